"""Step 5, the fit: boundary nodes onto the surface, interior nodes carried with them, then relaxed.

Side nodes move to the closest points of the surface's triangles. End nodes of
a flat end stay in their station's plane (where the surface is a flat cap
with the half-voxel chamfer of a voxel surface at its rim); rounded ends are
followed. Each interior node of a section moves by the blend (transfinite,
along its radial line) of the displacements of the side nodes of its line,
and each interior cap node by its blend of its line's surface node. A
Laplacian relaxation follows (side nodes slide in their station's plane),
kept only while it does not lower the worst scaled Jacobian. Last, the
volume: the rings of every station are scaled in its plane so that they
enclose the voxels' own area there (:func:`keep_section_areas`), and each
cap so that it holds the voxels' volume beyond its base
(:func:`keep_cap_volumes`). The surface places the nodes; the voxels set
the volume.
"""

from __future__ import annotations

import numpy as np

from .. import hexfit, hexquality, spine
from .sweep import SweptBlock

__all__ = ["enclosed_volume", "fit_to_surface", "keep_cap_volumes", "keep_section_areas", "relax", "voxel_volume_beyond"]

MAX_RING_SCALE = 0.15  # the most a ring may be scaled (a fraction of its radius) to hold its section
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
          surf: hexfit.TriangleSurface, *, iterations: int, tangents: np.ndarray | None = None) -> np.ndarray:
    """Laplacian relaxation of interior nodes, and of side nodes along the surface; kept only while it helps.

    ``tangents (N, 3)``: each side node's station tangent (zero rows for the caps' nodes); given, a
    side node slides in its station's plane only, so that the swept sections stay where they were
    cut (a base ring that slid into its cap would hand the cap's volume to the swept part).
    """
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
    x0 = x
    best = x.copy()
    best_sj = hexquality.scaled_jacobian(x[hexes]).min()
    for _ in range(int(iterations)):
        y = x.copy()
        y[interior] += 0.5 * ((adj @ x)[interior] / deg[interior, None] - x[interior])
        ys = x[side] + 0.5 * ((adj_s @ x)[side] / deg_s[side, None] - x[side])
        y[side], _ = surf.closest_points(ys)
        if tangents is not None:
            t = tangents[side]
            y[side] -= np.einsum("ij,ij->i", y[side] - x0[side], t)[:, None] * t
        sj = hexquality.scaled_jacobian(y[hexes]).min()
        if sj < best_sj - 1e-9:
            break
        x = y
        best, best_sj = y, sj
    return best


def keep_section_areas(x: np.ndarray, block: SweptBlock) -> np.ndarray:
    """Each station's rings moved in their plane so that they enclose the voxels' own section area.

    The section of the swept mesh at a station is the polygon of its side
    ring's nodes (the trilinear faces between them are chords). Fitted to a
    voxel surface, that polygon misses the voxels' area for two reasons: the
    chords cut inside the contour (``1 - sin(t) / t`` of a circle's area with
    ``t = 2 pi / n``: 0.64 % for 32 nodes, 2.6 % for 16), and the nodes sit
    where the staircase of the voxel contour puts them, on a step's outer
    corner or in its notch, which at a few nodes per step does not average out
    (-4 % to +0.7 % of the area on voxel cylinders of R 8-16 at 16-32 nodes).
    Each ring is therefore scaled in its station's plane about its mean, by
    the factor that makes its polygon's area the section's area measured on
    the voxels (``block.areas``: the section and its hole for the outer ring,
    the hole alone for a tube's inner ring). The ring layers inside move with
    the rings (the same transfinite blend as the fit), so the elements keep
    their shape.

    Raises
    ------
    spine.SpineError
        when a ring would have to move by more than ``MAX_RING_SCALE`` of its radius: the
        polygon does not describe the section (one line naming the section).
    """
    tpl = block.template
    n_tpl = len(tpl["uv"])
    ring, rho = np.asarray(tpl["ring"]), np.asarray(tpl["rho"], float)
    moves = ring >= 0
    out = x.copy()
    rings = [(0, tpl["outer"])] + ([(1, tpl["inner"])] if block.tube else [])
    for k in range(block.n_stations):
        tangent = block.tangents[k * n_tpl]
        step = np.zeros((2, len(tpl["theta"]), 3))
        for which, ids in rings:
            ids = k * n_tpl + np.asarray(ids, np.int64)
            d = x[ids] - x[ids].mean(axis=0)
            d -= (d @ tangent)[:, None] * tangent
            area = 0.5 * abs(float(np.sum(np.cross(d, np.roll(d, -1, axis=0)) @ tangent)))
            target = float(block.areas[k, which])
            if area <= 0 or target <= 0:
                continue
            factor = np.sqrt(target / area)
            if abs(factor - 1) > MAX_RING_SCALE:
                raise spine.SpineError(
                    f"station {k} of {block.n_stations}: its {'hole' if which else 'side'} ring holds "
                    f"{area / target:.0%} of the voxels' section area (the section is not what was swept)")
            step[which] = (factor - 1) * d
        sel = np.nonzero(moves)[0]
        blend = rho[sel, None] * step[0][ring[sel]] + (1 - rho[sel, None]) * step[1][ring[sel]]
        out[k * n_tpl + sel] += blend
    return out


