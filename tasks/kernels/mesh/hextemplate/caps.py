"""Step 4, the caps: where a rounded end begins, and the butterfly that closes it.

An end whose last section keeps the area of the sections a radius further in
(the object's own taper allowed for) is flat (cut by the scan, or the
object's own flat face) and needs no cap.
Otherwise the sweep stops at the outermost station from which the tip is at
least ``CAP_HEIGHT`` radii away, and a half-sphere butterfly (the O-grid's core
extruded, its ring layers wrapped up the sides and over the top) is mapped
onto the surface beyond it by rays from the cap's centre.
"""

from __future__ import annotations

import numpy as np

from .. import hexfit, ogrid, spine
from .sections import Section
from .stations import Stations

__all__ = ["choose_caps", "butterfly_cap", "ray_distance", "CAP_HEIGHT", "FLAT_END_FRACTION"]

CAP_HEIGHT = 0.8  # a cap's base is the outermost valid station at least this many radii below the tip
FLAT_END_FRACTION = 0.85  # an end section holding this fraction of the area a radius further in is flat
_MAX_TAPER = 2.5  # radii: a tip further than this beyond the cap's base cannot be closed
_RAY_BLOCK = 256  # rays intersected with all triangles at a time


def ray_distance(origin: np.ndarray, dirs: np.ndarray, surf: hexfit.TriangleSurface) -> np.ndarray:
    """Distance along each unit direction ``(D, 3)`` from ``origin`` to the first surface crossing (Moller-Trumbore)."""
    tri = surf._tri
    a, edge1, edge2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    s = origin - a  # (F, 3)
    qv = np.cross(s, edge1)  # (F, 3)
    out = np.full(len(dirs), np.inf)
    for i0 in range(0, len(dirs), _RAY_BLOCK):
        d = dirs[i0:i0 + _RAY_BLOCK]
        pv = np.cross(d[:, None, :], edge2[None])  # (D, F, 3)
        det = np.einsum("dfk,fk->df", pv, edge1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = np.einsum("dfk,fk->df", pv, s) * inv
            v = np.einsum("dk,fk->df", d, qv) * inv
            t = np.einsum("fk,fk->f", qv, edge2)[None] * inv
            hit = (np.abs(det) > 1e-14) & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (t > 1e-9)
        out[i0:i0 + _RAY_BLOCK] = np.where(hit, t, np.inf).min(axis=1)
    if not np.all(np.isfinite(out)):
        raise spine.SpineError("a rounded end is not star-shaped about its cap's centre")
    return out


def choose_caps(sections: list[Section | None], areas: np.ndarray, stations: Stations, first: int, last: int,
                surf: hexfit.TriangleSurface) -> dict[int, dict]:
    """The rounded ends and their caps: ``{end: {"k", "centre", "height", "dir"}}`` for ends 0 and 1.

    ``k`` is the cap's base station, ``centre`` (3,) mm its section's centre, ``height`` mm
    the distance from there to the tip, ``dir`` -1 (end 0) or +1 (end 1) along the tangent.
    A flat end has no entry.
    """
    median_radius = float(np.sqrt(float(np.median(areas)) / np.pi))
    caps = {}
    for end, k_end in ((0, first), (1, last)):
        if (end == 0 and k_end == 0) or (end == 1 and k_end == len(stations) - 1):
            # the end station is valid: a flat end keeps the area of the sections a radius further in
            if _is_flat_end(areas, stations.arc, k_end, first, last, median_radius):
                continue
        outward = -1.0 if end == 0 else 1.0
        order = range(k_end, last + 1) if end == 0 else range(k_end, first - 1, -1)
        chosen = None
        for k in order:
            sec = sections[k]
            centre = (stations.centres[k] + sec.centroid[0] * stations.normal_u[k]
                      + sec.centroid[1] * stations.normal_v[k])
            try:
                height = float(ray_distance(centre, (outward * stations.tangents[k])[None], surf)[0])
            except spine.SpineError:  # the station sits at the tip itself
                continue
            if height >= CAP_HEIGHT * sec.mean_radius():
                chosen = (k, centre, height)
                break
        if chosen is None or chosen[2] > _MAX_TAPER * median_radius:
            raise spine.SpineError(f"end {end} of the object tapers over more than "
                                   f"{_MAX_TAPER * median_radius:.2f} mm and cannot be closed with a cap")
        caps[end] = {"k": chosen[0], "centre": chosen[1], "height": chosen[2], "dir": outward}
    return caps


def _is_flat_end(areas: np.ndarray, arc: np.ndarray, k_end: int, first: int, last: int, radius: float) -> bool:
    """Whether the end station ``k_end`` (``first`` or ``last``) closes a flat end, not a rounded one.

    The end's section holds at least ``FLAT_END_FRACTION`` of the area of the
    nearest section a radius further in, the object's own taper allowed for:
    when the sections narrow towards this end, the ratio of that section's
    area to the one a radius further in again (at most 1) lowers the bar, so
    that a tapered shaft cut flat by the scan is not taken for a rounded end.
    """
    inward = np.arange(first, last + 1) if k_end == first else np.arange(last, first - 1, -1)
    d_in = np.abs(arc[inward] - arc[k_end])

    def station_at(distance):
        further = np.nonzero(d_in >= distance)[0]
        return int(inward[further[0]] if len(further) else inward[-1])

    k_in, k_in2 = station_at(radius), station_at(2 * radius)
    taper = min(1.0, float(areas[k_in] / areas[k_in2])) if areas[k_in2] > 0 else 1.0
    return bool(areas[k_end] >= FLAT_END_FRACTION * taper * areas[k_in])


def square_warp(xy: np.ndarray) -> np.ndarray:
    """Points of the core square moved so that its boundary nodes sit at the template's ring angles."""
    x, y = xy[:, 0], xy[:, 1]
    alpha = np.arctan2(y, x)
    centre = np.round(alpha / (np.pi / 2)) * (np.pi / 2)
    f = centre + (np.pi / 4) * np.tan(alpha - centre)
    rho = np.maximum(np.abs(x), np.abs(y))
    cf, sf = np.cos(f), np.sin(f)
    return rho[:, None] * np.stack([cf, sf], axis=1) / np.maximum(np.abs(cf), np.abs(sf))[:, None]


def butterfly_cap(tpl: dict, base_ids: np.ndarray, offset: int, centre: np.ndarray, normal_u: np.ndarray,
                  normal_v: np.ndarray, outward: np.ndarray, surf: hexfit.TriangleSurface, *, layers: int):
    """A rounded end closed by the O-grid's core and layers wrapped over it (a half-sphere butterfly).

    In reference coordinates the end is the unit half-ball over the station's unit disk: the
    core square is extruded ``layers`` layers into a half-cube of height ``core``; the ring
    layers of the section run up its sides and, as a lid of ``m`` layers, over its top. Each
    reference point ``q`` is mapped to ``centre + R(q/|q|) q`` (``R``: the distance from the
    cap's centre to the surface along that direction, in the station's frame with ``outward``
    along the tangent), and layer nodes blend the half-cube's point with its spherical image.

    Returns
    -------
    points (N, 3), hexes (H, 8) (global ids, ``offset`` for the first new node), outer (N,) the
    surface node on each new node's line, blend (N,) its weight, on_surface (N,) bool, top (P,)
    the ids of the end patch (the lid's outer layer).
    """
    uv, rho_t, ring_t = tpl["uv"], tpl["rho"], tpl["ring"]
    n_tpl, m, n_around = len(uv), int(tpl["m"]), int(tpl["n_around"])
    n = n_around // 4
    n_core = (n + 1) ** 2
    core = float(np.abs(uv[:n_core]).max())
    square = ogrid._square_ids(tpl)
    frame = np.stack([normal_u, normal_v, outward])  # rows

    def on_surface(q):
        dq = q @ frame
        nrm = np.linalg.norm(dq, axis=1, keepdims=True)
        return centre + ray_distance(centre, dq / nrm, surf)[:, None] * dq

    def on_sphere(q):
        w2 = square_warp(q[:, :2])
        p = np.c_[w2, q[:, 2]]
        return p / np.linalg.norm(p, axis=1, keepdims=True)

    pts, outer, blend, surface_flags = [], [], [], []
    ids = [np.asarray(base_ids)]
    hexes = []
    q_core = np.c_[uv[:n_core], np.zeros(n_core)]
    for j in range(1, int(layers) + 1):
        z = core * j / int(layers)
        q = np.empty((n_tpl, 3))
        q[:n_core] = np.c_[uv[:n_core], np.full(n_core, z)]
        ring_nodes = np.arange(n_core, n_tpl)
        q[ring_nodes] = np.c_[uv[square[ring_t[ring_nodes]]], np.full(len(ring_nodes), z)]
        w = rho_t.copy()
        w[:n_core] = 0.0
        pts.append((1 - w)[:, None] * on_surface(q) + w[:, None] * on_surface(on_sphere(q)))
        layer_ids = offset + (j - 1) * n_tpl + np.arange(n_tpl)
        ids.append(layer_ids)
        o = layer_ids.copy()
        o[ring_nodes] = layer_ids[tpl["outer"][ring_t[ring_nodes]]]
        outer.append(o)
        blend.append(w)
        surface_flags.append(np.isin(np.arange(n_tpl), tpl["outer"]))
        hexes.append(np.concatenate([ids[-2][tpl["quads"]], layer_ids[tpl["quads"]]], axis=1))
    top_ids = ids[-1]
    ring_core = ring_t[:n_core]
    core_inside = np.nonzero(ring_core < 0)[0]
    next_id = offset + int(layers) * n_tpl
    lid = [top_ids[:n_core]]
    q_top = q_core.copy()
    q_top[:, 2] = core
    flat_top, round_top = on_surface(q_top[core_inside]), on_surface(on_sphere(q_top[core_inside]))
    lid_outer = next_id + (m - 1) * len(core_inside) + np.arange(len(core_inside))
    core_quads = tpl["quads"][: n * n]
    for layer in range(1, m + 1):
        w = layer / m
        lay = np.empty(n_core, np.int64)
        rim = np.nonzero(ring_core >= 0)[0]
        lay[rim] = top_ids[n_core + (layer - 1) * n_around + ring_core[rim]]
        new = next_id + np.arange(len(core_inside))
        next_id += len(core_inside)
        lay[core_inside] = new
        pts.append((1 - w) * flat_top + w * round_top)
        outer.append(lid_outer)
        blend.append(np.full(len(core_inside), w))
        surface_flags.append(np.full(len(core_inside), layer == m))
        hexes.append(np.concatenate([lid[-1][core_quads], lay[core_quads]], axis=1))
        lid.append(lay)
    return (np.concatenate(pts), np.concatenate(hexes), np.concatenate(outer), np.concatenate(blend),
            np.concatenate(surface_flags), lid[-1])
