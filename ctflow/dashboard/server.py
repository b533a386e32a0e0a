"""The dashboard's HTTP server and JSON API.

Endpoints (all GET unless noted; every error is ``{"error": "one line"}``)::

    /                         the page (static/index.html); /static/<file> its files
    /api/workflow             stages, inputs, parameters, corrections, file version
    /api/status               each stage's state: cached | stale | missing | running | failed
    /api/stage?stage=S        details: key, meta.json, explain, failure, previews
    /api/slice.png?stage=S&array=A&axis=0&index=I[&lo=&hi=&cmap=&labels=1&alpha=]
    /api/pick?stage=S&array=A&axis=0&index=I&u=0.5&v=0.5   the voxel under a point of a slice
    /api/slice_labels?stage=S&array=A&axis=0&index=I     labels present in a slice
    /api/histogram.png?stage=S&name=N
    /api/mesh.bin?stage=S     boundary triangles and fields (see previews.mesh_binary)
    /api/sweeps, /api/sweep.png?id=N
    POST /api/corrections     {"stage", "drop", "merge", "version"}: writes the workflow file

Who may ask, as Jupyter does it: on the loopback (127.0.0.1, localhost, [::1])
a request whose ``Host`` is not that address with the server's port is refused
with 403, so a page that rebinds its own domain to 127.0.0.1 reads nothing; a
write needs the token made at start-up (printed in the URL ``/?token=...``, then
kept in a same-site cookie and sent by the page as ``X-Ctflow-Token``). Served
beyond the loopback (``--host``), every request needs the token. An internal
error replies with one line; its traceback goes to the log file.

The store is only read. The workflow file is re-read when it changes on disk;
the page is told through the ``version`` it polls.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import hmac
import ipaddress
import json
import logging
import mimetypes
import os
import secrets
import socket
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

from .. import artifacts, graph
from ..config import RESERVED_STAGE_KEYS, explain_validation, load_workflow
from ..errors import ArtifactError, CorrectionError, CtflowError, WorkflowError
from ..render import COLOURS, layers
from ..store import Lock, Store
from . import previews

STATIC = Path(__file__).parent / "static"
POLL_S = 1.0
TOKEN_HEADER = "X-Ctflow-Token"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
LOG = logging.getLogger("ctflow.dashboard")
LOG.addHandler(logging.NullHandler())  # never Python's last-resort handler on stderr


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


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


# ---------------------------------------------------------------- corrections


#: what the page does with each kind of ``Task.edits``: its buttons' roles
ROLES = {"labels": "drop", "label-groups": "merge"}


def editable(spec) -> dict[str, str]:
    """``{role: dotted parameter key}`` that the stage's task lets the dashboard edit (``Task.edits``)."""
    return {ROLES[kind]: key for key, kind in spec.task.edits.items() if kind in ROLES}


def _dotted(data: Mapping[str, Any], key: str) -> Any:
    for part in key.split("."):
        if not isinstance(data, Mapping) or part not in data:
            return None
        data = data[part]
    return data


def _labels_list(value: Any, where: str) -> list[int]:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise CorrectionError(f"{where} = {json.dumps(value)}: must be a list of label numbers, such as [2, 5]")
    if any(v < 0 for v in value):
        raise CorrectionError(f"{where} = {json.dumps(value)}: label numbers are >= 0")
    return [int(v) for v in value]


