"""Repair of hexahedral meshes below a scaled-Jacobian floor: untangling steps, then local back-off.

:func:`repair` works on any all-hex mesh (points in mm, VTK order; see
:mod:`.hexquality`), the smoothed voxels' and the swept template's alike.
Each round it takes the elements below the floor and moves their free nodes:

1. *untangle / relax*: a gradient step on each bad element's scaled Jacobian
   (on its least corner determinant over the cubed mean edge length while it
   is tangled; finite differences in the three directions of each node) asks
   for the move that would lift it to the floor plus ``margin`` to first
   order, at most ``largest`` of the element's mean edge length; a node in
   several bad elements takes the mean of their asks. The moves are then
   checked together: an element that held the floor must still hold it, and
   one below it must not get worse; the steps of the nodes of an element that
   breaks this are halved, and after ``halvings`` times dropped, so a round
   never makes the mesh worse.
2. *back-off*: with ``reference`` positions (the unsmoothed voxel grid, whose
   elements are boxes of SJ 1), a node that has sat in a bad element for
   ``patience`` rounds has its displacement from the reference shrunk by
   ``backoff`` each further round, and after another ``patience`` rounds it
   goes back to the reference, so the floor is met wherever the reference
   meets it (the smoothing is undone only where it must be).

:func:`low_quality_line` says, in one line, what is left below the floor:
how many elements, their worst value, their labels and their bounding box
in mm.

>>> import numpy as np
>>> cube = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
...                  [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
>>> bent = cube.copy(); bent[6] = [0.3, 0.3, 0.3]   # corner 6 pushed through the element: inverted
>>> fixed = np.arange(8) != 6
>>> x, info = repair(bent, np.arange(8)[None], floor=0.3, fixed=fixed)
>>> info["below_floor_before"], info["below_floor_after"], bool(info["min_after"] >= 0.3)
(1, 0, True)
"""

from __future__ import annotations

import numpy as np

from .hexquality import CORNERS, EDGES, scaled_jacobian

__all__ = ["repair", "low_quality_line"]

#: finite-difference step, as a fraction of the element's mean edge length
EPS = 1e-4


def repair(
    points: np.ndarray,
    hexes: np.ndarray,
    *,
    floor: float,
    reference: np.ndarray | None = None,
    fixed: np.ndarray | None = None,
    rounds: int = 300,
    margin: float = 0.005,
    largest: float = 0.1,
    halvings: int = 5,
    patience: int = 15,
    backoff: float = 0.7,
) -> tuple[np.ndarray, dict]:
    """Move the nodes of elements below ``floor`` until every element meets it, or nothing more helps.

    Parameters
    ----------
    points : (N, 3) float, mm
    hexes : (E, 8) int, VTK order
    floor : the least scaled Jacobian an element may have
    reference : (N, 3) float, mm, optional
        Positions to back off towards (for voxels: the unsmoothed grid); ``None`` for none.
    fixed : (N,) bool, optional
        Nodes that must not move (pinned sets; a template's surface).
    rounds : at most this many rounds
    margin : the untangling steps aim at ``floor + margin``
    largest : the longest step per round, in mean edge lengths of the element
    halvings : a step that breaks an element is halved this many times, then dropped
    patience : rounds in a bad element before a node backs off, and again before it is reset; without
        ``reference``, rounds without progress (fewer bad elements, or a better worst one) before it stops
    backoff : the factor on a backing-off node's displacement from ``reference`` per round

    Returns
    -------
    points : (N, 3) float64, mm (a copy)
    info : dict with ``below_floor_before``, ``below_floor_after``, ``min_before``, ``min_after``,
        ``rounds``, ``moved_nodes`` (nodes the repair moved), ``reset_nodes`` (put back on ``reference``)
    """
    x = np.array(points, dtype=np.float64)
    hexes = np.asarray(hexes, np.int64)
    n = len(x)
    if x.ndim != 2 or x.shape[1] != 3 or hexes.ndim != 2 or hexes.shape[1] != 8:
        raise ValueError(f"points must be (N, 3) and hexes (E, 8); got {x.shape} and {hexes.shape}")
    ref = None if reference is None else np.asarray(reference, np.float64)
    if ref is not None and ref.shape != x.shape:
        raise ValueError(f"reference must have the points' shape {x.shape}; got {ref.shape}")
    free = np.ones(n, bool) if fixed is None else ~np.asarray(fixed, bool)
    x0 = x.copy()
    sj = scaled_jacobian(x[hexes]) if len(hexes) else np.zeros(0)
    info = {"below_floor_before": int((sj < floor).sum()), "min_before": float(sj.min()) if sj.size else None,
            "rounds": 0, "moved_nodes": 0, "reset_nodes": 0}
    from scipy.sparse import csr_matrix

    incidence = csr_matrix((np.ones(hexes.size), (hexes.ravel(), np.repeat(np.arange(len(hexes)), 8))),
                           shape=(n, len(hexes)))
    stuck = np.zeros(n, np.int64)
    reset = np.zeros(n, bool)
    best, since = (np.inf, -np.inf), 0
    for r in range(int(rounds)):
        bad = np.nonzero(sj < floor)[0]
        if not len(bad):
            break
        state = (len(bad), -float(sj[bad].min()))
        best, since = (state, 0) if state < best else (best, since + 1)
        if ref is None and since > patience:  # nothing left to back off to, and no progress
            break
        info["rounds"] = r + 1
        step = _ascent(x, hexes[bad], sj[bad], free, target=floor + margin, largest=largest)
        x, sj = _accept(x, hexes, sj, step, incidence, floor=floor, halvings=halvings)
        if ref is not None:
            nodes = np.unique(hexes[sj < floor])
            stuck[nodes] += 1
            back = nodes[free[nodes] & (stuck[nodes] > patience)]
            x[back] = ref[back] + backoff * (x[back] - ref[back])
            home = back[stuck[back] > 2 * patience]
            x[home] = ref[home]
            reset[home] = True
            if len(back):
                touched = np.unique(incidence[back].indices)
                sj[touched] = scaled_jacobian(x[hexes[touched]])
    info.update({"below_floor_after": int((sj < floor).sum()), "min_after": float(sj.min()) if sj.size else None,
                 "moved_nodes": int((np.abs(x - x0).max(axis=1) > 0).sum()), "reset_nodes": int(reset.sum())})
    return x, info


