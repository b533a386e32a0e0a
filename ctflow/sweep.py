"""Parameter sweeps: a grid of variants run as one dask graph.

``ctflow sweep WORKFLOW --param recon.cutoff=0.25,0.3,0.35 --param seg.mode=2d,3d``
runs every combination. Variants share every stage whose key they share (a
sweep over the cut-off computes ``scan`` and ``prep`` once), the variants'
independent stages run concurrently, a failed variant is reported while the
others finish, and a repeated sweep is fully cached. Each variant's row holds
its parameters, its stages' keys and statuses, and the scalar metrics that
its stages recorded in their ``meta.json``.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import load_workflow, parse_value
from .errors import WorkflowError
from .runner import run_many
from .stores import open_store

PARAM_SOURCE = "--param"


def expand_range(text: str, *, where: str) -> list[float | int]:
    """``"0.25:0.5:0.05"`` -> ``[0.25, 0.3, ..., 0.5]`` (the stop is included when on the grid)."""
    parts = text.split(":")
    try:
        start, stop, step = (float(p) for p in parts)
    except ValueError as e:
        raise WorkflowError(f"{where} = {text!r}: a range is start:stop:step with numbers, such as 0.25:0.5:0.05") from e
    if step == 0 or (stop - start) / step < -1e-9:
        raise WorkflowError(f"{where} = {text!r}: an empty range; the step must go from start towards stop")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    values = [round(start + i * step, 12) for i in range(n)]
    if all(float(v).is_integer() for v in (start, stop, step)):
        return [int(v) for v in values]
    return values


def _split_list(raw: str) -> list[str]:
    out, depth, cur = [], 0, ""
    for ch in raw:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    out.append(cur)
    return [p for p in (x.strip() for x in out) if p]


def parse_param(text: str) -> tuple[str, list[Any]]:
    """``"recon.cutoff=0.25,0.3"`` or ``"recon.cutoff=0.25:0.5:0.05"`` -> (key, values)."""
    if "=" not in text:
        raise WorkflowError(f"{PARAM_SOURCE} {text!r}: expected STAGE.KEY=V1,V2,... or STAGE.KEY=START:STOP:STEP")
    key, _, raw = text.partition("=")
    key = key.strip()
    if "." not in key:
        raise WorkflowError(f"{PARAM_SOURCE} {text!r}: expected STAGE.KEY=V1,V2,... such as recon.cutoff=0.3,0.4")
    raw = raw.strip()
    where = f"{PARAM_SOURCE} {key}"
    if raw.count(":") == 2 and not raw.startswith(("[", '"', "'")):
        return key, expand_range(raw, where=where)
    values = [parse_value(p) for p in _split_list(raw)]
    if not values:
        raise WorkflowError(f"{where}: an empty list of values")
    return key, values


def sweep_table(table: Mapping[str, Any], *, src: str) -> dict[str, list[Any]]:
    """A workflow's ``[sweep]`` table as {key: values}."""
    out: dict[str, list[Any]] = {}
    for key, values in table.items():
        where = f"{src}: sweep.{key}"
        if isinstance(values, str) and values.count(":") == 2:
            out[key] = expand_range(values, where=where)
        elif isinstance(values, list) and values:
            out[key] = list(values)
        else:
            raise WorkflowError(f"{where} = {json.dumps(values)}: must be a non-empty list or \"start:stop:step\"")
    return out


