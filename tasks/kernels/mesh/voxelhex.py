"""Voxel hexahedra: one element per voxel (or coarsened block), and boundary smoothing.

Coordinates here are *voxel indices* in ``(ix, iy, iz)`` order (the last array
axis first, like the surface's ``(x, y, z)``); voxel centres are at integers,
so element corners are at half-integers. The stage scales them to mm.

Smoothing is hierarchical: the nodes of the outer surface (a label against air
or an excluded label) and those of material interfaces (two included labels)
are smoothed separately, each with the neighbours along its own boundary
quads (Taubin's lambda|mu scheme, which barely shrinks); nodes on both, and
pinned nodes, stay put. Large planar faces, in any orientation, are found
first (:func:`planar_regions`: a digitised plane is a staircase whose corners
lie in a thin slab) and their nodes are put on the fitted planes, edges on the
planes' intersections and corners on their common points, so that machined
faces stay flat and their edges sharp; those nodes then stay. Interior nodes
are relaxed by Laplacian steps with the boundary fixed. Finally, every element
whose scaled Jacobian (in mm: ``spacing``) is below the floor is repaired: its planar nodes are
lifted off their plane along the normal by gradient steps, as little as the
floor needs, and its other nodes have their displacements shrunk, back to the
voxel grid if need be, so the floor always holds (a voxel element has SJ 1).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numba
import numpy as np

from .hexquality import scaled_jacobian

TAUBIN_LAMBDA = 0.6307
TAUBIN_MU = -0.6732
#: a voxel face belongs to a plane's staircase when its normal has at least this component along the plane's
FACING = 0.05
#: the factor by which back-off shrinks a bad element's displacements, per round
BACKOFF = 0.8
#: voxels added to a plane's slab while its region grows (the last pass adds only the tolerance)
LOOSE = 0.5
#: a region whose fitted quadric bulges by more than this many voxels is curved, not planar
CURVED = 0.3
#: voxels: how far the surface three quads beyond a planar region must be from its plane (an edge)
EDGE = 1.2


def block_labels(labels: np.ndarray, *, include: Sequence[int], coarsen: int = 1) -> np.ndarray:
    """The label of each element: a voxel, or the majority of a ``coarsen``-cube block.

    Parameters
    ----------
    labels : (Z, Y, X) integer array
    include : the labels that become elements
    coarsen : voxels per element edge

    Returns
    -------
    (ceil(Z/c), ceil(Y/c), ceil(X/c)) int64, 0 where no element.
    """
    lab = np.asarray(labels)
    inc = np.asarray(sorted(set(int(i) for i in include)), dtype=np.int64)
    keep = np.where(np.isin(lab, inc), lab, 0).astype(np.int64)
    c = int(coarsen)
    if c < 1:
        raise ValueError(f"coarsen must be >= 1; got {coarsen}")
    if c == 1:
        return keep
    pad = [(0, (-s) % c) for s in keep.shape]
    keep = np.pad(keep, pad)
    nz, ny, nx = (s // c for s in keep.shape)
    blocks = keep.reshape(nz, c, ny, c, nx, c).transpose(0, 2, 4, 1, 3, 5).reshape(nz, ny, nx, c ** 3)
    # majority among {0 (no element), included labels}; ties go to the lower label
    cand = np.concatenate([[0], inc])
    counts = np.stack([(blocks == v).sum(axis=3) for v in cand], axis=3)
    return cand[np.argmax(counts, axis=3)]


def hex_grid(elem_labels: np.ndarray, *, coarsen: int = 1):
    """Elements and shared nodes for a grid of element labels.

    Returns
    -------
    points : (N, 3) float64, voxel-index coordinates (ix, iy, iz) of the corners
    hexes : (E, 8) int64, VTK order, positive orientation
    cell_label : (E,) int64
    cell_index : (E, 3) int64, the element's (k, j, i) in the element grid
    """
    lab = np.asarray(elem_labels)
    nz, ny, nx = lab.shape
    k, j, i = np.nonzero(lab)
    cell_label = lab[k, j, i].astype(np.int64)

    def nid(kk, jj, ii):
        return (kk * (ny + 1) + jj) * (nx + 1) + ii

    hexes = np.stack([nid(k, j, i), nid(k, j, i + 1), nid(k, j + 1, i + 1), nid(k, j + 1, i),
                      nid(k + 1, j, i), nid(k + 1, j, i + 1), nid(k + 1, j + 1, i + 1), nid(k + 1, j + 1, i)],
                     axis=1)
    used, hexes = np.unique(hexes, return_inverse=True)
    hexes = hexes.reshape(-1, 8)
    kk, rem = np.divmod(used, (ny + 1) * (nx + 1))
    jj, ii = np.divmod(rem, nx + 1)
    c = float(coarsen)
    points = np.stack([ii * c - 0.5, jj * c - 0.5, kk * c - 0.5], axis=1).astype(np.float64)
    return points, hexes, cell_label, np.stack([k, j, i], axis=1)


# quads of each element face, (axis, side) -> VTK corner positions, normal outward
_FACE_NODES = {(0, 0): (0, 3, 7, 4), (0, 1): (1, 2, 6, 5),   # x-, x+
               (1, 0): (0, 1, 5, 4), (1, 1): (3, 2, 6, 7),   # y-, y+
               (2, 0): (0, 1, 2, 3), (2, 1): (4, 5, 6, 7)}   # z-, z+


def boundary_quads(elem_labels: np.ndarray, hexes: np.ndarray, cell_index: np.ndarray):
    """Boundary faces of the element grid.

    Returns
    -------
    dict with ``quads (Q, 4)`` node ids, ``kind (Q,)`` 0 outer / 1 interface,
    ``axis (Q,)`` 0 x, 1 y, 2 z, ``side (Q,)`` 0 low / 1 high,
    ``elem (Q,)`` the element it belongs to (for interfaces, the lower label's).
    """
    lab = np.pad(np.asarray(elem_labels), 1)
    k, j, i = (cell_index + 1).T
    me = lab[k, j, i]
    out = {"quads": [], "kind": [], "axis": [], "side": [], "elem": []}
    for axis in range(3):
        for side in (0, 1):
            d = [0, 0, 0]
            d[2 - axis] = 1 if side else -1  # element grid is (k, j, i) = (z, y, x)
            nb = lab[k + d[0], j + d[1], i + d[2]]
            outer = nb == 0
            inter = (nb != 0) & (nb != me) & (me < nb)  # each interface face once
            for kind, sel in ((0, outer), (1, inter)):
                e = np.nonzero(sel)[0]
                out["quads"].append(hexes[e][:, list(_FACE_NODES[(axis, side)])])
                for name, val in (("kind", kind), ("axis", axis), ("side", side)):
                    out[name].append(np.full(len(e), val, np.int64))
                out["elem"].append(e)
    return {k2: np.concatenate(v) if k2 != "quads" else np.concatenate(v).reshape(-1, 4) for k2, v in out.items()}


def _adjacency(n: int, pairs: np.ndarray):
    from scipy.sparse import coo_matrix

    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    a = coo_matrix((np.ones(2 * len(pairs)), (np.r_[pairs[:, 0], pairs[:, 1]], np.r_[pairs[:, 1], pairs[:, 0]])),
                   shape=(n, n)).tocsr()
    a.data[:] = 1.0  # duplicate edges count once
    return a


def _quad_edges(quads: np.ndarray) -> np.ndarray:
    return np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]], quads[:, [3, 0]]])


def _laplace_step(x: np.ndarray, adj, deg: np.ndarray, movable: np.ndarray, factor: float) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (adj @ x) / np.maximum(deg, 1)[:, None]
    step = (mean - x) * factor
    step[~movable] = 0.0
    return x + step


def _quad_adjacency(quads: np.ndarray, n_points: int):
    """Quads that share an edge: a (Q, Q) CSR matrix."""
    e = np.sort(_quad_edges(quads), axis=1)
    key = e[:, 0] * np.int64(n_points) + e[:, 1]
    owner = np.tile(np.arange(len(quads)), 4)
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    # a chain through every group of quads on one edge
    return _adjacency(len(quads), np.stack([owner[order][:-1][same], owner[order][1:][same]], axis=1))


def planar_regions(points: np.ndarray, quads: np.ndarray, axis: np.ndarray, side: np.ndarray, *,
                   flat_width: int, angle: float = 8.0, tolerance: float = 0.2):
    """Large planar faces of a voxel boundary, whatever their orientation.

    A digitised plane is a staircase of voxel faces whose corners lie in a slab
    of thickness ``|n|_1`` (for a unit normal ``n``) about the plane. Quad
    normals are averaged over ``flat_width`` steps of the quad graph, and a
    seed region is grown through quads whose averaged normal is within
    ``angle`` degrees of the region's mean. Its plane is then refined: the
    region becomes the connected quads that face the plane's way and whose
    corners lie in its slab, widened by :data:`LOOSE` voxel while it grows,
    the plane is refitted to it, and a last pass uses the slab plus
    ``tolerance``. A region is kept when it is at least ``flat_width`` voxels
    across in both directions. Curved surfaces give regions that are too thin
    or too thick for their slab, and stay free.

    Parameters
    ----------
    points : (N, 3) node coordinates (voxel units)
    quads : (Q, 4) node ids; ``axis`` and ``side`` (Q,) their outward normals (0 x, 1 y, 2 z; 0 -, 1 +)

    Returns
    -------
    planes : list of ``(normal (3,), offset)`` with ``normal . x = offset`` on the plane
    owner : (Q,) the plane of each quad, -1 where none
    """
    nq = len(quads)
    owner = np.full(nq, -1, np.int64)
    planes: list[tuple[np.ndarray, float]] = []
    if nq == 0 or flat_width <= 0:
        return planes, owner
    x = np.asarray(points, float)
    raw = np.zeros((nq, 3))
    raw[np.arange(nq), axis] = np.where(side == 1, 1.0, -1.0)
    adj = _quad_adjacency(quads, len(x))
    xq = np.ascontiguousarray(x[quads])
    smooth = raw.copy()
    for _ in range(int(flat_width)):
        smooth = adj @ smooth + smooth
        smooth /= np.maximum(np.linalg.norm(smooth, axis=1, keepdims=True), 1e-12)
    cos_a = np.cos(np.radians(angle))
    untried = np.ones(nq, bool)
    for seed in range(nq):
        if not untried[seed]:
            continue
        ref = smooth[seed]
        for _ in range(3):  # the region's mean normal, re-estimated
            region = _grow_region(adj, seed, untried, raw, ref, smooth=smooth, cos_a=cos_a, force=True)
            ref = smooth[region].sum(axis=0)
            ref /= np.linalg.norm(ref)
        untried[region] = False
        # a part of a staircase (some of its steps' phases) is biased, but must be plane-like already
        plane = _fit_plane(x[np.unique(quads[region])], ref, flat_width=flat_width / 2, tolerance=LOOSE)
        if plane is None:
            continue
        region, plane = _refine(adj, x, quads, xq, raw, owner < 0, region, plane, tolerance)
        if region is None:
            continue
        plane = _fit_plane(x[np.unique(quads[region])], plane[0], flat_width=flat_width, tolerance=tolerance,
                           curved=CURVED)
        if plane is None or not _ends_at_edges(adj, xq, region, plane):
            continue
        owner[region] = len(planes)
        untried[region] = False
        planes.append(plane)
    return planes, owner


def _ends_at_edges(adj, xq, region, plane, hops: int = 3) -> bool:
    """Whether the surface turns away from the plane beyond the region (by 30 degrees or more, typically).

    A machined face ends at edges; the flat run at the top of a digitised
    cylinder ends where the curve goes on. Measured on the quads ``hops``
    steps outside the region: the median distance of their centres from the
    plane must reach :data:`EDGE` voxels.
    """
    inside = np.zeros(len(xq), bool)
    inside[region] = True
    ring = inside
    for _ in range(hops):
        prev = ring
        ring = ring | (np.asarray(adj @ ring.astype(float)).ravel() > 0)
    outer = ring & ~prev
    if not outer.any():
        return True
    n, d = plane
    return float(np.median(np.abs(xq[outer].mean(axis=1) @ n - d))) >= EDGE


def _refine(adj, x, quads, xq, raw, available, region, plane, tolerance, rounds: int = 10):
    """Grow ``region`` to the quads in its plane's slab (wide, then exact), refitting the plane each time.

    Returns ``(region, plane)``: the exact pass's region (``None`` when the slab
    loses it) and the plane of the wide passes, for the caller to fit and check.
    """
    for _ in range(rounds):
        new = _slab_component(adj, xq, raw, available, region, plane, LOOSE)
        if new is None:
            return None, plane
        plane = _fit_plane(x[np.unique(quads[new])], plane[0], flat_width=0, tolerance=np.inf)
        if np.array_equal(new, region):
            break
        region = new
    return _slab_component(adj, xq, raw, available, region, plane, tolerance), plane


def _grow_region(adj, sources, available, raw, n, *, smooth=None, cos_a=-2.0, xq=None, d=0.0, half=np.inf,
                 force=False) -> np.ndarray:
    """The quads reached from ``sources`` through quads that qualify, sorted (a breadth-first search: its
    cost is the region's, not the surface's).

    A quad qualifies when it is ``available``, faces ``n``'s way (``raw . n >
    FACING``), has an averaged normal (``smooth``) with ``smooth . n >= cos_a``,
    and has its corners ``xq`` within ``half`` of the plane ``n . x = d``.
    With ``force`` the sources count whatever they are.
    """
    smooth = np.zeros((0, 3)) if smooth is None else smooth
    xq = np.zeros((0, 4, 3)) if xq is None else xq
    return _grow_bfs(adj.indptr, adj.indices, np.atleast_1d(np.asarray(sources, np.int64)), force, available,
                     raw, np.asarray(n, float), FACING, smooth, float(cos_a), xq, float(d), float(half))


@numba.njit(cache=True, nogil=True)
def _grow_bfs(indptr, indices, sources, force, available, raw, n, facing, smooth, cos_a, xq, d,
              half):  # pragma: no cover - compiled
    nq = available.size
    state = np.zeros(nq, np.int8)  # 0 unknown, 1 in, 2 out

    def ok(r):
        if not available[r]:
            return False
        if raw[r, 0] * n[0] + raw[r, 1] * n[1] + raw[r, 2] * n[2] <= facing:
            return False
        if smooth.shape[0] and smooth[r, 0] * n[0] + smooth[r, 1] * n[1] + smooth[r, 2] * n[2] < cos_a:
            return False
        if xq.shape[0]:
            for k in range(4):
                if abs(xq[r, k, 0] * n[0] + xq[r, k, 1] * n[1] + xq[r, k, 2] * n[2] - d) > half:
                    return False
        return True

    out = np.empty(nq, np.int64)
    tail = 0
    for s in sources:
        if state[s] == 0:
            if force or ok(s):
                state[s] = 1
                out[tail] = s
                tail += 1
            else:
                state[s] = 2
    head = 0
    while head < tail:
        q = out[head]
        head += 1
        for k in range(indptr[q], indptr[q + 1]):
            r = indices[k]
            if state[r] == 0:
                if ok(r):
                    state[r] = 1
                    out[tail] = r
                    tail += 1
                else:
                    state[r] = 2
    return np.sort(out[:tail])


def _slab_component(adj, xq, raw, available, region, plane, tolerance):
    """The quads connected to ``region`` that face ``plane``'s way with corners in its slab (None if none)."""
    n, d = plane
    out = _grow_region(adj, region, available, raw, n, xq=xq, d=d, half=_slab(n, tolerance))
    return out if len(out) else None


