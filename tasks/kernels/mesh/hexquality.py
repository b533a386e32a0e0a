"""Quality of 8-node hexahedra: scaled Jacobian, edge ratio, skew, volume.

Nodes are in VTK (= Abaqus C3D8) order: ``0-1-2-3`` the bottom face counter-
clockwise seen from above, ``4-7`` the top face above them. Definitions follow
the Verdict report (Knupp et al., SAND2007-1751) as automesh and Cubit use them:

scaled Jacobian
    at each corner, the triple product of the three edge vectors leaving it
    (right-handed order) divided by the product of their lengths; the element's
    value is the minimum over its 8 corners. 1 for a cube, <= 0 when inverted.
edge ratio
    Verdict's *maximum edge ratio*: the largest ratio of the lengths of two of
    the element's principal axes ``X1 = (x1-x0)+(x2-x3)+(x5-x4)+(x6-x7)`` etc.
    (Cubit calls it the aspect ratio). 1 for a cube.
skew
    the largest ``|Xi . Xj|`` of the normalised principal axes. 0 for a box.

All functions take ``corners (E, 8, 3)`` in any length unit.

>>> import numpy as np
>>> cube = np.array([[0,0,0],[1,0,0],[1,1,0],[0,1,0],[0,0,1],[1,0,1],[1,1,1],[0,1,1]], float)
>>> float(scaled_jacobian(cube[None])[0]), float(skew(cube[None])[0]), round(float(hex_volume(cube[None])[0]), 12)
(1.0, 0.0, 1.0)
"""

from __future__ import annotations

import numpy as np

#: for each corner: (corner, u, v, w) with u x v . w > 0 for a well-oriented element
CORNERS = np.array([(0, 1, 3, 4), (1, 2, 0, 5), (2, 3, 1, 6), (3, 0, 2, 7),
                    (4, 7, 5, 0), (5, 4, 6, 1), (6, 5, 7, 2), (7, 6, 4, 3)])
