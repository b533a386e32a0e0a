"""Voxel hexahedra: one element per voxel (or coarsened block), and boundary smoothing.

Coordinates here are *voxel indices* in ``(ix, iy, iz)`` order (the last array
axis first, like the surface's ``(x, y, z)``); voxel centres are at integers,
so element corners are at half-integers. The stage scales them to mm.

Smoothing is hierarchical: the nodes of the outer surface (a label against air
or an excluded label) and those of material interfaces (two included labels)
are smoothed separately, each with the neighbours along its own boundary
quads (Taubin's lambda|mu scheme, which barely shrinks); nodes on both, and
pinned nodes, stay put. Nodes of large flat voxel faces (a face region that
survives a 2-D opening of ``flat_width`` elements) move only within their plane,
so that machined faces stay flat. Interior nodes are then relaxed by Laplacian
steps with the boundary fixed. Finally every element whose scaled Jacobian is
below the floor has its nodes' displacements halved, repeatedly, back to the
voxel grid if need be, so the floor always holds (a voxel element has SJ 1).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from .hexquality import scaled_jacobian

TAUBIN_LAMBDA = 0.6307
TAUBIN_MU = -0.6732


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


def _laplace_step(x: np.ndarray, adj, deg: np.ndarray, movable: np.ndarray, factor: float,
                  constraint: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (adj @ x) / np.maximum(deg, 1)[:, None]
    step = (mean - x) * factor * constraint
    step[~movable] = 0.0
    return x + step


def _plane_structure(axis: int) -> np.ndarray:
    """4-connectivity within planes normal to ``axis`` (x 0, y 1, z 2) of a (z, y, x) grid."""
    st = np.zeros((3, 3, 3), bool)
    c = [1, 1, 1]
    st[1, 1, 1] = True
    for a in range(3):
        if a == 2 - axis:
            continue
        for d in (0, 2):
            c2 = list(c)
            c2[a] = d
            st[tuple(c2)] = True
    return st


def flat_face_constraint(quads: dict, n_points: int, *, flat_width: int) -> np.ndarray:
    """A per-node, per-axis multiplier (N, 3): 0 along the normal of large flat faces.

    A boundary quad is *flat* where it lies in a coplanar region of outer quads
    with the same normal that contains a ``flat_width`` x ``flat_width`` square
    of quads (a 2-D binary opening); staircase treads of curved faces are
    narrower and stay free.
    """
    from scipy import ndimage

    cons = np.ones((n_points, 3))
    if flat_width <= 0:
        return cons
    outer = quads["kind"] == 0
    for axis in range(3):
        for side in (0, 1):
            sel = np.nonzero(outer & (quads["axis"] == axis) & (quads["side"] == side))[0]
            if len(sel) == 0:
                continue
            # quad -> integer plane coordinates through its first node's position key
            q = quads["quads"][sel]
            key = quads["_pos"][q].min(axis=1)  # (Q, 3) integer corner coords (x, y, z)
            lo = key.min(axis=0)
            idx = key - lo
            shape = idx.max(axis=0) + 1
            grid = np.zeros(tuple(shape[::-1]), bool)  # (z, y, x)
            grid[idx[:, 2], idx[:, 1], idx[:, 0]] = True
            st = np.ones((flat_width,) * 3, bool)
            sl = [slice(None)] * 3
            sl[2 - axis] = slice(0, 1)
            st = st[tuple(sl)]
            opened = ndimage.binary_opening(grid, structure=st)
            # the whole coplanar connected region of a flat patch is flat
            comp, _ = ndimage.label(grid, structure=_plane_structure(axis))
            flat_comp = np.unique(comp[opened])
            flat = np.isin(comp[idx[:, 2], idx[:, 1], idx[:, 0]], flat_comp[flat_comp > 0])
            cons[np.unique(q[flat]), axis] = 0.0
    return cons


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
    backoff_steps: int = 12,
) -> tuple[np.ndarray, dict]:
    """Hierarchical boundary smoothing with interior relaxation and quality back-off.

    Parameters
    ----------
    points : (N, 3) float, voxel-index coordinates (any unit works)
    hexes : (E, 8) int, VTK order
    quads : the :func:`boundary_quads` dict (plus ``_pos (N, 3)`` integer node positions)
    iterations : smoothing passes (a Taubin pass is one lambda and one mu step)
    method : ``"taubin"``, ``"laplace"`` or ``"none"``
    pinned : node ids that must not move
    flat_width : see :func:`flat_face_constraint`; 0 disables it
    min_scaled_jacobian : the floor that every element keeps

    Returns
    -------
    points : (N, 3) smoothed
    info : dict with ``backed_off`` (nodes pulled back) and ``backoff_rounds``
    """
    if method not in ("taubin", "laplace", "none"):
        raise ValueError(f"smoothing method {method!r}: pick one of taubin, laplace, none")
    x0 = np.asarray(points, float)
    x = x0.copy()
    n = len(x)
    info = {"backed_off": 0, "backoff_rounds": 0}
    if method == "none" or iterations <= 0 or len(quads["quads"]) == 0:
        return x, info
    q = quads["quads"]
    on_outer = np.zeros(n, bool)
    on_inter = np.zeros(n, bool)
    on_outer[q[quads["kind"] == 0].ravel()] = True
    on_inter[q[quads["kind"] == 1].ravel()] = True
    fixed = on_outer & on_inter
    fixed[np.asarray(list(pinned), np.int64)] = True
    cons = flat_face_constraint(quads, n, flat_width=flat_width)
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
                x = _laplace_step(x, adj, deg, movable, factor, cons)
    # interior relaxation, boundary fixed
    interior = ~(on_outer | on_inter)
    adj_h = _adjacency(n, np.concatenate([hexes[:, [a, b]] for a, b in
                                          ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
                                           (0, 4), (1, 5), (2, 6), (3, 7))]))
    deg_h = np.asarray(adj_h.sum(axis=1)).ravel()
    ones = np.ones((n, 3))
    for _ in range(int(relax_iterations if relax_iterations is not None else iterations)):
        x = _laplace_step(x, adj_h, deg_h, interior, 0.5, ones)
    # back-off: halve the displacement of every node of a bad element, then revert
    disp = x - x0
    halvings = np.zeros(n, np.int64)
    for r in range(100 * backoff_steps):
        sj = scaled_jacobian((x0 + disp)[hexes])
        bad = sj < min_scaled_jacobian
        if not bad.any():
            break
        info["backoff_rounds"] = r + 1
        nodes = np.unique(hexes[bad])
        halvings[nodes] += 1
        disp[nodes] *= 0.5
        disp[halvings >= backoff_steps] = 0.0
    info["backed_off"] = int((halvings > 0).sum())
    return x0 + disp, info