def _slab(normal: np.ndarray, tolerance: float) -> float:
    return 0.5 * np.abs(normal).sum() + tolerance


def _fit_plane(pts: np.ndarray, ref: np.ndarray, *, flat_width: float, tolerance: float, curved: float = np.inf):
    if len(pts) < 3:
        return None
    c = pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(pts - c, full_matrices=False)
    n = vt[2] if vt[2] @ ref >= 0 else -vt[2]
    r = (pts - c) @ n
    # both in-plane extents (a filled rectangle of side a has variance a^2 / 12)
    if np.sqrt(12.0 * sv[1] ** 2 / len(pts)) < flat_width:
        return None
    if r.max() - r.min() > 2.0 * _slab(n, tolerance):  # the corners' band, wherever the centroid falls in it
        return None
    if np.isfinite(curved) and _bulge((pts - c) @ vt[0], (pts - c) @ vt[1], r) > curved:
        return None
    return n, float(n @ c)


def _bulge(u, v, r) -> float:
    """The range over the points of the quadratic part of a least-squares quadric ``r(u, v)``.

    A staircase's saw-tooth averages out; a cylinder of radius R over a width
    w bulges by about w^2 / (8 R).
    """
    a = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)
    coef, *_ = np.linalg.lstsq(a, r, rcond=None)
    quad = a[:, 3:] @ coef[3:]
    return float(quad.max() - quad.min())


