"""The stage DAG: keys, cache state and why a stage is stale.

Keys are computed in topological order from each stage's task, code version,
parameters (defaults filled in) and its inputs' keys, so a changed parameter
changes the key of its stage and of every stage downstream, and nothing else.
No artifact data is read.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .config import WorkflowConfig
from .keys import canonical, key_of, key_parts
from .store import Store
from .stores import open_store


@dataclass(frozen=True)
class StagePlan:
    stage: str
    task: str
    key: str
    parts: dict[str, Any]
    upstream: dict[str, str]  # slot -> stage

    @property
    def dask_key(self) -> str:
        return f"{self.stage}-{self.key[:10]}"


def plan(config: WorkflowConfig) -> dict[str, StagePlan]:
    """Every stage's key, in topological order."""
    plans: dict[str, StagePlan] = {}
    for name in config.order:
        spec = config.stages[name]
        task = spec.task
        params = spec.param_dict
        inputs = {slot: plans[up].key for slot, up in spec.inputs.items()}
        extra: dict[str, Any] = {}
        if task.uses_chunks and spec.storage == "zarr":
            extra["chunks"] = list(config.workflow.chunks)
        if task.fingerprint is not None:
            extra["fingerprint"] = canonical(dict(task.fingerprint(spec.params, config.directory)))
        parts = key_parts(task.name, task.code_version(), params, inputs, extra)
        plans[name] = StagePlan(name, task.name, key_of(parts), parts, dict(spec.inputs))
    return plans


def status(config: WorkflowConfig, plans: dict[str, StagePlan] | None = None) -> dict[str, dict[str, Any]]:
    """``cached``, ``stale`` (an older artifact of the stage exists) or ``missing``."""
    plans = plans or plan(config)
    store = open_store(config.store_url)
    history = _history(store, config.workflow.name)
    out: dict[str, dict[str, Any]] = {}
    for name in config.order:
        p = plans[name]
        path = store.entry_path(p.task, p.key)
        if store.has(p.task, p.key):
            state = "cached"
        elif _nearest(store, p, history) is not None:
            state = "stale"
        else:
            state = "missing"
        out[name] = {"task": p.task, "key": p.key, "status": state, "artifact": str(path)}
    return out


def _history(store: Store, workflow: str) -> dict[str, list[str]]:
    """For each stage name, the keys it had in earlier runs of this workflow, newest first."""
    seen: dict[str, list[str]] = {}
    for record in reversed(store.runs()):
        if record.get("workflow") != workflow:
            continue
        for stage, info in record.get("stages", {}).items():
            keys = seen.setdefault(stage, [])
            if info["key"] not in keys:
                keys.append(info["key"])
    return seen


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


def diff_parts(old: dict[str, Any], new: dict[str, Any]) -> list[tuple[str, str, Any, Any]]:
    """(what, name, old, new) for each part of a key that differs."""
    diffs: list[tuple[str, str, Any, Any]] = []
    if old.get("code_version") != new.get("code_version"):
        diffs.append(("code", "version", old.get("code_version"), new.get("code_version")))
    for what in ("params", "extra"):
        a, b = _flatten(old.get(what, {})), _flatten(new.get(what, {}))
        for k in sorted(set(a) | set(b)):
            if a.get(k, "<unset>") != b.get(k, "<unset>"):
                diffs.append((what[:-1] if what == "params" else "setting", k, a.get(k, "<unset>"), b.get(k, "<unset>")))
    a, b = old.get("inputs", {}), new.get("inputs", {})
    for slot in sorted(set(a) | set(b)):
        if a.get(slot) != b.get(slot):
            diffs.append(("input", slot, a.get(slot), b.get(slot)))
    return diffs


def _nearest(store: Store, p: StagePlan, history: dict[str, list[str]]):
    """The artifact of this stage nearest to its current key, or None."""
    for key in history.get(p.stage, []):
        meta = store.meta(p.task, key)
        if meta is not None:
            return key, meta, "the last run of this stage"
    best = None
    for entry in store.entries(p.task):
        if entry.meta.get("stage") != p.stage:
            continue
        n = len(diff_parts(entry.meta.get("key_parts", {}), p.parts))
        if best is None or n < best[0]:
            best = (n, entry.key, entry.meta)
    if best is not None:
        return best[1], best[2], "the closest artifact of this stage"
    return None


def explain(config: WorkflowConfig, stage: str, plans: dict[str, StagePlan] | None = None,
            _depth: int = 0) -> list[str]:
    """Lines saying why ``stage`` is not cached (or that it is)."""
    plans = plans or plan(config)
    p = plans[stage]
    store = open_store(config.store_url)
    indent = "  " * _depth
    if store.has(p.task, p.key):
        return [f"{indent}{stage} ({p.task}) is cached: {p.task}/{p.key[:12]}"]
    near = _nearest(store, p, _history(store, config.workflow.name))
    if near is None:
        return [f"{indent}{stage} ({p.task}) is missing: no artifact of this stage is in the store yet"]
    key, meta, which = near
    lines = [f"{indent}{stage} ({p.task}) is stale: {which}, {p.task}/{key[:12]}, differs in:"]
    diffs = diff_parts(meta.get("key_parts", {}), p.parts)
    if not diffs:
        lines.append(f"{indent}  nothing recorded (an entry written by another ctflow version)")
    for what, name, old, new in diffs:
        if what == "input":
            up = p.upstream.get(name, "?")
            lines.append(f"{indent}  input {name!r} (stage {up}): its key changed")
            lines += explain(config, up, plans, _depth + 2) if up in plans else []
        elif what == "code":
            lines.append(f"{indent}  code version: {old} -> {new}")
        else:
            lines.append(f"{indent}  {what} {name}: {_show(old)} -> {_show(new)}")
    return lines


def _show(v: Any) -> str:
    import json

    return v if v == "<unset>" else json.dumps(v)
