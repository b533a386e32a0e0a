"""``workflow.toml`` to validated models, with ``--set`` overrides.

A workflow file has two tables: ``[workflow]`` (name, store, default chunk
shape) and ``[stages.NAME]``, one per stage. A stage table names its ``task``,
its upstream stage (``input = "prep"``, or ``inputs = {slot = "stage"}`` for a
task with several slots), and the task's own parameters, which the task's
pydantic model validates. Every error names the file (or ``--set``), the
stage and the key, and says what would be accepted.
"""

from __future__ import annotations

import json
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import annotated_types
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .artifacts import kind_fits
from .errors import RegistryError, WorkflowError
from .registry import Params, Task, get_task

OVERRIDE_SOURCE = "--set"
RESERVED_STAGE_KEYS = ("task", "input", "inputs")


class ClusterSection(BaseModel):
    """The ``[workflow.cluster]`` table: the cluster ctflow starts (see :mod:`ctflow.clusters`)."""

    model_config = ConfigDict(extra="forbid")

    kind: typing.Literal["local", "slurm", "pbs", "sge", "lsf", "htcondor", "kubernetes"] = Field(
        default="local", description="local (a LocalCluster), a dask-jobqueue batch system, or kubernetes")
    workers: int | None = Field(default=None, ge=1, description="worker processes (jobs, pods); default: "
                                "one per CPU for local, 1 otherwise")
    threads: int = Field(default=1, ge=1, description="threads per worker")
    memory: str | None = Field(default=None, description="memory per worker, such as '8GiB'")
    options: dict[str, typing.Any] = Field(default_factory=dict, description="passed to the cluster class "
                                           "as they are (queue, account, walltime, image, ...)")


class WorkflowSection(BaseModel):
    """The ``[workflow]`` table."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, description="the workflow's name")
    store: str = Field(
        default=".ctflow",
        description="a directory relative to the workflow file, or an fsspec URL",
    )
    chunks: tuple[int, ...] = Field(
        default=(32, 256, 256), description="the default chunk shape (z, y, x) of volumes"
    )
    scheduler: str | None = Field(
        default=None,
        description="'local' (a LocalCluster), 'threads', 'sync' or tcp://HOST:PORT",
    )
    cluster: ClusterSection = Field(default_factory=ClusterSection,
                                    description="the cluster ctflow starts when no scheduler address is given")
    description: str = Field("", description="a line about the workflow, shown in its report")

    @field_validator("chunks")
    @classmethod
    def _positive(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or any(c < 1 for c in v):
            raise ValueError("must be a list of positive integers, such as [32, 256, 256]")
        return v


@dataclass
class StageSpec:
    """One validated stage of a workflow."""

    name: str
    task: Task
    params: Params
    inputs: dict[str, str]  # slot -> upstream stage name
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def param_dict(self) -> dict[str, Any]:
        return self.params.model_dump(mode="json")

    @property
    def kind(self) -> str:
        """The artifact kind this stage makes."""
        return self.task.output_kind(self.params)

    @property
    def storage(self) -> str:
        """Its storage format: the first part of the kind (zarr, mesh, table)."""
        return self.kind.split("/")[0]


@dataclass
class WorkflowConfig:
    """A whole validated workflow."""

    path: Path
    workflow: WorkflowSection
    stages: dict[str, StageSpec]
    order: list[str]  # topological
    overrides: dict[str, Any]
    sweep: dict[str, Any] = field(default_factory=dict)  # the [sweep] table, unexpanded

    @property
    def directory(self) -> Path:
        return self.path.parent

    @property
    def store_url(self) -> str:
        store = self.workflow.store
        if "://" in store:
            return store
        p = Path(store).expanduser()
        if not p.is_absolute():
            p = self.directory / p
        return str(p.resolve())

    def upstream(self, stage: str) -> list[str]:
        """``stage`` and every stage it depends on, in topological order."""
        needed: set[str] = set()
        todo = [stage]
        while todo:
            s = todo.pop()
            if s in needed:
                continue
            needed.add(s)
            todo.extend(self.stages[s].inputs.values())
        return [s for s in self.order if s in needed]

    def downstream(self, stage: str) -> list[str]:
        """``stage`` and every stage that depends on it, in topological order."""
        hit = {stage}
        for s in self.order:
            if any(u in hit for u in self.stages[s].inputs.values()):
                hit.add(s)
        return [s for s in self.order if s in hit]


# ---------------------------------------------------------------- formatting


def show_value(value: Any) -> str:
    """A value as the user would write it in TOML."""
    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return repr(value)


def _members(annotation: Any) -> tuple[Any, ...]:
    """The types a (possibly optional, annotated or union) annotation stands for."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _members(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        return tuple(m for a in typing.get_args(annotation) if a is not type(None) for m in _members(a))
    return (annotation,)


