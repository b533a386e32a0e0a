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


LARGE_TRIANGLE = 4.0  # triangles wider than this many median radii are searched apart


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
        centroids = tri.mean(axis=1)
        self._tree = cKDTree(centroids)
        # a triangle's "radius" bounds how far the centroid of a closer triangle may be. A decimated
        # surface fans a few long slivers across its flat faces; they would widen every search, so
        # those above LARGE_TRIANGLE median radii are checked apart (see :meth:`_closest_large`)
        radius = np.linalg.norm(tri - centroids[:, None], axis=2).max(axis=1)
        large = radius > LARGE_TRIANGLE * np.median(radius)
        self._large = np.nonzero(large)[0]
        self._rmax = float(radius[~large].max()) if (~large).any() else float(radius.max())
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(normal, axis=1, keepdims=True)
        self._normal = np.divide(normal, norm, out=np.zeros_like(normal), where=norm > 0)
        self._centroid, self._radius = centroids, radius

    def closest_points(self, points: np.ndarray, *, k: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """Closest points on the surface ``(P, 3)`` and their distances ``(P,)``."""
        p = np.asarray(points, float)
        out, best = self._closest(p, min(k, len(self.faces)))
        # exact: a closer triangle that is not large has its centroid within best + rmax; where the
        # k candidates do not cover that ball, look wider (the large triangles are checked apart)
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
        if len(self._large):
            self._closest_large(p, out, best)
        return out, best

    def _closest_large(self, p, out, best, *, block: int = 4096):
        """``out``, ``best`` updated in place with the large triangles that are closer.

        A triangle is no closer than the larger of its plane's distance and its
        centroid's distance less its radius; only pairs below ``best`` are tried.
        """
        ids = self._large
        c, r, n, a = self._centroid[ids], self._radius[ids], self._normal[ids], self._tri[ids, 0]
        for i0 in range(0, len(p), block):
            q = p[i0:i0 + block]
            bound = np.maximum(np.linalg.norm(q[:, None] - c[None], axis=2) - r[None],
                               np.abs(np.einsum("pfk,fk->pf", q[:, None] - a[None], n)))
            pi, fi = np.nonzero(bound < best[i0:i0 + block, None])
            if not len(pi):
                continue
            t = self._tri[ids[fi]]
            x = closest_point_triangles(q[pi], t[:, 0], t[:, 1], t[:, 2])
            d = np.linalg.norm(x - q[pi], axis=1)
            order = np.lexsort((d, pi))
            first = order[np.r_[True, pi[order][1:] != pi[order][:-1]]]
            sel = d[first] < best[i0 + pi[first]]
            best[i0 + pi[first][sel]] = d[first][sel]
            out[i0 + pi[first][sel]] = x[first][sel]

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
