"""Chunked connected components and what is built on them: hole filling, slices filled, fragments dropped.

Each chunk is labelled in one pass that also stores its border planes, sizes
and tables (:func:`label_chunks`, :class:`Labelled`); labels are joined across
chunk faces with union-find (:func:`chunk_pairs`, :func:`union_lut`,
:func:`components`): exact up to numbering. :func:`fill_holes`,
:func:`fill_slices` and :func:`drop_fragments` equal their single-array
kernels exactly.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Sequence

import dask
import dask.array as da
import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..kernels.segment import morphology
from ..kernels.segment import watershed as ws
from .executor import Executor, _block_regions, _chunk_starts, slabs_of

CROSS_3D = ndi.generate_binary_structure(3, 1)


def _label_block(mask, *, structure):
    lab, _ = ndi.label(mask, structure=structure)
    return lab


class Labelled:
    """Labels numbered per chunk (1..k in each), stored in zarr with each chunk's six border planes.

    ``local`` holds the chunk's own numbers (int32); label ``l`` of chunk
    ``c`` is ``l + offsets[c]`` over the array, 1..n. The border planes sit in
    one zarr per axis, ``(chunks along the axis, 2, cross-section)``: entry
    ``[i, 0]`` is the lower face of the i-th row of chunks, ``[i, 1]`` its upper
    face, so a task reads whole cross-sections at a chunk boundary without
    reading the chunks. ``sizes`` are the voxels of each label (0: the rest)
    and ``summaries`` what the caller's ``summary`` returned per chunk.
    """

    def __init__(self, local, offsets, n, sizes, planes, summaries, path=None):
        self.local, self.offsets, self.n, self.sizes = local, offsets, n, sizes
        self.planes, self.summaries, self.path = planes, summaries, path

    def lookup(self, table: np.ndarray, dtype=None) -> da.Array:
        """``table[label]`` for every voxel (``table[0]`` for the background), lazily."""
        table = np.asarray(table)
        return self.local.map_blocks(_lookup_block, offsets=self.offsets, table=table,
                                     dtype=table.dtype if dtype is None else dtype)

    def numbered(self) -> da.Array:
        """The labels 1..n over the array (int64), lazily."""
        return self.lookup(np.arange(self.n + 1, dtype=np.int64))

    def source(self, table: np.ndarray) -> LabelSource:
        """``table[label]`` as tasks read it in boxes (:meth:`LabelSource.box`), without a pass that stores it."""
        return LabelSource(self.path, self.offsets, self.local.chunks, np.asarray(table))


class LabelSource:
    """``table[label]`` of a :class:`Labelled`, read by a task in any box straight from the chunk labels' zarr.

    What a task is sent is small (a path, the chunks' offsets, the table), so
    a look-up that is read a few times need not be written as an array of its own.
    """

    def __init__(self, path: str, offsets: np.ndarray, chunks, table: np.ndarray):
        self.path, self.offsets, self.chunks, self.table = path, offsets, chunks, table
        self.dtype = table.dtype

    def box(self, lo, hi) -> np.ndarray:
        """``table[label]`` over the box [lo, hi) (read chunk by chunk, each numbered with its offset)."""
        import zarr

        arr = zarr.open_array(self.path, mode="r")
        starts = _chunk_starts(self.chunks)
        out = np.zeros(tuple(int(b - a) for a, b in zip(lo, hi, strict=True)), dtype=self.table.dtype)
        ranges = [range(int(np.searchsorted(starts[a], lo[a], side="right") - 1),
                        int(np.searchsorted(starts[a], hi[a] - 1, side="right"))) for a in range(3)]
        for q in itertools.product(*ranges):
            qlo = [max(lo[a], starts[a][q[a]]) for a in range(3)]
            qhi = [min(hi[a], starts[a][q[a]] + self.chunks[a][q[a]]) for a in range(3)]
            part = arr[tuple(slice(x, y) for x, y in zip(qlo, qhi, strict=True))]
            off = int(self.offsets[q])
            out[tuple(slice(x - l_, y - l_) for x, y, l_ in zip(qlo, qhi, lo, strict=True))] = \
                self.table[np.where(part > 0, part.astype(np.int64) + off, 0)]
        return out


def _lookup_block(local, *, offsets, table, block_info=None):
    off = int(offsets[tuple(block_info[0]["chunk-location"])])
    return table[np.where(local > 0, local.astype(np.int64) + off, 0)]


def _label_task(block, loc, region, *, label, summary, path, planes):
    import zarr

    block = np.asarray(block)
    lab = label(block)
    if lab.size and int(lab.max()) >= 2**31:
        raise ValueError("label_chunks: a chunk holds 2**31 labels or more")
    lab = lab.astype(np.int32)
    zarr.open_array(path, mode="r+")[region] = lab
    for a, p in enumerate(planes or ()):
        arr = zarr.open_array(p, mode="r+")
        cross = tuple(r for b, r in enumerate(region) if b != a)
        arr[(loc[a], 0, *cross)] = np.take(lab, 0, axis=a)
        arr[(loc[a], 1, *cross)] = np.take(lab, -1, axis=a)
    counts = np.bincount(lab.ravel())
    return counts, (summary(block, lab) if summary else None)


def label_chunks(arr: da.Array, ex: Executor, *, label: Callable[[np.ndarray], np.ndarray], name: str,
                 planes: bool = True, summary: Callable | None = None) -> Labelled:
    """Label every chunk of ``arr`` with ``label`` (block -> int labels 1..k, 0 background) in one compute.

    Each task writes its labels and border planes and returns its counts (and
    ``summary(block, labels)``); the offsets that number the labels over the
    array follow from the counts.
    """
    if arr.ndim != 3:
        raise ValueError("label_chunks: needs a (Z, Y, X) array")
    # zarr chunks on every block boundary (a ragged last block is a partial zarr chunk, not a divisor)
    stored = tuple(math.gcd(*c[:-1]) if len(c) > 1 else c[0] for c in arr.chunks)
    path = ex.create(name, arr.shape, stored, np.int32)
    plane_paths = None
    if planes:
        plane_paths = []
        for a in range(3):
            others = [b for b in range(3) if b != a]
            plane_paths.append(ex.create(f"{name}-planes{a}", (arr.numblocks[a], 2, *(arr.shape[b] for b in others)),
                                         (1, 1, *(stored[b] for b in others)), np.int32))
    locs = list(np.ndindex(*arr.numblocks))
    tasks = [dask.delayed(_label_task)(b, loc, r, label=label, summary=summary, path=path, planes=plane_paths)
             for b, loc, r in zip(arr.to_delayed().ravel(), locs, _block_regions(arr.chunks), strict=True)]
    results = ex.compute(tasks)
    k = np.array([len(c) - 1 for c, _ in results], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(k)[:-1]]).reshape(arr.numblocks)
    sizes_ = np.concatenate([[sum(int(c[0]) for c, _ in results)]] + [c[1:] for c, _ in results]).astype(np.int64)
    local = ex.adopt(path, arr.chunks)
    return Labelled(local, offsets, int(k.sum()), sizes_, plane_paths, [s for _, s in results], path=path)


def _plane_pairs_task(*, lower, upper, shifts):
    """Distinct pairs of labels facing each other between two cross-sections (labels > 0)."""
    offsets = itertools.product((-1, 0, 1), repeat=2) if shifts else [(0, 0)]
    found = []
    for d0, d1 in offsets:
        sa = tuple(slice(max(0, -d), lower.shape[k] - max(0, d)) for k, d in enumerate((d0, d1)))
        sb = tuple(slice(max(0, d), lower.shape[k] + min(0, d)) for k, d in enumerate((d0, d1)))
        pa, pb = lower[sa], upper[sb]
        both = (pa > 0) & (pb > 0)
        if both.any():
            found.append(distinct_pairs(pa[both], pb[both]))
    if not found:
        return np.zeros((0, 2), dtype=np.int64)
    return distinct_pairs(*np.concatenate(found).T)


def _cross_section(planes, offsets, a: int, i: int, side: int, chunks) -> np.ndarray:
    """The i-th row of chunks' face ``side`` along axis ``a``, numbered over the array (int64)."""
    import zarr

    plane = zarr.open_array(planes[a], mode="r")[i, side].astype(np.int64)
    off = np.take(offsets, i, axis=a)
    others = [b for b in range(3) if b != a]
    off = np.repeat(np.repeat(off, chunks[others[0]], axis=0), chunks[others[1]], axis=1)
    return np.where(plane > 0, plane + off, 0)


def _boundary_task(planes, offsets, a, i, chunks, *, shifts):
    return _plane_pairs_task(lower=_cross_section(planes, offsets, a, i, 1, chunks),
                             upper=_cross_section(planes, offsets, a, i + 1, 0, chunks), shifts=shifts)


def _outer_task(planes, offsets, a, chunks):
    ends = (_cross_section(planes, offsets, a, 0, 0, chunks),
            _cross_section(planes, offsets, a, len(chunks[a]) - 1, 1, chunks))
    return np.unique(np.concatenate([e.ravel() for e in ends]))


def chunk_pairs(lab: Labelled, ex: Executor, *, shifts: bool, axes: Sequence[int] = (0, 1, 2),
                border: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Pairs of labels that touch across chunk boundaries, from the border planes: ((P, 2) int64, border labels).

    With ``shifts`` the pairs include diagonal neighbours (26-connectivity),
    else only voxels facing each other. With ``border`` the labels on the
    array's outer faces come too (else None). Each boundary is one task.
    """
    chunks = lab.local.chunks
    tasks = [dask.delayed(_boundary_task)(lab.planes, lab.offsets, a, i, chunks, shifts=shifts)
             for a in axes for i in range(len(chunks[a]) - 1)]
    if border:
        tasks += [dask.delayed(_outer_task)(lab.planes, lab.offsets, a, chunks) for a in range(3)]
    out = ex.compute(tasks) if tasks else []
    found = out[: len(out) - 3] if border else out
    pairs = distinct_pairs(*np.concatenate(found).T) if found else np.zeros((0, 2), dtype=np.int64)
    return pairs, (np.unique(np.concatenate(out[-3:])) if border else None)


def distinct_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The distinct rows of ``(a, b)`` (labels >= 0), sorted: (P, 2) int64."""
    a = np.asarray(a, dtype=np.int64).ravel()
    b = np.asarray(b, dtype=np.int64).ravel()
    if not len(a):
        return np.zeros((0, 2), dtype=np.int64)
    if max(int(a.max()), int(b.max())) < 2**31:
        key = np.unique((a << 32) | b)
        return np.stack([key >> 32, key & 0xFFFFFFFF], axis=1)
    return np.unique(np.stack([a, b], axis=1), axis=0)


def union_lut(n: int, pairs: np.ndarray) -> tuple[np.ndarray, int]:
    """Union-find over ``pairs`` of labels 1..n: (LUT from label to component 1..k, k)."""
    if len(pairs):
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n + 1, n + 1))
    else:
        graph = coo_matrix((n + 1, n + 1))
    _, comp = connected_components(graph, directed=False)
    # number the components 1..k by their smallest label (a stable, chunk-independent order)
    lut = np.zeros(n + 1, dtype=np.int64)
    seen: dict[int, int] = {}
    for lab in range(1, n + 1):
        lut[lab] = seen.setdefault(int(comp[lab]), len(seen) + 1)
    return lut, len(seen)