def _is_model(t: Any) -> bool:
    return isinstance(t, type) and issubclass(t, BaseModel)


def resolve_loc(model: type[BaseModel], loc: tuple[Any, ...]):
    """A pydantic error's location as the user wrote it, with the field found there.

    Pydantic puts the name of the union member it tried into the location
    (``materials.default.Material.E``); the user wrote ``materials.default.E``.
    Returns ``(loc, field info or None, the model that holds the field)``.
    """
    out: list[Any] = []
    current: tuple[Any, ...] = (model,)
    info, parent = None, model
    for part in loc:
        models = [t for t in current if _is_model(t)]
        if isinstance(part, str) and len(current) > 1 and not any(part in m.model_fields for m in models):
            named = [t for t in current if getattr(t, "__name__", None) == part]
            if named or not any(typing.get_origin(t) in (dict, Mapping) for t in current):
                current = tuple(named) or current  # a union member's tag: not part of what the user wrote
                continue
        out.append(part)
        owner = next((m for m in models if isinstance(part, str) and part in m.model_fields), None)
        if owner is not None:
            parent, info = owner, owner.model_fields[part]
            current = _members(info.annotation)
            continue
        if len(models) == 1:  # an unknown key inside this model
            parent = models[0]
        nxt: list[Any] = []
        for t in current:
            origin, args = typing.get_origin(t), typing.get_args(t)
            if origin in (dict, Mapping) and len(args) == 2:
                nxt += _members(args[1])
            elif origin in (list, tuple, set, frozenset) and args and isinstance(part, int):
                nxt += _members(args[0] if origin is not tuple or len(args) == 2 and args[1] is Ellipsis
                                else args[min(part, len(args) - 1)])
        if not nxt:
            info = None
        current = tuple(nxt)
    return tuple(out), info, parent


def _interval(info) -> str | None:
    lo = hi = None
    lo_open = hi_open = False
    for m in getattr(info, "metadata", []):
        if isinstance(m, annotated_types.Gt):
            lo, lo_open = m.gt, True
        elif isinstance(m, annotated_types.Ge):
            lo, lo_open = m.ge, False
        elif isinstance(m, annotated_types.Lt):
            hi, hi_open = m.lt, True
        elif isinstance(m, annotated_types.Le):
            hi, hi_open = m.le, False
    if lo is None and hi is None:
        return None
    if lo is not None and hi is not None:
        return f"must be in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if lo is not None:
        return f"must be {'>' if lo_open else '>='} {lo}"
    return f"must be {'<' if hi_open else '<='} {hi}"


def explain_validation(err: Mapping[str, Any], model: type[BaseModel]) -> str:
    """One pydantic error as 'what would be accepted'."""
    _, info, parent = resolve_loc(model, tuple(err["loc"]))
    kind = err["type"]
    if kind == "extra_forbidden":
        accepted = ", ".join(sorted(parent.model_fields)) if parent is not None else ""
        return f"unknown key; accepted keys: {accepted}" if accepted else "unknown key"
    if kind == "missing":
        return "this key is required"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal") and info:
        text = _interval(info) or err["msg"]
    elif kind == "literal_error":
        expected = err.get("ctx", {}).get("expected", "")
        text = f"must be one of {expected.replace(' or ', ', ')}"
    else:
        text = err["msg"]
        for a, b in (("Input should be", "must be"), ("Value error, ", ""), ("Input", "the value")):
            text = text.replace(a, b)
    if info is not None and info.description:
        text += f", {info.description}"
    return text


def _format_loc(prefix: str, loc: tuple[Any, ...]) -> str:
    out = prefix
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else f".{part}"
    return out


def _get(data: Mapping[str, Any], loc: tuple[Any, ...]) -> Any:
    cur: Any = data
    for part in loc:
        try:
            cur = cur[part]
        except (KeyError, IndexError, TypeError):
            return None
    return cur


# ---------------------------------------------------------------- overrides


def parse_value(raw: str) -> Any:
    """A command-line value as TOML (``0.35``, ``[1, 2]``, ``"x"``); a bare word is a string."""
    raw = raw.strip()
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw  # --set recon.filter=hann


def parse_override(text: str) -> tuple[str, Any]:
    """``"recon.cutoff=0.35"`` -> ``("recon.cutoff", 0.35)``; values are TOML."""
    if "=" not in text:
        raise WorkflowError(f"{OVERRIDE_SOURCE} {text!r}: expected STAGE.KEY=VALUE, such as recon.cutoff=0.35")
    key, _, raw = text.partition("=")
    key = key.strip()
    if not key or "." not in key:
        raise WorkflowError(f"{OVERRIDE_SOURCE} {text!r}: expected STAGE.KEY=VALUE, such as recon.cutoff=0.35")
    return key, parse_value(raw)


