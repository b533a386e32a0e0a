"""Previews of artifacts by kind and array shape, shared by the dashboard and the report.

Nothing here knows a pipeline: a 3D array of a zarr group is a volume (or
labels, when the artifact's kind is ``zarr/labels``), 1D arrays beside an
``edges`` array are histograms, and a mesh artifact is drawn as its boundary
surface coloured by any of its scalar cell or point data. Volumes are read one
slice at a time, never whole.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .. import artifacts
from ..errors import ArtifactError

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
    """The (z, y, x) voxel size of ``path`` from its parent's NGFF ``multiscales``, else ones."""
    parent_path, _, leaf = path.rpartition("/")
    parent = group[parent_path] if parent_path else group
    for ms in dict(parent.attrs).get("ome", {}).get("multiscales", []):
        for ds in ms.get("datasets", []):
            if ds.get("path") == leaf:
                for t in ds.get("coordinateTransformations", []):
                    if t.get("type") == "scale":
                        return [float(s) for s in t["scale"]][-3:]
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


def _png(rgba: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgba).save(buf, format="PNG", compress_level=3)
    return buf.getvalue()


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
def label_palette(n: int = 20) -> np.ndarray:
    import matplotlib

    cm = matplotlib.colormaps["tab20"]
    return (np.array([cm(i % 20) for i in range(n)]) * 255).astype(np.uint8)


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
        return _png(label_rgba(plane, alpha, highlight))
    if lo is None or hi is None:
        dlo, dhi = default_window(arr)
        lo = dlo if lo is None else lo
        hi = dhi if hi is None else hi
    return _png(grey_rgba(plane, lo, hi, cmap))


def figure_png(fig, dpi: int = 100) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def histogram_png(hist: Mapping[str, Any], *, log: bool = True, title: str | None = None) -> bytes:
    plt = _plt()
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
    plt = _plt()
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
    plt = _plt()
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


# ---------------------------------------------------------------- meshes

# faces of 3D cells, in meshio (VTK) node order, outward
CELL_FACES: dict[str, list[tuple[int, ...]]] = {
    "tetra": [(0, 2, 1), (0, 1, 3), (1, 2, 3), (0, 3, 2)],
    "hexahedron": [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)],
    "wedge": [(0, 2, 1), (3, 4, 5), (0, 1, 4, 3), (1, 2, 5, 4), (2, 0, 3, 5)],
}
SURFACE_CELLS = ("triangle", "quad")


def _label_of(name: str, index: int) -> int:
    m = re.search(r"(\d+)$", name)
    return int(m.group(1)) if m else index


def _scalar(values: np.ndarray) -> np.ndarray | None:
    v = np.asarray(values)
    if v.dtype.kind not in "fiub":
        return None
    if v.ndim == 1:
        return v.astype(np.float32)
    if v.ndim == 2 and v.shape[1] in (2, 3):
        return np.linalg.norm(v.astype(np.float64), axis=1).astype(np.float32)
    return None


