"""What the dashboard and the report both look up for a workflow: its sweep results, the volume under labels.

Both read the store through these, so that a sweep found by one is found by
the other and labels are laid over the same volume in both.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .. import artifacts, graph
from ..errors import CtflowError
from ..store import Store
from ..stores import open_store
from . import previews

__all__ = ["find_sweeps", "nearest_volume"]


def _content_sha(doc: Any) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def find_sweeps(config, extra: Sequence[Path] = ()) -> list[dict[str, Any]]:
    """Sweep results of this workflow: ``extra`` files, ``<store>/sweeps/*.json``, and
    JSON results beside the workflow file (what ``ctflow sweep -o results.csv`` writes)."""
    candidates = [Path(p) for p in extra]
    sdir = open_store(config.store_url).root / "sweeps"
    if sdir.is_dir():
        candidates += sorted(sdir.glob("*.json"))
    candidates += sorted(config.directory.glob("*.json"))
    out, seen, contents = [], set(), set()
    for path in candidates:
        path = path.resolve()
        if path in seen or not path.is_file() or path.stat().st_size > 20_000_000:
            continue
        seen.add(path)
        try:
            text = path.read_text()
            doc = json.loads(text)
        except (OSError, ValueError):
            continue
        if _content_sha(doc) in contents:
            continue  # the same result saved twice (beside the workflow and in the store)
        contents.add(_content_sha(doc))
        if not (isinstance(doc, dict) and isinstance(doc.get("sweep"), dict) and isinstance(doc.get("variants"), list)):
            continue
        if doc.get("workflow") not in (None, config.workflow.name):
            continue
        out.append({"id": len(out), "path": str(path), "doc": doc, "metrics": previews.sweep_numeric_metrics(doc)})
    return out


def nearest_volume(config, plans: Mapping[str, graph.StagePlan], store: Store, stage: str, shape: Sequence[int], *,
                   open_group=None) -> tuple[str, str] | None:
    """The nearest upstream (else any) cached volume stage whose main 3D array has ``shape``.

    Returns ``(stage, array path)``: what labels of ``stage`` are laid over.
    """
    order: list[str] = []
    todo = list(config.stages[stage].inputs.values())
    while todo:
        s = todo.pop(0)
        if s not in order:
            order.append(s)
            todo.extend(config.stages[s].inputs.values())
    order += [s for s in config.order if s not in order and s != stage]
    for s in order:
        spec = config.stages[s]
        if spec.storage != "zarr" or spec.kind.startswith("zarr/labels"):
            continue
        p = plans[s]
        if not store.has(p.task, p.key):
            continue
        try:
            group = open_group(s) if open_group else artifacts.open_zarr(store.entry_path(p.task, p.key))
            main = artifacts.main_array_name(group)
            if list(group[main].shape) == list(shape):
                return s, main
        except (CtflowError, KeyError):
            continue
    return None