#: the 12 edges
EDGES = np.array([(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
                  (0, 4), (1, 5), (2, 6), (3, 7)])
#: the 6 faces, outward normals by the right-hand rule
FACES = np.array([(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)])


def _corners(corners) -> np.ndarray:
    x = np.asarray(corners, dtype=np.float64)
    if x.ndim != 3 or x.shape[1:] != (8, 3):
        raise ValueError(f"corners must have shape (E, 8, 3); got {x.shape}")
    return x


def corner_jacobians(corners) -> np.ndarray:
    """Scaled Jacobian at each corner.

    Parameters
    ----------
    corners : (E, 8, 3) array
        Node coordinates of each element, VTK order.

    Returns
    -------
    (E, 8) float64
        Normalised triple products; ``-inf`` where an edge has zero length.
    """
    x = _corners(corners)
    c = x[:, CORNERS[:, 0]]
    u = x[:, CORNERS[:, 1]] - c
    v = x[:, CORNERS[:, 2]] - c
    w = x[:, CORNERS[:, 3]] - c
    det = np.einsum("eki,eki->ek", np.cross(u, v), w)
    lengths = np.linalg.norm(u, axis=2) * np.linalg.norm(v, axis=2) * np.linalg.norm(w, axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        sj = np.where(lengths > 1e-300, det / np.where(lengths > 1e-300, lengths, 1.0), -np.inf)
    return sj


def scaled_jacobian(corners) -> np.ndarray:
    """Minimum scaled Jacobian of each element, ``(E,)`` dimensionless, in [-1, 1]."""
    return corner_jacobians(corners).min(axis=1)


def _principal_axes(x: np.ndarray) -> np.ndarray:
    x1 = (x[:, 1] - x[:, 0]) + (x[:, 2] - x[:, 3]) + (x[:, 5] - x[:, 4]) + (x[:, 6] - x[:, 7])
    x2 = (x[:, 3] - x[:, 0]) + (x[:, 2] - x[:, 1]) + (x[:, 7] - x[:, 4]) + (x[:, 6] - x[:, 5])
    x3 = (x[:, 4] - x[:, 0]) + (x[:, 5] - x[:, 1]) + (x[:, 6] - x[:, 2]) + (x[:, 7] - x[:, 3])
    return np.stack([x1, x2, x3], axis=1)  # (E, 3, 3)


def edge_ratio(corners) -> np.ndarray:
    """Verdict's maximum edge ratio (ratio of principal-axis lengths), ``(E,)``, >= 1."""
    n = np.linalg.norm(_principal_axes(_corners(corners)), axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return n.max(axis=1) / n.min(axis=1)


def skew(corners) -> np.ndarray:
    """Verdict's skew: the largest |cos| between principal axes, ``(E,)``, in [0, 1]."""
    ax = _principal_axes(_corners(corners))
    with np.errstate(divide="ignore", invalid="ignore"):
        ax = ax / np.linalg.norm(ax, axis=2, keepdims=True)
    d = np.abs(np.stack([np.einsum("ei,ei->e", ax[:, i], ax[:, j]) for i, j in ((0, 1), (0, 2), (1, 2))], axis=1))
    return d.max(axis=1)


_G = np.array([-1.0, 1.0]) / np.sqrt(3.0)
_XI = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float)


def hex_volume(corners) -> np.ndarray:
    """Exact volume of each trilinear hexahedron, ``(E,)``, in length unit cubed.

    2 x 2 x 2 Gauss quadrature of det J, exact for the trilinear map.
    """
    x = _corners(corners)
    vol = np.zeros(len(x))
    for a in _G:
        for b in _G:
            for c in _G:
                p = np.array([a, b, c])
                # shape-function derivatives (8, 3) at p
                d = np.empty((8, 3))
                t = 1 + _XI * p  # (8, 3)
                d[:, 0] = _XI[:, 0] * t[:, 1] * t[:, 2] / 8
                d[:, 1] = _XI[:, 1] * t[:, 0] * t[:, 2] / 8
                d[:, 2] = _XI[:, 2] * t[:, 0] * t[:, 1] / 8
                jac = np.einsum("enj,nk->ejk", x, d)  # (E, 3, 3): dx_j / dxi_k
                vol += np.linalg.det(jac)
    return vol


def quality(corners) -> dict[str, np.ndarray]:
    """All metrics at once: ``scaled_jacobian``, ``edge_ratio``, ``skew``, ``volume`` (each ``(E,)``)."""
    return {"scaled_jacobian": scaled_jacobian(corners), "edge_ratio": edge_ratio(corners),
            "skew": skew(corners), "volume": hex_volume(corners)}


def boundary_faces(hexes: np.ndarray) -> np.ndarray:
    """Faces used by exactly one hexahedron, ``(B, 4)`` node ids (outward)."""
    f = np.asarray(hexes)[:, FACES].reshape(-1, 4)
    key = np.sort(f, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return f[cnt[inv.ravel()] == 1]


def euler_characteristic(quads: np.ndarray) -> int:
    """V - E + F of a quad surface ``(B, 4)``: 2 per sphere-like part, 0 per torus."""
    if len(quads) == 0:
        return 0
    e = np.sort(np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]], quads[:, [3, 0]]]), axis=1)
    return int(len(np.unique(quads)) - len(np.unique(e, axis=0)) + len(quads))


def summary(sj: np.ndarray, *, floor: float, bins: int = 10) -> dict:
    """Sidecar figures of the scaled Jacobian: min, mean, histogram on [-1, 1], count below ``floor``."""
    sj = np.asarray(sj, float)
    counts, edges = np.histogram(np.clip(sj, -1, 1), bins=bins, range=(-1.0, 1.0))
    return {"min": float(sj.min()) if sj.size else None, "mean": float(sj.mean()) if sj.size else None,
            "histogram": {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts]},
            "below_floor": int((sj < floor).sum()), "floor": float(floor)}
