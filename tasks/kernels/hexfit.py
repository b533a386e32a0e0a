"""Fitting a mesh's boundary nodes to a triangle surface: closest points on the triangles.

:func:`closest_points` finds, for each query point, the closest point on the
triangles themselves (not only their vertices): candidates are the ``k``
triangles whose centroids are nearest (a KD-tree), and the exact point-triangle
closest point (Ericson, *Real-Time Collision Detection*, 5.1.5) decides.
Units are whatever the inputs are in (mm here).
"""

from __future__ import annotations

import numpy as np


def closest_point_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point of triangle ``(a, b, c)`` to ``p``; all ``(P, 3)``, paired row by row."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v = vb * denom
        w = vc * denom
        out = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        # edge regions
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    e_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    out = np.where(e_bc[:, None], b + (c - b) * t_bc[:, None], out)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    out = np.where(e_ac[:, None], a + ac * t_ac[:, None], out)
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    out = np.where(e_ab[:, None], a + ab * t_ab[:, None], out)
    # vertex regions
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    return out


class TriangleSurface:
    """A triangle surface ready for closest-point queries.

    Parameters
    ----------
    verts : (V, 3) float
    faces : (F, 3) int
    """

    def __init__(self, verts: np.ndarray, faces: np.ndarray):
        from scipy.spatial import cKDTree

        self.verts = np.asarray(verts, float)
        self.faces = np.asarray(faces, np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ValueError(f"faces must be a non-empty (F, 3) array; got {self.faces.shape}")
        tri = self.verts[self.faces]
        self._tri = tri
        self._tree = cKDTree(tri.mean(axis=1))
        # the largest triangle "radius" bounds how far a closer triangle's centroid may be
        self._rmax = float(np.linalg.norm(tri - tri.mean(axis=1, keepdims=True), axis=2).max())

    def closest_points(self, points: np.ndarray, *, k: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """Closest points on the surface ``(P, 3)`` and their distances ``(P,)``."""
        p = np.asarray(points, float)
        out, best = self._closest(p, min(k, len(self.faces)))
        # exact: a closer triangle has its centroid within best + rmax; where the k candidates do
        # not cover that ball (large or sliver triangles of a decimated surface), look wider
        k = min(k, len(self.faces))
        dk, _ = self._tree.query(p, k=k)
        need = np.nonzero(dk.reshape(len(p), -1)[:, -1] < best + self._rmax)[0] if k < len(self.faces) else []
        if len(need):
            balls = self._tree.query_ball_point(p[need], best[need] + self._rmax)
            cnt = np.fromiter((len(b) for b in balls), np.int64, len(balls))
            pi = np.repeat(need, cnt)
            ti = np.fromiter((i for b in balls for i in b), np.int64, int(cnt.sum()))
            t = self._tri[ti]
            q = closest_point_triangles(p[pi], t[:, 0], t[:, 1], t[:, 2])
            d = np.linalg.norm(q - p[pi], axis=1)
            order = np.lexsort((d, pi))
            first = order[np.r_[True, pi[order][1:] != pi[order][:-1]]]
            sel = d[first] < best[pi[first]]
            best[pi[first][sel]] = d[first][sel]
            out[pi[first][sel]] = q[first][sel]
        return out, best

    def _closest(self, p, k):
        dk, cand = self._tree.query(p, k=k)
        cand = cand.reshape(len(p), k)
        dk = dk.reshape(len(p), k)
        best = np.full(len(p), np.inf)
        out = np.zeros_like(p)
        for j in range(k):
            t = self._tri[cand[:, j]]
            q = closest_point_triangles(p, t[:, 0], t[:, 1], t[:, 2])
            d = np.linalg.norm(q - p, axis=1)
            better = d < best
            best[better] = d[better]
            out[better] = q[better]
        return out, best
