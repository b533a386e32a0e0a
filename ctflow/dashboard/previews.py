"""Previews of artifacts by kind and array shape, shared by the dashboard and the report.

Nothing here knows a pipeline: a 3D array of a zarr group is a volume (or
labels, when the artifact's kind is ``zarr/labels``), 1D arrays beside an
``edges`` array are histograms, and a mesh artifact is drawn as its boundary
surface coloured by any of its scalar cell or point data. Volumes are read one
slice at a time, never whole.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .. import artifacts
from ..errors import ArtifactError
from .meshviews import (  # noqa: F401  (previews of every kind, one module to the callers)
    CELL_FACES,
    CLIP_PERCENTILES,
    cell_values,
    clip_range,
    mesh_binary,
    mesh_fields_info,
    mesh_picture_png,
    mesh_previews,
    mesh_surface,
)
from .pictures import figure_png, label_palette, png_bytes, pyplot

#: the names of a histogram's bin-edge array
EDGE_NAMES = ("edges", "bin_edges", "bins")
#: the longest side of a slice picture (larger slices are subsampled)
MAX_SLICE_PX = 1024
AXES = ("z", "y", "x")


# ---------------------------------------------------------------- zarr groups


def walk_arrays(group, prefix: str = "") -> list[tuple[str, Any]]:
    """Every array of a zarr group, recursively, as ``(path, array)``."""
    out = []
    for name, arr in sorted(group.arrays()):
        out.append((f"{prefix}{name}", arr))
    for name, sub in sorted(group.groups()):
        out += walk_arrays(sub, f"{prefix}{name}/")
    return out


def array_spacing(group, path: str) -> list[float]:
    """The (z, y, x) voxel size of ``path`` from its parent's NGFF ``multiscales`` (its own entry, or that of
    an image of the same shape beside it, whose grid it shares), else ``spacing_mm``, else ones."""
    parent_path, _, leaf = path.rpartition("/")
    parent = group[parent_path] if parent_path else group
    shape = parent[leaf].shape if leaf in parent else None
    found = None
    for ms in dict(parent.attrs).get("ome", {}).get("multiscales", []):
        for ds in ms.get("datasets", []):
            scale = next((t["scale"] for t in ds.get("coordinateTransformations", []) if t.get("type") == "scale"),
                         None)
            if scale is None:
                continue
            if ds.get("path") == leaf:
                return [float(s) for s in scale][-3:]
            if found is None and ds.get("path") in parent and parent[ds["path"]].shape == shape:
                found = [float(s) for s in scale][-3:]
    if found is not None:
        return found
    spacing = dict(group.attrs).get("spacing_mm")
    if isinstance(spacing, list) and len(spacing) == 3:
        return [float(s) for s in spacing]
    return [1.0, 1.0, 1.0]


def histograms(group) -> list[dict[str, Any]]:
    """Histograms in a zarr group: 1D arrays beside an ``edges`` array (n + 1 long).

    An array whose attrs give ``edges`` (or ``bin_edges``) is a histogram on its own.
    Returns ``[{"name": group path, "edges": [...], "series": {name: counts}}]``.
    """
    found: dict[str, dict[str, Any]] = {}
    arrays = [(p, a) for p, a in walk_arrays(group) if len(a.shape) == 1]
    by_parent: dict[str, list[tuple[str, Any]]] = {}
    for p, a in arrays:
        by_parent.setdefault(p.rpartition("/")[0], []).append((p, a))
    for parent, members in by_parent.items():
        edges = next((a for p, a in members if p.rpartition("/")[2] in EDGE_NAMES), None)
        for p, a in members:
            leaf = p.rpartition("/")[2]
            if leaf in EDGE_NAMES:
                continue
            own = dict(a.attrs).get("edges", dict(a.attrs).get("bin_edges"))
            if own is not None and len(own) == a.shape[0] + 1:
                found[p] = {"name": p, "edges": [float(e) for e in own], "series": {leaf: a[...].tolist()}}
            elif edges is not None and edges.shape[0] == a.shape[0] + 1:
                h = found.setdefault(parent or "histogram", {"name": parent or "histogram",
                                                             "edges": edges[...].astype(float).tolist(),
                                                             "series": {}})
                h["series"][leaf] = a[...].tolist()
    return list(found.values())


def zarr_previews(group, kind: str) -> list[dict[str, Any]]:
    """What can be shown of a zarr artifact: volumes (3D arrays) and histograms."""
    out: list[dict[str, Any]] = []
    try:
        main = artifacts.main_array_name(group)
    except ArtifactError:
        main = None
    is_labels = kind.split("/")[1:2] == ["labels"]
    for path, arr in walk_arrays(group):
        if len(arr.shape) == 3:
            labels = is_labels and (path == main or main is None)
            out.append({"type": "labels" if labels else "volume", "array": path, "shape": list(arr.shape),
                        "dtype": str(arr.dtype), "spacing": array_spacing(group, path), "main": path == main})
    out.sort(key=lambda p: (not p["main"], p["array"]))
    for h in histograms(group):
        out.append({"type": "histogram", "name": h["name"], "series": list(h["series"])})
    return out


def slice_index(shape: Sequence[int], axis: int, index: int | None) -> int:
    n = int(shape[axis])
    if index is None:
        return n // 2
    if not 0 <= index < n:
        raise ArtifactError(f"slice {AXES[axis]} = {index}: must be in [0, {n - 1}]")
    return int(index)


def read_slice(arr, axis: int, index: int | None = None, *, max_px: int = MAX_SLICE_PX) -> np.ndarray:
    """One orthogonal slice of a (Z, Y, X) array, oriented for display.

    A z slice is (Y, X); y and x slices are (Z, X) and (Z, Y) with z upwards.
    Slices larger than ``max_px`` are subsampled. Only this slice is read.
    """
    if axis not in (0, 1, 2):
        raise ArtifactError(f"axis {axis}: must be 0 (z), 1 (y) or 2 (x)")
    index = slice_index(arr.shape, axis, index)
    region: list[Any] = [slice(None)] * 3
    region[axis] = index
    plane = np.asarray(arr[tuple(region)])
    step = max(1, int(np.ceil(max(plane.shape) / max_px)))
    if step > 1:
        plane = plane[::step, ::step]
    if axis != 0:
        plane = plane[::-1]
    return plane


def voxel_at(shape: Sequence[int], axis: int, index: int, u: float, v: float) -> tuple[int, int, int]:
    """The voxel under the point (u, v) in [0, 1]² of a slice picture from :func:`read_slice`."""
    index = slice_index(shape, axis, index)
    others = [a for a in range(3) if a != axis]
    rows, cols = (int(shape[a]) for a in others)
    r = min(rows - 1, max(0, int(v * rows)))
    c = min(cols - 1, max(0, int(u * cols)))
    if axis != 0:
        r = rows - 1 - r
    voxel = [0, 0, 0]
    voxel[axis], voxel[others[0]], voxel[others[1]] = index, r, c
    return voxel[0], voxel[1], voxel[2]


def default_window(arr) -> tuple[float, float]:
    """A window (lo, hi) from the 0.5 and 99.5 percentiles of the three central slices."""
    values = np.concatenate([read_slice(arr, a, max_px=256).ravel() for a in range(3)]).astype(np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(values, [0.5, 99.5])
    if hi <= lo:
        lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        hi = lo + 1.0
    return float(lo), float(hi)


# ---------------------------------------------------------------- pictures


def grey_rgba(plane: np.ndarray, lo: float, hi: float, cmap: str = "gray") -> np.ndarray:
    import matplotlib

    t = (plane.astype(np.float64) - lo) / (hi - lo if hi > lo else 1.0)
    t = np.nan_to_num(np.clip(t, 0.0, 1.0))
    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError as e:
        raise ArtifactError(f"colormap {cmap!r}: unknown; try gray, viridis, magma, bone") from e
    return (cm(t) * 255).astype(np.uint8)


#: label colours: a fixed categorical palette (tab20), label 0 transparent
def label_rgba(plane: np.ndarray, alpha: float = 0.5, highlight: Sequence[int] = ()) -> np.ndarray:
    plane = plane.astype(np.int64)
    pal = label_palette()
    rgba = pal[np.mod(plane, 20)].copy()
    rgba[..., 3] = int(round(255 * alpha))
    rgba[plane == 0] = 0
    for lab in highlight:
        rgba[plane == lab] = (255, 255, 255, 230)
    return rgba


def slice_png(arr, axis: int, index: int | None, *, lo: float | None = None, hi: float | None = None,
              cmap: str = "gray", labels: bool = False, alpha: float = 0.5,
              highlight: Sequence[int] = ()) -> bytes:
    """One slice as a PNG: grey values in a window, or labels as an RGBA overlay."""
    plane = read_slice(arr, axis, index)
    if labels:
        return png_bytes(label_rgba(plane, alpha, highlight))
    if lo is None or hi is None:
        dlo, dhi = default_window(arr)
        lo = dlo if lo is None else lo
        hi = dhi if hi is None else hi
    return png_bytes(grey_rgba(plane, lo, hi, cmap))


def histogram_png(hist: Mapping[str, Any], *, log: bool = True, title: str | None = None) -> bytes:
    plt = pyplot()
    edges = np.asarray(hist["edges"], dtype=float)
    fig, ax = plt.subplots(figsize=(6, 3))
    for name, counts in hist["series"].items():
        c = np.asarray(counts, dtype=float)
        ax.stairs(c, edges, label=name, lw=1.3)
    if log:
        ax.set_yscale("symlog", linthresh=1)
    ax.set_xlabel("value")
    ax.set_ylabel("count")
    ax.set_title(title or hist["name"], fontsize=9)
    if len(hist["series"]) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return figure_png(fig)


def values_histogram_png(values: np.ndarray, name: str, *, bins: int = 40, title: str | None = None) -> bytes:
    plt = pyplot()
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.hist(v, bins=bins, color="#4c72b0")
    ax.set_xlabel(name)
    ax.set_ylabel("cells")
    if v.size:
        ax.set_title(title or f"{name}: min {v.min():.3g}, mean {v.mean():.3g}, max {v.max():.3g}", fontsize=9)
    fig.tight_layout()
    return figure_png(fig)


def three_slices_png(arr, *, lo=None, hi=None, spacing=(1.0, 1.0, 1.0), labels_arr=None, labels_only=False,
                     title: str = "") -> bytes:
    """The three central orthogonal slices side by side (labels overlaid when given)."""
    plt = pyplot()
    if lo is None or hi is None:
        lo, hi = default_window(arr) if not labels_only else (0.0, 1.0)
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.6))
    for axis, ax in enumerate(axes):
        plane = read_slice(arr, axis)
        if labels_only:
            rgba = label_rgba(plane, 1.0)
            rgba[..., 3] = np.where(plane > 0, 255, 0)
            ax.imshow(np.zeros(plane.shape), cmap="gray", vmin=0, vmax=1)
            img = rgba
        else:
            img = grey_rgba(plane, lo, hi)
        others = [a for a in range(3) if a != axis]
        aspect = spacing[others[0]] / spacing[others[1]]
        ax.imshow(img, aspect=aspect, interpolation="nearest")
        if labels_arr is not None:
            ax.imshow(label_rgba(read_slice(labels_arr, axis), 0.45), aspect=aspect, interpolation="nearest")
        n = arr.shape[axis]
        ax.set_title(f"{AXES[axis]} = {n // 2} of {n}", fontsize=9)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return figure_png(fig)


# ---------------------------------------------------------------- sweeps


def sweep_numeric_metrics(doc: Mapping[str, Any]) -> list[str]:
    names: list[str] = []
    for v in doc.get("variants", []):
        for k, val in v.get("metrics", {}).items():
            if isinstance(val, (int, float)) and not isinstance(val, bool) and k not in names:
                names.append(k)
    return names


def sweep_plot_png(doc: Mapping[str, Any], *, max_plots: int = 12) -> bytes | None:
    """Each numeric metric against the first swept parameter (one line per other combination)."""
    plt = pyplot()
    keys = list(doc.get("sweep", {}))
    metrics = sweep_numeric_metrics(doc)[:max_plots]
    if not keys or not metrics:
        return None
    x_key, others = keys[0], keys[1:]
    cols = min(3, len(metrics))
    rows = -(-len(metrics) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.8 * rows), squeeze=False)
    for ax, metric in zip(axes.flat, metrics, strict=False):
        groups: dict[tuple, list] = {}
        for v in doc["variants"]:
            val = v.get("metrics", {}).get(metric)
            if isinstance(val, (int, float)) and not isinstance(val, bool):
                label = tuple(v["params"].get(k) for k in others)
                groups.setdefault(label, []).append((v["params"].get(x_key), val))
        for label, pts in groups.items():
            pts.sort(key=lambda p: p[0] if isinstance(p[0], (int, float)) else str(p[0]))
            name = ", ".join(f"{k}={val}" for k, val in zip(others, label, strict=True)) or None
            ax.plot([str(p[0]) if not isinstance(p[0], (int, float)) else p[0] for p in pts],
                    [p[1] for p in pts], marker="o", label=name)
        ax.set_xlabel(x_key, fontsize=8)
        ax.set_title(metric, fontsize=9)
        if others:
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(metrics):]:
        ax.set_axis_off()
    fig.tight_layout()
    return figure_png(fig)