def _apply_overrides(doc: dict[str, Any], overrides: Mapping[str, Any],
                     source: str = OVERRIDE_SOURCE) -> set[tuple[str, ...]]:
    touched: set[tuple[str, ...]] = set()
    stages = doc.setdefault("stages", {})
    for dotted, value in overrides.items():
        parts = tuple(p for p in dotted.split("."))
        if parts[0] == "stages":
            parts = parts[1:]
        if parts[0] == "workflow":
            path = parts
            table = doc.setdefault("workflow", {})
            rest = parts[1:]
        else:
            if parts[0] not in stages:
                known = ", ".join(stages) or "none"
                raise WorkflowError(f"{source} {dotted}: no stage {parts[0]!r}; stages are: {known}")
            path = ("stages",) + parts
            table = stages[parts[0]]
            rest = parts[1:]
        if not rest:
            raise WorkflowError(f"{source} {dotted}: name a key inside the table")
        for p in rest[:-1]:
            nxt = table.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise WorkflowError(f"{source} {dotted}: {p!r} is a {type(nxt).__name__}, not a table")
            table = nxt
        table[rest[-1]] = value
        touched.add(path)
    return touched


# ---------------------------------------------------------------- loading


def load_workflow(path: str | Path, overrides: Mapping[str, Any] | None = None, *,
                  source: str = OVERRIDE_SOURCE) -> WorkflowConfig:
    """Read, override, validate, resolve and order a workflow file.

    ``source`` names the overrides in error messages (``--set``, ``--param``).
    """
    path = Path(path)
    doc = read_workflow(path)
    sweep = doc.pop("sweep", None)
    overrides = dict(overrides or {})
    where = _Sources(str(path), source, _apply_overrides(doc, overrides, source))
    section = _validate_section(doc, where)
    specs = {name: _validate_stage(name, table, where) for name, table in _stage_tables(doc, where).items()}
    _resolve_inputs(specs, doc["stages"], where)
    order = _toposort(str(path), specs)
    if sweep is not None and not isinstance(sweep, dict):
        raise WorkflowError(f"{path}: sweep: must be a table of \"STAGE.KEY\" = [values] or \"start:stop:step\"")
    return WorkflowConfig(path=path.resolve(), workflow=section, stages=specs, order=order, overrides=overrides,
                          sweep=dict(sweep or {}))


