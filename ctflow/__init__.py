"""ctflow: X-ray CT data to finite-element models, as a content-hashed dask workflow.

The ``ctflow`` package is the engine (configuration, keys, store, graph,
runner, CLI). It knows nothing of CT: the pipeline's stages are tasks, found
through the ``ctflow.tasks`` entry-point group.
"""

from importlib.metadata import PackageNotFoundError, version

from .context import InputArtifact, StageContext
from .errors import CtflowError
from .registry import Params, Task
from .runner import RunResult
from .workflow import Workflow

try:
    __version__ = version("ctflow")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = ["CtflowError", "InputArtifact", "Params", "RunResult", "StageContext", "Task", "Workflow", "__version__"]