def plane_constraints(points: np.ndarray, planes, owner: np.ndarray, quads: np.ndarray, *, rcond: float = 0.15):
    """Each planar node's position on its planes.

    A node of one plane goes to its closest point on it; a node of two to the
    closest point of their intersection line (an edge); a node of three or
    more to the point closest to all (a corner). Nearly parallel planes
    (singular values under ``rcond`` of the largest) count as one.

    Returns
    -------
    nodes : (M,) node ids
    target : (M, 3) their positions on their planes
    normal : (M, 3) the plane's unit normal for nodes of one plane, 0 for edges and corners
    """
    x = np.asarray(points, float)
    if not planes:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    normals = np.array([p[0] for p in planes])
    offsets = np.array([p[1] for p in planes])
    per_plane = [np.unique(quads[owner == k]) for k in range(len(planes))]
    node = np.concatenate(per_plane)
    plane = np.concatenate([np.full(len(v), k) for k, v in enumerate(per_plane)])
    order = np.lexsort((plane, node))
    node, plane = node[order], plane[order]
    uniq, start, count = np.unique(node, return_index=True, return_counts=True)
    target = x[uniq].copy()
    normal = np.zeros((len(uniq), 3))
    one = count == 1
    normal[one] = normals[plane[start[one]]]
    d1 = offsets[plane[start[one]]]
    target[one] += normal[one] * (d1 - np.einsum("ij,ij->i", normal[one], target[one]))[:, None]
    for i in np.nonzero(~one)[0]:
        ks = plane[start[i]:start[i] + count[i]]
        nk = normals[ks]
        target[i] += np.linalg.pinv(nk, rcond=rcond) @ (offsets[ks] - nk @ target[i])
    return uniq, target, normal


