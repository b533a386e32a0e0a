"""The task contract, and how the engine finds tasks.

A task is a pipeline stage's implementation. It declares its name, a version,
a pydantic ``Params`` model, named input slots with the artifact kinds they
take, the kind of artifact it makes, and the function that does the work::

    task = Task(
        name="smooth",
        version="1",
        params=SmoothParams,
        inputs={"input": "zarr/volume"},
        output="zarr/volume",
        run=smooth_stage,
    )

and registers it in its package's ``pyproject.toml``::

    [project.entry-points."ctflow.tasks"]
    smooth = "mypackage.smooth:task"

The engine finds tasks only through the ``ctflow.tasks`` entry-point group;
the built-in stages register there in the same way as a third-party package.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cache
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict

from .artifacts import fit_chunks
from .errors import RegistryError
from .keys import code_version

if TYPE_CHECKING:
    from .context import StageContext

ENTRY_POINT_GROUP = "ctflow.tasks"
#: what ``Task.edits`` may declare: the kinds of values the dashboard knows how to edit
EDIT_KINDS = ("labels", "label-groups")


class Params(BaseModel):
    """Base class for a task's parameters: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass(frozen=True)
class PlannedArray:
    """An array that a stage will write, known before it runs: for the pre-flight check.

    ``chunks`` is the stage's own chunk shape, when it does not use the
    workflow's default chunks fitted to ``shape``.
    """

    shape: tuple[int, ...]
    dtype: str
    chunks: tuple[int, ...] | None = None

    @property
    def nbytes(self) -> int:
        import math

        return math.prod(self.shape) * _itemsize(self.dtype)

    def chunk_nbytes(self, default_chunks: tuple[int, ...]) -> int:
        import math

        return math.prod(self.chunks or fit_chunks(default_chunks, self.shape)) * _itemsize(self.dtype)


def _itemsize(dtype: str) -> int:
    import numpy as np

    return np.dtype(dtype).itemsize


#: ``arrays(params, inputs, chunks) -> {name: PlannedArray} | None``: see ``Task.arrays``
ArraysPlan = Callable[[Any, Mapping[str, "Mapping[str, PlannedArray] | None"], tuple[int, ...]],
                      "Mapping[str, PlannedArray] | None"]


