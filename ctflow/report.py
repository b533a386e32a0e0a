"""``ctflow report WORKFLOW -o report.html``: one self-contained HTML file.

The report holds the stage graph and every stage's parameters and metrics,
then one section per kind of artifact the workflow has: slice pictures of its
volumes and labels (labels over the nearest volume of their shape), the
histograms of its zarr groups, pictures of its surfaces and meshes, the
histogram of a mesh-quality cell field (``scaled_jacobian``), pictures
coloured by a stress field (``von_mises``), its tables (an FE summary, say)
and its sweep results. Each section appears only when the workflow has such
artifacts. Pictures are PNG inlined as base64, so a reviewer reads it offline.
Like the dashboard, it reads one slice of a volume at a time.
"""

from __future__ import annotations

import base64
import html
import json
import tempfile
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from . import artifacts
from .errors import ArtifactError, CtflowError
from .render import COLOURS, draw

#: cell or point fields shown as a quality histogram, and as a stress picture
QUALITY_FIELDS = ("scaled_jacobian",)
STRESS_FIELDS = ("von_mises",)

CSS = """
body { font: 14px/1.45 system-ui, Helvetica, Arial, sans-serif; color: #222; max-width: 1100px; margin: 1.5em auto; padding: 0 1em; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; border-bottom: 1px solid #ccd; padding-bottom: .2em; margin-top: 2em; }
h3 { font-size: 1em; margin: 1.2em 0 .4em; }
table { border-collapse: collapse; font-size: 13px; margin: .4em 0; }
th, td { border: 1px solid #ccd; padding: 2px 7px; text-align: left; vertical-align: top; }
th { background: #f1f3f6; }
code, pre { font: 12px/1.35 ui-monospace, Menlo, monospace; }
pre { background: #f5f6f8; padding: .5em; overflow: auto; }
img { max-width: 100%; }
.muted { color: #667; }
.status { padding: 0 .4em; border: 1px solid #555; border-radius: 3px; }
"""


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


