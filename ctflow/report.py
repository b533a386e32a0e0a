"""``ctflow report WORKFLOW -o report.html``: one self-contained HTML file.

It leads with results: a table of every stage's headline metrics (those its
task declares, :attr:`ctflow.Task.headline`) beside the stage graph. Then one
section per stage, in the workflow's order: its headline metrics, then its
pictures (slices of its volumes and labels, the labels over the nearest
volume of their shape; the histograms of its zarr groups; its surfaces and
meshes; the histograms of the mesh fields its task declares as quality fields,
:attr:`ctflow.Task.quality_fields`; the mesh coloured by those it declares as
stresses, :attr:`ctflow.Task.stress_fields`, on a scale clipped to the 1st-99th
percentile with the true range beside it; its tables), and last, folded away
in a ``<details>``, its parameters, inputs, key and all its metrics. Sweep
results and the provenance (keys, times, sizes, software) close the page.
Pictures are PNG inlined as base64, so a reviewer reads it offline. Like the
dashboard, it reads one slice of a volume at a time. The page is
``templates/report.html`` (a :class:`string.Template`); each section is made by
one function here.
"""

from __future__ import annotations

import base64
import html
import json
import string
import tempfile
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from . import artifacts
from .errors import ArtifactError, CtflowError
from .render import COLOURS, draw
from .summary import metric_at

#: the page: ``templates/report.html``, a :class:`string.Template` whose fields are the sections
PAGE = string.Template((Path(__file__).parent / "templates" / "report.html").read_text(encoding="utf-8"))

STAGE_ROW = string.Template(
    '<tr><td><b>$stage</b></td><td>$task</td><td>$kind</td>'
    '<td><span class="status" style="background:$colour">$status</span></td>'
    "<td><code>$key</code></td><td>$seconds</td><td>$size</td></tr>")
STAGE_TABLE = string.Template(
    "<table><tr><th>stage</th><th>task</th><th>kind</th><th>status</th><th>key</th><th>seconds</th>"
    "<th>size</th></tr>\n$rows\n</table>")
PARAMETERS = string.Template(
    "<details class='parameters'><summary>parameters, inputs, key and all metrics of $stage</summary>\n"
    "<p class='muted'>task $task, inputs: $inputs, key <code>$key</code></p>\n<pre>$params</pre>$metrics</details>")
STAGE = string.Template(
    "<section class='stage' id='stage-$stage'>\n<h2>$stage <span class='muted'>($task → $kind)</span></h2>\n"
    "$headline\n$figures\n$parameters\n</section>")
FIGURE = string.Template("<h3>$title</h3>$body")
SECTION = string.Template("<h2>$title</h2>$intro\n$body")
CAPTIONS = {
    "slices": "The three central orthogonal slices; y and x slices with z upwards; "
              "grey values windowed to the 0.5–99.5 percentiles.",
    "meshes": "Boundary faces, coloured by mesh (label) number; large meshes are drawn with a random subset of faces.",
    "stress": "Colour scale clipped to the {lo:g}–{hi:g}th percentile; the true range is given beside it.",
}


def _e(text: Any) -> str:
    return html.escape(str(text))


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.5g}"
    if isinstance(v, (dict, list)):
        return json.dumps(v)
    return str(v)


def _table_html(table: Mapping[str, Any]) -> str:
    parts = []
    rows = table.get("rows")
    if isinstance(rows, list) and rows and all(isinstance(r, Mapping) for r in rows):
        cols: list[str] = []
        for r in rows:
            cols += [k for k in r if k not in cols]
        parts.append("<table><tr>" + "".join(f"<th>{_e(c)}</th>" for c in cols) + "</tr>")
        for r in rows[:500]:
            parts.append("<tr>" + "".join(f"<td>{_e(_fmt(r.get(c, '')))}</td>" for c in cols) + "</tr>")
        parts.append("</table>")
        if len(rows) > 500:
            parts.append(f'<p class="muted">{len(rows) - 500} more rows not shown</p>')
    rest = {k: v for k, v in table.items() if k != "rows"}
    if rest:
        parts.append(_kv_table(rest))
    return "\n".join(parts)