def components(mask: da.Array, ex: Executor, *, structure: np.ndarray = ws.FULL_3D,
               name: str = "components", summary: Callable | None = None) -> tuple[Labelled, np.ndarray, int]:
    """Chunked connected components of ``mask``: (the chunks' labels, the LUT joining them, k).

    ``lab.lookup(lut)`` gives labels 1..k numbered by their smallest chunk label
    (chunk-independent up to renumbering); ``np.bincount(lut, lab.sizes)`` their sizes;
    ``lab.summaries`` what ``summary(block, chunk labels)`` returned per chunk.
    """
    lab = label_chunks(mask, ex, label=functools.partial(_label_block, structure=structure), name=name,
                       summary=summary)
    pairs, _ = chunk_pairs(lab, ex, shifts=bool(structure.sum() > 7))
    lut, k = union_lut(lab.n, pairs)
    return lab, lut, k


def fill_holes(mask: da.Array, ex: Executor, *, mode: str) -> da.Array:
    """Chunked :func:`.morphology.fill_holes` (6-connected background in 3D; per slice in 2D)."""
    if mode == "2d":
        if mask.chunks[1] != (mask.shape[1],) or mask.chunks[2] != (mask.shape[2],):
            raise ValueError("2d hole filling needs chunks holding whole slices")
        return mask.map_blocks(morphology.fill_holes, mode="2d", dtype=bool)
    bg = label_chunks(~mask, ex, label=functools.partial(_label_block, structure=CROSS_3D), name="background")
    pairs, border = chunk_pairs(bg, ex, shifts=False, border=True)
    lut, k = union_lut(bg.n, pairs)
    outside = np.zeros(k + 1, dtype=bool)
    outside[lut[border]] = True
    outside[0] = True
    return mask | bg.lookup(~outside[lut])