def build_report(wf, *, sweeps: list[Path] | tuple = ()) -> str:
    """The report of a loaded :class:`ctflow.Workflow`, as HTML text."""
    from .dashboard import previews
    from .dashboard.server import find_sweeps, nearest_volume

    config = wf.config
    plans = wf.plans()
    states = wf.status()
    store = wf.store
    cached = [s for s in config.order if states[s]["status"] == "cached"]
    body: list[str] = []
    add = body.append
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    add(f"<h1>ctflow report: {_e(config.workflow.name)}</h1>")
    add(f'<p class="muted">workflow file <code>{_e(config.path)}</code>, store <code>{_e(config.store_url)}</code>, '
        f"written {now}.</p>")
    if config.workflow.description:
        add(f"<p>{_e(config.workflow.description)}</p>")

    # ------------------------------------------------------------ graph and parameters
    add("<h2>Stages</h2>")
    add(_img(_graph_png(config, states), "the stage graph"))
    add("<table><tr><th>stage</th><th>task</th><th>kind</th><th>status</th><th>key</th><th>seconds</th>"
        "<th>size</th></tr>")
    metas: dict[str, dict[str, Any]] = {}
    for name in config.order:
        st = states[name]
        meta = store.meta(st["task"], st["key"]) if st["status"] == "cached" else None
        if meta is not None:
            metas[name] = meta
        colour = COLOURS.get(st["status"], "#fff")
        add(f"<tr><td><b>{_e(name)}</b></td><td>{_e(st['task'])}</td><td>{_e(config.stages[name].kind)}</td>"
            f'<td><span class="status" style="background:{colour}">{_e(st["status"])}</span></td>'
            f"<td><code>{_e(st['key'][:16])}</code></td>"
            f"<td>{_e(_fmt(meta['seconds'])) if meta else ''}</td>"
            f"<td>{_e(_size(meta.get('size_bytes'))) if meta else ''}</td></tr>")
    add("</table>")
    missing = [s for s in config.order if s not in metas]
    if missing:
        add(f'<p class="muted">Not computed for their current keys (no pictures): {_e(", ".join(missing))}. '
            f"Run <code>ctflow run {_e(config.path.name)}</code> first.</p>")
    add("<h2>Parameters and metrics</h2>")
    for name in config.order:
        spec = config.stages[name]
        inputs = ", ".join(f"{slot} ← {up}" for slot, up in spec.inputs.items()) or "none"
        add(f"<h3>{_e(name)} <span class='muted'>({_e(spec.task.name)}; inputs: {_e(inputs)})</span></h3>")
        add(f"<pre>{_e(json.dumps(spec.param_dict, indent=1))}</pre>")
        metrics = metas.get(name, {}).get("metrics")
        if metrics:
            add(_kv_table(metrics))

    # ------------------------------------------------------------ volumes, labels, histograms
    slices, hists = [], []
    for name in cached:
        spec = config.stages[name]
        if spec.storage != "zarr":
            continue
        p = plans[name]
        try:
            group = artifacts.open_zarr(store.entry_path(p.task, p.key))
            items = previews.zarr_previews(group, spec.kind)
        except CtflowError as e:
            slices.append(f'<p class="muted">{_e(name)}: {_e(e)}</p>')
            continue
        for item in items:
            if item["type"] in ("volume", "labels"):
                arr = group[item["array"]]
                title = f"{name}: {item['array']} {'×'.join(map(str, item['shape']))} {item['dtype']}"
                if item["type"] == "labels":
                    under = nearest_volume(config, plans, store, name, item["shape"])
                    if under is not None:
                        up = plans[under[0]]
                        vol = artifacts.open_zarr(store.entry_path(up.task, up.key))[under[1]]
                        title += f", over {under[0]}"
                        png = previews.three_slices_png(vol, labels_arr=arr, spacing=item["spacing"], title=title)
                    else:
                        png = previews.three_slices_png(arr, labels_only=True, spacing=item["spacing"], title=title)
                else:
                    png = previews.three_slices_png(arr, spacing=item["spacing"], title=title)
                slices.append(f"<h3>{_e(title)}</h3>" + _img(png, title))
        for h in previews.histograms(group):
            hists.append(f"<h3>{_e(name)}: {_e(h['name'])}</h3>"
                         + _img(previews.histogram_png(h, title=f"{name}: {h['name']}"), h["name"]))
    if slices:
        add("<h2>Slices</h2><p class='muted'>The three central orthogonal slices; y and x slices with z upwards; "
            "grey values windowed to the 0.5–99.5 percentiles.</p>")
        body.extend(slices)
    if hists:
        add("<h2>Histograms</h2>")
        body.extend(hists)

    # ------------------------------------------------------------ meshes
    surfaces, quality, stress = [], [], []
    for name in cached:
        spec = config.stages[name]
        if spec.storage != "mesh":
            continue
        p = plans[name]
        try:
            meshes = artifacts.open_meshes(store.entry_path(p.task, p.key))
        except (ArtifactError, OSError, ValueError) as e:
            surfaces.append(f'<p class="muted">{_e(name)}: {_e(e)}</p>')
            continue
        surf = previews.mesh_surface(meshes)
        counts = ", ".join(f"{n} {t}" for t, n in surf["cells"].items())
        title = f"{name}: {len(meshes)} mesh{'es' if len(meshes) != 1 else ''} ({counts})"
        surfaces.append(f"<h3>{_e(title)}</h3>" + _img(previews.mesh_picture_png(surf, "label", title=f"{name}, by label"),
                                                         title))
        for field in surf["fields"]:
            low = field.lower()
            if any(q in low for q in QUALITY_FIELDS):
                values = previews.cell_values(meshes, field)
                if values is not None and values.size:
                    stats = {"cells": int(values.size), "min": float(values.min()), "mean": float(values.mean()),
                             "max": float(values.max()),
                             "below 0.2": int((values < 0.2).sum()), "below 0.5": int((values < 0.5).sum())}
                    quality.append(f"<h3>{_e(name)}: {_e(field)}</h3>" + _kv_table(stats)
                                   + _img(previews.values_histogram_png(values, field), field))
            if any(q in low for q in STRESS_FIELDS):
                stress.append(f"<h3>{_e(name)}: coloured by {_e(field)}</h3>"
                              + _img(previews.mesh_picture_png(surf, field, title=f"{name}: {field}"), field))
    if surfaces:
        add("<h2>Surfaces and meshes</h2><p class='muted'>Boundary faces, coloured by mesh (label) number; "
            "large meshes are drawn with a random subset of faces.</p>")
        body.extend(surfaces)
    if quality:
        add("<h2>Mesh quality</h2>")
        body.extend(quality)

    # ------------------------------------------------------------ tables (an FE summary), stress pictures
    tables = []
    for name in cached:
        spec = config.stages[name]
        if spec.storage == "table":
            p = plans[name]
            tables.append(f"<h3>{_e(name)} ({_e(spec.kind)})</h3>"
                          + _table_html(artifacts.open_table(store.entry_path(p.task, p.key))))
    if tables or stress:
        add("<h2>Results</h2>")
        body.extend(tables)
        body.extend(stress)

    # ------------------------------------------------------------ sweeps
    found = find_sweeps(config, sweeps)
    if found:
        add("<h2>Sweeps</h2>")
        for s in found:
            doc = s["doc"]
            keys = list(doc["sweep"])
            grid = "; ".join(f"{k} = {', '.join(map(str, v))}" for k, v in doc["sweep"].items())
            add(f"<h3>{_e(grid)} <span class='muted'>({len(doc['variants'])} variants, {_e(s['path'])})</span></h3>")
            cols = [*keys, "status", *s["metrics"]]
            add("<table><tr>" + "".join(f"<th>{_e(c)}</th>" for c in cols) + "</tr>")
            for v in doc["variants"]:
                cells = [v["params"].get(k, "") for k in keys] + [v.get("status", "")]
                cells += [v.get("metrics", {}).get(m, "") for m in s["metrics"]]
                add("<tr>" + "".join(f"<td>{_e(_fmt(c))}</td>" for c in cells) + "</tr>")
            add("</table>")
            png = previews.sweep_plot_png(doc)
            if png:
                add(_img(png, "sweep plot"))

    versions = next(iter(metas.values()), {}).get("versions", {})
    if versions:
        add("<h2>Software</h2>" + _kv_table(versions))
    return ("<!doctype html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<title>ctflow report: {_e(config.workflow.name)}</title><style>{CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")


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
