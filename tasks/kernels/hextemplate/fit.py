"""Step 5, the fit: boundary nodes onto the surface, interior nodes carried with them, then relaxed.

Side nodes move to the closest points of the surface's triangles. End nodes of
a flat end stay in their station's plane (where the surface is a flat cap
with the half-voxel chamfer of a voxel surface at its rim); rounded ends are
followed. Each interior node of a section moves by the blend (transfinite,
along its radial line) of the displacements of the side nodes of its line,
and each interior cap node by its blend of its line's surface node. A
Laplacian relaxation follows, kept only while it does not lower the worst
scaled Jacobian.
"""

from __future__ import annotations

import numpy as np

from .. import hexfit, hexquality
from .sweep import SweptBlock

__all__ = ["fit_to_surface", "keep_section_areas", "relax"]

HEX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def fit_to_surface(block: SweptBlock, surf: hexfit.TriangleSurface, *, voxel: float) -> np.ndarray:
    """The block's points ``(N, 3)`` mm moved onto the surface, interior nodes carried along."""
    tpl, x = block.template, block.points
    n_tpl, n_swept = len(tpl["uv"]), block.n_swept
    n_cap = len(x) - n_swept
    on_surface = block.side | block.end
    proj, _ = surf.closest_points(x[on_surface])
    disp = np.zeros_like(x)
    disp[on_surface] = proj - x[on_surface]
    axial = np.einsum("ij,ij->i", disp, block.tangents)
    flat_end = block.end & (np.abs(axial) <= 0.5 * voxel)
    disp[flat_end] -= axial[flat_end, None] * block.tangents[flat_end]
    # the rim of a flat end continues the side wall: it moves in its plane as the side does one
    # station in, not into the chamfer with which a voxel surface rounds the edge
    rim = np.r_[tpl["outer"], tpl["inner"]].astype(np.int64)
    for k, k_in in ((0, 1), (block.n_stations - 1, block.n_stations - 2)):
        ids, ids_in = k * n_tpl + rim, k_in * n_tpl + rim
        if block.end[ids].all() and not block.end[ids_in].any():
            d_in = disp[ids_in]
            disp[ids] = d_in - np.einsum("ij,ij->i", d_in, block.tangents[ids])[:, None] * block.tangents[ids]
    node_tpl = np.tile(np.arange(n_tpl), block.n_stations)
    station_of = np.repeat(np.arange(block.n_stations), n_tpl)
    ring = np.r_[tpl["ring"][node_tpl], np.full(n_cap, -1)]
    rho = np.r_[tpl["rho"][node_tpl], np.zeros(n_cap)]
    interior = ~on_surface
    interior[n_swept:] = False
    for k in range(block.n_stations):
        d_outer = disp[k * n_tpl + tpl["outer"]]  # (n_around, 3) by ring index
        sel = np.nonzero(interior[:n_swept] & (station_of == k) & (ring[:n_swept] >= 0))[0]
        if block.tube:
            d_inner = disp[k * n_tpl + tpl["inner"]]
            disp[sel] = rho[sel, None] * d_outer[ring[sel]] + (1 - rho[sel, None]) * d_inner[ring[sel]]
        else:
            disp[sel] = rho[sel, None] * d_outer[ring[sel]]
    if n_cap:
        cap_ids = n_swept + np.arange(n_cap)
        inside = ~block.cap_on_surface
        disp[cap_ids[inside]] = block.cap_blend[inside, None] * disp[block.cap_outer[inside]]
    return x + disp


def relax(x: np.ndarray, hexes: np.ndarray, on_surface: np.ndarray, side: np.ndarray,
          surf: hexfit.TriangleSurface, *, iterations: int) -> np.ndarray:
    """Laplacian relaxation of interior nodes, and of side nodes along the surface; kept only while it helps."""
    from scipy.sparse import coo_matrix

    n = len(x)
    e = np.concatenate([hexes[:, [a, b]] for a, b in HEX_EDGES])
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


def keep_section_areas(x: np.ndarray, block: SweptBlock) -> np.ndarray:
    """The side rings moved out so that their chords enclose the section's area, not less.

    A ring of ``n`` nodes on a circle of radius ``r`` bounds a polygon of area
    ``(n / 2) r^2 sin(2 pi / n)``, short of ``pi r^2`` by ``1 - sin(t) / t`` with
    ``t = 2 pi / n`` (0.64 % for 32 nodes, 0.24 % for 52): the trilinear faces
    between side nodes are chords. Scaling each station's rings about their
    centre by ``sqrt(t / sin t)`` (for 52 nodes, 0.12 %: 0.012 voxel at R = 10)
    puts the chords across the surface instead, so that each section keeps its
    area. For a tube the hole's ring moves out by the same factor, so that the
    hole keeps its area too.
    """
    tpl = block.template
    n_tpl, t = len(tpl["uv"]), 2 * np.pi / int(tpl["n_around"])
    factor = np.sqrt(t / np.sin(t))
    out = x.copy()
    for k in range(block.n_stations):
        outer = k * n_tpl + tpl["outer"]
        centre = x[outer].mean(axis=0)
        for ring in (tpl["outer"], tpl["inner"]):
            ids = k * n_tpl + np.asarray(ring, np.int64)
            out[ids] = centre + (x[ids] - centre) * factor
    return out