def _hole_block(codes, *, structure):
    return _label_block(codes > 0, structure=structure)


def _lifted_summary(codes, lab):
    return np.bincount(lab[codes == 2], minlength=int(lab.max(initial=0)) + 1)


def lifted_holes(mask: da.Array, filled: da.Array, grey: da.Array, volume: da.Array, ex: Executor, *,
                 radius: int) -> da.Array:
    """Chunked :func:`.morphology.lifted_holes`: exact. The holes are labelled over the array in one pass that
    also counts, per chunk label, the voxels that the closing lifted."""
    codes = (filled & ~mask).astype(np.uint8) * (1 + (grey > volume)).astype(np.uint8)
    lab = label_chunks(codes, ex, label=functools.partial(_hole_block, structure=CROSS_3D), name="holes",
                       summary=_lifted_summary)
    pairs, _ = chunk_pairs(lab, ex, shifts=False)
    lut, k = union_lut(lab.n, pairs)
    lifted_of = np.zeros(lab.n + 1)  # per chunk label
    for off, counts in zip(lab.offsets.ravel(), lab.summaries, strict=True):
        lifted_of[np.arange(1, len(counts)) + int(off)] = counts[1:]
    keep = morphology.kept_holes(np.bincount(lut, weights=lab.sizes, minlength=k + 1),
                                 np.bincount(lut, weights=lifted_of, minlength=k + 1), radius=radius)
    return mask | lab.lookup(keep[lut])


