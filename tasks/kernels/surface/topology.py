"""Topology and measures of closed triangle meshes: watertight, manifold, oriented, genus.

All functions take ``verts (V, 3)`` float and ``faces (F, 3)`` int arrays and
work in whatever length unit the vertices are in (voxels or mm).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


def _edges(faces: np.ndarray) -> np.ndarray:
    """Directed half-edges ``(3F, 2)``: ``(f0, f1), (f1, f2), (f2, f0)`` per face."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def face_components(n_verts: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components through shared vertices: ``(count, label per face)``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = _edges(faces)
    g = coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(n_verts, n_verts))
    _, vlab = connected_components(g, directed=False)
    flab = vlab[faces[:, 0]]
    uniq, flab = np.unique(flab, return_inverse=True)
    return len(uniq), flab.reshape(-1)


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume by the divergence theorem (positive for outward normals), unit³."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0)


def surface_area(verts: np.ndarray, faces: np.ndarray) -> float:
    """Total triangle area, unit²."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


@dataclass
class Topology:
    """What :func:`check_topology` found on one mesh."""

    vertices: int
    faces: int
    watertight: bool  # every edge shared by exactly two faces
    manifold: bool  # watertight and one fan of faces around every vertex
    oriented: bool  # every shared edge is used once in each direction
    components: int
    euler: list[int] = field(default_factory=list)  # V - E + F per component
    genus: list[int] = field(default_factory=list)  # (2 - euler) / 2 per component
    volumes: list[float] = field(default_factory=list)  # signed volume per component
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.watertight and self.manifold and self.oriented and not self.problems

    def to_json(self) -> dict:
        return asdict(self)


def check_topology(verts: np.ndarray, faces: np.ndarray) -> Topology:
    """Watertightness, manifoldness, orientation and Euler characteristic per component.

    Parameters
    ----------
    verts : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    Topology
        ``problems`` lists each failure in words (counts of bad edges or
        vertices); the genus is only meaningful when the mesh is ``ok``.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    >>> f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    >>> t = check_topology(v, f); t.ok, t.euler, t.genus
    (True, [2], [0])
    """
    faces = np.asarray(faces, dtype=np.int64)
    nv = len(verts)
    problems: list[str] = []
    if len(faces) == 0:
        return Topology(nv, 0, False, False, False, 0, problems=["no faces"])
    he = _edges(faces)
    und = np.sort(he, axis=1)
    ukey, uinv, ucount = np.unique(und, axis=0, return_inverse=True, return_counts=True)
    uinv = uinv.reshape(-1)
    watertight = bool(np.all(ucount == 2))
    if not watertight:
        problems.append(f"{int(np.sum(ucount == 1))} boundary edges, "
                        f"{int(np.sum(ucount > 2))} edges shared by more than two faces")
    # orientation: each directed half-edge at most once (with watertightness:
    # exactly once in each direction)
    _, dcount = np.unique(he, axis=0, return_counts=True)
    oriented = bool(np.all(dcount == 1))
    if not oriented:
        problems.append(f"{int(np.sum(dcount > 1))} edges used twice in the same direction")
    degenerate = int(np.sum((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
                            | (faces[:, 0] == faces[:, 2])))
    if degenerate:
        problems.append(f"{degenerate} faces with a repeated vertex")
    # vertex manifoldness: the corners around a vertex, joined across shared
    # edges, must form a single fan
    manifold = watertight
    if watertight:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        nf = len(faces)
        # corner id = 3 * face + position; half-edge i of face f joins positions
        # (k, k+1); its twin shares both endpoints
        fidx = np.tile(np.arange(nf), 3)
        pos_a = np.repeat(np.arange(3), nf)
        pos_b = (pos_a + 1) % 3
        order = np.argsort(uinv, kind="stable")
        h1, h2 = order[0::2], order[1::2]  # the two half-edges of each edge
        # half-edge h runs from corner (f, a) to corner (f, b); its twin runs
        # from (g, b') to (g, a') with the same vertices swapped
        ca = 3 * fidx + pos_a
        cb = 3 * fidx + pos_b
        rows = np.concatenate([ca[h1], cb[h1]])
        cols = np.concatenate([cb[h2], ca[h2]])
        g = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(3 * nf, 3 * nf))
        _, clab = connected_components(g, directed=False)
        corner_vert = faces.reshape(-1)  # corner 3f+k is at vertex faces[f, k]
        pairs = np.unique(np.stack([corner_vert, clab]), axis=1)
        fans = np.bincount(pairs[0], minlength=nv)
        bad = int(np.sum(fans > 1))
        if bad:
            manifold = False
            problems.append(f"{bad} non-manifold vertices (more than one fan of faces)")
    unused = nv - len(np.unique(faces))
    if unused:
        problems.append(f"{unused} unreferenced vertices")
    ncomp, flab = face_components(nv, faces)
    euler, genus, volumes = [], [], []
    for c in range(ncomp):
        fc = faces[flab == c]
        v = len(np.unique(fc))
        e = len(np.unique(np.sort(_edges(fc), axis=1), axis=0))
        chi = v - e + len(fc)
        euler.append(int(chi))
        genus.append(int((2 - chi) // 2))
        volumes.append(signed_volume(verts, fc))
    return Topology(nv, len(faces), watertight, manifold, oriented, ncomp, euler, genus, volumes, problems)


def outward_fraction(verts: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> float:
    """Area-weighted fraction of faces whose winding agrees with outward vertex normals.

    ``normals (V, 3)`` are outward normals from the data, not from the
    winding (marching cubes' in-to-out edge directions); a consistently
    outward mesh gives 1.0.
    """
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    fn = np.cross(b - a, c - a)
    agree = np.einsum("ij,ij->i", fn, normals[faces].sum(axis=1)) > 0
    w = np.linalg.norm(fn, axis=1)
    return float(w[agree].sum() / max(w.sum(), 1e-300))
