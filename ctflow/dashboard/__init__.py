"""The web dashboard: ``ctflow dashboard WORKFLOW [--port 8765]``.

A small threaded HTTP server on 127.0.0.1 (:mod:`ctflow.dashboard.server`)
serves one page (``static/``) and a JSON API: the stage graph and its live
state, a stage's details, previews read from the store one slice at a time
(:mod:`ctflow.dashboard.previews`), sweep results, and label corrections,
which are the only thing it writes (into the workflow file, never the store).
"""

from __future__ import annotations

from .server import DashboardServer, serve

__all__ = ["DashboardServer", "serve"]