def write_corrections(path: Path, stage: str, drop: Any, merge: Any, *, version: str | None = None) -> str:
    """Write ``drop`` and ``merge`` into the keys that the stage's task lets the dashboard edit.

    The keys are the task's ``Task.edits``; the file's formatting is kept.
    Other keys of the table are kept. ``version`` is the file's version that the
    page saw: a file changed since is not overwritten. Returns the new version.
    """
    import tomlkit

    text = path.read_bytes()
    if version is not None and _sha(text) != version:
        raise CorrectionError(f"{path.name}: the workflow file changed on disk since the page loaded it; "
                              "the page has reloaded it: check the corrections and save again")
    config = load_workflow(path)
    if stage not in config.stages:
        raise CorrectionError(f"{path.name}: no stage {stage!r}; stages are: {', '.join(config.order)}")
    spec = config.stages[stage]
    keys = editable(spec)
    if not keys:
        raise CorrectionError(f"{path.name}: stage {stage!r} (task {spec.task.name!r}) takes no corrections")
    where = f"stages.{stage}"
    drop = _labels_list(drop, f"{where}.{keys.get('drop', 'drop')}")
    merge_at = f"{where}.{keys.get('merge', 'merge')}"
    if not isinstance(merge, list):
        raise CorrectionError(f"{merge_at} = {json.dumps(merge)}: must be a list of label groups, such as [[3, 4]]")
    groups = []
    for i, g in enumerate(merge):
        g = _labels_list(g, f"{merge_at}[{i}]")
        if len(set(g)) < 2:
            raise CorrectionError(f"{merge_at}[{i}] = {json.dumps(g)}: a merge names two or more different labels")
        groups.append(g)
    for lab in drop:
        if any(lab in g for g in groups):
            raise CorrectionError(f"{where}: label {lab} is both dropped and merged; choose one")
    doc = tomlkit.parse(text.decode("utf-8"))
    for role, value in (("drop", drop), ("merge", groups)):
        if role not in keys:
            if value:
                raise CorrectionError(f"{where}: task {spec.task.name!r} takes no labels to {role}")
            continue
        *parents, leaf = keys[role].split(".")
        table = doc["stages"][stage]
        for part in parents:
            if part not in table:
                if not value:
                    break
                table[part] = tomlkit.table()
            table = table[part]
        else:
            if value or leaf in table:
                table[leaf] = value
    params_raw = {k: v for k, v in doc.unwrap()["stages"][stage].items() if k not in RESERVED_STAGE_KEYS}
    from pydantic import ValidationError

    try:
        spec.task.params.model_validate(params_raw)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise CorrectionError(f"{path.name}: stages.{stage}.{loc}: {explain_validation(err, spec.task.params)}") from e
    new = tomlkit.dumps(doc).encode("utf-8")
    tmp = path.with_name(f".{path.name}.dashboard.tmp")
    tmp.write_bytes(new)
    with contextlib.suppress(OSError):
        os.chmod(tmp, path.stat().st_mode & 0o7777)
    os.replace(tmp, path)
    return _sha(new)


def find_sweeps(config, extra: Sequence[Path] = ()) -> list[dict[str, Any]]:
    """Sweep results of this workflow: ``extra`` files, ``<store>/sweeps/*.json``, and
    JSON results beside the workflow file (what ``ctflow sweep -o results.csv`` writes)."""
    candidates = [Path(p) for p in extra]
    sdir = Store(config.store_url).root / "sweeps"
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
        if _sha(json.dumps(doc, sort_keys=True).encode()) in contents:
            continue  # the same result saved twice (beside the workflow and in the store)
        contents.add(_sha(json.dumps(doc, sort_keys=True).encode()))
        if not (isinstance(doc, dict) and isinstance(doc.get("sweep"), dict) and isinstance(doc.get("variants"), list)):
            continue
        if doc.get("workflow") not in (None, config.workflow.name):
            continue
        out.append({"id": len(out), "path": str(path), "doc": doc, "metrics": previews.sweep_numeric_metrics(doc)})
    return out


# ---------------------------------------------------------------- state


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
            version = _sha(data)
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
        return Store(self.config.store_url)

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
                corr = {role: (_dotted(dumped, keys[role]) or []) if role in keys else [] for role in ROLES.values()}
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


# ---------------------------------------------------------------- HTTP