def voxel_volume_beyond(mask: np.ndarray, spacing_xyz: np.ndarray, centre: np.ndarray, outward: np.ndarray) -> float:
    """The voxels' volume (mm^3) beyond the plane through ``centre`` (mm) normal to the unit ``outward``.

    Each voxel counts with the fraction of its extent along ``outward`` that
    lies beyond the plane: exact for a plane normal to an array axis, and
    within a fraction of a voxel layer's volume for any other.
    """
    d = (spine.voxel_points(mask, spacing_xyz) - centre) @ outward
    half = 0.5 * float(np.abs(outward) @ spacing_xyz)
    return float(np.clip((d + half) / (2 * half), 0.0, 1.0).sum()) * float(np.prod(spacing_xyz))


def enclosed_volume(quads: np.ndarray, x: np.ndarray, apex: np.ndarray) -> float:
    """The volume (mm^3) of the cone from ``apex`` over the bilinear quads ``(Q, 4)`` of points ``x``.

    ``(1/3) sum of the integral of (x - apex) . n dA`` over each patch, exact
    with 2 x 2 Gauss points (the integrand is quadratic in each parameter).
    Closed by the triangles from ``apex`` to its rim (they add nothing), the
    quads of a cap bound the region between the cap and its base, whatever
    the nodes inside do; positive for quads oriented away from ``apex``.
    """
    p = x[quads] - apex  # (Q, 4, 3)
    total = 0.0
    for u in (0.5 - 0.5 / np.sqrt(3), 0.5 + 0.5 / np.sqrt(3)):
        for v in (0.5 - 0.5 / np.sqrt(3), 0.5 + 0.5 / np.sqrt(3)):
            point = ((1 - u) * (1 - v) * p[:, 0] + u * (1 - v) * p[:, 1] + u * v * p[:, 2] + (1 - u) * v * p[:, 3])
            d_u = (1 - v) * (p[:, 1] - p[:, 0]) + v * (p[:, 2] - p[:, 3])
            d_v = (1 - u) * (p[:, 3] - p[:, 0]) + u * (p[:, 2] - p[:, 1])
            total += 0.25 * float(np.einsum("ij,ij->", point, np.cross(d_u, d_v)))
    return total / 3.0


def keep_cap_volumes(x: np.ndarray, block: SweptBlock, mask: np.ndarray, spacing_xyz: np.ndarray) -> np.ndarray:
    """Each rounded end's cap moved out (or in) so that it holds the voxels' volume beyond its base.

    The cap's surface nodes lie on the surface and its quads span it as
    chords, so a cap holds less than the dome it closes (1.7 % at 1-voxel
    elements on R = 10, 5 % at 3). Each surface node moves away from the
    cap's centre by ``(s - 1) w`` of its distance, ``w`` the sine of its
    elevation over the base plane (0 at the base ring, which the swept part
    owns; 1 at the tip), the nodes inside by their blend of their line's
    surface node, and ``s`` is solved (secant steps) so that the volume
    between the cap's outer quads and its base (:func:`enclosed_volume` from
    the cap's centre) is :func:`voxel_volume_beyond` the base plane.

    Raises
    ------
    spine.SpineError
        when the cap would have to move by more than ``MAX_RING_SCALE`` of its size.
    """
    if not block.cap_parts:
        return x
    out = x.copy()
    n_swept = block.n_swept
    for part in block.cap_parts.values():
        nodes, hexes = part["nodes"], block.hexes[part["hexes"]]
        centre, outward = part["centre"], part["outward"]
        target = voxel_volume_beyond(mask, spacing_xyz, centre, outward)
        faces = hexes[:, hexquality.FACES].reshape(-1, 4)
        _, inverse, count = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
        once = faces[count[inverse.ravel()] == 1]
        dome = once[(once >= n_swept).any(axis=1)]  # the cap's outer quads, not its base
        d = x[nodes] - centre
        w = np.clip((d @ outward) / np.maximum(np.linalg.norm(d, axis=1), 1e-12), 0.0, 1.0)
        direction = np.zeros_like(x)
        direction[nodes] = w[:, None] * d
        inside = nodes[~block.cap_on_surface[nodes - n_swept]]
        blend = block.cap_blend[inside - n_swept]
        direction[inside] = blend[:, None] * direction[block.cap_outer[inside - n_swept]]
        held = abs(enclosed_volume(dome, out, centre))
        factor = _cap_factor(dome, out, direction, centre, target)
        if abs(factor - 1) > MAX_RING_SCALE:
            raise spine.SpineError(f"a rounded end's cap holds {held / target:.0%} of the voxels' volume "
                                   "beyond its base (the cap does not follow the surface)")
        out = out + (factor - 1) * direction
    return out


def _cap_factor(dome: np.ndarray, x: np.ndarray, direction: np.ndarray, centre: np.ndarray, target: float) -> float:
    """The ``s`` for which the cap ``x + (s - 1) direction`` encloses ``target`` mm^3 (secant steps from 1)."""
    sign = np.sign(enclosed_volume(dome, x, centre)) or 1.0
    s0, v0, s1 = 1.0, sign * enclosed_volume(dome, x, centre), 1.01
    for _ in range(4):
        v1 = sign * enclosed_volume(dome, x + (s1 - 1) * direction, centre)
        if abs(v1 - target) <= 1e-9 * target or v1 == v0:
            break
        s0, v0, s1 = s1, v1, s1 + (target - v1) * (s1 - s0) / (v1 - v0)
    return float(s1)
