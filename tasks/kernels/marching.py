"""Marching cubes on blocks of a labels volume, and welding the pieces at the seams.

Coordinates here are *voxel indices* of the whole (unpadded) labels volume,
in array-axis order ``(iz, iy, ix)``; the stage turns them into millimetres.

The volume is treated as if it were padded with one voxel of background on
every side, so that an object touching the volume's boundary still gets a
closed surface (capped half a voxel outside the boundary).

Ties: on a binary mask the saddle of an ambiguous face lies exactly on the
level 0.5, and scikit-image's Lewiner tables then disagree between the two
cubes that share the face (edges shared by four faces). The extraction runs
at :data:`LEVEL` (just above 0.5), which resolves every tie the same way --
voxels that touch only along an edge or at a corner are *not* joined, i.e.
the object is 6-connected -- and then snaps each vertex back to its edge's
midpoint. The surface's Euler characteristic then equals twice the Euler
number of the 6-connected voxel object, which :func:`voxel_euler8` computes
chunk by chunk as a check.

Chunking: a cube of the marching-cubes grid spans voxels ``p`` and ``p + 1``
along each axis. The cubes whose lower corner lies in a chunk's index range
belong to that chunk, so a chunk needs its own voxels plus one voxel on its
*low* side (:data:`HALO`); the last chunk along an axis also needs the padding
voxel past the volume's end. Every cube is then triangulated by exactly one
chunk, with the same eight values as in a single-volume extraction, and the
Lewiner case tables depend on those eight values only: the union of the
pieces is the single-volume surface. Vertices on a seam are made by both
chunks; :func:`weld` merges them by their exact position on the grid edge.
The same argument splits a block into tiles (:data:`TILE` cubes a side):
tiles that no surface crosses are skipped, and the others' pieces welded.

Parallel extraction (:func:`surface_tasks`): one task per block of
:func:`block_chunks` (whole stored chunks, at least :data:`MIN_BLOCK` voxels a
side), which reads its block and halo straight from the zarr store and returns
compact pieces (float32 vertices, int32 faces); :func:`merge_block_results`
welds them.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

#: voxels of overlap a chunk needs on its low side: a marching cube spans 2 voxels
HALO = 1

#: iso-level: ties on binary masks resolve as "not joined" (see the module docstring)
LEVEL = 0.5 + 1e-3



#: marching cubes per tile of this many cubes along each axis inside a block;
#: tiles whose voxels are all inside or all outside the label are skipped
TILE = 24

#: smallest block edge (voxels) of :func:`block_chunks`: big enough that the
#: scheduler's per-task cost is small next to the work of a block
MIN_BLOCK = 128

Piece = tuple[np.ndarray, np.ndarray, np.ndarray, int]


def _label_boxes(block: np.ndarray, wanted: set[int] | None) -> dict[int, tuple[slice, ...]]:
    """Bounding box of each wanted label ``>= 1`` present in ``block``.

    A block with few possible labels (the usual case) is scanned once per
    label (a comparison and three projections, all vectorised); one with many
    goes through :func:`scipy.ndimage.find_objects`, one pass for all.
    """
    lo_val, hi_val = block.min(), block.max()
    if hi_val < 1 or lo_val == hi_val:  # one label everywhere: no surface crosses this block
        return {}
    hi_val = int(hi_val)
    if wanted is not None:
        candidates = sorted(w for w in wanted if 0 < w <= hi_val)
    elif hi_val <= 8:
        candidates = list(range(1, hi_val + 1))
    elif hi_val < 1 << 20:
        from scipy import ndimage

        objs = ndimage.find_objects(block if block.dtype.kind in "iu" else block.astype(np.int64))
        return {lab: sl for lab, sl in enumerate(objs, start=1) if sl is not None}
    else:
        candidates = [int(v) for v in np.unique(block) if v >= 1]
    out = {}
    for lab in candidates:
        m = block == lab
        iz = np.flatnonzero(m.any(axis=(1, 2)))
        if len(iz) == 0:
            continue
        m = m[iz[0]:iz[-1] + 1]
        iy = np.flatnonzero(m.any(axis=(0, 2)))
        ix = np.flatnonzero(m.any(axis=(0, 1)))
        out[lab] = (slice(int(iz[0]), int(iz[-1]) + 1), slice(int(iy[0]), int(iy[-1]) + 1),
                    slice(int(ix[0]), int(ix[-1]) + 1))
    return out


def _tile_pieces(sub: np.ndarray, marching_cubes) -> tuple[list, list, list, int]:
    """Marching cubes of one label's cropped mask, tile by tile, skipping uniform tiles."""
    verts, faces, normals, euler8 = [], [], [], 0
    n_cubes = [s - 1 for s in sub.shape]
    starts = [range(0, n, TILE) for n in n_cubes]
    nv = 0
    for z0 in starts[0]:
        for y0 in starts[1]:
            for x0 in starts[2]:
                tile = sub[z0:z0 + TILE + 1, y0:y0 + TILE + 1, x0:x0 + TILE + 1]
                count = np.count_nonzero(tile)
                if count == 0 or count == tile.size:  # no cube of the tile is crossed
                    continue
                v, f, n, _ = marching_cubes(tile.astype(np.float32), LEVEL, method="lewiner")
                euler8 += voxel_euler8(tile)
                if len(f) == 0:
                    continue
                # every vertex lies on a grid edge: snap it to the edge's midpoint
                v = np.round(v * 2.0) * 0.5
                v += np.array((z0, y0, x0), dtype=v.dtype)
                verts.append(v)
                # scikit-image winds the faces clockwise seen from the low side
                # (its normals point to lower values, out of the mask): reverse
                # them so that the right-hand rule gives outward face normals
                faces.append(f[:, ::-1] + nv)
                normals.append(n)
                nv += len(v)
    return verts, faces, normals, euler8


