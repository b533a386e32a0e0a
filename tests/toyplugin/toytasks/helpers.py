"""A helper module: editing it must invalidate the tasks that import it."""


def offset() -> float:
    return 0.0