@dataclass(frozen=True)
class Task:
    """One registered task: see the module docstring."""

    name: str
    version: str
    params: type[Params]
    #: the artifact kind it makes, such as ``zarr/volume``; or a function of
    #: the parameters, for a task (a loader) whose output depends on them
    output: str | Callable[[Params], str]
    run: Callable[[StageContext], Mapping[str, Any] | None]
    inputs: Mapping[str, str | tuple[str, ...]] = field(default_factory=dict)
    optional_inputs: tuple[str, ...] = ()
    #: ``fingerprint(params, workflow_dir) -> dict`` adds facts about external
    #: files to the key (a loader's input files, say); it must be cheap.
    fingerprint: Callable[[Params, Any], Mapping[str, Any]] | None = None
    #: ``{".inp": write(entry_dir, out_path) -> list[Path]}``: the task's own
    #: exporters, tried before the generic ones of its storage format
    exporters: Mapping[str, Callable[[Any, Any], Any]] = field(default_factory=dict)
    #: ``describe_file(path, folder) -> {"description": str, "stages": {name: table}} | None``: the
    #: stages of a workflow for the data file at ``path`` (``ctflow init --from FILE FOLDER``; paths in
    #: the tables relative to ``folder``), or None where the task does not read such a file
    describe_file: Callable[[Any, Any], Mapping[str, Any] | None] | None = None
    #: ``{name: preview(inputs, params, out) -> list[Path]}``: quick looks that a user takes before
    #: committing to a run (``ctflow preview WORKFLOW STAGE``): each gets the stage's input
    #: artifacts' entry folders by slot, its parameters and an output path, and writes there
    previews: Mapping[str, Callable[[Mapping[str, Any], Any, Any], Any]] = field(default_factory=dict)
    #: the metrics (dotted names inside the stage's metrics) that summarise it:
    #: sweeps show these first, the report leads with them and a run ends with them
    headline: tuple[str, ...] = ()
    #: ``{what: path inside the entry}``: files a user opens in other programs (a ``.vtu`` for ParaView, a
    #: deck for a solver), named at the end of ``ctflow run``
    opens: Mapping[str, str] = field(default_factory=dict)
    #: the input whose image this task's main array labels (0 background, 1, 2, ... its objects):
    #: ``ctflow export WORKFLOW STAGE -o x.ome.zarr`` then writes that image with these labels as
    #: its NGFF ``labels/``
    labels_of: str | None = None
    #: mesh cell or point fields (names, or parts of names) that measure element
    #: quality: the report shows their histogram
    quality_fields: tuple[str, ...] = ()
    #: mesh fields that hold stresses: the report draws the mesh coloured by
    #: them, and the dashboard colours by the first of them it finds; both clip
    #: the scale of these and of the quality fields to the 1st-99th percentile
    stress_fields: tuple[str, ...] = ()
    #: whether the workflow's default chunk shape is part of the key
    uses_chunks: bool = True
    description: str = ""
    #: ``arrays(params, inputs, chunks) -> {name: PlannedArray}``: the arrays the
    #: stage will write, from its parameters and its inputs' planned arrays
    #: (``inputs[slot]`` is None where they are unknown) and the workflow's
    #: chunks, without reading data; None where it cannot tell. The pre-flight
    #: check refuses work whose artifacts or chunks would not fit.
    arrays: ArraysPlan | None = None
    #: the libraries (distribution names) whose versions the task's results
    #: depend on: recorded with each artifact beside the engine's own
    libraries: tuple[str, ...] = ()
    #: parameters that the dashboard may edit from what it shows, by dotted key:
    #: ``{"corrections.drop": "labels", "corrections.merge": "label-groups"}``;
    #: ``labels`` is a list of label numbers (picked in a slice, to drop),
    #: ``label-groups`` a list of groups of two or more (to merge)
    edits: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key, kind in self.edits.items():
            if kind not in EDIT_KINDS:
                raise RegistryError(f"task {self.name!r}: edits[{key!r}] = {kind!r}: must be one of "
                                    f"{', '.join(EDIT_KINDS)}")

    @property
    def module(self) -> str:
        return self.run.__module__

    def output_kind(self, params: Params | None = None) -> str:
        """The kind of artifact made with these parameters."""
        if callable(self.output):
            if params is None:
                params = self.params()
            return self.output(params)
        return self.output

    def code_version(self) -> str:
        return code_version(self.version, self.module)

    def check_code_version(self, planned: str) -> None:
        """Raise :class:`CodeChanged` when the code on disk is not the ``planned`` version (a key's)."""
        now = self.code_version()
        if now != planned:
            raise CodeChanged(f"the code of task {self.name!r} changed on disk during the run, or this worker "
                              f"runs other code (planned {planned}, here {now}); nothing was stored under the "
                              f"planned key: run again")


class CodeChanged(RuntimeError):
    """A task's code on disk is not the code its key was planned with."""


@cache
def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    # scanning every installed distribution costs tens of milliseconds: once per process
    found: dict[str, importlib.metadata.EntryPoint] = {}
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep)
    return found


def known_tasks() -> list[str]:
    """Names of every registered task, without importing any of them."""
    return sorted(_entry_points())


@cache
def get_task(name: str) -> Task:
    """Load the task registered as ``name``."""
    eps = _entry_points()
    if name not in eps:
        known = ", ".join(known_tasks()) or "none are installed"
        raise RegistryError(f"unknown task {name!r}; known tasks: {known}")
    ep = eps[name]
    try:
        obj = ep.load()
    except Exception as e:  # a broken plugin must not look like a missing one
        raise RegistryError(
            f"task {name!r} ({ep.value}) failed to import: {type(e).__name__}: {e}"
        ) from e
    if not isinstance(obj, Task):
        raise RegistryError(
            f"entry point {name!r} = {ep.value!r} is a {type(obj).__name__}, not a ctflow Task"
        )
    if obj.name != name:
        raise RegistryError(f"entry point {name!r} loads a task named {obj.name!r}")
    return obj


def clear_cache() -> None:
    get_task.cache_clear()
    _entry_points.cache_clear()