def mesh_surface(meshes: Mapping[str, Any]) -> dict[str, Any]:
    """The boundary triangles of one or more meshio meshes, with scalar fields.

    Triangles and quads are kept; of tetrahedra, hexahedra and wedges only the
    faces on the boundary (used by one cell) are kept, and quads are split in
    two triangles. Each triangle remembers its cell, so cell data colour it.

    Returns ``{"points": (n, 3) float32, "triangles": (m, 3) uint32,
    "fields": {name: {"assoc": "cell" | "point", "values": array}}, "cells": counts}``;
    the field ``label`` is the mesh's number (from its name, ``label-3`` -> 3).
    """
    all_pts, all_tris, tri_cell_vals, point_vals = [], [], {}, {}
    labels_per_tri = []
    n_points = 0
    counts: dict[str, int] = {}
    names_cell: list[str] = []
    names_point: list[str] = []
    for mesh in meshes.values():
        for k in mesh.cell_data:
            if k not in names_cell:
                names_cell.append(k)
        for k in mesh.point_data:
            if k not in names_point:
                names_point.append(k)
    for mi, (name, mesh) in enumerate(meshes.items()):
        pts = np.asarray(mesh.points, dtype=np.float32)
        if pts.shape[1] == 2:
            pts = np.column_stack([pts, np.zeros(len(pts), np.float32)])
        tris, owner_block, owner_cell = [], [], []
        for bi, block in enumerate(mesh.cells):
            data = np.asarray(block.data)
            counts[block.type] = counts.get(block.type, 0) + len(data)
            if block.type in SURFACE_CELLS:
                faces = [tuple(range(data.shape[1]))]
                face_nodes = data[:, None, :]
                cell_idx = np.arange(len(data))
            elif block.type in CELL_FACES:
                faces = CELL_FACES[block.type]
                quads = [f for f in faces if len(f) == 4]
                trisf = [f for f in faces if len(f) == 3]
                pieces = []
                for group in (trisf, quads):
                    if not group:
                        continue
                    fn = data[:, group]  # (cells, faces, corners)
                    cells = np.repeat(np.arange(len(data)), len(group))
                    fn = fn.reshape(-1, fn.shape[-1])
                    key = np.sort(fn, axis=1)
                    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
                    once = cnt[inv.ravel()] == 1
                    pieces.append((fn[once], cells[once]))
                for fn, cells in pieces:
                    tris_b, own = _triangulate(fn, cells)
                    tris.append(tris_b)
                    owner_block.append(np.full(len(own), bi))
                    owner_cell.append(own)
                continue
            else:
                continue
            for f in faces:
                fn = face_nodes[:, 0, list(f)]
                tris_b, own = _triangulate(fn, cell_idx)
                tris.append(tris_b)
                owner_block.append(np.full(len(own), bi))
                owner_cell.append(own)
        if tris:
            t = np.concatenate(tris).astype(np.int64)
            ob = np.concatenate(owner_block)
            oc = np.concatenate(owner_cell)
        else:
            t = np.zeros((0, 3), np.int64)
            ob = oc = np.zeros(0, np.int64)
        all_pts.append(pts)
        all_tris.append(t + n_points)
        labels_per_tri.append(np.full(len(t), _label_of(name, mi), np.float32))
        for k in names_cell:
            vals = np.full(len(t), np.nan, np.float32)
            blocks = mesh.cell_data.get(k)
            if blocks is not None:
                for bi, arr in enumerate(blocks):
                    s = _scalar(arr)
                    sel = ob == bi
                    if s is not None and sel.any():
                        vals[sel] = s[oc[sel]]
            tri_cell_vals.setdefault(k, []).append(vals)
        for k in names_point:
            s = _scalar(mesh.point_data[k]) if k in mesh.point_data else None
            point_vals.setdefault(k, []).append(s if s is not None else np.full(len(pts), np.nan, np.float32))
        n_points += len(pts)
    fields: dict[str, dict[str, Any]] = {}
    if labels_per_tri:
        fields["label"] = {"assoc": "cell", "values": np.concatenate(labels_per_tri)}
    for k, parts in tri_cell_vals.items():
        fields[k] = {"assoc": "cell", "values": np.concatenate(parts)}
    for k, parts in point_vals.items():
        fields[k if k not in fields else f"{k} (points)"] = {"assoc": "point", "values": np.concatenate(parts)}
    points = np.concatenate(all_pts) if all_pts else np.zeros((0, 3), np.float32)
    triangles = np.concatenate(all_tris) if all_tris else np.zeros((0, 3), np.int64)
    return {"points": points, "triangles": triangles.astype(np.uint32), "fields": fields, "cells": counts}