def _kv_table(d: Mapping[str, Any]) -> str:
    return "<table>" + "".join(f"<tr><td>{_e(k)}</td><td>{_e(_fmt(v))}</td></tr>" for k, v in d.items()) + "</table>"


def _graph_png(config, states) -> bytes:
    with tempfile.TemporaryDirectory(prefix="ctflow-report-") as d:
        out = Path(d) / "graph.png"
        draw(config, states, out)
        return out.read_bytes()


def _section(title: str, parts: list[str], intro: str = "") -> str:
    return SECTION.substitute(title=title, intro=intro, body="\n".join(parts)) if parts else ""


def _caption(which: str) -> str:
    from .dashboard.previews import CLIP_PERCENTILES

    lo, hi = CLIP_PERCENTILES
    return f"<p class='muted'>{_e(CAPTIONS[which].format(lo=lo, hi=hi))}</p>"


def _headline(task, meta: Mapping[str, Any] | None) -> dict[str, Any]:
    """The stage's headline metrics that it has (its task's :attr:`~ctflow.Task.headline`), scalars only."""
    metrics = (meta or {}).get("metrics") or {}
    found = {h: metric_at(metrics, h) for h in task.headline}
    return {h: v for h, v in found.items() if v is not None and not isinstance(v, (dict, list))}


def _results(config, metas) -> str:
    """The lead: every computed stage's headline metrics, one row each."""
    rows = []
    for name in config.order:
        found = _headline(config.stages[name].task, metas.get(name))
        if found:
            cells = ", ".join(f"{_e(k)} <b>{_e(_fmt(v))}</b>" for k, v in found.items())
            rows.append(f"<tr><td><a href='#stage-{_e(name)}'><b>{_e(name)}</b></a></td><td>{cells}</td></tr>")
    return ("<table class='headline'><tr><th>stage</th><th>headline metrics</th></tr>\n" + "\n".join(rows)
            + "\n</table>") if rows else "<p class='muted'>No stage has headline metrics yet.</p>"


def _stage_table(config, states, store) -> tuple[str, dict[str, dict[str, Any]]]:
    """The table of stages, and the metadata of those computed for their current keys."""
    rows, metas = [], {}
    for name in config.order:
        st = states[name]
        meta = store.meta(st["task"], st["key"]) if st["status"] == "cached" else None
        if meta is not None:
            metas[name] = meta
        rows.append(STAGE_ROW.substitute(
            stage=_e(name), task=_e(st["task"]), kind=_e(config.stages[name].kind),
            colour=COLOURS.get(st["status"], "#fff"), status=_e(st["status"]), key=_e(st["key"][:16]),
            seconds=_e(_fmt(meta["seconds"])) if meta else "", size=_e(_size(meta.get("size_bytes"))) if meta else ""))
    return STAGE_TABLE.substitute(rows="\n".join(rows)), metas


def _parameters(config, name: str, key: str, meta: Mapping[str, Any] | None) -> str:
    """The stage's parameters, inputs, key and all its metrics, folded away."""
    spec = config.stages[name]
    inputs = ", ".join(f"{slot} ← {up}" for slot, up in spec.inputs.items()) or "none"
    metrics = (meta or {}).get("metrics")
    return PARAMETERS.substitute(stage=_e(name), task=_e(spec.task.name), inputs=_e(inputs), key=_e(key),
                                 params=_e(json.dumps(spec.param_dict, indent=1)),
                                 metrics="\n" + _kv_table(metrics) if metrics else "")


