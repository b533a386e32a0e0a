"""Drawing the stage graph: DOT text, or SVG/PNG through matplotlib.

Stages are laid out in layers by their depth in the DAG and coloured by
cache state, so no Graphviz installation is needed.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .config import WorkflowConfig
from .errors import WorkflowError

COLOURS = {
    "cached": "#7fc97f",
    "computed": "#7fc97f",
    "stale": "#fdc086",
    "missing": "#d9d9d9",
    "running": "#80b1d3",
    "failed": "#f0027f",
    "skipped": "#bebada",
}


def to_dot(config: WorkflowConfig, states: Mapping[str, Mapping[str, Any]]) -> str:
    lines = [f'digraph "{config.workflow.name}" {{', "  rankdir=LR;",
             '  node [shape=box, style="rounded,filled", fontname="Helvetica"];']
    for name in config.order:
        st = states.get(name, {})
        status = st.get("status", "missing")
        label = f"{name}\\n{config.stages[name].task.name}\\n{status} {st.get('key', '')[:8]}"
        lines.append(f'  "{name}" [label="{label}", fillcolor="{COLOURS.get(status, "#ffffff")}"];')
    for name in config.order:
        for slot, up in config.stages[name].inputs.items():
            lines.append(f'  "{up}" -> "{name}" [label="{slot}"];')
    lines.append("}")
    return "\n".join(lines) + "\n"


def layers(config: WorkflowConfig) -> dict[str, int]:
    depth: dict[str, int] = {}
    for name in config.order:
        ups = config.stages[name].inputs.values()
        depth[name] = 1 + max((depth[u] for u in ups), default=-1)
    return depth


def draw(config: WorkflowConfig, states: Mapping[str, Mapping[str, Any]], out: Path) -> Path:
    ext = out.suffix.lower()
    if ext == ".dot":
        out.write_text(to_dot(config, states))
        return out
    if ext not in (".svg", ".png", ".pdf"):
        raise WorkflowError(f"{out}: cannot draw a graph as {ext or 'a file without extension'}; "
                            "accepted: .dot, .svg, .png, .pdf")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyBboxPatch

    depth = layers(config)
    columns: dict[int, list[str]] = {}
    for name in config.order:
        columns.setdefault(depth[name], []).append(name)
    tallest = max(len(v) for v in columns.values())
    pos = {}
    for d, names in columns.items():
        for i, name in enumerate(names):
            pos[name] = (d * 3.0, ((len(names) - 1) / 2 - i) * 1.6)
    width = max(4.0, 3.0 * len(columns) + 1)
    height = max(2.0, 1.6 * tallest + 0.6)
    fig, ax = plt.subplots(figsize=(width, height))
    w, h = 2.2, 1.0
    for name in config.order:
        for up in config.stages[name].inputs.values():
            (x0, y0), (x1, y1) = pos[up], pos[name]
            ax.annotate("", xy=(x1 - w / 2, y1), xytext=(x0 + w / 2, y0),
                        arrowprops={"arrowstyle": "->", "color": "#555555", "lw": 1.2})
    for name in config.order:
        x, y = pos[name]
        st = states.get(name, {})
        status = st.get("status", "missing")
        ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0.05",
                                    fc=COLOURS.get(status, "#ffffff"), ec="#333333", lw=1))
        ax.text(x, y + 0.22, name, ha="center", va="center", fontsize=11, weight="bold")
        ax.text(x, y - 0.05, config.stages[name].task.name, ha="center", va="center", fontsize=8)
        ax.text(x, y - 0.3, f"{status} {st.get('key', '')[:8]}", ha="center", va="center", fontsize=7)
    xs = [p[0] for p in pos.values()]
    ys = [p[1] for p in pos.values()]
    ax.set_xlim(min(xs) - w, max(xs) + w)
    ax.set_ylim(min(ys) - h, max(ys) + h)
    ax.set_axis_off()
    ax.set_title(f"workflow {config.workflow.name}", fontsize=10)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out