def label_surface_pieces(
    block: np.ndarray,
    *,
    offset: Sequence[int],
    labels: Iterable[int] | None = None,
) -> dict[int, Piece]:
    """Marching cubes (Lewiner) of each label's mask in one block.

    Each label is cropped to its bounding box in the block (found for all the
    labels in one pass) and extracted tile by tile (:data:`TILE` cubes a
    side), skipping the tiles that no surface crosses; the tiles' pieces are
    welded. The result is the same as one extraction of the whole block.

    Parameters
    ----------
    block : (Z, Y, X) ndarray of int
        Labels, already haloed: its voxel ``(0, 0, 0)`` is voxel ``offset`` of
        the volume (which may be ``-1``: the background padding).
    offset : (3,) ints
        Index of the block's first voxel in the volume, in voxels.
    labels : iterable of int, optional
        Labels to extract; default every label ``>= 1`` present in the block.

    Returns
    -------
    dict
        ``{label: (verts, faces, normals, euler8)}``: verts ``(V, 3)`` float32
        in volume voxel indices ``(iz, iy, ix)``, at grid-edge midpoints (exact
        in float32), unique and sorted; faces ``(F, 3)`` int32, wound so that
        the face normals point out of the label; normals ``(V, 3)`` float32,
        outward gradient normals; ``euler8``: eight times the block's share of
        the 6-connected voxel Euler number (see :func:`voxel_euler8`). Labels
        whose mask is uniform in the block are left out.

    Examples
    --------
    >>> b = np.zeros((4, 4, 4), np.uint32); b[1:3, 1:3, 1:3] = 2
    >>> v, f, n, e8 = label_surface_pieces(b, offset=(0, 0, 0))[2]
    >>> float(v.min()), float(v.max()), len(f), e8 // 8
    (0.5, 2.5, 44, 1)
    """
    from skimage.measure import marching_cubes

    block = np.asarray(block)
    if block.size == 0:
        return {}
    wanted = None if labels is None else {int(v) for v in labels}
    out: dict[int, Piece] = {}
    off = np.asarray(offset, dtype=np.float64)
    for lab, box in sorted(_label_boxes(block, wanted).items()):
        # crop to the label's bounding box plus one background voxel: the cubes
        # left out are all background and carry no triangles
        lo = [max(sl.start - 1, 0) for sl in box]
        hi = [min(sl.stop + 1, s) for sl, s in zip(box, block.shape, strict=True)]
        sub = block[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] == lab
        if min(sub.shape) < 2:
            continue
        verts, faces, normals, euler8 = _tile_pieces(sub, marching_cubes)
        if not verts:
            if euler8:
                out[lab] = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                            np.zeros((0, 3), np.float32), euler8)
            continue
        v, f, n, _ = weld([(np.concatenate(verts), np.concatenate(faces), np.concatenate(normals), 0)])
        v = v + (off + np.asarray(lo, dtype=np.float64))
        out[lab] = (v.astype(np.float32), f.astype(np.int32), n.astype(np.float32), euler8)
    return out


_EULER_WEIGHTS = np.array([[[128, 32], [64, 16]], [[8, 2], [4, 1]]], dtype=np.int64)

_euler_coefs: np.ndarray | None = None


def _euler_table() -> np.ndarray:
    """Euler contribution of each of the 256 2×2×2 configurations, indexed by the codes below."""
    global _euler_coefs
    if _euler_coefs is None:
        from skimage.measure._regionprops_utils import EULER_COEFS3D_26

        _euler_coefs = np.asarray(EULER_COEFS3D_26, dtype=np.int64)[::-1].copy()
    return _euler_coefs


