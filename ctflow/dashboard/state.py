"""What the dashboard shows: the workflow, its stages' states, and their previews, read from the store.

The store is only read. The workflow file is re-read when it changes on disk;
the page is told through the ``version`` it polls.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .. import artifacts, graph
from ..config import load_workflow
from ..errors import ArtifactError, CtflowError, WorkflowError
from ..locks import Lock
from ..render import COLOURS, layers
from ..store import Store
from ..stores import open_store
from . import previews
from .corrections import ROLES, dotted, editable, file_version
from .lookups import find_sweeps, nearest_volume

POLL_S = 1.0


class _LRU(OrderedDict):
    def __init__(self, size: int):
        super().__init__()
        self.size = size
        self.lock = threading.Lock()

    def get_or(self, key, make):
        with self.lock:
            if key in self:
                self.move_to_end(key)
                return self[key]
        value = make()
        with self.lock:
            self[key] = value
            while len(self) > self.size:
                self.popitem(last=False)
        return value


class DashboardState:
    """The open workflow, re-read when its file changes, and the store it reads."""

    def __init__(self, path: str | Path, sweeps: Sequence[str | Path] = ()):
        self.path = Path(path).resolve()
        self.sweep_paths = [Path(p).resolve() for p in sweeps]
        self.lock = threading.RLock()
        self.config = None
        self.version = ""
        self.error: str | None = None
        self.message: str | None = None
        self._stat: tuple[int, int] | None = None
        self._plans: tuple[float, dict[str, graph.StagePlan]] | None = None
        self._explain: dict[tuple, list[str]] = {}
        self.groups = _LRU(16)
        self.surfaces = _LRU(4)
        self.windows = _LRU(64)
        self.refresh()
        if self.config is None:
            raise WorkflowError(self.error or f"{self.path}: cannot load the workflow")

    def refresh(self) -> None:
        """Reload the workflow when its file changed on disk (cheap when it did not)."""
        with self.lock:
            try:
                st = self.path.stat()
            except FileNotFoundError:
                self.error = (f"{self.path}: no such workflow file" if self.config is None else
                              f"{self.path.name}: the workflow file is gone; showing the last version read")
                return
            stat = (st.st_mtime_ns, st.st_size)
            if stat == self._stat:
                return
            self._stat = stat
            data = self.path.read_bytes()
            version = file_version(data)
            if version == self.version:
                return
            try:
                config = load_workflow(self.path)
            except CtflowError as e:
                self.error = f"{e} (showing the last valid version)" if self.config is not None else str(e)
                self.version = version
                return
            if self.config is not None:
                self.message = f"{self.path.name} changed on disk; reloaded at {time.strftime('%H:%M:%S')}"
            self.config, self.version, self.error = config, version, None
            self._plans = None

    @property
    def store(self) -> Store:
        return open_store(self.config.store_url)

    def plans(self) -> dict[str, graph.StagePlan]:
        with self.lock:
            now = time.monotonic()
            if self._plans is None or now - self._plans[0] > POLL_S / 2:
                self._plans = (now, graph.plan(self.config))
            return self._plans[1]

    def stage(self, name: str | None):
        if not name or name not in self.config.stages:
            raise WorkflowError(f"{self.path.name}: no stage {name!r}; stages are: {', '.join(self.config.order)}")
        return self.config.stages[name], self.plans()[name]

    # ------------------------------------------------------------ JSON documents

    def workflow_doc(self) -> dict[str, Any]:
        c = self.config
        depth = layers(c)
        rows: dict[int, int] = {}
        stages = []
        for name in c.order:
            spec = c.stages[name]
            row = rows.get(depth[name], 0)
            rows[depth[name]] = row + 1
            corr = None
            keys = editable(spec)
            if keys:
                dumped = spec.param_dict
                corr = {role: (dotted(dumped, keys[role]) or []) if role in keys else [] for role in ROLES.values()}
                corr["accepts"] = sorted(keys)
                corr["keys"] = keys
            stages.append({"name": name, "task": spec.task.name, "kind": spec.kind, "storage": spec.storage,
                           "inputs": dict(spec.inputs), "depth": depth[name], "row": row,
                           "params": spec.param_dict, "corrections": corr,
                           "description": spec.task.description})
        return {"name": c.workflow.name, "file": str(self.path), "store": c.store_url, "version": self.version,
                "error": self.error, "colours": COLOURS, "stages": stages, "poll_s": POLL_S}

    def _reason(self, name: str, plan: graph.StagePlan) -> list[str]:
        store = self.store

        def mtime(p: Path) -> int:
            try:
                return p.stat().st_mtime_ns
            except OSError:
                return 0

        ident = (name, plan.key, mtime(store.root / "runs"), mtime(store.root / plan.task))
        if ident not in self._explain:
            self._explain[ident] = graph.explain(self.config, name, self.plans())
        return self._explain[ident]

    def status_doc(self) -> dict[str, Any]:
        self.refresh()
        with self.lock:
            plans = self.plans()
            config = self.config
        store = self.store
        states = graph.status(config, plans)
        progress: dict[str, dict[str, Any]] = {}
        pdir = store.root / "progress"
        if pdir.is_dir():
            for run_dir in pdir.iterdir():
                for stage, info in store.read_progress(run_dir.name).items():
                    if stage not in progress or info.get("time", 0) > progress[stage].get("time", 0):
                        progress[stage] = info
        out: dict[str, dict[str, Any]] = {}
        for name, st in states.items():
            p = plans[name]
            doc = {"task": st["task"], "key": st["key"], "status": st["status"]}
            if st["status"] != "cached":
                lock = store.lock_path(p.task, p.key)
                failure = store.failure(p.task, p.key)
                if lock.exists() and not Lock.is_stale(lock)[0]:
                    doc["status"] = "running"
                    if name in progress:
                        doc["progress"] = {k: progress[name].get(k) for k in ("done", "total", "label")}
                elif failure is not None:
                    doc["status"] = "failed"
                    doc["error"] = failure.get("error")
                if st["status"] == "stale":
                    lines = self._reason(name, p)
                    doc["reason"] = "\n".join(lines)
            out[name] = doc
        runs = store.runs()
        latest = runs[-1] if runs else None
        dask = next((r for r in reversed(runs) if r.get("dask_dashboard")), None)
        running = any(s["status"] == "running" for s in out.values())
        doc: dict[str, Any] = {
            "version": self.version, "error": self.error, "message": self.message, "stages": out,
            "running": running, "time": time.time(),
            "last_run": None if latest is None else {k: latest.get(k) for k in ("id", "started", "finished", "status")},
        }
        if dask is not None:
            doc["dask_dashboard"] = {"url": dask["dask_dashboard"], "run": dask.get("id"),
                                     "finished": dask.get("finished")}
        return doc

    def stage_doc(self, name: str) -> dict[str, Any]:
        spec, p = self.stage(name)
        store = self.store
        doc: dict[str, Any] = {"stage": name, "task": p.task, "key": p.key, "kind": spec.kind,
                               "storage": spec.storage, "inputs": dict(spec.inputs), "params": spec.param_dict,
                               "code_version": p.parts.get("code_version"),
                               "explain": graph.explain(self.config, name, self.plans()), "previews": []}
        failure = store.failure(p.task, p.key)
        if failure is not None:
            doc["failure"] = {"error": failure.get("error"), "traceback": failure.get("traceback"),
                              "time": failure.get("time")}
        meta = store.meta(p.task, p.key)
        doc["cached"] = meta is not None
        shown = p.key
        if meta is None:
            # a stale stage: show what its last artifact was, so corrections can be checked
            near = graph._nearest(store, p, graph._history(store, self.config.workflow.name))
            if near is None:
                return doc
            shown, meta, _ = near
            doc["preview_of"] = f"the previous artifact {p.task}/{shown[:12]} (the stage is stale)"
        doc["preview_key"] = shown
        doc["meta"] = {k: meta.get(k) for k in ("seconds", "size_bytes", "metrics", "versions", "started",
                                                 "committed", "host", "run", "inputs")}
        try:
            doc["previews"] = self.previews(name, spec, shown)
        except CtflowError as e:
            doc["preview_error"] = str(e)
        return doc

    # ------------------------------------------------------------ previews

    def entry(self, name: str, key: str | None = None, storage: str | None = None) -> tuple[str, str, Path]:
        """(task, key, path) of a stage's artifact: its current key, or an older ``key`` of it."""
        spec, p = self.stage(name)
        if storage is not None and spec.storage != storage:
            raise ArtifactError(f"stage {name!r} makes {spec.kind}, not {storage}")
        key = key or p.key
        if not (len(key) == 64 and all(c in "0123456789abcdef" for c in key)):
            raise ArtifactError(f"key {key[:80]!r}: not a key")
        if not self.store.has(p.task, key):
            which = "its current key" if key == p.key else "key"
            raise ArtifactError(f"stage {name!r} has no artifact for {which} {key[:12]}")
        return p.task, key, self.store.entry_path(p.task, key)

    def group(self, name: str, key: str | None = None):
        task, key, path = self.entry(name, key, "zarr")
        return self.groups.get_or((task, key), lambda: artifacts.open_zarr(path))

    def array(self, name: str, path: str | None, key: str | None = None):
        group = self.group(name, key)
        path = path or artifacts.main_array_name(group)
        try:
            arr = group[path]
        except KeyError as e:
            raise ArtifactError(f"stage {name!r}: no array {path!r}") from e
        if not hasattr(arr, "shape"):
            raise ArtifactError(f"stage {name!r}: {path!r} is a group, not an array")
        return arr

    def window(self, name: str, path: str, key: str | None = None) -> tuple[float, float]:
        task, key, _ = self.entry(name, key)
        return self.windows.get_or((task, key, path), lambda: previews.default_window(self.array(name, path, key)))

    def underlay(self, name: str, shape: Sequence[int]) -> dict[str, Any] | None:
        found = nearest_volume(self.config, self.plans(), self.store, name, shape, open_group=self.group)
        if found is None:
            return None
        stage, array = found
        lo, hi = self.window(stage, array)
        return {"stage": stage, "array": array, "lo": lo, "hi": hi, "key": self.plans()[stage].key}

    def previews(self, name: str, spec, key: str) -> list[dict[str, Any]]:
        _, key, entry = self.entry(name, key)
        if spec.storage == "zarr":
            items = previews.zarr_previews(self.group(name, key), spec.kind)
            for item in items:
                if item["type"] == "volume":
                    item["lo"], item["hi"] = self.window(name, item["array"], key)
                elif item["type"] == "labels":
                    item["underlay"] = self.underlay(name, item["shape"])
            return items
        if spec.storage == "mesh":
            meshes = artifacts.open_meshes(entry)
            items = previews.mesh_previews(meshes)
            items[0]["fields"] = previews.mesh_fields_info(self.surface(name, key))
            items[0]["preferred_fields"] = [*spec.task.stress_fields, *spec.task.quality_fields]
            return items
        if spec.storage == "table":
            table = artifacts.open_table(entry)
            if isinstance(table.get("rows"), list):
                table = dict(table, rows=table["rows"][:500])
            return [{"type": "table", "table": table}]
        return []

    def surface(self, name: str, key: str | None = None) -> dict[str, Any]:
        task, key, path = self.entry(name, key, "mesh")
        return self.surfaces.get_or((task, key), lambda: previews.mesh_surface(artifacts.open_meshes(path)))

    def histogram(self, name: str, hist_name: str, key: str | None = None) -> dict[str, Any]:
        for h in previews.histograms(self.group(name, key)):
            if h["name"] == hist_name:
                return h
        raise ArtifactError(f"stage {name!r}: no histogram {hist_name!r}")

    # ------------------------------------------------------------ sweeps

    def sweeps(self) -> list[dict[str, Any]]:
        return find_sweeps(self.config, self.sweep_paths)