def read_workflow(path: Path) -> dict[str, Any]:
    """The workflow file's TOML document."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as e:
        raise WorkflowError(f"{path}: no such workflow file") from e
    except (OSError, UnicodeDecodeError) as e:
        raise WorkflowError(f"{path}: cannot read the workflow file: {e}") from e
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise WorkflowError(f"{path}: invalid TOML: {e}") from e


@dataclass(frozen=True)
class _Sources:
    """Where each key came from: the file, or the overrides that touched it."""

    file: str
    overrides: str
    touched: set[tuple[str, ...]]

    def of(self, loc: tuple[Any, ...]) -> str:
        loc = tuple(str(p) for p in loc)
        if any(loc[:n] in self.touched for n in range(len(loc), 0, -1)):
            return self.overrides
        return self.file


def _validation_error(e: ValidationError, model: type[BaseModel], raw: Mapping[str, Any], prefix: tuple[str, ...],
                      where: _Sources) -> WorkflowError:
    """The first error of ``e`` as one line: the key and the value as the user wrote them, what is accepted."""
    err = e.errors()[0]
    loc, _, _ = resolve_loc(model, tuple(err["loc"]))
    shown = "" if err["type"] == "missing" else f" = {show_value(_get(raw, loc))}"
    return WorkflowError(f"{where.of(prefix + loc)}: {_format_loc('.'.join(prefix), loc)}{shown}: "
                         f"{explain_validation(err, model)}")


def _validate_section(doc: dict[str, Any], where: _Sources) -> WorkflowSection:
    for top in doc:
        if top not in ("workflow", "stages"):
            raise WorkflowError(f"{where.file}: {top}: unknown table; accepted: workflow, stages, sweep")
    if "workflow" not in doc or not isinstance(doc["workflow"], dict):
        raise WorkflowError(f"{where.file}: workflow: a [workflow] table with a name is required")
    try:
        return WorkflowSection.model_validate(doc["workflow"])
    except ValidationError as e:
        raise _validation_error(e, WorkflowSection, doc["workflow"], ("workflow",), where) from e


def _stage_tables(doc: dict[str, Any], where: _Sources) -> dict[str, Any]:
    raw_stages = doc.get("stages", {})
    if not isinstance(raw_stages, dict) or not raw_stages:
        raise WorkflowError(f"{where.file}: stages: at least one [stages.NAME] table is required")
    return raw_stages


def _validate_stage(name: str, table: Any, where: _Sources) -> StageSpec:
    """One ``[stages.NAME]`` table: its task, its input slots and its parameters."""
    at = f"stages.{name}"
    if not isinstance(table, dict):
        raise WorkflowError(f"{where.file}: {at}: must be a table, such as [stages.{name}]")
    if "task" not in table:
        raise WorkflowError(f"{where.file}: {at}.task: this key is required: the registered task to run")
    try:
        task = get_task(str(table["task"]))
    except RegistryError as e:
        raise WorkflowError(f"{where.of(('stages', name, 'task'))}: {at}.task = {show_value(table['task'])}: {e}") from e
    inputs = _stage_inputs(name, table, task, where)
    params_raw = {k: v for k, v in table.items() if k not in RESERVED_STAGE_KEYS}
    try:
        params = task.params.model_validate(params_raw)
    except ValidationError as e:
        raise _validation_error(e, task.params, params_raw, ("stages", name), where) from e
    return StageSpec(name=name, task=task, params=params, inputs=inputs, raw=params_raw)


def _stage_inputs(name: str, table: dict[str, Any], task: Task, where: _Sources) -> dict[str, str]:
    """``input = "stage"`` or ``inputs = {slot = "stage"}``, checked against the task's slots."""
    at, src = f"stages.{name}", where.file
    if "input" in table and "inputs" in table:
        raise WorkflowError(f"{src}: {at}: give either input or inputs, not both")
    inputs: dict[str, str] = {}
    if "input" in table:
        value = table["input"]
        if not isinstance(value, str):
            raise WorkflowError(f"{where.of(('stages', name, 'input'))}: {at}.input = {show_value(value)}: "
                                "must be the name of one upstream stage")
        slots = list(task.inputs)
        if len(slots) != 1:
            accepted = "no inputs" if not slots else "inputs = { " + ", ".join(f'{s} = "STAGE"' for s in slots) + " }"
            raise WorkflowError(f"{src}: {at}.input: task {task.name!r} takes {len(slots)} inputs; write {accepted}")
        inputs[slots[0]] = value
    elif "inputs" in table:
        value = table["inputs"]
        if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
            raise WorkflowError(f"{src}: {at}.inputs = {show_value(value)}: must be a table of slot = \"stage\"")
        for slot, up in value.items():
            if slot not in task.inputs:
                accepted = ", ".join(task.inputs) or "none"
                raise WorkflowError(f"{where.of(('stages', name, 'inputs', slot))}: {at}.inputs.{slot}: "
                                    f"task {task.name!r} has no slot {slot!r}; its slots: {accepted}")
            inputs[slot] = up
    for slot in task.inputs:
        if slot not in inputs and slot not in task.optional_inputs:
            key = "input" if len(task.inputs) == 1 else f"inputs.{slot}"
            raise WorkflowError(f"{src}: {at}.{key}: this key is required: task {task.name!r} takes "
                                f"{task.inputs[slot]} in slot {slot!r}")
    return inputs


def _resolve_inputs(specs: Mapping[str, StageSpec], raw_stages: Mapping[str, Any], where: _Sources) -> None:
    """Every input names a stage, and that stage makes a kind its slot takes."""
    for name, spec in specs.items():
        for slot, up in spec.inputs.items():
            key = "input" if "input" in raw_stages[name] else f"inputs.{slot}"
            loc = ("stages", name) + tuple(key.split("."))
            if up not in specs:
                known = ", ".join(s for s in specs if s != name) or "none"
                raise WorkflowError(f"{where.of(loc)}: stages.{name}.{key} = {show_value(up)}: no such stage; "
                                    f"stages are: {known}")
            produced = specs[up].kind
            accepted = spec.task.inputs[slot]
            if not kind_fits(produced, accepted):
                acc = accepted if isinstance(accepted, str) else " or ".join(accepted)
                raise WorkflowError(f"{where.of(loc)}: stages.{name}.{key} = {show_value(up)}: stage {up!r} makes "
                                    f"{produced}, but slot {slot!r} of task {spec.task.name!r} takes {acc}")


def _toposort(src: str, specs: Mapping[str, StageSpec]) -> list[str]:
    """Stages in dependency order (file order among equals); a cycle is an error."""
    state: dict[str, int] = {}
    order: list[str] = []
    stack: list[str] = []

    def visit(name: str) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            cycle = stack[stack.index(name):] + [name]
            raise WorkflowError(f"{src}: stages form a cycle: {' -> '.join(cycle)}")
        state[name] = 1
        stack.append(name)
        for up in specs[name].inputs.values():
            visit(up)
        stack.pop()
        state[name] = 2
        order.append(name)

    for name in specs:
        visit(name)
    return order
