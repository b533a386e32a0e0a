"""All-hex volume meshes of labelled objects: a swept O-grid template, or smoothed voxels.

``method = "template"`` (the study's way, for tubular parts): a spine through
the centroids of sections normal to the object's principal axis (a smoothing
spline by arc length, with rotation-minimising frames), an O-grid ("butterfly")
quad section -- or an annulus for tubes -- scaled to each station's contour and
swept into hexahedra, boundary nodes projected to the closest points of the
extracted surface's triangles, interior nodes moved with them (transfinite
blending along each radial line) and relaxed. Where an object cannot be
swept (it branches, a contour is not star-shaped about its centroid, the spine
folds, or an element would fall below the quality floor) the stage fails with
one line that says why and suggests ``method = "voxel"``.

``method = "voxel"``: one C3D8 per voxel, or per ``coarsen``-cube block by
majority; labels share nodes at their interfaces; hierarchical Taubin
smoothing of outer surfaces and interfaces with local back-off, so that every
element keeps ``min_scaled_jacobian`` (see :mod:`ctflow.tasks.kernels.voxelhex`).

Output ``mesh/hex``: one mesh ``hex`` (VTK hexahedra, points in mm ``(x, y, z)``
like the surface: ``x = origin_x + sx * ix``) with cell data ``label``,
``scaled_jacobian``, ``edge_ratio``, ``skew``; point sets ``end0``, ``end1``
(the spine's end faces; for voxels the bounding-box faces across the longest
extent), ``surface`` (outer boundary), and for voxels ``xmin`` ... ``zmax``;
cell sets ``label-<id>``. Exports: ``.vtu`` (stored), ``.xdmf``, and an
Abaqus ``.inp`` that CalculiX ``ccx`` reads as it is (C3D8, ``.12e``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import Field

from ctflow import Params, StageContext, Task
from ctflow.errors import StageError

if TYPE_CHECKING:  # annotations only: imported where the work is done
    from .kernels import hexfit

__all__ = ["voxel_mesh", "template_mesh", "HexmeshError", "task"]


class HexmeshError(StageError):
    """A mesh that cannot be made as asked; the message says why and what to try."""


# ----------------------------------------------------------------- helpers


def boundary_faces(hexes: np.ndarray) -> np.ndarray:
    """Faces used by exactly one hexahedron, ``(B, 4)`` node ids (outward)."""
    from .kernels import hexquality

    f = np.asarray(hexes)[:, hexquality.FACES].reshape(-1, 4)
    key = np.sort(f, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return f[cnt[inv.ravel()] == 1]


def euler_characteristic(quads: np.ndarray) -> int:
    """V - E + F of a quad surface ``(B, 4)``: 2 per sphere-like part, 0 per torus."""
    if len(quads) == 0:
        return 0
    e = np.sort(np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]], quads[:, [3, 0]]]), axis=1)
    return int(len(np.unique(quads)) - len(np.unique(e, axis=0)) + len(quads))


def _finish(points_mm: np.ndarray, hexes: np.ndarray, cell_label: np.ndarray, point_sets: dict) -> meshio.Mesh:  # noqa: F821
    import meshio

    from .kernels import hexquality

    q = hexquality.quality(points_mm[hexes])
    cell_sets = {f"label-{int(v)}": [np.nonzero(cell_label == v)[0].astype(np.int64)] for v in np.unique(cell_label)}
    mesh = meshio.Mesh(points_mm, [("hexahedron", hexes.astype(np.int64))],
                       cell_data={"label": [cell_label.astype(np.int64)],
                                  "scaled_jacobian": [q["scaled_jacobian"]], "edge_ratio": [q["edge_ratio"]],
                                  "skew": [q["skew"]]},
                       point_sets={k: np.asarray(v, np.int64) for k, v in point_sets.items()},
                       cell_sets=cell_sets)
    return mesh


def mesh_report(mesh, *, floor: float) -> dict:
    """The sidecar figures of a hex mesh: quality, counts, volume per label (mm^3), Euler characteristics."""
    from .kernels import hexquality

    hexes = mesh.cells_dict["hexahedron"]
    lab = mesh.cell_data["label"][0]
    vol = hexquality.hex_volume(mesh.points[hexes])
    per_label = {}
    for v in np.unique(lab):
        sel = lab == v
        per_label[f"label-{int(v)}"] = {"elements": int(sel.sum()), "volume_mm3": float(vol[sel].sum()),
                                        "euler_boundary": euler_characteristic(boundary_faces(hexes[sel]))}
    return {"scaled_jacobian": hexquality.summary(mesh.cell_data["scaled_jacobian"][0], floor=floor),
            "edge_ratio_max": float(mesh.cell_data["edge_ratio"][0].max()),
            "skew_max": float(mesh.cell_data["skew"][0].max()),
            "elements": int(len(hexes)), "nodes": int(len(mesh.points)),
            "volume_mm3": float(vol.sum()), "labels": per_label,
            "euler_boundary": euler_characteristic(boundary_faces(hexes)),
            "point_sets": {k: int(len(v)) for k, v in mesh.point_sets.items()}}


def _default_include(labels: np.ndarray) -> list[int]:
    return [int(v) for v in np.unique(labels) if v > 1]


# ----------------------------------------------------------------- voxel method


def voxel_mesh(
    labels: np.ndarray,
    *,
    spacing: Sequence[float],
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    include: Sequence[int] | None = None,
    coarsen: int = 1,
    smoothing: str = "taubin",
    iterations: int = 20,
    pin: Sequence[str] = (),
    flat_width: int = 8,
    min_scaled_jacobian: float = 0.3,
):
    """One hexahedron per voxel (or block), shared nodes between labels, smoothed boundaries.

    Parameters
    ----------
    labels : (Z, Y, X) integer array
        0 air, 1 the envelope, 2+ objects.
    spacing, origin : (3,) floats, mm, array-axis order ``(z, y, x)``
    include : labels to mesh; default all but 0 and 1
    coarsen : voxels per element edge (a block's label is its majority)
    smoothing : ``"taubin"``, ``"laplace"`` or ``"none"``
    iterations : smoothing passes
    pin : names of node sets that must not move (``"zmin"``, ``"end1"``, ...)
    flat_width : flat voxel faces at least this many elements wide stay flat (0: off)
    min_scaled_jacobian : the floor that every element keeps after smoothing

    Returns
    -------
    meshio.Mesh
        ``hexahedron`` cells, points in mm ``(x, y, z)``, cell data and sets as
        described in the module docstring.

    Examples
    --------
    >>> lab = np.zeros((4, 4, 4), np.uint32); lab[1:3, 1:3, 1:3] = 2
    >>> m = voxel_mesh(lab, spacing=(1, 1, 1), smoothing="none")
    >>> m.cells_dict["hexahedron"].shape, len(m.points)
    ((8, 8), 27)
    """
    from .kernels import voxelhex

    lab = np.asarray(labels)
    if lab.ndim != 3:
        raise ValueError(f"labels must be (Z, Y, X); got shape {lab.shape}")
    include = _default_include(lab) if include is None else [int(v) for v in include]
    el = voxelhex.block_labels(lab, include=include, coarsen=coarsen)
    if not el.any():
        raise HexmeshError(f"no voxels of labels {include} to mesh (present: {np.unique(lab).tolist()})")
    pts, hexes, cell_label, cell_index = voxelhex.hex_grid(el, coarsen=coarsen)
    quads = voxelhex.boundary_quads(el, hexes, cell_index)
    pos = np.rint((pts + 0.5) / coarsen).astype(np.int64)
    sets: dict[str, np.ndarray] = {}
    for a, name in enumerate("xyz"):
        sets[f"{name}min"] = np.nonzero(pos[:, a] == pos[:, a].min())[0]
        sets[f"{name}max"] = np.nonzero(pos[:, a] == pos[:, a].max())[0]
    long_axis = int(np.argmax(np.ptp(pos, axis=0)))
    sets["end0"] = sets[f"{'xyz'[long_axis]}min"]
    sets["end1"] = sets[f"{'xyz'[long_axis]}max"]
    sets["surface"] = np.unique(quads["quads"][quads["kind"] == 0])
    unknown = [p for p in pin if p not in sets]
    if unknown:
        raise ValueError(f"pin names unknown node sets {unknown}; known: {', '.join(sorted(sets))}")
    pinned = np.unique(np.concatenate([sets[p] for p in pin])) if pin else np.zeros(0, np.int64)
    pts, _info = voxelhex.smooth_voxel_mesh(pts, hexes, quads, iterations=iterations, method=smoothing,
                                            pinned=pinned, flat_width=flat_width,
                                            min_scaled_jacobian=min_scaled_jacobian)
    sp = np.asarray(spacing, float)[::-1]
    org = np.asarray(origin, float)[::-1]
    return _finish(org + pts * sp, hexes, cell_label, sets)


# ----------------------------------------------------------------- template method


def _surface_arrays(surface) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(surface, tuple):
        return np.asarray(surface[0], float), np.asarray(surface[1], np.int64)
    return np.asarray(surface.points, float), np.asarray(surface.cells_dict["triangle"], np.int64)


def template_mesh(
    labels: np.ndarray,
    surface,
    *,
    spacing: Sequence[float],
    label: int,
    element_size: float | None = None,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    core: float = 0.55,
    relax_iterations: int = 10,
    min_scaled_jacobian: float = 0.3,
):
    """The study's template mesh of one tubular label: an O-grid swept along its spine.

    Parameters
    ----------
    labels : (Z, Y, X) integer array
    surface : meshio.Mesh with ``triangle`` cells, or ``(verts (V, 3), faces (F, 3))``
        The label's extracted surface, mm ``(x, y, z)`` (same convention as the points here).
    spacing, origin : (3,) floats, mm, array-axis order ``(z, y, x)``
    label : the label to mesh
    element_size : mm along the spine and around the section; default a 40th of the
        mean circumference
    core : half-width of the O-grid's square core, in section radii
    relax_iterations : smoothing passes of interior (and, along the surface, boundary) nodes
    min_scaled_jacobian : the floor; a mesh that cannot meet it is an error

    Returns
    -------
    meshio.Mesh with ``hexahedron`` cells (see the module docstring)

    Raises
    ------
    HexmeshError
        one line: why the object cannot be swept, suggesting ``method = "voxel"``.
    """
    from .kernels import spine

    try:
        return _template_mesh(np.asarray(labels), surface, spacing=spacing, label=int(label),
                              element_size=element_size, origin=origin, core=core,
                              relax_iterations=relax_iterations, floor=min_scaled_jacobian)
    except spine.SpineError as e:
        raise HexmeshError(f"label {label}: cannot sweep a template: {e}; use method = \"voxel\" "
                           "or split the label into tubular parts") from e


def _template_mesh(labels, surface, *, spacing, label, element_size, origin, core, relax_iterations, floor):
    from .kernels import hexfit, hexquality, ogrid, spine

    sp = np.asarray(spacing, float)[::-1]
    org = np.asarray(origin, float)[::-1]
    mask = labels == label
    if not mask.any():
        raise HexmeshError(f"label {label} is not in the labels (present: {np.unique(labels).tolist()})")
    verts, faces = _surface_arrays(surface)
    verts = verts - org
    surf = hexfit.TriangleSurface(verts, faces)
    pts = spine.voxel_points(mask, sp)
    c, axis = spine.principal_axis(pts)
    t = (pts - c) @ axis
    vox = float(sp.max())
    nb = max(2, int(np.ceil((t.max() - t.min()) / (2 * vox))))
    b = np.minimum(((t - t.min()) / (t.max() - t.min() + 1e-12) * nb).astype(int), nb - 1)
    cnt = np.bincount(b, minlength=nb)
    cen = np.stack([np.bincount(b, weights=pts[:, i], minlength=nb) for i in range(3)], axis=1)
    ok = cnt > 0
    cen = cen[ok] / cnt[ok, None]
    sp_line = spine.fit_spine(cen, tolerance=0.5 * float(sp.min()))
    s_dense = np.linspace(0, sp_line.length, 200)
    tan_dense = sp_line.tangents(s_dense)
    if np.min(tan_dense @ axis) < 0.2:
        raise spine.SpineError("the spine folds back on itself")
    # extend the spine to the surface's end caps
    p0, t0 = sp_line.points(0.0), sp_line.tangents(0.0)
    p1, t1 = sp_line.points(sp_line.length), sp_line.tangents(sp_line.length)
    e0 = float(np.min((verts - p0) @ t0))
    e1 = float(np.max((verts - p1) @ t1))
    e0, e1 = min(e0, 0.0), max(e1, 0.0)
    total = sp_line.length + e1 - e0
    # radial extent, for the sampling window
    d = pts - c
    perp = np.sqrt(np.maximum((d ** 2).sum(1) - (d @ axis) ** 2, 0))
    dev = np.sqrt(np.maximum(((cen - c) ** 2).sum(1) - ((cen - c) @ axis) ** 2, 0)).max()
    half = float(perp.max() + dev + 3 * vox)

    def along(s):
        s = np.asarray(s, float)
        inside = np.clip(s, 0.0, sp_line.length)
        p = sp_line.points(inside) + np.where(s[:, None] < 0, s[:, None] * t0, 0) + np.where(
            s[:, None] > sp_line.length, (s - sp_line.length)[:, None] * t1, 0)
        return p, sp_line.tangents(inside)

    r_mean = float(np.sqrt(mask.sum() * np.prod(sp) / np.pi / max(total, vox)))
    h = float(element_size) if element_size else 2 * np.pi * r_mean / 40
    k_axis = int(np.argmax(np.abs(axis)))
    if abs(axis[k_axis]) > 0.9:
        # nearly aligned with an array axis: per-slice sections (planes normal to that axis),
        # whose centres follow the spine -- the study's way; flat caps cut by the scan stay flat
        e = np.eye(3)[k_axis]
        s_dense = np.linspace(e0, e0 + total, 2001)
        p_dense, _ = along(s_dense)
        w_dense = p_dense @ e
        if np.any(np.diff(w_dense) <= 0):
            raise spine.SpineError("the spine folds back on itself")
        w0, w1 = float(verts[:, k_axis].min()), float(verts[:, k_axis].max())
        n_layers = max(2, int(round((w1 - w0) / h)))
        w_st = np.linspace(w0, w1, n_layers + 1)
        w_sample = np.clip(w_st, w0 + vox, w1 - vox)

        def centre_at(w):
            return np.stack([np.interp(w, w_dense, p_dense[:, i], left=np.nan, right=np.nan)
                             if i != k_axis else w for i in range(3)], axis=1)

        def extrapolated(w):
            c_ = centre_at(w)
            for lo_side, i0, i1 in ((w < w_dense[0], 0, 1), (w > w_dense[-1], -2, -1)):
                if lo_side.any():
                    d_ = p_dense[i1] - p_dense[i0]
                    d_ = d_ / (d_ @ e)
                    ref = p_dense[i0 if i0 == 0 else i1]
                    c_[lo_side] = ref + (w[lo_side] - ref @ e)[:, None] * d_
            return c_

        p_sample, p_st = extrapolated(w_sample), extrapolated(w_st)
        tang = np.repeat(e[None], len(w_st), axis=0)
        n1 = np.repeat(np.eye(3)[(k_axis + 1) % 3][None], len(w_st), axis=0)
        n2 = np.repeat(np.eye(3)[(k_axis + 2) % 3][None], len(w_st), axis=0)
        s_st = w_st - w0 + e0
    else:
        n_layers = max(2, int(round(total / h)))
        s_st = e0 + np.linspace(0, total, n_layers + 1)
        s_sample = np.clip(s_st, e0 + vox, e0 + total - vox)
        p_sample, tang = along(s_sample)
        p_st, _ = along(s_st)
        n1, n2 = spine.rotation_minimising_frames(p_sample, tang)
    # sections: centroid, contours; the ends of a rounded (or tapered) object are trimmed
    # to the stations whose contours are valid, and closed with a butterfly cap
    mask_f = mask.astype(np.float32)
    step = 0.5 * float(sp.min())
    probe_theta = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    secs, errors, areas = [], [], []
    for k in range(len(s_st)):
        where = f"section {k} of {len(s_st)} at {s_st[k] - e0:.2f} mm along the spine"
        sec, g = spine.sample_section(mask_f, sp, p_sample[k], n1[k], n2[k], half_width=half, step=step)
        areas.append(float((sec > 0.5).sum()) * step ** 2)
        try:
            cuv, outer, inner = spine.section_contours(sec, g, where=where)
            spine.star_radius(outer, cuv, probe_theta, where=where)
            if inner is not None:
                spine.star_radius(inner, cuv, probe_theta, where=where)
            secs.append((where, cuv, outer, inner))
            errors.append(None)
        except spine.SpineError as err:
            secs.append(None)
            errors.append(err)
    areas = np.asarray(areas)
    med = float(np.median(areas))
    small = areas < _MIN_AREA_FRACTION * med
    valid = np.array([e is None for e in errors]) & ~small
    for k in range(len(s_st)):
        if errors[k] is not None and not small[k]:
            raise errors[k]
    if not valid.any():
        raise spine.SpineError("no section of the object is large enough to sweep")
    ka, kb = int(np.argmax(valid)), int(len(valid) - 1 - np.argmax(valid[::-1]))
    if not valid[ka:kb + 1].all():
        k = ka + int(np.argmin(valid[ka:kb + 1]))
        raise spine.SpineError(f"section {k} of {len(s_st)} at {s_st[k] - e0:.2f} mm along the spine holds "
                               f"{areas[k] / med:.0%} of the median section area (the object necks)")
    r_med = float(np.sqrt(med / np.pi))
    caps = {}  # end (0, 1) -> dict(base station, height)
    for end, kk in ((0, ka), (1, kb)):
        if (end == 0 and kk == 0) or (end == 1 and kk == len(s_st) - 1):
            # the end station is valid: a flat end (cut by the scan, or the object's own flat face)
            # keeps the area of the sections a radius further in; a rounded one does not
            d_in = np.abs(s_st - s_st[kk])
            k_in = int(np.argmax(d_in >= r_med)) if (d_in >= r_med).any() else (kb if end == 0 else ka)
            if areas[kk] >= _FLAT_END_FRACTION * areas[k_in]:
                continue
        out_dir = -1.0 if end == 0 else 1.0
        order = range(kk, kb + 1) if end == 0 else range(kk, ka - 1, -1)
        chosen = None
        for k in order:
            where, cuv, outer, _ = secs[k]
            centre = p_st[k] + cuv[0] * n1[k] + cuv[1] * n2[k]
            r_k = float(np.mean(np.hypot(*(outer - cuv).T)))
            try:
                hgt = float(_ray_distance(centre, (out_dir * tang[k])[None], surf)[0])
            except spine.SpineError:  # the station sits at the tip itself
                continue
            if hgt >= _CAP_HEIGHT * r_k:
                chosen = (k, centre, hgt)
                break
        if chosen is None or chosen[2] > 2.5 * r_med:
            raise spine.SpineError(f"end {end} of the object tapers over more than {2.5 * r_med:.2f} mm "
                                   "and cannot be closed with a cap")
        caps[end] = {"k": chosen[0], "centre": chosen[1], "height": chosen[2], "dir": out_dir}
    ka = caps[0]["k"] if 0 in caps else 0
    kb = caps[1]["k"] if 1 in caps else len(s_st) - 1
    if kb - ka < 1:
        raise spine.SpineError("the object is too short between its rounded ends to sweep a template")
    secs = secs[ka:kb + 1]
    p_st, tang, n1, n2, s_st = p_st[ka:kb + 1], tang[ka:kb + 1], n1[ka:kb + 1], n2[ka:kb + 1], s_st[ka:kb + 1]
    holes = [s[3] is not None for s in secs]
    if any(holes) and not all(holes):
        raise spine.SpineError("the hole of the tube does not run through every section")
    tube = all(holes)
    if tube and caps:
        raise spine.SpineError("a tube with closed ends cannot be swept")
    r_out_mean = float(np.mean([np.mean(np.hypot(*(s[2] - s[1]).T)) for s in secs]))
    if tube:
        r_in_mean = float(np.mean([np.mean(np.hypot(*(s[3] - s[1]).T)) for s in secs]))
        n_around = max(8, 4 * int(round(2 * np.pi * r_out_mean / h / 4)))
        m = max(1, int(round((r_out_mean - r_in_mean) / h)))
        tpl = ogrid.annulus_template(n_around, m)
    else:
        n = max(2, int(round(2 * np.pi * r_out_mean / h / 4)))
        m = max(1, int(round(r_out_mean * (1 - 1.15 * core) / h)))
        tpl = ogrid.ogrid_template(n, m, core=core)
    theta = tpl["theta"]
    sections = np.empty((len(s_st), len(tpl["uv"]), 3))
    for k, (where, cuv, outer, inner) in enumerate(secs):
        r_o = spine.star_radius(outer, cuv, theta, where=where)
        r_i = spine.star_radius(inner, cuv, theta, where=where) if tube else None
        uv = ogrid.place_section(tpl, r_o, r_i) + cuv
        sections[k] = p_st[k] + uv[:, :1] * n1[k] + uv[:, 1:] * n2[k]
    hexes = ogrid.sweep(sections, tpl["quads"])
    if np.median(hexquality.scaled_jacobian(sections.reshape(-1, 3)[hexes])) < 0:  # left-handed: flip
        hexes = hexes[:, [4, 5, 6, 7, 0, 1, 2, 3]]
    S, T = sections.shape[:2]
    node_station = np.repeat(np.arange(S), T)
    node_tpl = np.tile(np.arange(T), S)
    side_tpl = np.r_[tpl["outer"], tpl["inner"]]
    is_side = np.isin(node_tpl, side_tpl)
    is_end = ((node_station == 0) & (0 not in caps)) | ((node_station == S - 1) & (1 not in caps))
    # the caps: new nodes after the swept ones, each with the surface node of its line and its blend
    pts_list = [sections.reshape(-1, 3)]
    hex_list = [hexes]
    n_nodes = S * T
    cap_outer, cap_w, cap_surface = [], [], []
    end_sets = {0: np.nonzero(node_station == 0)[0], 1: np.nonzero(node_station == S - 1)[0]}
    for end, cap in caps.items():
        kst = 0 if end == 0 else S - 1
        base_ids = kst * T + np.arange(T)
        c_pts, c_hex, c_outer, c_w, c_surf, c_top = _butterfly_cap(
            tpl, base_ids, n_nodes, cap["centre"], n1[kst], n2[kst], cap["dir"] * tang[kst], surf,
            layers=max(1, int(round(core * cap["height"] / h))))
        if np.median(hexquality.scaled_jacobian(np.concatenate(pts_list + [c_pts])[c_hex])) < 0:
            c_hex = c_hex[:, [4, 5, 6, 7, 0, 1, 2, 3]]
        pts_list.append(c_pts)
        hex_list.append(c_hex)
        cap_outer.append(c_outer)
        cap_w.append(c_w)
        cap_surface.append(c_surf)
        end_sets[end] = c_top
        n_nodes += len(c_pts)
    x = np.concatenate(pts_list)
    hexes = np.concatenate(hex_list)
    n_cap = n_nodes - S * T
    cap_outer = np.concatenate(cap_outer) if caps else np.zeros(0, np.int64)
    cap_w = np.concatenate(cap_w) if caps else np.zeros(0)
    cap_surface = np.concatenate(cap_surface) if caps else np.zeros(0, bool)
    is_side = np.r_[is_side, cap_surface]
    is_end = np.r_[is_end, np.zeros(n_cap, bool)]
    on_surface = is_side | is_end
    # project the boundary, and carry each side node's displacement along its radial line
    proj, _ = surf.closest_points(x[on_surface])
    disp = np.zeros_like(x)
    disp[on_surface] = proj - x[on_surface]
    # end faces stay in their station's plane where the surface is a flat cap with the
    # half-voxel chamfer of a voxel surface at its rim; rounded caps are followed
    tan_st = np.r_[np.repeat(tang, T, axis=0), np.zeros((n_cap, 3))]
    axial = np.einsum("ij,ij->i", disp, tan_st)
    flat_cap = is_end & (np.abs(axial) <= 0.5 * vox)
    disp[flat_cap] -= axial[flat_cap, None] * tan_st[flat_cap]
    ring = np.r_[tpl["ring"][node_tpl], np.full(n_cap, -1)]
    rho = np.r_[tpl["rho"][node_tpl], np.zeros(n_cap)]
    interior = ~on_surface
    interior[S * T:] = False
    for k in range(S):
        base = k * T
        d_out = disp[base + tpl["outer"]]  # (4n, 3) by ring index
        sel = np.nonzero(interior[:S * T] & (node_station == k) & (ring[:S * T] >= 0))[0]
        if tube:
            d_in = disp[base + tpl["inner"]]
            disp[sel] = rho[sel, None] * d_out[ring[sel]] + (1 - rho[sel, None]) * d_in[ring[sel]]
        else:
            disp[sel] = rho[sel, None] * d_out[ring[sel]]
    if n_cap:
        cap_ids = S * T + np.arange(n_cap)
        inner_cap = ~cap_surface
        disp[cap_ids[inner_cap]] = cap_w[inner_cap, None] * disp[cap_outer[inner_cap]]
    x = x + disp
    x = _relax(x, hexes, on_surface, is_side & ~is_end, surf, iterations=relax_iterations)
    sj = hexquality.scaled_jacobian(x[hexes])
    if sj.min() < floor:
        worst = int(np.argmin(sj))
        raise spine.SpineError(
            f"the swept template reaches a scaled Jacobian of {sj.min():.3f} (floor {floor}) near "
            f"{np.round(x[hexes[worst]].mean(0) + org, 2).tolist()} mm")
    sets = {"end0": end_sets[0], "end1": end_sets[1], "surface": np.nonzero(on_surface)[0]}
    return _finish(org + x, hexes, np.full(len(hexes), label, np.int64), sets)


_MIN_AREA_FRACTION = 0.5  # sections below this fraction of the median area are end caps, not sweep stations
_CAP_HEIGHT = 0.8  # a cap's base is the outermost valid station at least this many radii below the tip
_FLAT_END_FRACTION = 0.85  # an end section holding this fraction of the area a radius further in is flat


def _ray_distance(origin: np.ndarray, dirs: np.ndarray, surf: hexfit.TriangleSurface) -> np.ndarray:
    """Distance along each unit direction ``(D, 3)`` from ``origin`` to the first surface crossing (Moller-Trumbore)."""
    from .kernels import spine

    tri = surf._tri
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    s = origin - a  # (F, 3)
    qv = np.cross(s, e1)  # (F, 3)
    out = np.full(len(dirs), np.inf)
    for i0 in range(0, len(dirs), 256):
        d = dirs[i0:i0 + 256]
        pv = np.cross(d[:, None, :], e2[None])  # (D, F, 3)
        det = np.einsum("dfk,fk->df", pv, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = np.einsum("dfk,fk->df", pv, s) * inv
            v = np.einsum("dk,fk->df", d, qv) * inv
            t = np.einsum("fk,fk->f", qv, e2)[None] * inv
        hit = (np.abs(det) > 1e-14) & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (t > 1e-9)
        out[i0:i0 + 256] = np.where(hit, t, np.inf).min(axis=1)
    if not np.all(np.isfinite(out)):
        raise spine.SpineError("a rounded end is not star-shaped about its cap's centre")
    return out


def _square_warp(xy: np.ndarray) -> np.ndarray:
    """Points of the core square moved so that its boundary nodes sit at the template's ring angles."""
    x, y = xy[:, 0], xy[:, 1]
    alpha = np.arctan2(y, x)
    centre = np.round(alpha / (np.pi / 2)) * (np.pi / 2)
    f = centre + (np.pi / 4) * np.tan(alpha - centre)
    rho = np.maximum(np.abs(x), np.abs(y))
    cf, sf = np.cos(f), np.sin(f)
    return rho[:, None] * np.stack([cf, sf], axis=1) / np.maximum(np.abs(cf), np.abs(sf))[:, None]


def _butterfly_cap(tpl, base_ids, offset, centre, n1, n2, tout, surf, *, layers: int):
    """A rounded end closed by the O-grid's core and layers wrapped over it (a half-sphere butterfly).

    In reference coordinates the end is the unit half-ball over the station's unit disk: the
    core square is extruded ``layers`` layers into a half-cube of height ``core``; the ring
    layers of the section run up its sides and, as a lid of ``m`` layers, over its top. Each
    reference point ``q`` is mapped to ``centre + R(q/|q|) q`` (``R``: the distance from the
    cap's centre to the surface along that direction, in the station's frame with ``tout``
    outward), and layer nodes blend the half-cube's point with its spherical image.

    Returns
    -------
    points (N, 3), hexes (H, 8) (global ids, ``offset`` for the first new node), outer (N,) the
    surface node on each new node's line, w (N,) its blend, on_surface (N,) bool, top (P,) the
    ids of the end patch (the lid's outer layer).
    """
    from .kernels import ogrid

    uv, rho_t, ring_t = tpl["uv"], tpl["rho"], tpl["ring"]
    T, m, n4 = len(uv), int(tpl["m"]), int(tpl["n_around"])
    n = n4 // 4
    nc = (n + 1) ** 2
    core = float(np.abs(uv[:nc]).max())
    sq = ogrid._square_ids(tpl)
    frame = np.stack([n1, n2, tout])  # rows

    def phys(q):
        dq = q @ frame
        nrm = np.linalg.norm(dq, axis=1, keepdims=True)
        return centre + _ray_distance(centre, dq / nrm, surf)[:, None] * dq

    def sphere(q):
        w2 = _square_warp(q[:, :2])
        p = np.c_[w2, q[:, 2]]
        return p / np.linalg.norm(p, axis=1, keepdims=True)

    J = int(layers)
    pts = []
    outer, wts, on_surf = [], [], []
    ids = [np.asarray(base_ids)]
    hexes = []
    q_core = np.c_[uv[:nc], np.zeros(nc)]
    for j in range(1, J + 1):
        z = core * j / J
        q = np.empty((T, 3))
        q[:nc] = np.c_[uv[:nc], np.full(nc, z)]
        rn = np.arange(nc, T)
        q[rn] = np.c_[uv[sq[ring_t[rn]]], np.full(len(rn), z)]
        w = rho_t.copy()
        w[:nc] = 0.0
        pq = phys(q)
        ps = phys(sphere(q))
        pts.append((1 - w)[:, None] * pq + w[:, None] * ps)
        st_ids = offset + (j - 1) * T + np.arange(T)
        ids.append(st_ids)
        o = st_ids.copy()
        o[rn] = st_ids[tpl["outer"][ring_t[rn]]]
        outer.append(o)
        wts.append(w)
        on_surf.append(np.isin(np.arange(T), tpl["outer"]))
        hexes.append(np.concatenate([ids[-2][tpl["quads"]], st_ids[tpl["quads"]]], axis=1))
    top_ids = ids[-1]
    ring_core = ring_t[:nc]
    interior_g = np.nonzero(ring_core < 0)[0]
    nxt = offset + J * T
    lid = [top_ids[:nc]]
    q_top = q_core.copy()
    q_top[:, 2] = core
    pq, ps = phys(q_top[interior_g]), phys(sphere(q_top[interior_g]))
    lid_outer = nxt + (m - 1) * len(interior_g) + np.arange(len(interior_g))
    cq = tpl["quads"][: n * n]
    for layer in range(1, m + 1):
        w = layer / m
        lay = np.empty(nc, np.int64)
        bnd = np.nonzero(ring_core >= 0)[0]
        lay[bnd] = top_ids[nc + (layer - 1) * n4 + ring_core[bnd]]
        new = nxt + np.arange(len(interior_g))
        nxt += len(interior_g)
        lay[interior_g] = new
        pts.append((1 - w) * pq + w * ps)
        outer.append(lid_outer)
        wts.append(np.full(len(interior_g), w))
        on_surf.append(np.full(len(interior_g), layer == m))
        hexes.append(np.concatenate([lid[-1][cq], lay[cq]], axis=1))
        lid.append(lay)
    return (np.concatenate(pts), np.concatenate(hexes), np.concatenate(outer), np.concatenate(wts),
            np.concatenate(on_surf), lid[-1])


_HEX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def _relax(x, hexes, on_surface, side, surf, *, iterations: int):
    """Laplacian relaxation of interior nodes, and of side nodes along the surface; kept only while it helps."""
    from scipy.sparse import coo_matrix

    from .kernels import hexquality

    n = len(x)
    e = np.concatenate([hexes[:, [a, b]] for a, b in _HEX_EDGES])
    adj = coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    adj.data[:] = 1.0
    # side nodes average over their side neighbours only
    s_e = e[side[e[:, 0]] & side[e[:, 1]]]
    adj_s = coo_matrix((np.ones(2 * len(s_e)), (np.r_[s_e[:, 0], s_e[:, 1]], np.r_[s_e[:, 1], s_e[:, 0]])),
                       shape=(n, n)).tocsr()
    adj_s.data[:] = 1.0
    deg = np.maximum(np.asarray(adj.sum(1)).ravel(), 1)
    deg_s = np.maximum(np.asarray(adj_s.sum(1)).ravel(), 1)
    interior = ~on_surface
    best = x.copy()
    best_sj = hexquality.scaled_jacobian(x[hexes]).min()
    for _ in range(int(iterations)):
        y = x.copy()
        y[interior] += 0.5 * ((adj @ x)[interior] / deg[interior, None] - x[interior])
        ys = x[side] + 0.5 * ((adj_s @ x)[side] / deg_s[side, None] - x[side])
        y[side], _ = surf.closest_points(ys)
        sj = hexquality.scaled_jacobian(y[hexes]).min()
        if sj < best_sj - 1e-9:
            break
        x = y
        best, best_sj = y, sj
    return best


# ----------------------------------------------------------------- the stage


class Smoothing(Params):
    method: Literal["taubin", "laplace", "none"] = "taubin"
    iterations: int = Field(20, ge=0, le=1000, description="smoothing passes")


class HexmeshParams(Params):
    method: Literal["template", "voxel"] = Field("voxel", description="swept template or smoothed voxels")
    include: list[int] | None = Field(None, description="labels to mesh; default all but 0 and 1")
    element_size: float | None = Field(None, gt=0, description="template: mm along the spine and around")
    section: Literal["ogrid"] = Field("ogrid", description="template: the cross-section (annulus for tubes)")
    coarsen: int = Field(1, ge=1, le=16, description="voxel: voxels per element edge")
    smoothing: Smoothing = Smoothing()
    pin: list[str] = Field(default_factory=list, description="voxel: node sets that stay put")
    flat_width: int = Field(8, ge=0, description="voxel: flat faces this many elements wide stay flat")
    min_scaled_jacobian: float = Field(0.3, gt=-1, lt=1, description="the quality floor")


def _merge(meshes: list):
    """Concatenate meshes (no shared nodes), their sets and cell data."""
    import meshio

    if len(meshes) == 1:
        return meshes[0]
    pts, hx, cd, ps, off_p = [], [], {k: [] for k in ("label", "scaled_jacobian", "edge_ratio", "skew")}, {}, 0
    cs: dict[str, list] = {}
    off_c = 0
    for m in meshes:
        h = m.cells_dict["hexahedron"]
        pts.append(m.points)
        hx.append(h + off_p)
        for k in cd:
            cd[k].append(m.cell_data[k][0])
        for k, v in m.point_sets.items():
            ps.setdefault(k, []).append(np.asarray(v) + off_p)
        for k, v in m.cell_sets.items():
            cs.setdefault(k, []).append(np.asarray(v[0]) + off_c)
        off_p += len(m.points)
        off_c += len(h)
    return meshio.Mesh(np.concatenate(pts), [("hexahedron", np.concatenate(hx))],
                       cell_data={k: [np.concatenate(v)] for k, v in cd.items()},
                       point_sets={k: np.concatenate(v) for k, v in ps.items()},
                       cell_sets={k: [np.concatenate(v)] for k, v in cs.items()})


def run(ctx: StageContext):
    p: HexmeshParams = ctx.params
    art = ctx.input("labels")
    labels_da = art.array("labels") if "labels" in set(art.group().array_keys()) else art.array()
    (labels,) = ctx.compute([labels_da], label="labels")
    attrs = dict(art.group().attrs)
    spacing = [float(s) for s in attrs.get("spacing_mm", (1.0, 1.0, 1.0))]
    origin = [float(o) for o in attrs.get("origin_mm", (0.0, 0.0, 0.0))]
    include = p.include if p.include is not None else _default_include(labels)
    where = f"stage {ctx.stage!r}"
    if p.method == "voxel":
        mesh = voxel_mesh(labels, spacing=spacing, origin=origin, include=include, coarsen=p.coarsen,
                          smoothing=p.smoothing.method, iterations=p.smoothing.iterations, pin=p.pin,
                          flat_width=p.flat_width, min_scaled_jacobian=p.min_scaled_jacobian)
    else:
        if "surface" not in ctx.inputs:
            raise HexmeshError(f"{where}: method = \"template\" needs a surface input "
                               "(inputs = {{ labels = ..., surface = ... }}); or use method = \"voxel\"")
        surfaces = ctx.input("surface").open()
        if not isinstance(surfaces, Mapping):
            surfaces = {f"label-{include[0]}": surfaces} if len(include) == 1 else {}
        meshes = []
        for lab in include:
            name = f"label-{lab}"
            if name not in surfaces:
                raise HexmeshError(f"{where}: the surface input has no mesh {name!r}; it has "
                                   f"{', '.join(sorted(surfaces))}")
            try:
                meshes.append(template_mesh(labels, surfaces[name], spacing=spacing, origin=origin, label=lab,
                                            element_size=p.element_size,
                                            min_scaled_jacobian=p.min_scaled_jacobian))
            except HexmeshError as e:
                raise HexmeshError(f"{where}: {e}") from e
        mesh = _merge(meshes)
    report = mesh_report(mesh, floor=p.min_scaled_jacobian)
    report.update({"method": p.method, "include": include, "spacing_mm": spacing, "origin_mm": origin,
                   "convention": "points in mm, (x, y, z) = origin + spacing * (ix, iy, iz); VTK hexahedra"})
    ctx.write_meshes({"hex": mesh}, report, ext=".vtu")
    return {"elements": report["elements"], "nodes": report["nodes"],
            "min_scaled_jacobian": report["scaled_jacobian"]["min"]}


# ----------------------------------------------------------------- exports


def _open_hex(entry_dir):
    from ctflow import artifacts

    meshes = artifacts.open_meshes(entry_dir)
    return meshes["hex"] if "hex" in meshes else next(iter(meshes.values()))


def export_inp(entry_dir, out) -> list[Path]:
    """The hex mesh as an Abaqus/CalculiX deck (C3D8, ``.12e``, ``*NSET``/``*ELSET``)."""
    from .kernels import abaqus

    mesh = _open_hex(entry_dir)
    cell_sets = {k: v[0] for k, v in mesh.cell_sets.items() if len(v)}
    return [abaqus.write_inp(out, mesh.points, mesh.cells_dict["hexahedron"], point_sets=mesh.point_sets,
                             cell_sets=cell_sets)]


def export_xdmf(entry_dir, out) -> list[Path]:
    """The hex mesh as XDMF with its cell data (sets are in the .inp and the store)."""
    import meshio

    mesh = _open_hex(entry_dir)
    plain = meshio.Mesh(mesh.points, mesh.cells, cell_data={k: list(v) for k, v in mesh.cell_data.items()})
    meshio.write(out, plain)
    return [Path(out)]


task = Task(
    name="hexmesh",
    version="1",
    params=HexmeshParams,
    inputs={"labels": "zarr/labels", "surface": "mesh/surface"},
    optional_inputs=("surface",),
    output="mesh/hex",
    run=run,
    libraries=("numpy", "scipy", "scikit-image", "numba", "meshio"),
    exporters={".inp": export_inp, ".xdmf": export_xdmf},
    uses_chunks=False,
    description="all-hex meshes: a swept O-grid template along a spine, or smoothed voxels",
)
