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
along each axis, and the Lewiner case tables depend on its eight values
only. A block (a whole number of stored chunks, padded with background where
it touches the volume's faces) triangulates every cube that lies inside it,
reading nothing but its own chunks. The cubes that straddle two or more
blocks are the *seams*: each block also returns its six boundary planes, and
:func:`merge_block_results` assembles the seams from them -- one slab two
voxels thick per seam, the cubes crossing a z-seam first, then those crossing
only a y-seam, then those crossing only an x-seam -- and triangulates them
with the same kernel. Every cube is then triangulated exactly once, with the
same eight values as in a single-volume extraction: the union of the pieces
is the single-volume surface. Vertices on a seam are made by both sides;
:func:`weld` merges them by their exact position on the grid edge.
The same argument makes the triangulation a table of the 256 corner
configurations of a binary cube, which :mod:`.mcubes` builds from
scikit-image once and applies in one compiled pass per label.

Parallel extraction (:func:`surface_tasks`): one task per block of
:func:`block_chunks` (whole stored chunks, at least :data:`MIN_BLOCK` voxels a
side), which reads its block straight from the zarr store -- no halo, so no
neighbouring chunk is decompressed for one plane -- and returns compact
pieces (float32 vertices, int32 faces) and its boundary planes;
:func:`merge_block_results` triangulates the seams and welds.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from . import mcubes

#: iso-level: ties on binary masks resolve as "not joined" (see the module docstring)
LEVEL = 0.5 + 1e-3



#: smallest block edge (voxels) of :func:`block_chunks`: big enough that the
#: scheduler's per-task cost is small next to the work of a block
MIN_BLOCK = 128

Piece = tuple[np.ndarray, np.ndarray, np.ndarray, int]


def _label_boxes(block: np.ndarray, wanted: set[int] | None) -> dict[int, tuple[slice, ...]]:
    """Bounding box of each wanted label ``>= 1`` present in ``block`` (one compiled pass)."""
    lo_val, hi_val = block.min(), block.max()
    if hi_val < 1 or lo_val == hi_val:  # one label everywhere: no surface crosses this block
        return {}
    top = int(hi_val) if wanted is None else min(int(hi_val), max(wanted, default=0))
    if top < 1:
        return {}
    if top >= 1 << 22:  # labels too large for a table indexed by label: one pass per label
        from scipy import ndimage

        values = [int(v) for v in np.unique(block) if v >= 1 and (wanted is None or int(v) in wanted)]
        return {v: ndimage.find_objects((block == v).view(np.uint8))[0] for v in values}
    boxes = mcubes.label_boxes(block, top)
    return boxes if wanted is None else {v: b for v, b in boxes.items() if v in wanted}


def label_surface_pieces(
    block: np.ndarray,
    *,
    offset: Sequence[int],
    labels: Iterable[int] | None = None,
) -> dict[int, Piece]:
    """Marching cubes (Lewiner) of each label's mask in one block.

    Each label is cropped to its bounding box in the block (found for all the
    labels in one pass) and extracted by :func:`.mcubes.march_label`, whose
    triangles are scikit-image's Lewiner triangles of the same cubes.

    Parameters
    ----------
    block : (Z, Y, X) ndarray of int
        Labels, already padded: its voxel ``(0, 0, 0)`` is voxel ``offset`` of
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
        in float32), unique; faces ``(F, 3)`` int32, wound so that
        the face normals point out of the label; normals ``(V, 3)`` float32,
        outward normals from the voxels (see :func:`.mcubes.march_label`);
        ``euler8``: eight times the block's share of the 6-connected voxel
        Euler number (see :func:`voxel_euler8`). Labels whose mask is uniform
        in the block are left out.

    Examples
    --------
    >>> b = np.zeros((4, 4, 4), np.uint32); b[1:3, 1:3, 1:3] = 2
    >>> v, f, n, e8 = label_surface_pieces(b, offset=(0, 0, 0))[2]
    >>> float(v.min()), float(v.max()), len(f), e8 // 8
    (0.5, 2.5, 44, 1)
    """
    block = np.asarray(block)
    if block.size == 0:
        return {}
    wanted = None if labels is None else {int(v) for v in labels}
    out: dict[int, Piece] = {}
    off = np.asarray(offset, dtype=np.float64)
    table = _euler_table()
    for lab, box in sorted(_label_boxes(block, wanted).items()):
        # crop to the label's bounding box plus one background voxel: the cubes
        # left out are all background and carry no triangles
        lo = [max(sl.start - 1, 0) for sl in box]
        hi = [min(sl.stop + 1, s) for sl, s in zip(box, block.shape, strict=True)]
        sub = block[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        if min(sub.shape) < 2:
            continue
        v, f, n, euler8 = mcubes.march_label(sub, lab, level=LEVEL, euler_table=table)
        if len(f) == 0 and not euler8:
            continue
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


@dataclass
class BlockResult:
    """What one block's task returns: its pieces, and what its seams need.

    ``offset`` and ``shape`` place the padded block in the volume (voxel
    indices, ``-1`` for the background padding at a low face); ``planes`` are
    its first and last planes along z, y and x, in that order.
    """

    offset: tuple[int, int, int]
    shape: tuple[int, int, int]
    pieces: dict[int, Piece]
    planes: tuple[np.ndarray, ...]


def _planes(block: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(p) for p in (
        block[0], block[-1], block[:, 0], block[:, -1], block[:, :, 0], block[:, :, -1]))


def _seam_slabs(results: Sequence[BlockResult]):
    """The seams between blocks, as ``(slab, offset)``: every straddling cube exactly once.

    A cube straddling a z-seam belongs to that seam's slab (two voxels thick in
    z, the whole padded y-x extent); one straddling a y-seam but no z-seam to
    that seam's slab within one z-block; one straddling only an x-seam to that
    seam's slab within one (z, y) block.
    """
    if not results:
        return
    starts = [sorted({r.offset[a] for r in results}) for a in range(3)]
    lo = [s[0] for s in starts]
    hi = [max(r.offset[a] + r.shape[a] for r in results) for a in range(3)]
    ends = [starts[a][1:] + [hi[a]] for a in range(3)]
    dtype = results[0].planes[0].dtype

    def place(slab, slab_off, r, axis, side, plane):
        # copy block r's boundary plane into the slab: ``side`` 0/1 is the
        # slab's layer along ``axis``; the plane spans r's extent in the others
        index = [slice(None)] * 3
        index[axis] = side
        for b in range(3):
            if b != axis:
                index[b] = slice(r.offset[b] - slab_off[b], r.offset[b] - slab_off[b] + r.shape[b])
        slab[tuple(index)] = plane

    for axis in range(3):
        outer = [list(zip(starts[b], ends[b], strict=True)) for b in range(axis)]
        for seam in starts[axis][1:]:
            for cell in itertools.product(*outer):
                off = [c[0] for c in cell] + [seam - 1] + lo[axis + 1:]
                shape = [c[1] - c[0] for c in cell] + [2] + [hi[b] - lo[b] for b in range(axis + 1, 3)]
                slab = np.zeros(shape, dtype=dtype)
                for r in results:
                    if any(r.offset[b] != cell[b][0] for b in range(axis)):
                        continue
                    if r.offset[axis] + r.shape[axis] == seam:
                        place(slab, off, r, axis, 0, r.planes[2 * axis + 1])
                    elif r.offset[axis] == seam:
                        place(slab, off, r, axis, 1, r.planes[2 * axis])
                yield slab, tuple(off)


def merge_block_results(
    results: Iterable[BlockResult],
    *,
    labels: Iterable[int] | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """Triangulate the seams between the blocks, then weld every label's pieces.

    Parameters
    ----------
    results : iterable of BlockResult
        From :func:`extract_block` or :func:`extract_stored_block`, one per
        block of one block grid (:func:`block_regions`).
    labels : iterable of int, optional
        Labels to extract at the seams (default: all ``>= 1``); pass the
        blocks' selection.

    Returns
    -------
    dict
        ``{label: (verts, faces, normals, voxel_euler)}``, see :func:`weld`.
    """
    results = list(results)
    by_label: dict[int, list] = {}
    pieces = [r.pieces for r in results]
    pieces += [label_surface_pieces(slab, offset=off, labels=labels) for slab, off in _seam_slabs(results)]
    for res in pieces:
        for lab, piece in res.items():
            by_label.setdefault(int(lab), []).append(piece)
    return {lab: weld(p) for lab, p in sorted(by_label.items())}


def block_regions(
    shape: Sequence[int], chunks: Sequence[Sequence[int]],
) -> list[tuple[tuple[slice, ...], tuple[tuple[int, int], ...], tuple[int, ...]]]:
    """Where each block comes from, and its background padding.

    Parameters
    ----------
    shape : (3,) ints
        Shape of the labels volume, in voxels.
    chunks : three sequences of ints
        Block sizes along each axis (dask's ``.chunks``), summing to ``shape``.

    Returns
    -------
    list of (region, pad, offset)
        ``region``: slices of the volume to read (the block: no halo);
        ``pad``: background voxels to add before and after along each axis
        (one at the volume's faces); ``offset``: index of the padded block's
        first voxel in the volume (``-1`` at the low face).

    Examples
    --------
    >>> [(r[0], p[0], o[0]) for r, p, o in block_regions((5, 1, 1), ((3, 2), (1,), (1,)))]
    [(slice(0, 3, None), (1, 0), -1), (slice(3, 5, None), (0, 1), 3)]
    """
    per_axis = []
    for n, c in zip(shape, chunks, strict=True):
        edges = np.cumsum((0, *c)).tolist()
        per_axis.append([(slice(s, e), (int(s == 0), int(e == n)), s - int(s == 0))
                         for s, e in itertools.pairwise(edges)])
    return [(tuple(a[0] for a in combo), tuple(a[1] for a in combo), tuple(a[2] for a in combo))
            for combo in itertools.product(*per_axis)]


def _block_result(block: np.ndarray, offset: Sequence[int], labels: Iterable[int] | None) -> BlockResult:
    return BlockResult(tuple(int(o) for o in offset), tuple(int(s) for s in block.shape),
                       label_surface_pieces(block, offset=offset, labels=labels), _planes(block))


def extract_block(
    region: np.ndarray,
    *,
    pad: Sequence[tuple[int, int]],
    offset: Sequence[int],
    labels: Iterable[int] | None = None,
) -> BlockResult:
    """Pad one region (see :func:`block_regions`) with background and extract its pieces."""
    block = np.pad(np.asarray(region), [tuple(p) for p in pad], mode="constant", constant_values=0)
    return _block_result(block, offset, labels)


def block_chunks(
    shape: Sequence[int], stored: Sequence[int], *, minimum: int = MIN_BLOCK,
) -> tuple[tuple[int, ...], ...]:
    """Chunks (dask's ``.chunks`` form) of the marching-cubes blocks of a stored volume.

    Each block edge is the smallest multiple of the stored chunk edge that is
    at least ``minimum`` voxels (or the whole axis), so that a block reads
    whole stored chunks and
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
    """Read one block straight from the store and extract its pieces.

    The task of one block in :func:`surface_tasks`: it reads only its own
    voxels (no halo, no sliced dask chunks travelling between workers) and
    returns compact pieces (float32 vertices, int32 faces) and its planes.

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
    BlockResult
    """
    return _block_result(read_region(source, region, pad), offset, labels)


def surface_tasks(
    source,
    shape: Sequence[int],
    chunks: Sequence[Sequence[int]],
    *,
    labels: Iterable[int] | None = None,
) -> list:
    """One dask task per block, each reading its block from ``source``.

    Compute them (``StageContext.compute`` in a stage, or a distributed
    client) and weld their results with :func:`merge_block_results` (with the
    same ``labels``).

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
