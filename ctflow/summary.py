"""What a run made, said at its end: each stage's headline metrics, the files to open elsewhere, how to look.

Tasks declare both: :attr:`Task.headline` (dotted names in the stage's
metrics) and :attr:`Task.opens` (``{what: file inside the entry}``); this
module knows no task. A stage that found something the user must see (data
clipped, a floor missed, a centre in doubt) lists it under ``warnings`` in its
metrics, one line each: the summary says every one of them, first and loudly.
"""

from __future__ import annotations

import math
from typing import Any


def metric_at(metrics: Any, dotted: str):
    """The value at ``dotted`` ("score.merged") inside nested ``metrics``, or None."""
    for part in dotted.split("."):
        if not isinstance(metrics, dict) or part not in metrics:
            return None
        metrics = metrics[part]
    return metrics


def stage_warnings(metrics: Any) -> list[str]:
    """The lines a stage's metrics list under ``warnings`` (a string or a list of them)."""
    found = metrics.get("warnings") if isinstance(metrics, dict) else None
    if not found:
        return []
    return [str(w) for w in ([found] if isinstance(found, str) else found)]


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, float):
        return str(value)
    if not math.isfinite(value) or value == 0:
        return str(value)
    return f"{value:.4g}"


def lines(wf, result) -> list[str]:
    """The summary of ``result`` (a :class:`ctflow.runner.RunResult` of ``wf``), one string per line."""
    out: list[str] = []
    opens: list[str] = []
    warned: list[str] = []
    for name, s in result.stages.items():
        if s.status not in ("computed", "cached"):
            continue
        task = wf.config.stages[name].task
        metrics = wf.meta(name).get("metrics", {})
        warned += [f"  WARNING {name}: {w}" for w in stage_warnings(metrics)]
        if task.headline:
            found = [(h, metric_at(metrics, h)) for h in task.headline]
            shown = [f"{h} {_fmt(v)}" for h, v in found if v is not None and not isinstance(v, dict | list)]
            if shown:
                out.append(f"  {name}: " + ", ".join(shown))
        if task.opens:
            entry = wf.artifact_path(name)
            for what, rel in task.opens.items():
                if (entry / rel).exists():
                    opens.append(f"  {what}: {entry / rel}")
    text = ["warnings:", *warned] if warned else []
    text += ["results:", *out] if out else []
    if opens:
        text += ["files to open elsewhere:", *opens]
    if result.stages:
        path = wf.config.path
        text += ["look:", f"  ctflow dashboard {path}", f"  ctflow report {path} -o report.html"]
    return text