def voxel_euler8(mask: np.ndarray) -> int:
    """Eight times the Euler number that the 2×2×2 windows of ``mask`` contribute.

    The Euler number of a 6-connected voxel object is a sum of local terms, one
    per marching cube (Ohser et al. 2002; scikit-image's ``euler_number`` with
    ``connectivity=1``, whose table this uses); summing the terms of the cubes
    each chunk owns gives the whole volume's number times eight. Uniform
    windows (all inside or all outside) contribute nothing.

    Parameters
    ----------
    mask : (Z, Y, X) bool

    Returns
    -------
    int

    Examples
    --------
    >>> m = np.zeros((5, 5, 5), bool); m[1:4, 1:4, 1:4] = True; m[2, 2, 2] = False
    >>> voxel_euler8(m) // 8
    2
    """
    m = np.asarray(mask, dtype=bool).view(np.uint8)
    if min(m.shape) < 2:
        return 0
    Z, Y, X = (s - 1 for s in m.shape)
    code = np.zeros((Z, Y, X), dtype=np.uint8)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                shift = int(_EULER_WEIGHTS[dz, dy, dx]).bit_length() - 1
                code |= m[dz:Z + dz, dy:Y + dy, dx:X + dx] << np.uint8(shift)
    counts = np.bincount(code.ravel(), minlength=256)
    return int(counts @ _euler_table())


def weld(
    pieces: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, int]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Merge surface pieces into one mesh, joining vertices at the same grid position.

    Parameters
    ----------
    pieces : sequence of (verts (V, 3), faces (F, 3), normals (V, 3), euler8)
        From :func:`label_surface_pieces` on the blocks of one volume (any
        float and int dtypes).

    Returns
    -------
    verts : (V, 3) float64
        Unique vertices, sorted lexicographically by position (voxel indices).
    faces : (F, 3) int64
        Faces into ``verts`` (a cube belongs to one chunk: no face is made twice).
    normals : (V, 3) float64
    euler : int
        The 6-connected voxel object's Euler number (the pieces' sum / 8).
    """
    euler8 = sum(int(p[3]) for p in pieces)
    pieces = [p for p in pieces if len(p[1])]
    if not pieces:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), euler8 // 8
    verts = np.concatenate([np.asarray(p[0], dtype=np.float64) for p in pieces])
    normals = np.concatenate([np.asarray(p[2], dtype=np.float64) for p in pieces])
    starts = np.cumsum([0] + [len(p[0]) for p in pieces[:-1]])
    faces = np.concatenate([np.asarray(p[1], dtype=np.int64) + s for p, s in zip(pieces, starts, strict=True)])
    # vertices sit at grid-edge midpoints: twice a coordinate is an exact
    # integer >= -1 (the id of the grid edge); pack the three into one int64 key
    ij = np.rint(verts * 2.0).astype(np.int64) + 1
    span = ij.max(axis=0) + 1
    keys = (ij[:, 0] * span[1] + ij[:, 1]) * span[2] + ij[:, 2]
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    return verts[first], faces, normals[first], euler8 // 8


def merge_block_results(
    results: Iterable[Mapping[int, tuple[np.ndarray, np.ndarray, np.ndarray, int]]],
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """Weld every label's pieces from all blocks: ``{label: (verts, faces, normals, voxel_euler)}``."""
    by_label: dict[int, list] = {}
    for res in results:
        for lab, piece in res.items():
            by_label.setdefault(int(lab), []).append(piece)
    return {lab: weld(p) for lab, p in sorted(by_label.items())}


def block_regions(
    shape: Sequence[int], chunks: Sequence[Sequence[int]],
) -> list[tuple[tuple[slice, ...], tuple[tuple[int, int], ...], tuple[int, ...]]]:
    """Where each chunk's marching-cubes block comes from.

    Parameters
    ----------
    shape : (3,) ints
        Shape of the labels volume, in voxels.
    chunks : three sequences of ints
        Chunk sizes along each axis (dask's ``.chunks``), summing to ``shape``.

    Returns
    -------
    list of (region, pad, offset)
        ``region``: slices of the volume to read (the chunk plus :data:`HALO`
        voxel on its low side); ``pad``: background voxels to add before and
        after along each axis (at the volume's faces); ``offset``: index of the
        padded block's first voxel in the volume (``-1`` at the low face).

    Examples
    --------
    >>> [(r[0], p[0], o[0]) for r, p, o in block_regions((5, 1, 1), ((3, 2), (1,), (1,)))]
    [(slice(0, 3, None), (1, 0), -1), (slice(2, 5, None), (0, 1), 2)]
    """
    import itertools

    per_axis = []
    for n, c in zip(shape, chunks, strict=True):
        edges = np.cumsum((0, *c))
        axis = []
        for s, e in itertools.pairwise(edges.tolist()):
            lo = s - HALO
            axis.append((slice(max(lo, 0), e), (max(-lo, 0), 1 if e == n else 0), lo))
        per_axis.append(axis)
    out = []
    for combo in itertools.product(*per_axis):
        out.append((tuple(a[0] for a in combo), tuple(a[1] for a in combo), tuple(a[2] for a in combo)))
    return out


