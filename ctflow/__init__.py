"""ctflow: X-ray CT data to finite-element models, as a content-hashed dask workflow.

The ``ctflow`` package is the engine (configuration, keys, store, graph,
runner, CLI). It knows nothing of CT: the pipeline's stages are tasks, found
through the ``ctflow.tasks`` entry-point group.

The names below are imported on first use, so that ``import ctflow`` (and a
task module's ``from ctflow import Params, Task``) costs only what it uses.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

_EXPORTS = {
    "CtflowError": ".errors",
    "InputArtifact": ".context",
    "Params": ".registry",
    "PlannedArray": ".registry",
    "RunResult": ".runner",
    "StageContext": ".context",
    "Task": ".registry",
    "Workflow": ".workflow",
}

try:
    __version__ = version("ctflow")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = [*sorted(_EXPORTS), "__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ctflow' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