def grid(params: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Every combination, the first parameter varying slowest."""
    keys = list(params)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(params[k] for k in keys))]


def _scalars(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, bool) or isinstance(value, (int, float, str)):
        out[prefix] = value
    elif isinstance(value, Mapping):
        for k, v in value.items():
            _scalars(f"{prefix}.{k}", v, out)


@dataclass
class SweepResult:
    workflow: str
    params: dict[str, list[Any]]
    variants: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    headline: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(v["status"] == "ok" for v in self.variants)

    def metric_names(self) -> list[str]:
        names: list[str] = []
        for v in self.variants:
            names += [k for k in v["metrics"] if k not in names]
        return names

    def varying_metrics(self, limit: int | None = None) -> list[str]:
        """The metrics whose values differ between variants (the informative ones), in order."""
        out = []
        for m in self.metric_names():
            values = {json.dumps(v["metrics"].get(m), sort_keys=True) for v in self.variants}
            if len(values) > 1 and not any(m == k or m.endswith("." + k.split(".", 1)[1]) and m.split(".")[0] == k.split(".")[0]
                                           for k in self.params):
                out.append(m)
        first = [m for m in self.headline if m in out]
        out = first + [m for m in out if m not in first]
        return out[:limit] if limit else out

    def to_json(self) -> dict[str, Any]:
        return {"workflow": self.workflow, "sweep": self.params, "variants": self.variants}

    def write_csv(self, path: Path) -> None:
        keys = list(self.params)
        metrics = self.metric_names()
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([*keys, "status", *metrics])
            for v in self.variants:
                w.writerow([*(v["params"][k] for k in keys), v["status"], *(v["metrics"].get(m, "") for m in metrics)])

    def plot(self, stem: Path) -> list[Path]:
        """Each numeric metric against the first swept parameter, as PNG and SVG."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        keys = list(self.params)
        x_key, others = keys[0], keys[1:]
        numeric = [m for m in self.varying_metrics()
                   if all(isinstance(v["metrics"].get(m), (int, float)) and not isinstance(v["metrics"].get(m), bool)
                          for v in self.variants if m in v["metrics"])]
        numeric = numeric[:12]
        if not numeric:
            return []
        cols = min(3, len(numeric))
        rows = math.ceil(len(numeric) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
        for ax, metric in zip(axes.flat, numeric, strict=False):
            groups: dict[tuple, list[tuple[Any, Any]]] = {}
            for v in self.variants:
                if metric in v["metrics"]:
                    label = tuple(v["params"][k] for k in others)
                    groups.setdefault(label, []).append((v["params"][x_key], v["metrics"][metric]))
            for label, pts in groups.items():
                pts.sort(key=lambda p: p[0] if isinstance(p[0], (int, float)) else str(p[0]))
                name = ", ".join(f"{k}={val}" for k, val in zip(others, label, strict=True)) or None
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
            ax.set_xlabel(x_key)
            ax.set_title(metric, fontsize=9)
            if others:
                ax.legend(fontsize=7)
        for ax in list(axes.flat)[len(numeric):]:
            ax.set_axis_off()
        fig.suptitle(f"sweep of {self.workflow}", fontsize=10)
        fig.tight_layout()
        written = []
        for ext in (".png", ".svg"):
            out = stem.with_suffix(ext)
            fig.savefig(out)
            written.append(out)
        plt.close(fig)
        return written


def sweep(path: str | Path, params: Mapping[str, Sequence[Any]] | None = None, *,
          overrides: Mapping[str, Any] | None = None, scheduler: str | None = None,
          on_event=None) -> SweepResult:
    """Run the grid of ``params`` (or the workflow's ``[sweep]`` table)."""
    import time

    t0 = time.perf_counter()
    base = load_workflow(path, overrides)
    if not params:
        params = sweep_table(base.sweep, src=str(path))
        source = f"{path}: sweep"
    else:
        source = PARAM_SOURCE
    if not params:
        raise WorkflowError(f"{path}: nothing to sweep: give --param STAGE.KEY=V1,V2 or a [sweep] table")
    for key in params:
        stage = key.split(".")[0]
        if stage not in base.stages:
            raise WorkflowError(f"{source} {key}: no stage {stage!r}; stages are: {', '.join(base.order)}")
    combos = grid(params)
    configs = [load_workflow(path, {**dict(overrides or {}), **combo}, source=source) for combo in combos]
    results = run_many(configs, scheduler=scheduler, on_event=on_event)
    out = SweepResult(base.workflow.name, {k: list(v) for k, v in params.items()},
                      headline=[f"{name}.{h}" for name in base.order for h in base.stages[name].task.headline])
    for combo, config, result in zip(combos, configs, results, strict=True):
        store = open_store(config.store_url)
        metrics: dict[str, Any] = {}
        for name, st in result.stages.items():
            meta = store.meta(st.task, st.key)
            if meta is not None:
                _scalars(name, meta.get("metrics", {}), metrics)
        out.variants.append({
            "params": combo,
            "status": "ok" if result.ok else "failed",
            "stages": {n: s.to_json() for n, s in result.stages.items()},
            "metrics": metrics,
            "failed": result.failed,
        })
    out.seconds = time.perf_counter() - t0
    # kept in the store too, where the dashboard and the report find it
    from .locks import now_iso
    from .store import atomic_write_text

    out_dir = open_store(base.store_url).root / "sweeps"
    atomic_write_text(out_dir / f"{open_store(base.store_url).new_run_id()}.json",
                      json.dumps({**out.to_json(), "finished": now_iso()}, indent=1))
    return out
