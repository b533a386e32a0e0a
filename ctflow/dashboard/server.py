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

What the page shows is read by :class:`.state.DashboardState`; corrections are
written by :mod:`.corrections`.
"""

from __future__ import annotations

import contextlib
import errno
import hmac
import ipaddress
import json
import logging
import mimetypes
import secrets
import socket
import threading
import traceback
from collections.abc import Mapping, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

from ..errors import ArtifactError, CorrectionError, CtflowError
from . import previews
from .corrections import write_corrections
from .state import DashboardState

STATIC = Path(__file__).parent / "static"
POLL_S = 1.0
TOKEN_HEADER = "X-Ctflow-Token"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
LOG = logging.getLogger("ctflow.dashboard")
LOG.addHandler(logging.NullHandler())  # never Python's last-resort handler on stderr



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
                   cache=rel.startswith("vendor/"))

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