def _triangulate(faces: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if faces.shape[1] == 3:
        return faces, cells
    a = faces[:, [0, 1, 2]]
    b = faces[:, [0, 2, 3]]
    return np.concatenate([a, b]), np.concatenate([cells, cells])


#: the percentiles that a field's colour scale is clipped to by default: a stress
#: concentration at a corner or a clamp would otherwise take the whole scale
CLIP_PERCENTILES = (1.0, 99.0)


def clip_range(values: np.ndarray, percentiles: tuple[float, float] = CLIP_PERCENTILES) -> tuple[float, float]:
    """The (low, high) percentiles of the finite ``values``, for a colour scale.

    >>> clip_range(np.r_[np.arange(100.0), 1e6])
    (1.0, 99.0)
    """
    v = np.asarray(values, dtype=float)
    finite = v[np.isfinite(v)]
    if not finite.size:
        return 0.0, 0.0
    lo, hi = np.percentile(finite, percentiles)
    return float(lo), float(hi)


def mesh_fields_info(surface: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Each field's name, association, true range (min, max) and its 1st and 99th percentiles (p1, p99)."""
    out = []
    for name, f in surface["fields"].items():
        v = f["values"]
        finite = v[np.isfinite(v)]
        p1, p99 = clip_range(finite)
        out.append({"name": name, "assoc": f["assoc"],
                    "min": float(finite.min()) if finite.size else 0.0,
                    "max": float(finite.max()) if finite.size else 0.0,
                    "p1": p1, "p99": p99})
    return out


def mesh_binary(surface: Mapping[str, Any]) -> bytes:
    """A compact binary form for the browser.

    Layout: uint32 header length (little-endian), the JSON header (padded with
    spaces to a multiple of 4 bytes), then float32 points (n·3), uint32
    triangles (m·3), and one float32 array per field (m for cell fields, n
    for point fields) in the header's order.
    """
    pts = np.ascontiguousarray(surface["points"], dtype="<f4")
    tris = np.ascontiguousarray(surface["triangles"], dtype="<u4")
    info = mesh_fields_info(surface)
    bbox = ([pts.min(axis=0).tolist(), pts.max(axis=0).tolist()] if len(pts) else [[0, 0, 0], [1, 1, 1]])
    header = {"n_points": int(len(pts)), "n_triangles": int(len(tris)), "fields": info, "bbox": bbox,
              "cells": surface.get("cells", {})}
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 4)
    parts = [np.uint32(len(text)).astype("<u4").tobytes(), text, pts.tobytes(), tris.tobytes()]
    for f in info:
        parts.append(np.ascontiguousarray(surface["fields"][f["name"]]["values"], dtype="<f4").tobytes())
    return b"".join(parts)


def mesh_picture_png(surface: Mapping[str, Any], field: str | None = None, *, max_triangles: int = 20000,
                     title: str = "", cmap: str = "viridis", clip: bool = False) -> bytes:
    """A matplotlib 3D picture of a surface, coloured by a field (or by label).

    With ``clip`` the colour scale runs over the field's 1st to 99th
    percentile (:data:`CLIP_PERCENTILES`) and its label gives the true range.
    """
    plt = _plt()
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    pts = np.asarray(surface["points"], dtype=float)
    tris = np.asarray(surface["triangles"], dtype=np.int64)
    field = field or "label"
    f = surface["fields"].get(field)
    values = None if f is None else np.asarray(f["values"], dtype=float)
    if values is not None and f["assoc"] == "point":
        values = values[tris].mean(axis=1)
    rng = np.random.default_rng(0)
    if len(tris) > max_triangles:
        keep = np.sort(rng.choice(len(tris), max_triangles, replace=False))
        tris = tris[keep]
        values = values[keep] if values is not None else None
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    polys = pts[tris]
    label = field
    if values is not None and field == "label":
        pal = label_palette() / 255.0
        colours = pal[np.mod(np.nan_to_num(values).astype(int), 20)]
        mappable = None
    elif values is not None:
        import matplotlib

        finite = values[np.isfinite(values)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        if clip and finite.size:
            true_lo, true_hi = lo, hi
            lo, hi = clip_range(finite)
            label = (f"{field}: {CLIP_PERCENTILES[0]:g}–{CLIP_PERCENTILES[1]:g}th percentile\n"
                     f"(true range {true_lo:.4g} – {true_hi:.4g})")
        norm = matplotlib.colors.Normalize(lo, hi if hi > lo else lo + 1)
        cm = matplotlib.colormaps[cmap]
        colours = cm(norm(np.nan_to_num(values, nan=lo)))
        mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=cm)
    else:
        colours, mappable = "#9ab", None
    # simple Lambert shading towards the viewer
    if len(polys):
        n = np.cross(polys[:, 1] - polys[:, 0], polys[:, 2] - polys[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        light = np.array([0.4, -0.6, 0.7])
        shade = 0.55 + 0.45 * np.abs(n @ (light / np.linalg.norm(light)))
        if not isinstance(colours, str):
            colours = np.array(colours, dtype=float)
            colours[:, :3] *= shade[:, None]
    coll = Poly3DCollection(polys, facecolors=colours, edgecolors="none", linewidths=0)
    ax.add_collection3d(coll)
    if len(pts):
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-9)
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    if mappable is not None:
        fig.colorbar(mappable, ax=ax, shrink=0.6, label=label, extend="both" if clip else "neither")
    ax.set_title(title or f"coloured by {field}", fontsize=9)
    return figure_png(fig)


def mesh_previews(meshes: Mapping[str, Any]) -> list[dict[str, Any]]:
    info = []
    for name, mesh in meshes.items():
        info.append({"name": name, "points": int(len(mesh.points)),
                     "cells": {b.type: int(len(b.data)) for b in mesh.cells},
                     "cell_data": sorted(mesh.cell_data), "point_data": sorted(mesh.point_data)})
    return [{"type": "mesh", "meshes": info}]


def cell_values(meshes: Mapping[str, Any], name: str) -> np.ndarray | None:
    """All cells' values of the cell data ``name`` (scalars), or None."""
    parts = []
    for mesh in meshes.values():
        for arr in mesh.cell_data.get(name, []):
            s = _scalar(arr)
            if s is not None:
                parts.append(s)
    return np.concatenate(parts) if parts else None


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
    plt = _plt()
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