def _zarr_figures(config, plans, store, name: str) -> list[str]:
    """Slices of a stage's volumes and label arrays (labels over the nearest volume), and its histograms."""
    from .dashboard import previews
    from .dashboard.lookups import nearest_volume

    spec, p = config.stages[name], plans[name]
    try:
        group = artifacts.open_zarr(store.entry_path(p.task, p.key))
        items = previews.zarr_previews(group, spec.kind)
    except CtflowError as e:
        return [f'<p class="muted">{_e(name)}: {_e(e)}</p>']
    slices, hists = [], []
    for item in items:
        if item["type"] not in ("volume", "labels"):
            continue
        arr = group[item["array"]]
        title = f"{name}: {item['array']} {'×'.join(map(str, item['shape']))} {item['dtype']}"
        under = nearest_volume(config, plans, store, name, item["shape"]) if item["type"] == "labels" else None
        if under is not None:
            up = plans[under[0]]
            vol = artifacts.open_zarr(store.entry_path(up.task, up.key))[under[1]]
            title += f", over {under[0]}"
            png = previews.three_slices_png(vol, labels_arr=arr, spacing=item["spacing"], title=title)
        else:
            png = previews.three_slices_png(arr, labels_only=item["type"] == "labels", spacing=item["spacing"],
                                            title=title)
        slices.append(FIGURE.substitute(title=_e(title), body=_img(png, title)))
    for h in previews.histograms(group):
        hists.append(FIGURE.substitute(title=f"{_e(name)}: histogram {_e(h['name'])}",
                                       body=_img(previews.histogram_png(h, title=f"{name}: {h['name']}"), h["name"])))
    return ([_caption("slices")] if slices else []) + slices + hists


def _quality_figure(name: str, field: str, values) -> str:
    stats = {"cells": int(values.size), "min": float(values.min()), "mean": float(values.mean()),
             "max": float(values.max()), "below 0.2": int((values < 0.2).sum()), "below 0.5": int((values < 0.5).sum())}
    from .dashboard import previews

    return FIGURE.substitute(title=f"{_e(name)}: {_e(field)}",
                             body=_kv_table(stats) + _img(previews.values_histogram_png(values, field), field))


def _mesh_figures(config, plans, store, name: str) -> list[str]:
    """A stage's mesh picture, the histograms of its quality fields and its pictures coloured by stress.

    Which fields are quality and which stresses, the stage's task says
    (:attr:`ctflow.Task.quality_fields`, :attr:`ctflow.Task.stress_fields`).
    Stress scales are clipped to the 1st-99th percentile, with the true range given.
    """
    from .dashboard import previews

    spec, p = config.stages[name], plans[name]
    try:
        meshes = artifacts.open_meshes(store.entry_path(p.task, p.key))
    except (ArtifactError, OSError, ValueError) as e:
        return [f'<p class="muted">{_e(name)}: {_e(e)}</p>']
    surf = previews.mesh_surface(meshes)
    counts = ", ".join(f"{n} {t}" for t, n in surf["cells"].items())
    title = f"{name}: {len(meshes)} mesh{'es' if len(meshes) != 1 else ''} ({counts})"
    stress, quality = [], []
    for field in surf["fields"]:
        low = field.lower()
        if any(s in low for s in spec.task.stress_fields):
            values = surf["fields"][field]["values"]
            lo, hi = previews.clip_range(values)
            true = f"true range {_fmt(float(np.nanmin(values)))} – {_fmt(float(np.nanmax(values)))}"
            stress.append(FIGURE.substitute(
                title=f"{_e(name)}: coloured by {_e(field)}",
                body=_caption("stress") + f"<p>colour scale {_e(_fmt(lo))} – {_e(_fmt(hi))}; {_e(true)}</p>"
                + _img(previews.mesh_picture_png(surf, field, title=f"{name}: {field}", clip=True), field)))
        if any(q in low for q in spec.task.quality_fields):
            values = previews.cell_values(meshes, field)
            if values is not None and values.size:
                quality.append(_quality_figure(name, field, values))
    picture = FIGURE.substitute(
        title=_e(title), body=_caption("meshes")
        + _img(previews.mesh_picture_png(surf, "label", title=f"{name}, by label"), title))
    return [*stress, picture, *quality]


def _table_figures(config, plans, store, name: str) -> list[str]:
    """A stage's table (an FE summary, say)."""
    spec, p = config.stages[name], plans[name]
    return [FIGURE.substitute(title=f"{_e(name)} ({_e(spec.kind)})",
                              body=_table_html(artifacts.open_table(store.entry_path(p.task, p.key))))]


#: the pictures of a stage, by its storage format
FIGURES = {"zarr": _zarr_figures, "mesh": _mesh_figures, "table": _table_figures}