def _q(query: Mapping[str, list[str]], name: str, default: Any = None, kind=str):
    values = query.get(name)
    if not values or values[0] == "":
        return default
    try:
        return kind(values[0])
    except ValueError as e:
        raise ArtifactError(f"?{name}={values[0]}: must be a {kind.__name__}") from e


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or name to bind) is this machine's loopback only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class Access:
    """Which requests the server answers: see the module docstring."""

    def __init__(self, host: str, port: int, token: str):
        self.loopback = is_loopback(host)
        self.port = port
        self.token = token
        self.cookie = f"ctflow-token-{port}"
        names = LOOPBACK_NAMES if self.loopback else ()
        self.hosts = {f"{n}:{port}" for n in names} | ({*names} if port == 80 else set())

    def host_ok(self, host: str | None) -> bool:
        return not self.loopback or (host or "").lower() in self.hosts

    def _same(self, given: str | None) -> bool:
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    def token_of(self, headers, query: Mapping[str, list[str]]) -> str | None:
        """The valid token this request carries (header, ``?token=`` or cookie), else None."""
        candidates = [headers.get(TOKEN_HEADER), *(query.get("token") or [])]
        for part in (headers.get("Cookie") or "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == self.cookie:
                candidates.append(value)
        return next((c for c in candidates if self._same(c)), None)


class Handler(BaseHTTPRequestHandler):
    server_version = "ctflow-dashboard"
    state: DashboardState  # set on the subclass made per server
    access: Access
    log_path: Path | None = None
    _set_cookie: str | None = None

    def log_message(self, format: str, *args: Any) -> None:  # quiet: the CLI is the only printer
        return

    def _send(self, status: int, body: bytes, ctype: str, *, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        if self._set_cookie:
            self.send_header("Set-Cookie", self._set_cookie)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj: Any, status: int = 200) -> None:
        self._send(status, json.dumps(obj, default=_json_default).encode(), "application/json")

    def do_GET(self) -> None:
        self._dispatch("GET")

    def do_HEAD(self) -> None:
        self._dispatch("GET")

    def do_POST(self) -> None:
        self._dispatch("POST")

    def _dispatch(self, method: str) -> None:
        url = urlparse(self.path)
        query = parse_qs(url.query)
        access = self.access
        if not access.host_ok(self.headers.get("Host")):
            return self._json({"error": f"Host {self.headers.get('Host')!r} is not this dashboard's address; "
                                        f"open http://127.0.0.1:{access.port}/"}, 403)
        self._set_cookie = None
        self.token = access.token_of(self.headers, query)
        if self.token is None and (method == "POST" or not access.loopback):
            return self._json({"error": "this request needs the dashboard's token: open the URL that "
                                        "`ctflow dashboard` printed, with its ?token="}, 403)
        if self.token is not None and query.get("token"):
            self._set_cookie = f"{access.cookie}={self.token}; Path=/; HttpOnly; SameSite=Strict"
        try:
            if method == "POST":
                if url.path != "/api/corrections":
                    return self._json({"error": f"no POST endpoint {url.path}"}, 404)
                return self._corrections()
            route = ROUTES.get(url.path)
            if route is not None:
                return route(self, query)
            if url.path == "/" or url.path == "/index.html":
                return self._static("index.html")
            if url.path.startswith("/static/"):
                return self._static(url.path.removeprefix("/static/"))
            return self._json({"error": f"no such page {url.path}"}, 404)
        except CtflowError as e:
            return self._json({"error": str(e)}, 400)
        except (BrokenPipeError, ConnectionResetError):
            return None
        except Exception as e:  # a bug: one line to the page, the traceback to the log
            LOG.error("%s %s: internal error\n%s", method, url.path, traceback.format_exc())
            where = f" (traceback in {self.log_path})" if self.log_path else ""
            line = f"{type(e).__name__}: {e}".splitlines()[0] if str(e) else type(e).__name__
            return self._json({"error": f"internal error: {line}{where}"}, 500)

    def _static(self, rel: str) -> None:
        path = (STATIC / rel).resolve()
        if STATIC.resolve() not in path.parents or not path.is_file():
            return self._json({"error": f"no such file {rel}"}, 404)
        ctype = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        if path.suffix == ".js":
            ctype = "text/javascript"
        body = path.read_bytes()
        if rel == "index.html" and self.token is not None:  # the page sends it back with its writes
            body = body.replace(b"<head>", f'<head>\n<meta name="ctflow-token" content="{self.token}">'.encode(), 1)
        self._send(200, body, ctype + ("; charset=utf-8" if ctype.startswith("text/") else ""),
                   cache=rel.startswith("three"))

    # ------------------------------------------------------------ routes

    def workflow(self, query) -> None:
        self.state.refresh()
        self._json(self.state.workflow_doc())

    def status(self, query) -> None:
        self._json(self.state.status_doc())

    def stage(self, query) -> None:
        self._json(self.state.stage_doc(_q(query, "stage")))

    def slice_png(self, query) -> None:
        stage = _q(query, "stage")
        arr = self.state.array(stage, _q(query, "array"), _q(query, "key"))
        if len(arr.shape) != 3:
            raise ArtifactError(f"stage {stage!r}: array of shape {list(arr.shape)} is not a volume (z, y, x)")
        labels = _q(query, "labels", 0, int) == 1
        highlight = [int(x) for x in (_q(query, "highlight", "") or "").split(",") if x.strip().lstrip("-").isdigit()]
        body = previews.slice_png(arr, _q(query, "axis", 0, int), _q(query, "index", None, int),
                                  lo=_q(query, "lo", None, float), hi=_q(query, "hi", None, float),
                                  cmap=_q(query, "cmap", "gray"), labels=labels,
                                  alpha=_q(query, "alpha", 0.5, float), highlight=highlight)
        self._send(200, body, "image/png")

    def pick(self, query) -> None:
        stage = _q(query, "stage")
        arr = self.state.array(stage, _q(query, "array"), _q(query, "key"))
        axis = _q(query, "axis", 0, int)
        index = previews.slice_index(arr.shape, axis, _q(query, "index", None, int))
        voxel = previews.voxel_at(arr.shape, axis, index, _q(query, "u", 0.5, float), _q(query, "v", 0.5, float))
        value = arr[voxel].item() if hasattr(arr[voxel], "item") else arr[voxel]
        self._json({"voxel": list(voxel), "value": value})

    def slice_labels(self, query) -> None:
        import numpy as np

        stage = _q(query, "stage")
        arr = self.state.array(stage, _q(query, "array"), _q(query, "key"))
        plane = previews.read_slice(arr, _q(query, "axis", 0, int), _q(query, "index", None, int))
        values, counts = np.unique(plane, return_counts=True)
        self._json({"labels": [{"label": int(v), "pixels": int(c)} for v, c in zip(values, counts, strict=True)
                               if v != 0][:500]})

    def histogram_png(self, query) -> None:
        stage = _q(query, "stage")
        h = self.state.histogram(stage, _q(query, "name"), _q(query, "key"))
        self._send(200, previews.histogram_png(h, log=_q(query, "log", 1, int) == 1,
                                               title=f"{stage}: {h['name']}"), "image/png")

    def mesh_bin(self, query) -> None:
        self._send(200, previews.mesh_binary(self.state.surface(_q(query, "stage"), _q(query, "key"))), "application/octet-stream")

    def sweeps(self, query) -> None:
        self._json({"sweeps": self.state.sweeps()})

    def sweep_png(self, query) -> None:
        sweeps = self.state.sweeps()
        i = _q(query, "id", 0, int)
        if not 0 <= i < len(sweeps):
            raise ArtifactError(f"sweep {i}: there are {len(sweeps)} sweep results")
        body = previews.sweep_plot_png(sweeps[i]["doc"])
        if body is None:
            raise ArtifactError(f"sweep {i}: no numeric metrics to plot")
        self._send(200, body, "image/png")

    def _corrections(self) -> None:
        # only the page itself may write: a cross-site form cannot send JSON without a preflight
        if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
            raise CorrectionError("corrections: send them as application/json, as the dashboard page does")
        length = int(self.headers.get("Content-Length") or 0)
        try:
            body = json.loads(self.rfile.read(length) or b"{}")
        except ValueError as e:
            raise CorrectionError(f"corrections: the request is not JSON: {e}") from e
        st = self.state
        with st.lock:
            st.refresh()
            version = write_corrections(st.path, str(body.get("stage")), body.get("drop", []),
                                        body.get("merge", []), version=body.get("version"))
            st.refresh()
            st.message = f"corrections of stage {body.get('stage')} written to {st.path.name}"
        self._json({"ok": True, "version": version, "message": st.message})


ROUTES = {
    "/api/workflow": Handler.workflow,
    "/api/status": Handler.status,
    "/api/stage": Handler.stage,
    "/api/slice.png": Handler.slice_png,
    "/api/pick": Handler.pick,
    "/api/slice_labels": Handler.slice_labels,
    "/api/histogram.png": Handler.histogram_png,
    "/api/mesh.bin": Handler.mesh_bin,
    "/api/sweeps": Handler.sweeps,
    "/api/sweep.png": Handler.sweep_png,
}


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


class _Server6(ThreadingHTTPServer):
    address_family = socket.AF_INET6


class DashboardServer:
    """The dashboard bound to ``host``:``port`` (0 picks a free port), 127.0.0.1 by default.

    ``token`` (made here unless given) is what writes, and beyond the loopback
    every request, must carry; ``url`` is the bare address, ``login_url`` the one
    to open. ``log`` is the file internal errors' tracebacks go to.
    """

    def __init__(self, workflow: str | Path, *, port: int = 8765, host: str = "127.0.0.1",
                 sweeps: Sequence[str | Path] = (), token: str | None = None, log: str | Path | None = None):
        self.state = DashboardState(workflow, sweeps)
        self.token = token or secrets.token_urlsafe(24)
        self.log_path = Path(log) if log else None
        self._log_handler = None
        if self.log_path is not None:
            with contextlib.suppress(OSError):
                self.log_path.parent.mkdir(parents=True, exist_ok=True)
                self._log_handler = logging.FileHandler(self.log_path, encoding="utf-8", delay=True)
                self._log_handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
                LOG.addHandler(self._log_handler)
        handler = type("BoundHandler", (Handler,), {"state": self.state, "log_path": self.log_path})
        server_class = _Server6 if ":" in host else ThreadingHTTPServer
        try:
            self.httpd = server_class((host.strip("[]"), port), handler)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise CtflowError(f"port {port} is in use; choose another with --port") from e
            raise CtflowError(f"cannot serve on {host}:{port}: {e.strerror or e}") from e
        self.httpd.daemon_threads = True
        self.host, self.port = self.httpd.server_address[:2]
        handler.access = Access(host, self.port, self.token)
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @property
    def login_url(self) -> str:
        """The address to open: with the token, so that the page may write."""
        return f"{self.url}?token={self.token}"

    def serve_forever(self) -> None:
        try:
            self.httpd.serve_forever(poll_interval=0.2)
        finally:
            self.httpd.server_close()

    def start(self) -> DashboardServer:
        """Serve in a background thread (for tests and for ``run --dashboard``)."""
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="ctflow-dashboard", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._log_handler is not None:
            LOG.removeHandler(self._log_handler)
            self._log_handler.close()

    def __enter__(self) -> DashboardServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def serve(workflow: str | Path, *, port: int = 8765, sweeps: Sequence[str | Path] = ()) -> DashboardServer:
    """A started dashboard server (in a background thread)."""
    return DashboardServer(workflow, port=port, sweeps=sweeps).start()
