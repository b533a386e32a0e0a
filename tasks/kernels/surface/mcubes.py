"""Marching cubes of one label in a labels block, in one compiled pass.

scikit-image's Lewiner marching cubes triangulates each cube from its eight
corner values alone. On a binary mask at the iso-level
:data:`~ctflow.tasks.kernels.surface.marching.LEVEL` (just above 0.5) a cube's values
are one of 256 corner configurations, so its triangles are one of 256 fixed
lists: :func:`case_table` builds that table once by running scikit-image on
each configuration (every vertex lands on a grid-edge midpoint), and
:func:`march_label` applies it to every cube of a block with numba. The
result is scikit-image's surface, triangle for triangle, without building a
float mask per label, and with the Euler-number terms of the same cubes
(:func:`~ctflow.tasks.kernels.surface.marching.voxel_euler8`) summed in the same
pass.

Vertices are numbered once per grid edge, through per-plane index arrays
(memory ``5 · Y · X`` int32, not a volume, reused plane after plane without
resets), in the order they are first met.
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np

#: bit of each cube corner ``[dz, dy, dx]`` in a configuration code (the
#: order of scikit-image's 3D Euler-number table)
CORNER_BITS = np.array([[[128, 32], [64, 16]], [[8, 2], [4, 1]]], dtype=np.int64)


@lru_cache(maxsize=4)
def case_table(level: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of each of the 256 corner configurations of a binary cube.

    Parameters
    ----------
    level : float
        Iso-level strictly between 0 and 1 (ties at 0.5 are resolved by its sign).

    Returns
    -------
    start : (257,) int32
        Triangles of configuration ``c`` are rows ``start[c]:start[c + 1]``.
    tris : (T, 3, 4) int8
        For each triangle corner: the grid edge it lies on, as
        ``(dz, dy, dx, axis)`` -- the edge's lower corner in the cube and the
        axis it runs along -- wound so that the right-hand rule points out
        of the mask.
    """
    from skimage.measure import marching_cubes

    start, tris = [0], []
    for code in range(256):
        if 0 < code < 255:
            cube = ((code & CORNER_BITS) != 0).astype(np.float32)
            v, f, _, _ = marching_cubes(cube, level, method="lewiner")
            twice = np.rint(v * 2.0).astype(np.int64)
            on_edge = (twice == 1).sum(axis=1) == 1
            if not on_edge.all() or np.abs(v * 2.0 - twice).max() > 0.01 + 2 * abs(level - 0.5):
                raise RuntimeError(f"marching cubes case {code}: a vertex off the grid-edge midpoints; "
                                   "this scikit-image's tables differ from the ones ctflow was built on")
            axis = np.argmax(twice == 1, axis=1)
            lower = twice.copy()
            lower[np.arange(len(v)), axis] = 0
            corners = np.concatenate([lower // 2, axis[:, None]], axis=1).astype(np.int8)
            # scikit-image winds faces clockwise seen from outside: reverse them
            tris.extend(corners[f[:, ::-1]])
        start.append(len(tris))
    return np.asarray(start, dtype=np.int32), np.asarray(tris, dtype=np.int8).reshape(-1, 3, 4)


@numba.njit(cache=True, nogil=True)
def _crossed_cubes(block, lab, start, euler_table):
    """Pass 1: the cubes the surface crosses (flat index and configuration), in order.

    The configuration slides along x: a cube's high-x corners are the next
    cube's low-x ones (bits ``32, 16, 2, 1`` shifted to ``128, 64, 8, 4``).
    """
    Z, Y, X = block.shape
    cells = np.empty(1024, np.int64)
    codes = np.empty(1024, np.uint8)
    n = 0
    n_tri = 0
    euler8 = 0
    for z in range(Z - 1):
        # grow once per layer, outside the hot loops (a reallocation inside
        # them keeps numba from optimising the loop)
        if n + (Y - 1) * (X - 1) > len(cells):
            grow = max(len(cells), (Y - 1) * (X - 1))
            cells = np.concatenate((cells, np.empty(grow, np.int64)))
            codes = np.concatenate((codes, np.empty(grow, np.uint8)))
        for y in range(Y - 1):
            c = 0
            if block[z, y, 0] == lab:
                c |= 32
            if block[z, y + 1, 0] == lab:
                c |= 16
            if block[z + 1, y, 0] == lab:
                c |= 2
            if block[z + 1, y + 1, 0] == lab:
                c |= 1
            for x in range(X - 1):
                c = (c & 51) << 2
                if block[z, y, x + 1] == lab:
                    c |= 32
                if block[z, y + 1, x + 1] == lab:
                    c |= 16
                if block[z + 1, y, x + 1] == lab:
                    c |= 2
                if block[z + 1, y + 1, x + 1] == lab:
                    c |= 1
                if c != 0 and c != 255:
                    cells[n] = (z * Y + y) * X + x
                    codes[n] = c
                    n += 1
                    n_tri += start[c + 1] - start[c]
                    euler8 += euler_table[c]
    return cells[:n], codes[:n], n_tri, euler8


@numba.njit(cache=True, nogil=True)
def _march(block, lab, start, tris, euler_table):
    Z, Y, X = block.shape
    cells, codes, n_tri, euler8 = _crossed_cubes(block, lab, start, euler_table)
    cap = 3 * n_tri
    twice = np.empty((cap, 3), np.int32)
    normals = np.zeros((cap, 3), np.float32)
    faces = np.empty((n_tri, 3), np.int64)
    # vertex id of each grid edge crossing the layers in reach: the edges
    # along y and x of plane p in [p % 2], those along z of the current layer;
    # a slot is taken only if its vertex lies on that plane (no resets)
    edge_y = np.full((2, Y, X), -1, np.int32)
    edge_x = np.full((2, Y, X), -1, np.int32)
    edge_z = np.full((Y, X), -1, np.int32)
    nv = 0
    nt = 0
    for i in range(len(cells)):
        cell = cells[i]
        c = codes[i]
        x = cell % X
        y = (cell // X) % Y
        z = cell // (X * Y)
        for t in range(start[c], start[c + 1]):
            for k in range(3):
                pz = z + tris[t, k, 0]
                py = y + tris[t, k, 1]
                px = x + tris[t, k, 2]
                axis = tris[t, k, 3]
                if axis == 0:
                    vid = edge_z[py, px]
                elif axis == 1:
                    vid = edge_y[pz % 2, py, px]
                else:
                    vid = edge_x[pz % 2, py, px]
                if vid < 0 or twice[vid, 0] != 2 * pz + (axis == 0):
                    vid = nv
                    nv += 1
                    if axis == 0:
                        edge_z[py, px] = vid
                    elif axis == 1:
                        edge_y[pz % 2, py, px] = vid
                    else:
                        edge_x[pz % 2, py, px] = vid
                    twice[vid, 0] = 2 * pz + (axis == 0)
                    twice[vid, 1] = 2 * py + (axis == 1)
                    twice[vid, 2] = 2 * px + (axis == 2)
                    # outward: along the edge, from its voxel inside the label
                    # to the one outside (the surface separates exactly those two)
                    normals[vid, axis] = 1.0 if block[pz, py, px] == lab else -1.0
                faces[nt, k] = vid
            nt += 1
    return twice[:nv].copy(), normals[:nv].copy(), faces, euler8


def march_label(block: np.ndarray, label: int, *, level: float,
                euler_table: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Marching cubes (scikit-image's Lewiner triangulation) of ``block == label``.

    Parameters
    ----------
    block : (Z, Y, X) ndarray of int
        Labels; every cube of 2×2×2 voxels is triangulated.
    label : int
    level : float
        Iso-level of the binary mask, strictly between 0 and 1.
    euler_table : (256,) int64
        Euler-number term of each corner configuration (codes as :data:`CORNER_BITS`).

    Returns
    -------
    verts : (V, 3) float64
        Block voxel indices ``(iz, iy, ix)`` at grid-edge midpoints, unique,
        in the order the cubes met them (:func:`~.marching.weld` sorts).
    faces : (F, 3) int64
        Wound so that the face normals point out of the label.
    normals : (V, 3) float32
        Outward normals from the voxels, not from the winding: each vertex's
        grid edge as a unit vector, from its voxel inside the label to the one
        outside (the two that the surface separates).
    euler8 : int
        Sum of the cubes' Euler terms (eight times the block's share).

    Examples
    --------
    >>> from ctflow.tasks.kernels import marching
    >>> b = np.zeros((4, 4, 4), np.uint32); b[1:3, 1:3, 1:3] = 2
    >>> v, f, n, e8 = march_label(b, 2, level=marching.LEVEL, euler_table=marching._euler_table())
    >>> len(v), len(f), e8 // 8
    (24, 44, 1)
    """
    block = np.ascontiguousarray(block)
    if block.ndim != 3 or min(block.shape) < 2:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32), 0
    start, tris = case_table(float(level))
    lab = block.dtype.type(label)
    twice, normals, faces, euler8 = _march(block, lab, start, tris, euler_table)
    return twice * 0.5, faces, normals, int(euler8)


@numba.njit(cache=True, nogil=True)
def _boxes(block, top):
    Z, Y, X = block.shape
    lo = np.full((top + 1, 3), 1 << 30, np.int64)
    hi = np.full((top + 1, 3), -1, np.int64)
    for z in range(Z):
        for y in range(Y):
            run = 0  # label of the current run of voxels along x (0: none)
            for x in range(X):
                v = block[z, y, x]
                if v == run:
                    continue
                if run != 0 and x - 1 > hi[run, 2]:
                    hi[run, 2] = x - 1
                run = v if 0 < v <= top else 0
                if run != 0:
                    if z < lo[run, 0]:
                        lo[run, 0] = z
                    hi[run, 0] = max(hi[run, 0], z)
                    if y < lo[run, 1]:
                        lo[run, 1] = y
                    hi[run, 1] = max(hi[run, 1], y)
                    if x < lo[run, 2]:
                        lo[run, 2] = x
            if run != 0 and X - 1 > hi[run, 2]:
                hi[run, 2] = X - 1
    return lo, hi


def label_boxes(block: np.ndarray, top: int) -> dict[int, tuple[slice, slice, slice]]:
    """Bounding box of every label ``1..top`` present in ``block``, in one compiled pass.

    Parameters
    ----------
    block : (Z, Y, X) ndarray of int
    top : int
        Largest label of interest (memory ``O(top)``).

    Returns
    -------
    dict
        ``{label: (slice_z, slice_y, slice_x)}``.

    Examples
    --------
    >>> b = np.zeros((3, 4, 5), np.uint8); b[1, 2:4, 0:2] = 7
    >>> label_boxes(b, 8)
    {7: (slice(1, 2, None), slice(2, 4, None), slice(0, 2, None))}
    """
    lo, hi = _boxes(np.ascontiguousarray(block), int(top))
    found = np.flatnonzero(hi[:, 0] >= 0)
    return {int(v): tuple(slice(int(lo[v, a]), int(hi[v, a]) + 1) for a in range(3)) for v in found}