def extract_block(
    region: np.ndarray,
    *,
    pad: Sequence[tuple[int, int]],
    offset: Sequence[int],
    labels: Iterable[int] | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """Pad one region (see :func:`block_regions`) with background and extract its pieces."""
    block = np.pad(np.asarray(region), [tuple(p) for p in pad], mode="constant", constant_values=0)
    return label_surface_pieces(block, offset=offset, labels=labels)


def block_chunks(
    shape: Sequence[int], stored: Sequence[int], *, minimum: int = MIN_BLOCK,
) -> tuple[tuple[int, ...], ...]:
    """Chunks (dask's ``.chunks`` form) of the marching-cubes blocks of a stored volume.

    Each block edge is the smallest multiple of the stored chunk edge that is
    at least ``minimum`` voxels (or the whole axis), so that a block reads
    whole stored chunks (plus the :data:`HALO` plane of its low neighbours) and
    a task's work is large next to the scheduler's cost of running it.

    Parameters
    ----------
    shape : (3,) ints
        Shape of the volume.
    stored : (3,) ints
        Chunk shape of the stored (zarr) array.
    minimum : int
        Smallest block edge, voxels.

    Returns
    -------
    tuple of three tuples of int

    Examples
    --------
    >>> block_chunks((300, 64, 100), (32, 64, 200))
    ((128, 128, 44), (64,), (100,))
    """
    out = []
    for n, c in zip(shape, stored, strict=True):
        n, c = int(n), max(1, int(c))
        b = min(n, c * -(-int(minimum) // c)) if n else 1
        out.append(tuple([b] * (n // b) + ([n % b] if n % b else [])) if n else (0,))
    return tuple(out)


def read_region(source, region: Sequence[slice], pad: Sequence[tuple[int, int]]) -> np.ndarray:
    """One block of a stored volume with its background padding (see :func:`block_regions`).

    Parameters
    ----------
    source : str or array-like
        Path of a zarr array (opened read-only here, in the worker) or anything
        sliceable into NumPy (a zarr or NumPy array).
    region : three slices
    pad : three (before, after) pairs

    Returns
    -------
    ndarray
    """
    if isinstance(source, str):
        import zarr

        source = zarr.open_array(source, mode="r")
    region = tuple(region)
    inner = tuple(r.stop - r.start for r in region)
    if not any(a or b for a, b in pad):
        return np.ascontiguousarray(source[region])
    out = np.zeros(tuple(s + a + b for s, (a, b) in zip(inner, pad, strict=True)), dtype=source.dtype)
    out[tuple(slice(a, a + s) for s, (a, _) in zip(inner, pad, strict=True))] = source[region]
    return out


def extract_stored_block(
    source,
    region: Sequence[slice],
    *,
    pad: Sequence[tuple[int, int]],
    offset: Sequence[int],
    labels: Iterable[int] | None = None,
) -> dict[int, Piece]:
    """Read one block with its halo straight from the store and extract its pieces.

    The task of one block in :func:`surface_tasks`: it reads only the voxels it
    needs (no sliced, overlapping dask chunks travel between workers) and
    returns compact pieces (float32 vertices, int32 faces).

    Parameters
    ----------
    source : str or array-like
        See :func:`read_region`.
    region, pad, offset
        One entry of :func:`block_regions`.
    labels : iterable of int, optional
        See :func:`label_surface_pieces`.

    Returns
    -------
    dict
        See :func:`label_surface_pieces`.
    """
    return label_surface_pieces(read_region(source, region, pad), offset=offset, labels=labels)


def surface_tasks(
    source,
    shape: Sequence[int],
    chunks: Sequence[Sequence[int]],
    *,
    labels: Iterable[int] | None = None,
) -> list:
    """One dask task per block, each reading its block from ``source``.

    Compute them (``StageContext.compute`` in a stage, or a distributed
    client) and weld their results with :func:`merge_block_results`.

    Parameters
    ----------
    source : str or array-like
        Path of a zarr array (best: each worker opens it) or an array.
    shape : (3,) ints
        Shape of the volume.
    chunks : three sequences of int
        Block chunks, e.g. from :func:`block_chunks`.
    labels : iterable of int, optional
        Labels to extract (default: all ``>= 1``).

    Returns
    -------
    list of dask.delayed.Delayed
    """
    from dask import delayed

    labels = None if labels is None else [int(v) for v in labels]
    task = delayed(extract_stored_block, pure=True)
    return [task(source, r, pad=p, offset=o, labels=labels) for r, p, o in block_regions(shape, chunks)]
