"""Mesh previews, shared by the dashboard and the report: a mesh artifact's boundary surface, its scalar
fields with their clipped colour ranges, as binary for three.js or as a picture.

Nothing here knows a pipeline: any scalar cell or point data of a mesh is a field.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from .pictures import figure_png, label_palette, pyplot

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
    plt = pyplot()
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


