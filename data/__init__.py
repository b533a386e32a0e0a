"""ctflow's bundled data, installed as the package ``ctflow.data``: the attenuation tables and the samples.

Read it with :func:`importlib.resources.files`; see ``README.md`` beside this file.
"""
