"""The pre-flight check: refuse work that cannot fit, before any of it starts.

Each task may say which arrays it will write (``Task.arrays``), from its
parameters and its inputs' planned arrays, without reading data. Before a run
computes anything, the stages it would compute are sized in topological order,
and the run is refused, with one line naming the stage, the size and the limit,
when

* the artifacts (their arrays uncompressed, an upper bound of what is written)
  would not fit the store's free space, or
* one chunk of an array would not fit a worker's memory limit.

A stage that cannot tell its arrays (a mesh, a shape read from a file) is not
sized, nor are the stages below it that need its shape.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from .config import WorkflowConfig
from .errors import PreflightError
from .paths import is_remote
from .registry import PlannedArray


def size_text(nbytes: float) -> str:
    """``1536`` -> ``'1.5 kB'``: decimal units, as disks are sold."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB", "EB"):
        if abs(nbytes) < 1000 or unit == "EB":
            return f"{nbytes:.0f} B" if unit == "B" else f"{nbytes:.1f} {unit}"
        nbytes /= 1000
    return f"{nbytes:.1f} EB"  # pragma: no cover


def planned_arrays(config: WorkflowConfig) -> dict[str, dict[str, PlannedArray] | None]:
    """Each stage's planned arrays (None where unknown), in topological order."""
    out: dict[str, dict[str, PlannedArray] | None] = {}
    chunks = tuple(config.workflow.chunks)
    for name in config.order:
        spec = config.stages[name]
        plan = spec.task.arrays
        if plan is None:
            out[name] = None
            continue
        inputs = {slot: out.get(up) for slot, up in spec.inputs.items()}
        try:
            arrays = plan(spec.params, inputs, chunks)
        except (ArithmeticError, ValueError, KeyError, TypeError):  # it cannot tell: not sized
            arrays = None
        out[name] = dict(arrays) if arrays is not None else None
    return out


def _describe(arrays: Mapping[str, PlannedArray], limit: int = 2) -> str:
    big = sorted(arrays.items(), key=lambda kv: -kv[1].nbytes)[:limit]
    return ", ".join(f"{n} {list(a.shape)} {a.dtype}" for n, a in big)


def free_bytes(root: Any) -> int | None:
    """Free space where the store is (None for an object store)."""
    if is_remote(root):
        return None
    path = Path(root)
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None


def check(config: WorkflowConfig, stages: Iterable[str], *, store_root: Any,
          memory_limit: int | None) -> dict[str, int]:
    """Refuse (``PreflightError``) the ``stages`` to compute when they cannot fit; else their sizes in bytes."""
    where = config.path.name
    planned = planned_arrays(config)
    chunks = tuple(config.workflow.chunks)
    sizes: dict[str, int] = {}
    for name in stages:
        arrays = planned.get(name)
        if not arrays:
            continue
        task = config.stages[name].task.name
        sizes[name] = sum(a.nbytes for a in arrays.values())
        if memory_limit:
            for array_name, a in arrays.items():
                chunk = a.chunk_nbytes(chunks)
                if chunk > memory_limit:
                    shown = list(a.chunks or ())
                    raise PreflightError(
                        f"{where}: stage {name} ({task}): one chunk of {array_name} {list(a.shape)} {a.dtype}"
                        f"{f' (chunks {shown})' if shown else ''} would be {size_text(chunk)}, above a worker's "
                        f"memory limit of {size_text(memory_limit)}; make it smaller or give the workers more "
                        "memory ([workflow.cluster] memory)")
    free = free_bytes(store_root)
    if free is not None and sizes:
        total = 0
        for name, nbytes in sizes.items():
            total += nbytes
            if total > free:
                task = config.stages[name].task.name
                whole = "" if total == nbytes else f" ({size_text(total)} with the stages before it)"
                raise PreflightError(
                    f"{where}: stage {name} ({task}): its artifact would be {size_text(nbytes)}{whole} "
                    f"({_describe(planned[name] or {})}), above the {size_text(free)} free in the store "
                    f"{store_root}; make it smaller or free space")
    return sizes


def memory_limit(config: WorkflowConfig, mode: str) -> int | None:
    """A worker's memory limit for this run: what the runner gives a local cluster, else what is known."""
    cluster = config.workflow.cluster
    if cluster.memory:
        from dask.utils import parse_bytes

        return parse_bytes(cluster.memory)
    if mode == "local" and cluster.kind == "local":
        n = cluster.workers or int(os.environ.get("CTFLOW_WORKERS", 0)) or (os.cpu_count() or 1)
        return int(_memory("total") * 0.8 / n)
    if mode in ("threads", "sync"):
        return int(_memory("available"))
    return None


def _memory(which: str) -> int:
    try:  # without importing psutil, on POSIX
        pages = os.sysconf("SC_PHYS_PAGES" if which == "total" else "SC_AVPHYS_PAGES")
        return pages * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        import psutil

        return getattr(psutil.virtual_memory(), which)
