"""The example workflows, installed as the package ``ctflow.workflows``; ``ctflow init DIR`` copies them out."""