def smooth_voxel_mesh(
    points: np.ndarray,
    hexes: np.ndarray,
    quads: dict,
    *,
    iterations: int = 20,
    method: str = "taubin",
    pinned: Iterable[int] = (),
    flat_width: int = 8,
    relax_iterations: int | None = None,
    min_scaled_jacobian: float = 0.3,
    backoff_steps: int = 30,
    spacing: Sequence[float] = (1.0, 1.0, 1.0),
) -> tuple[np.ndarray, dict]:
    """Hierarchical boundary smoothing with interior relaxation and quality back-off.

    Parameters
    ----------
    points : (N, 3) float, voxel-index coordinates (any unit works)
    hexes : (E, 8) int, VTK order
    quads : the :func:`boundary_quads` dict
    iterations : smoothing passes (a Taubin pass is one lambda and one mu step)
    method : ``"taubin"``, ``"laplace"`` or ``"none"``
    pinned : node ids that must not move
    flat_width : planar faces at least this many voxels across in both directions are flattened
        (:func:`planar_regions`); 0 disables it
    min_scaled_jacobian : the floor that every element keeps, measured on ``points * spacing``
    spacing : (3,) mm per unit of ``points``' columns ``(x, y, z)``; the scaled Jacobian is not invariant
        under unequal scaling (on 1.5 x 3.2 x 3.2 mm voxels a 45 degree corner becomes 25 degrees)

    Returns
    -------
    points : (N, 3) smoothed
    info : dict with ``backed_off`` (nodes pulled back or lifted), ``backoff_rounds``, and
        ``planes_outer`` / ``planes_interface`` (planar faces found)
    """
    if method not in ("taubin", "laplace", "none"):
        raise ValueError(f"smoothing method {method!r}: pick one of taubin, laplace, none")
    x0 = np.asarray(points, float)
    x = x0.copy()
    n = len(x)
    info = {"backed_off": 0, "backoff_rounds": 0, "planes_outer": 0, "planes_interface": 0}
    if method == "none" or iterations <= 0 or len(quads["quads"]) == 0:
        return x, info
    q = quads["quads"]
    on_outer = np.zeros(n, bool)
    on_inter = np.zeros(n, bool)
    on_outer[q[quads["kind"] == 0].ravel()] = True
    on_inter[q[quads["kind"] == 1].ravel()] = True
    fixed = on_outer & on_inter
    fixed[np.asarray(list(pinned), np.int64)] = True
    # large planar faces (any orientation): their nodes go onto the fitted planes, edges onto the planes'
    # intersections, corners onto their common point, and stay there (moving them within the plane
    # would spread the stairs' short risers, and the floor would then need more lift off the plane)
    normal = np.zeros((n, 3))
    for kind in (0, 1):
        sel = quads["kind"] == kind
        planes, owner = planar_regions(x0, q[sel], quads["axis"][sel], quads["side"][sel], flat_width=flat_width)
        nodes, target, nrm = plane_constraints(x0, planes, owner, q[sel])
        nodes, target, nrm = nodes[~fixed[nodes]], target[~fixed[nodes]], nrm[~fixed[nodes]]
        x[nodes] = target
        normal[nodes] = nrm
        fixed[nodes] = True
        info[("planes_outer", "planes_interface")[kind]] = len(planes)
    levels = []
    for kind, on in ((0, on_outer), (1, on_inter)):
        sel = quads["kind"] == kind
        if not sel.any():
            continue
        adj = _adjacency(n, _quad_edges(q[sel]))
        deg = np.asarray(adj.sum(axis=1)).ravel()
        levels.append((adj, deg, on & ~fixed))
    steps = (TAUBIN_LAMBDA, TAUBIN_MU) if method == "taubin" else (0.5,)
    for _ in range(int(iterations)):
        for factor in steps:
            for adj, deg, movable in levels:
                x = _laplace_step(x, adj, deg, movable, factor)
    # interior relaxation, boundary fixed
    interior = ~(on_outer | on_inter)
    adj_h = _adjacency(n, np.concatenate([hexes[:, [a, b]] for a, b in
                                          ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
                                           (0, 4), (1, 5), (2, 6), (3, 7))]))
    deg_h = np.asarray(adj_h.sum(axis=1)).ravel()
    for _ in range(int(relax_iterations if relax_iterations is not None else iterations)):
        x = _laplace_step(x, adj_h, deg_h, interior, 0.5)
    # back-off. A node of one planar face first leaves its plane along the normal, as little as the
    # floor needs: a hexahedron with three corners on one straight line is flat, so a staircase
    # flattened completely has such elements at its steps. Those nodes are lifted by gradient steps
    # on the element's scaled Jacobian; every other node of a bad element has its displacement
    # shrunk, and after ``backoff_steps`` rounds in bad elements it goes back to the voxel grid.
    from scipy.sparse import csr_matrix

    liftable = np.linalg.norm(normal, axis=1) > 0
    disp = x - x0
    shrunk = np.zeros(n, np.int64)
    incidence = csr_matrix((np.ones(hexes.size, bool), (hexes.ravel(), np.repeat(np.arange(len(hexes)), 8))),
                           shape=(n, len(hexes)))
    mm = np.asarray(spacing, float).reshape(1, 3)
    sj = scaled_jacobian((x * mm)[hexes])
    for r in range(100 * backoff_steps):
        if r:  # only elements with a node that moved
            touched = np.unique(incidence[nodes].indices)
            sj[touched] = scaled_jacobian(((x0 + disp) * mm)[hexes[touched]])
        bad = sj < min_scaled_jacobian
        if not bad.any():
            break
        info["backoff_rounds"] = r + 1
        nodes = np.unique(hexes[bad])
        shrunk[nodes] += 1
        lift = liftable & (shrunk < backoff_steps // 2)
        disp += _lift(x0 + disp, hexes[bad], sj[bad], normal, lift, target=min_scaled_jacobian + 0.005, mm=mm)
        other = nodes[~lift[nodes]]
        disp[other] *= BACKOFF
        disp[shrunk >= backoff_steps] = 0.0
    info["backed_off"] = int((shrunk > 0).sum())
    return x0 + disp, info


def _lift(x, hexes, sj, normal, lift, *, target, mm, eps=1e-3, largest=0.02):
    """A gradient step on the scaled Jacobian of each bad element, moving its ``lift`` nodes along ``normal``.

    Each element asks its liftable nodes to move so that its SJ would reach
    ``target`` to first order (at most ``largest`` per node); a node in several
    bad elements takes the mean of their asks. The scaled Jacobian is measured on ``x * mm``.
    """
    corners = x[hexes] * mm
    grads = np.zeros(hexes.shape)
    for j in range(8):
        moved = corners.copy()
        moved[:, j] += eps * normal[hexes[:, j]] * mm
        grads[:, j] = (scaled_jacobian(moved) - sj) / eps
    movable = lift[hexes]
    grads *= movable
    # volume-neutral: the element's liftable nodes move by zero in the mean (the angle depends on their
    # differences only), so lifting does not shrink or swell the faces
    k = movable.sum(axis=1)
    several = k >= 2
    grads[several] -= (grads[several].sum(axis=1) / k[several])[:, None] * movable[several]
    norm2 = (grads ** 2).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ask = np.where(norm2[:, None] > 0, (target - sj)[:, None] / norm2[:, None] * grads, 0.0)
    ask = np.clip(ask, -largest, largest)
    total = np.zeros(len(x))
    count = np.zeros(len(x))
    np.add.at(total, hexes.ravel(), ask.ravel())
    np.add.at(count, hexes.ravel(), movable.ravel().astype(float))
    step = np.where(count > 0, total / np.maximum(count, 1), 0.0)
    return step[:, None] * normal