def _ascent(x, hexes, sj, free, *, target, largest):
    """Each node's step: the mean over its bad elements of the first-order move to ``target`` (N, 3)."""
    corners = x[hexes]  # (B, 8, 3)
    h = _mean_edge(corners)  # (B,)
    eps = EPS * h
    tangled = sj <= 0
    value = _objective(corners, tangled, h)[1]
    grad = np.zeros(corners.shape)
    for j in range(8):
        for d in range(3):
            moved = corners.copy()
            moved[:, j, d] += eps
            grad[:, j, d] = (_objective(moved, tangled, h)[1] - value) / eps
    grad *= free[hexes][:, :, None]
    norm2 = (grad ** 2).sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        ask = np.where(norm2[:, None, None] > 0, ((target - value) / norm2)[:, None, None] * grad, 0.0)
    size = np.linalg.norm(ask, axis=2)
    cap = (largest * h)[:, None]
    ask *= np.where(size > cap, cap / np.maximum(size, 1e-300), 1.0)[:, :, None]
    total = np.zeros(x.shape)
    count = np.zeros(len(x))
    np.add.at(total, hexes.ravel(), ask.reshape(-1, 3))
    np.add.at(count, hexes.ravel(), 1.0)
    return total / np.maximum(count, 1.0)[:, None]


def _objective(corners, tangled, h):
    """The scaled Jacobian, and the objective: the same, or for tangled elements the least corner
    determinant over ``h^3``.

    Near an inverted corner (SJ -1) the scaled Jacobian is flat, and it jumps
    at a flat corner; the plain determinant grows steadily as the node moves
    back through the opposite face, so tangled elements climb on it.
    """
    sj = scaled_jacobian(corners)
    value = sj.copy()
    if tangled.any():
        c = corners[tangled]
        u, v, w = (c[:, CORNERS[:, k]] - c[:, CORNERS[:, 0]] for k in (1, 2, 3))
        det = np.einsum("eki,eki->ek", np.cross(u, v), w).min(axis=1)
        value[tangled] = det / h[tangled] ** 3
    return sj, value


def _accept(x, hexes, sj, step, incidence, *, floor, halvings):
    """Apply ``step`` where it breaks no element (a held floor kept, a bad element's objective not lower)."""
    moving = np.nonzero(np.abs(step).max(axis=1) > 0)[0]
    if not len(moving):
        return x, sj
    touched = np.unique(incidence[moving].indices)
    before = sj[touched]
    held, tangled = before >= floor, before <= 0
    h = _mean_edge(x[hexes[touched]])
    value = _objective(x[hexes[touched]], tangled, h)[1]
    scale = np.ones(len(x))
    for k in range(halvings + 1 + len(moving)):
        trial = x + step * scale[:, None]
        after, trial_value = _objective(trial[hexes[touched]], tangled, h)
        broken = np.where(held, after < floor, trial_value < value - 1e-12)
        if not broken.any():
            break
        nodes = np.unique(hexes[touched[broken]])
        scale[nodes] = 0.5 * scale[nodes] if k < halvings else 0.0
    sj = sj.copy()
    sj[touched] = after
    return trial, sj


def _mean_edge(corners):
    return np.linalg.norm(corners[:, EDGES[:, 0]] - corners[:, EDGES[:, 1]], axis=2).mean(axis=1)


def low_quality_line(points: np.ndarray, hexes: np.ndarray, sj: np.ndarray, *, floor: float,
                     labels: np.ndarray | None = None) -> str | None:
    """One line on the elements below ``floor``: count, worst value, labels, bounding box in mm; None if none.

    >>> import numpy as np
    >>> cube = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
    ...                  [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    >>> low_quality_line(cube, np.arange(8)[None], np.array([0.2]), floor=0.3, labels=np.array([2]))
    '1 of 1 elements below the floor 0.3 (worst 0.200, label 2, x 0..1, y 0..1, z 0..1 mm)'
    """
    sj = np.asarray(sj, float)
    bad = np.nonzero(sj < floor)[0]
    if not len(bad):
        return None
    corners = np.asarray(points, float)[np.asarray(hexes)[bad]].reshape(-1, 3)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    box = ", ".join(f"{a} {lo[i]:.4g}..{hi[i]:.4g}" for i, a in enumerate("xyz"))
    where = ""
    if labels is not None:
        found = np.unique(np.asarray(labels)[bad]).tolist()
        where = f"label{'s' if len(found) > 1 else ''} {', '.join(str(int(v)) for v in found[:6])}" + \
            (", ..." if len(found) > 6 else "") + ", "
    return (f"{len(bad)} of {len(sj)} elements below the floor {floor:g} "
            f"(worst {sj[bad].min():.3f}, {where}{box} mm)")