def _stage_section(config, plans, states, store, name: str, meta: Mapping[str, Any] | None) -> str:
    """One stage: its headline metrics, its pictures, then its parameters folded away."""
    spec = config.stages[name]
    found = _headline(spec.task, meta)
    headline = _kv_table(found) if found else ""
    if meta is None:
        figures = (f"<p class='muted'>{_e(states[name]['status'])}: not computed for its current key; "
                   f"run <code>ctflow run {_e(config.path.name)}</code> to see its results.</p>")
    else:
        make = FIGURES.get(spec.storage)
        figures = "\n".join(make(config, plans, store, name)) if make else ""
    return STAGE.substitute(stage=_e(name), task=_e(spec.task.name), kind=_e(spec.kind), headline=headline,
                            figures=figures, parameters=_parameters(config, name, states[name]["key"], meta))


def _sweeps(config, sweeps) -> str:
    from .dashboard import previews
    from .dashboard.lookups import find_sweeps

    parts = []
    for s in find_sweeps(config, sweeps):
        doc = s["doc"]
        keys = list(doc["sweep"])
        grid = "; ".join(f"{k} = {', '.join(map(str, v))}" for k, v in doc["sweep"].items())
        parts.append(f"<h3>{_e(grid)} <span class='muted'>({len(doc['variants'])} variants, {_e(s['path'])})</span></h3>")
        cols = [*keys, "status", *s["metrics"]]
        rows = ["<tr>" + "".join(f"<th>{_e(c)}</th>" for c in cols) + "</tr>"]
        for v in doc["variants"]:
            cells = [v["params"].get(k, "") for k in keys] + [v.get("status", "")]
            cells += [v.get("metrics", {}).get(m, "") for m in s["metrics"]]
            rows.append("<tr>" + "".join(f"<td>{_e(_fmt(c))}</td>" for c in cells) + "</tr>")
        parts.append("<table>" + "\n".join(rows) + "\n</table>")
        png = previews.sweep_plot_png(doc)
        if png:
            parts.append(_img(png, "sweep plot"))
    return _section("Sweeps", parts)


def _provenance(stage_table: str, metas) -> str:
    """Keys, times and sizes of the stages, and the software that computed them."""
    versions = next(iter(metas.values()), {}).get("versions", {})
    parts = [stage_table] + (["<h3>Software</h3>", _kv_table(versions)] if versions else [])
    return _section("Provenance", parts)


def build_report(wf, *, sweeps: list[Path] | tuple = ()) -> str:
    """The report of a loaded :class:`ctflow.Workflow`, as HTML text."""
    config = wf.config
    plans = wf.plans()
    states = wf.status()
    store = wf.store
    stage_table, metas = _stage_table(config, states, store)
    missing = [s for s in config.order if s not in metas]
    not_computed = (f'<p class="muted">Not computed for their current keys (no pictures): {_e(", ".join(missing))}. '
                    f"Run <code>ctflow run {_e(config.path.name)}</code> first.</p>") if missing else ""
    stages = "\n".join(_stage_section(config, plans, states, store, name, metas.get(name)) for name in config.order)
    description = config.workflow.description
    return PAGE.substitute(
        title=_e(config.workflow.name), workflow_file=_e(config.path), store=_e(config.store_url),
        written=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        description=f"<p>{_e(description)}</p>" if description else "",
        results=_results(config, metas), graph=_img(_graph_png(config, states), "the stage graph"),
        not_computed=not_computed, stages=stages, sweeps=_sweeps(config, sweeps),
        provenance=_provenance(stage_table, metas))


def _size(n: Any) -> str:
    if not isinstance(n, (int, float)):
        return ""
    for unit, f in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= f:
            return f"{n / f:.2f} {unit}"
    return f"{int(n)} B"


def write_report(wf, out: str | Path, *, sweeps: list[Path] | tuple = ()) -> Path:
    """Write the report of ``wf`` to ``out`` (an .html file); returns the path."""
    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise CtflowError(f"-o {out}: the report is HTML; give a path ending in .html")
    text = build_report(wf, sweeps=sweeps)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out)
    return out