def fill_slices(extent: da.Array, envelope: da.Array, ex: Executor) -> da.Array:
    """Chunked :func:`.kernels.segment.watershed.fill_slices` on slabs of whole slices (both arrays persisted by ``ex``).

    The slabs are read straight from the scratch zarrs and the result goes
    back to the chunks of ``extent`` through the disk; a slab holds at most
    :data:`SLAB_BYTES` of int64 hole labels.
    """
    filled = da.map_blocks(ws.fill_slices, slabs_of(extent, ex), slabs_of(envelope, ex), dtype=bool)
    return ex.persist("extent", filled, chunks=tuple(c[0] for c in extent.chunks))


def drop_fragments(regions: da.Array, ex: Executor, *, min_size: int) -> tuple[da.Array, np.ndarray]:
    """Chunked :func:`.kernels.segment.peel.drop_fragments`: exact.

    Each chunk's pieces (face-connected voxels of one label) are numbered over
    the array, pieces of the same label that face each other across chunk
    faces are joined (union-find), and the joined pieces under ``min_size``
    voxels go. ``regions`` is read once, by the labelling (it need not be
    stored): what is kept is a look-up of the pieces, each of which knows its label.

    Returns
    -------
    (kept, sizes): the regions left (lazily) and the voxels of each label 0..max
    """
    pieces = label_chunks(regions, ex, label=_pieces_block, name="pieces", summary=_piece_labels)
    label_of = np.zeros(pieces.n + 1, dtype=np.int64)
    for off, (ids, labels) in zip(pieces.offsets.ravel(), pieces.summaries, strict=True):
        label_of[ids + off] = labels
    pairs, _ = chunk_pairs(pieces, ex, shifts=False)
    pairs = pairs[label_of[pairs[:, 0]] == label_of[pairs[:, 1]]] if len(pairs) else pairs
    lut, k = union_lut(pieces.n, pairs)
    joined = np.bincount(lut, weights=pieces.sizes, minlength=k + 1)
    keep = joined[lut] >= min_size
    keep[0] = False
    kept_sizes = np.bincount(label_of[keep], weights=pieces.sizes[keep], minlength=int(label_of.max()) + 1)
    kept_sizes[0] = pieces.sizes.sum() - kept_sizes[1:].sum()
    return pieces.lookup(np.where(keep, label_of, 0).astype(regions.dtype)), kept_sizes.astype(np.int64)


def _pieces_block(regions):
    from skimage.measure import label

    return label(regions, background=0, connectivity=1)


def _piece_labels(regions, pieces):
    both = distinct_pairs(pieces, regions)
    both = both[both[:, 0] > 0]
    return both[:, 0], both[:, 1]

