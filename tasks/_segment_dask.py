"""The chunk-parallel layer of the segment stage: thin dask wrappers of the segmentation kernels.

It wraps the NumPy kernels of :mod:`.kernels.morphology` and
:mod:`.kernels.watershed` (which know nothing of dask) so that the stage's
result equals :func:`.kernels.watershed.segment_array`'s on one array:

* local operators run with ``map_overlap``, ``boundary="none"`` and a halo
  derived from their footprint (:func:`.morphology.halo`): exact;
* histograms, sizes and tables are per-chunk counts summed (reductions): exact;
* grey-scale reconstruction iterates a per-chunk reconstruction with a
  one-voxel halo until no chunk changes (:func:`reconstruct_by_erosion`): exact,
  because every value read lies between the true result and the start, and a
  round without changes is a fixed point. Each round is one compute; only the
  chunks next to a changed border run again, they only propagate from their
  refreshed halo, and only changed chunks are written (two zarr buffers);
* the 3D markers (:func:`markers_3d`) are found on slabs of whole slices and
  linked with tables summed over slabs and slab faces: exact;
* connected components label each chunk, then join labels across chunk faces
  with union-find (:func:`components`): exact up to numbering;
* the watershed floods each chunk plus a halo of ``watershed_halo`` voxels
  from the global markers: an approximation, measured in the tests.

Intermediate arrays go to zarr under a scratch directory (:class:`Executor`),
so a worker holds a few chunks with their halos, never the volume.
"""

from __future__ import annotations

import itertools
import math
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

import dask
import dask.array as da
import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ctflow import paths

from .kernels import morphology, thresholds
from .kernels import watershed as ws

CROSS_3D = ndi.generate_binary_structure(3, 1)


#: bytes of int64 region labels in one slab of whole slices, at most
#: (32 slices of 256²; 8 slices of 512²)
SLAB_BYTES = 16 << 20


class Executor:
    """Where chunked work is computed and where its intermediates are stored.

    Parameters
    ----------
    root : directory for zarr scratch arrays (removed by :meth:`cleanup`)
    compute : ``compute(list_of_collections) -> list_of_results``; the stage
        passes ``ctx.compute``; the default is ``dask.compute``.
    """

    def __init__(self, root: str | Path, compute: Callable[[list], list] | None = None):
        self.root = paths.as_path(root) if isinstance(root, str) else root
        self.root.mkdir(parents=True, exist_ok=True)
        self._compute = compute or (lambda cs: list(dask.compute(*cs)))
        self._paths: dict[str, str] = {}

    def compute(self, collections: Sequence) -> list:
        return self._compute(list(collections))

    def batches(self, collections: Sequence, size: int = 4):
        """Compute ``collections`` a few at a time, yielding each result in order.

        For results that are consumed one by one (planes at chunk faces, say):
        their number grows with the volume, so computing them all at once would
        hold memory in proportion to the volume, not to a chunk.
        """
        collections = list(collections)
        for i in range(0, len(collections), size):
            yield from self._compute(collections[i:i + size])

    def persist(self, name: str, arr: da.Array, *, chunks: tuple[int, ...] | None = None) -> da.Array:
        """Write ``arr`` to zarr in the scratch directory; return it read back lazily.

        With ``chunks`` the result is read back in those (regular) chunks
        instead of ``arr``'s: the zarr chunks are then the common divisors of
        both, so each of ``arr``'s blocks writes whole zarr chunks and each
        block read back reads only its own bytes. That is a rechunk through
        the disk, whose memory is a block's, where ``arr.rechunk(chunks)`` would
        hold every block of ``arr`` that a row of new blocks touches.
        """
        stored = tuple(c[0] for c in arr.chunks)
        if chunks is not None:
            stored = tuple(math.gcd(a, b) for a, b in zip(stored, chunks, strict=True))
        path = self.create(name, arr.shape, stored, arr.dtype)
        regions = _block_regions(arr.chunks)
        writes = [dask.delayed(_write_block)(path, b, r) for b, r in zip(arr.to_delayed().ravel(), regions, strict=True)]
        self.compute(writes)
        out = da.from_zarr(path, chunks=arr.chunks if chunks is None else chunks)
        self._paths[out.name] = path
        return out

    def create(self, name: str, shape, chunks, dtype) -> str:
        """A new, empty scratch zarr array named after ``name`` (filled with 0): its path."""
        import zarr

        path = str(self.root / f"{name}-{uuid.uuid4().hex[:8]}.zarr")
        # scratch is written once and read a few times: uncompressed, it costs no codec time
        zarr.create_array(store=path, shape=shape, chunks=tuple(chunks), dtype=dtype, fill_value=0,
                          compressors=None, zarr_format=3)
        return path

    def adopt(self, path: str, chunks) -> da.Array:
        """A scratch zarr written by tasks of the caller's own, read back lazily (and dropped with the rest)."""
        out = da.from_zarr(path, chunks=chunks)
        self._paths[out.name] = path
        return out

    def path_of(self, arr: da.Array) -> str | None:
        """The scratch zarr that ``arr`` reads, when it is a persisted array."""
        return self._paths.get(arr.name)

    def drop(self, arr: da.Array) -> None:
        """Remove a persisted array's scratch files (when nothing reads it any more)."""
        path = self._paths.pop(arr.name, None)
        if path:
            paths.rmtree(paths.as_path(path))

    def cleanup(self) -> None:
        paths.rmtree(self.root)


def _block_regions(chunks) -> list[tuple[slice, ...]]:
    edges = []
    for c in chunks:
        starts = list(itertools.accumulate((0, *c)))
        edges.append([slice(a, b) for a, b in itertools.pairwise(starts)])
    return list(itertools.product(*edges))


def _write_block(path: str, block, region) -> int:
    import zarr

    zarr.open_array(path, mode="r+")[region] = block
    return 1


# ------------------------------------------------------------------ local operators


def grey_dilation(volume: da.Array, *, radius: int, mode: str) -> da.Array:
    """Chunked :func:`.morphology.grey_dilation` (halo: the footprint's radius)."""
    return da.map_overlap(morphology.grey_dilation, volume, depth=morphology.halo(radius, mode),
                          boundary="none", dtype=volume.dtype, radius=radius, mode=mode)


def gradient(volume: da.Array, *, mode: str) -> da.Array:
    """Chunked :func:`.morphology.morphological_gradient` (halo 1)."""
    return da.map_overlap(morphology.morphological_gradient, volume, depth=morphology.halo(1, mode),
                          boundary="none", dtype=np.float32, mode=mode)


def _erode(mask, *, radius, mode):
    return ndi.binary_erosion(mask, structure=morphology.footprint(radius, mode), border_value=1)


def erosion(mask: da.Array, *, radius: int, mode: str) -> da.Array:
    """Chunked binary erosion by a ball or disc (halo: the radius)."""
    if radius == 0:
        return mask
    return da.map_overlap(_erode, mask, depth=morphology.halo(radius, mode), boundary="none", dtype=bool,
                          radius=radius, mode=mode)


# ------------------------------------------------------------------ reconstruction


def _neighbours(loc, grid, mode):
    ranges = [(0,) if (mode == "2d" and a == 0) else (-1, 0, 1) for a in range(3)]
    for d in itertools.product(*ranges):
        q = tuple(int(x + dx) for x, dx in zip(loc, d, strict=True))
        if all(0 <= q[a] < grid[a] for a in range(3)):
            yield q


def _chunk_starts(chunks) -> list[list[int]]:
    """The first index of every chunk along each axis."""
    return [np.concatenate([[0], np.cumsum(c)[:-1]]).astype(int).tolist() for c in chunks]


def _box(loc, starts, chunks, depth, shape):
    """The chunk ``loc``'s region grown by ``depth`` (clipped to the array): (lo, hi) per axis."""
    lo = [max(0, starts[a][loc[a]] - depth[a]) for a in range(3)]
    hi = [min(shape[a], starts[a][loc[a]] + chunks[a][loc[a]] + depth[a]) for a in range(3)]
    return lo, hi


def _read_box(paths, latest, lo, hi, starts, chunks):
    """Read the box [lo, hi) chunk by chunk, each chunk from the buffer that holds its latest version."""
    import zarr

    arrays = [zarr.open_array(p, mode="r") for p in paths]
    out = None
    ranges = []
    for a in range(3):
        first = int(np.searchsorted(starts[a], lo[a], side="right") - 1)
        last = int(np.searchsorted(starts[a], hi[a] - 1, side="right") - 1)
        ranges.append(range(first, last + 1))
    for q in itertools.product(*ranges):
        qlo = [max(lo[a], starts[a][q[a]]) for a in range(3)]
        qhi = [min(hi[a], starts[a][q[a]] + chunks[a][q[a]]) for a in range(3)]
        part = arrays[latest.get(q, 0)][tuple(slice(x, y) for x, y in zip(qlo, qhi, strict=True))]
        if out is None:
            out = np.empty(tuple(h - x for x, h in zip(lo, hi, strict=True)), dtype=part.dtype)
        out[tuple(slice(x - l_, y - l_) for x, y, l_ in zip(qlo, qhi, lo, strict=True))] = part
    return out


def _recon_task(loc, *, paths, mask_path, latest, starts, chunks, shape, depth, mode, incremental):
    """One chunk, one round: reconstruct it with a halo read from the latest buffers; write it if it changed.

    With ``incremental`` the chunk's centre is already reconstructed against
    its old halo, so only the propagation from the halo runs (Vincent's FIFO
    phase). The chunk is written to the buffer that its neighbours do not read
    this round (the other one than its latest), so no read sees a half-written
    chunk. Returns the chunk, whether it changed and which of its 26 border
    regions (-1, 0, 1 per axis) changed.
    """
    import zarr

    lo, hi = _box(loc, starts, chunks, depth, shape)
    current = _read_box(paths, latest, lo, hi, starts, chunks)
    mask = zarr.open_array(mask_path, mode="r")[tuple(slice(x, y) for x, y in zip(lo, hi, strict=True))]
    c0 = [starts[a][loc[a]] - lo[a] for a in range(3)]
    centre = tuple(slice(c, c + chunks[a][loc[a]]) for a, c in enumerate(c0))
    seeds = None
    if incremental:
        seeds = np.ones(current.shape, dtype=bool)
        seeds[centre] = False
    new = morphology.reconstruct_by_erosion(current, mask, mode=mode, seeds=seeds)
    moved = new[centre] != current[centre]
    if not moved.any():
        return loc, False, ()
    target = 1 - latest.get(loc, 0)
    region = tuple(slice(starts[a][loc[a]], starts[a][loc[a]] + chunks[a][loc[a]]) for a in range(3))
    zarr.open_array(paths[target], mode="r+")[region] = new[centre]
    return loc, True, _moved_sides(moved, depth)


def _moved_sides(moved, depth):
    """The directions (dz, dy, dx) of the neighbours whose halo holds a changed voxel."""
    sides = []
    for d in itertools.product((-1, 0, 1), repeat=3):
        if d == (0, 0, 0) or any(d[a] and not depth[a] for a in range(3)):
            continue
        box = tuple(slice(None) if d[a] == 0 else (slice(0, depth[a]) if d[a] < 0 else slice(-depth[a], None))
                    for a in range(3))
        if moved[box].any():
            sides.append(d)
    return tuple(sides)


def _latest_block(*, paths, latest, block_info=None):
    import zarr

    loc = tuple(block_info[None]["chunk-location"])
    region = tuple(slice(a, b) for a, b in block_info[None]["array-location"])
    return zarr.open_array(paths[latest.get(loc, 0)], mode="r")[region]


def reconstruct_by_erosion(marker: da.Array, mask: da.Array, ex: Executor, *, mode: str,
                           max_rounds: int = 10_000) -> tuple[da.Array, int]:
    """Chunked grey-scale reconstruction by erosion: halo exchanges until nothing changes.

    The state lives in two zarr buffers. Each round is one compute: every
    active chunk reads itself and a one-voxel halo (from whichever buffer holds
    each chunk's latest version), reconstructs that box to convergence in
    memory, and writes its centre only if it changed. A round without changes
    is the fixed point; only the neighbours of chunks that changed run again.
    Every value read lies between the result and the start, whatever the
    order of the tasks, so the result equals the single-array one exactly.

    Returns
    -------
    (result, rounds): the result (reading the buffers lazily) and the number of rounds
    """
    mask_path = ex.path_of(mask)
    if mask_path is None:
        mask = ex.persist("mask", mask)
        mask_path = ex.path_of(mask)
    first = ex.persist("recon", da.maximum(marker, mask).astype(mask.dtype))
    paths = [ex.path_of(first), ex.create("recon-b", first.shape, (c[0] for c in first.chunks), first.dtype)]
    chunks = first.chunks
    starts = _chunk_starts(chunks)
    grid = first.numblocks
    depth = morphology.halo(1, mode)
    latest: dict[tuple[int, ...], int] = {}
    active = list(np.ndindex(*grid))
    for rounds in range(1, max_rounds + 1):
        tasks = [dask.delayed(_recon_task)(loc, paths=paths, mask_path=mask_path, latest=dict(latest),
                                           starts=starts, chunks=chunks, shape=first.shape, depth=depth, mode=mode,
                                           incremental=rounds > 1,
                                           dask_key_name=f"reconstruct-{rounds}-{'-'.join(map(str, loc))}-"
                                                         f"{uuid.uuid4().hex[:8]}")
                 for loc in active]
        results = [r for r in ex.compute(tasks) if r[1]]
        for loc, _, _ in results:
            latest[loc] = 1 - latest.get(loc, 0)
        if not results:
            out = da.map_blocks(_latest_block, paths=paths, latest=dict(latest), chunks=chunks,
                                dtype=first.dtype, name=f"reconstructed-{uuid.uuid4().hex}")
            return out, rounds
        # only the neighbours facing a changed border run again (a chunk's own
        # interior is at its fixed point for the halo it has seen)
        nxt = set()
        for loc, _, sides in results:
            for d in sides:
                q = tuple(int(x + dx) for x, dx in zip(loc, d, strict=True))
                if all(0 <= q[a] < grid[a] for a in range(3)):
                    nxt.add(q)
        active = sorted(nxt)
    raise RuntimeError(f"grey-scale reconstruction did not converge in {max_rounds} rounds")


# ------------------------------------------------------------------ reductions


def value_range(volume: da.Array, ex: Executor) -> tuple[float, float]:
    lo, hi = ex.compute([volume.min(), volume.max()])
    return float(lo), float(hi)


def _hist_block(values, where, *, edges):
    w = None if where is None else where
    return thresholds.histogram(values, edges, where=w)[None, None, None, :]


def histogram(values: da.Array, edges: np.ndarray, ex: Executor, where: da.Array | None = None) -> np.ndarray:
    """Counts of ``values`` (where ``where``) in the bins ``edges``, summed over chunks: (B,) int64."""
    nb = len(edges) - 1
    if where is None:
        parts = da.map_blocks(_hist_block, values, None, edges=edges, dtype=np.int64, new_axis=3,
                              chunks=(1, 1, 1, nb))
    else:
        parts = da.map_blocks(_hist_block, values, where, edges=edges, dtype=np.int64, new_axis=3,
                              chunks=(1, 1, 1, nb))
    (h,) = ex.compute([parts.sum(axis=(0, 1, 2))])
    return np.asarray(h, dtype=np.int64)


def _bincount_block(labels, *, n):
    return np.bincount(labels.ravel(), minlength=n + 1)[None, None, None, :]


def sizes(labels: da.Array, n: int, ex: Executor) -> np.ndarray:
    """Voxels per label 0..n, summed over chunks: (n + 1,) int64."""
    parts = da.map_blocks(_bincount_block, labels, n=n, dtype=np.int64, new_axis=3, chunks=(1, 1, 1, n + 1))
    (s,) = ex.compute([parts.sum(axis=(0, 1, 2))])
    return np.asarray(s, dtype=np.int64)


# ------------------------------------------------------------------ connected components


def _label_block(mask, *, structure):
    lab, _ = ndi.label(mask, structure=structure)
    return lab.astype(np.int64)


def _block_max(labels):
    return np.array([[[int(labels.max()) if labels.size else 0]]], dtype=np.int64)


def _offset_block(labels, *, offsets, block_info=None):
    loc = tuple(block_info[0]["chunk-location"])
    return np.where(labels > 0, labels + offsets[loc], 0)


def _apply_lut(labels, *, lut):
    return lut[labels]


def face_pairs(labels: da.Array, ex: Executor, *, axes: Sequence[int] = (0, 1, 2),
               shifts: bool = True) -> np.ndarray:
    """Pairs of labels that touch across chunk faces: (P, 2) int64.

    ``labels`` must be numbered uniquely over the whole array. With ``shifts``
    the pairs include diagonal neighbours (26-connectivity), else only voxels
    facing each other.
    """
    planes = []
    for ax in axes:
        bounds = np.cumsum(labels.chunks[ax])[:-1]
        for b in bounds:
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[ax] = int(b) - 1
            hi[ax] = int(b)
            planes.append((ax, labels[tuple(lo)], labels[tuple(hi)]))
    if not planes:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = []
    for ab in ex.batches([da.stack([a, b]) for _, a, b in planes]):
        a, b = ab[0], ab[1]
        offsets = itertools.product((-1, 0, 1), repeat=2) if shifts else [(0, 0)]
        plane = []
        for d0, d1 in offsets:
            sa = tuple(slice(max(0, -d), a.shape[k] - max(0, d)) for k, d in enumerate((d0, d1)))
            sb = tuple(slice(max(0, d), a.shape[k] + min(0, d)) for k, d in enumerate((d0, d1)))
            pa, pb = a[sa], b[sb]
            both = (pa > 0) & (pb > 0)
            if both.any():
                plane.append(distinct_pairs(pa[both], pb[both]))
        # a face of a large component repeats one pair for every voxel: keep each pair once per
        # face, so that what is held grows with the pairs, not with the faces' area
        if plane:
            pairs.append(distinct_pairs(*np.concatenate(plane).T))
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    return distinct_pairs(*np.concatenate(pairs).T)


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


def unique_numbering(local: da.Array, ex: Executor) -> tuple[da.Array, int]:
    """Offset per-chunk labels (each 1..n_chunk) so that they are unique over the array."""
    local = ex.persist("local", local)
    (maxes,) = ex.compute([da.map_blocks(_block_max, local, dtype=np.int64, chunks=(1, 1, 1))])
    counts = maxes.ravel()
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).reshape(maxes.shape)
    offsets = {tuple(int(i) for i in loc): int(starts[tuple(loc)]) for loc in np.ndindex(maxes.shape)}
    return local.map_blocks(_offset_block, offsets=offsets, dtype=np.int64), int(counts.sum())


def components(mask: da.Array, ex: Executor, *, structure: np.ndarray = ws.FULL_3D) -> tuple[da.Array, int]:
    """Chunked connected components of ``mask``: (int64 labels 1..n numbered by smallest chunk label, n)."""
    local = mask.map_blocks(_label_block, structure=structure, dtype=np.int64)
    glob, n = unique_numbering(local, ex)
    full = bool(structure.sum() > 7)
    pairs = face_pairs(glob, ex, shifts=full)
    lut, k = union_lut(n, pairs)
    return ex.persist("components", glob.map_blocks(_apply_lut, lut=lut, dtype=np.int64)), k


def _border_labels(labels: da.Array, ex: Executor) -> np.ndarray:
    faces = []
    for ax in range(3):
        for idx in (0, -1):
            s = [slice(None)] * 3
            s[ax] = idx
            faces.append(labels[tuple(s)].ravel())
    (u,) = ex.compute([da.unique(da.concatenate(faces))])
    return np.asarray(u)


def _fill_block(mask, bg, *, keep_bg):
    return mask | ((bg > 0) & ~keep_bg[bg])


def fill_holes(mask: da.Array, ex: Executor, *, mode: str) -> da.Array:
    """Chunked :func:`.morphology.fill_holes` (6-connected background in 3D; per slice in 2D)."""
    if mode == "2d":
        if mask.chunks[1] != (mask.shape[1],) or mask.chunks[2] != (mask.shape[2],):
            raise ValueError("2d hole filling needs chunks holding whole slices")
        return mask.map_blocks(morphology.fill_holes, mode="2d", dtype=bool)
    bg, n = components(~mask, ex, structure=CROSS_3D)
    outside = np.zeros(n + 1, dtype=bool)
    outside[_border_labels(bg, ex)] = True
    outside[0] = True
    return da.map_blocks(_fill_block, mask, bg, keep_bg=outside, dtype=bool)


def slabs_of(arr: da.Array, ex: Executor) -> da.Array:
    """``arr`` in slabs of whole slices, at most :data:`SLAB_BYTES` of int64 per slab (thinner for larger
    slices, so that a task's memory does not grow with the volume), read straight from its scratch zarr
    when ``ex`` persisted it (a rechunk would hold every chunk that a row of slabs touches)."""
    z = max(1, min(arr.chunks[0][0], SLAB_BYTES // (8 * arr.shape[1] * arr.shape[2])))
    slabs = (z, arr.shape[1], arr.shape[2])
    path = ex.path_of(arr)
    return arr.rechunk(slabs) if path is None else da.from_zarr(path, chunks=slabs)


def fill_slices(extent: da.Array, envelope: da.Array, ex: Executor) -> da.Array:
    """Chunked :func:`.kernels.watershed.fill_slices` on slabs of whole slices (both arrays persisted by ``ex``).

    The slabs are read straight from the scratch zarrs and the result goes
    back to the chunks of ``extent`` through the disk; a slab holds at most
    :data:`SLAB_BYTES` of int64 hole labels.
    """
    filled = da.map_blocks(ws.fill_slices, slabs_of(extent, ex), slabs_of(envelope, ex), dtype=bool)
    return ex.persist("extent", filled, chunks=tuple(c[0] for c in extent.chunks))


# ------------------------------------------------------------------ watershed


def _ws_task(loc, *, volume, markers, mask, out, starts, chunks, shape, halo, mode):
    """One chunk: the gradient and the watershed of its box grown by ``halo``; its centre written to ``out``.

    Everything is read from the scratch zarrs and the result written there, so
    the task holds one box and the graph has no edges between chunks (a
    ``map_overlap`` of the gradient and then of the watershed keeps a row of
    neighbouring gradient blocks alive per block, a row that grows with the
    volume's cross-section).
    """
    import zarr

    lo, hi = _box(loc, starts, chunks, halo, shape)
    # the gradient's own halo of one voxel, clipped at the array's faces as map_overlap's boundary="none" is
    glo = [max(0, a - 1) for a in lo]
    ghi = [min(n, b + 1) for b, n in zip(hi, shape, strict=True)]
    v = zarr.open_array(volume, mode="r")[tuple(slice(a, b) for a, b in zip(glo, ghi, strict=True))]
    inner = tuple(slice(a - g, b - g) for a, b, g in zip(lo, hi, glo, strict=True))
    grad = morphology.morphological_gradient(v, mode=mode)[inner]
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    m = zarr.open_array(markers, mode="r")[box]
    o = zarr.open_array(mask, mode="r")[box]
    regions = ws.watershed(grad, m, o, mode=mode)
    centre = tuple(slice(starts[a][loc[a]] - lo[a], starts[a][loc[a]] - lo[a] + chunks[a][loc[a]]) for a in range(3))
    region = tuple(slice(starts[a][loc[a]], starts[a][loc[a]] + chunks[a][loc[a]]) for a in range(3))
    zarr.open_array(out, mode="r+")[region] = regions[centre]
    return 1


def watershed(volume: da.Array, markers: da.Array, mask: da.Array, ex: Executor, *, mode: str,
              halo: int) -> da.Array:
    """Marker-controlled watershed of the gradient of ``volume``, per chunk plus ``halo`` voxels, from global markers.

    ``volume``, ``markers`` and ``mask`` must be persisted by ``ex`` with the
    same chunks; the result is too. In 2D mode the halo is in-plane only.
    """
    sources = [ex.path_of(a) for a in (volume, markers, mask)]
    if None in sources or not (volume.chunks == markers.chunks == mask.chunks):
        raise ValueError("watershed: volume, markers and mask must be persisted arrays with the same chunks")
    out = ex.create("regions", volume.shape, (c[0] for c in volume.chunks), np.int64)
    chunks = volume.chunks
    starts = _chunk_starts(chunks)
    depth = (0, halo, halo) if mode == "2d" else (halo, halo, halo)
    tasks = [dask.delayed(_ws_task)(loc, volume=sources[0], markers=sources[1], mask=sources[2], out=out,
                                    starts=starts, chunks=chunks, shape=volume.shape, halo=depth, mode=mode,
                                    dask_key_name=f"watershed-{'-'.join(map(str, loc))}-{uuid.uuid4().hex[:8]}")
             for loc in np.ndindex(*volume.numblocks)]
    ex.compute(tasks)
    return ex.adopt(out, chunks)


# ------------------------------------------------------------------ 3D markers


def _slab_regions(objects, *, depth):
    return ws.slice_regions(objects, depth=depth)[0]


def _tables_block(regions, *, n):
    out = np.empty((1, 1, 1), dtype=object)
    out[0, 0, 0] = ws.region_tables(regions, n=n)
    return out


def markers_3d(obj: da.Array, ex: Executor, opts: ws.SegmentOptions) -> tuple[da.Array, int]:
    """Chunked :func:`.kernels.watershed.markers_3d`: exact.

    The slice regions are found on slabs of whole slices (the in-plane
    distance transform is global within a slice); their tables (overlaps,
    contacts, sizes) are per-slab sums plus the overlaps across slab faces,
    so the links are those of one array.

    Returns
    -------
    (markers, n_markers, k): int64 markers chunked like ``obj``, how many, and the largest number
    """
    local = slabs_of(obj, ex).map_blocks(_slab_regions, depth=opts.neck_depth, dtype=np.int64)
    regions, n = unique_numbering(local, ex)
    tables = regions.map_blocks(_tables_block, n=n, dtype=object, chunks=(1, 1, 1))
    bounds = [int(b) for b in np.cumsum(regions.chunks[0])[:-1]]
    reach = max(ws.LINK_STEPS)
    windows = [(max(0, b - reach), min(obj.shape[0], b + reach)) for b in bounds]
    (tables,) = ex.compute([tables])
    parts = list(np.asarray(tables).ravel())
    across = []
    prev = 0
    planes = ex.batches([regions[lo:hi] for lo, hi in windows])
    for b, (lo, _), win in zip(bounds, windows, planes, strict=True):
        # the pairs (i, j) with prev <= i < b <= j <= i + reach: each pair once, at the first boundary after i
        for i in range(max(lo, prev), b):
            for step in ws.LINK_STEPS:
                j = i + step
                if b <= j < lo + len(win):
                    p = ws.count_pairs(win[i - lo], win[j - lo])
                    across.append(np.concatenate([np.full((len(p), 1), step, dtype=np.int64), p], axis=1))
        prev = b
    overlaps = ws.sum_rows([p[0] for p in parts] + across, 4)
    inplane = ws.sum_pairs([p[1] for p in parts])
    region_sizes = np.sum([p[2] for p in parts], axis=0)
    lut = ws.link_objects(overlaps, inplane, region_sizes, fraction=opts.fragment_fraction)
    # back to obj's chunks through the disk: a rechunk of slabs would hold a row of them per chunk
    linked = ex.persist("linked", regions.map_blocks(_apply_lut, lut=lut, dtype=np.int64),
                        chunks=tuple(c[0] for c in obj.chunks))
    core = erosion(obj, radius=opts.marker_erosion, mode="3d")
    marked = da.where(core, linked, 0)
    k = int(lut.max())
    keep = sizes(marked, k, ex) >= opts.marker_min_size
    keep[0] = False
    mlut = np.where(keep, np.arange(k + 1), 0)
    markers = ex.persist("markers", marked.map_blocks(_apply_lut, lut=mlut, dtype=np.int64))
    return markers, int(keep.sum()), k


# ------------------------------------------------------------------ the pipeline


def _slab_2d(volume, grey, *, t_env, t_obj, opts):
    """2D mode, one slab of whole slices: masks, markers, watershed, linked within the slab."""
    env = volume > t_env if t_env is not None else np.ones(volume.shape, dtype=bool)
    obj = env & (grey > t_obj)
    if opts.fill_holes:
        obj = morphology.fill_holes(obj, mode="2d")
    if ws.method_uses_watershed(opts):
        markers, _ = ws.markers_from_mask(obj, mode="2d", erosion=opts.marker_erosion,
                                          min_size=opts.marker_min_size)
        grad = morphology.morphological_gradient(volume, mode="2d")
        regions = ws.watershed(grad, markers, obj, mode="2d")
        regions, _ = ws.link_slices(regions)
    else:
        regions, _ = ndi.label(obj, structure=ws.FULL_3D)
    return regions.astype(np.int64)


def _recon_2d(volume, *, radius):
    return morphology.reconstruct_by_erosion(morphology.grey_dilation(volume, radius=radius, mode="2d"),
                                             volume, mode="2d")


def drop_fragments(regions: da.Array, ex: Executor, *, min_size: int) -> da.Array:
    """Chunked :func:`.kernels.watershed.drop_fragments`: exact.

    Each chunk's pieces (face-connected voxels of one label) are numbered over
    the array, pieces of the same label that face each other across chunk
    faces are joined (union-find), and the joined pieces under ``min_size``
    voxels go.
    """
    local = regions.map_blocks(_pieces_block, dtype=np.int64)
    pieces, n = unique_numbering(local, ex)
    (tables,) = ex.compute([da.map_blocks(_piece_labels_block, pieces, regions, dtype=object, chunks=(1, 1, 1))])
    label_of = np.zeros(n + 1, dtype=np.int64)
    for ids, labels in np.asarray(tables).ravel():
        label_of[ids] = labels
    pairs = face_pairs(pieces, ex, shifts=False)
    pairs = pairs[label_of[pairs[:, 0]] == label_of[pairs[:, 1]]] if len(pairs) else pairs
    lut, k = union_lut(n, pairs)
    joined = np.bincount(lut, weights=sizes(pieces, n, ex), minlength=k + 1)
    keep = joined[lut] >= min_size
    keep[0] = False
    return ex.persist("kept", da.map_blocks(_keep_block, regions, pieces, keep=keep, dtype=np.int64))


def _pieces_block(regions):
    from skimage.measure import label

    return label(regions, background=0, connectivity=1).astype(np.int64)


def _piece_labels_block(pieces, regions):
    both = distinct_pairs(pieces, regions)
    both = both[both[:, 0] > 0]
    out = np.empty((1, 1, 1), dtype=object)
    out[0, 0, 0] = (both[:, 0], both[:, 1])
    return out


def _keep_block(regions, pieces, *, keep):
    return np.where(keep[pieces], regions, 0)


def _label_hist_block(regions, volume, *, edges, n):
    return ws.label_histograms(regions, volume, edges, n=n)[None, None, None]


def local_levels(regions: da.Array, volume: da.Array, env: da.Array, edges: np.ndarray, n: int,
                 ex: Executor) -> np.ndarray:
    """Chunked :func:`.watershed.local_levels`: per-label histograms and the envelope's outside the objects."""
    nb = len(edges) - 1
    parts = da.map_blocks(_label_hist_block, regions, volume, edges=edges, n=n, dtype=np.int64, new_axis=(3, 4),
                          chunks=(1, 1, 1, n + 1, nb))
    (hist,) = ex.compute([parts.sum(axis=(0, 1, 2))])
    outside = histogram(volume, edges, ex, where=env & (regions == 0))
    return ws.local_levels(np.asarray(hist), outside, edges)


def _peel_block(regions, volume, envelope, *, level):
    return ws.peel(regions, volume, envelope, level=level)


def _final_block(regions, env, *, lut):
    obj = lut[regions]
    return np.where(obj > 0, obj, np.where(env, 1, 0)).astype(np.uint32)


def segment(volume: da.Array, ex: Executor, opts: ws.SegmentOptions, *, watershed_halo: int = 8):
    """Chunked :func:`.watershed.segment_array`.

    Parameters
    ----------
    volume : (Z, Y, X) dask array, float32 attenuation in 1/mm, regularly chunked
    ex : Executor
    opts : SegmentOptions
    watershed_halo : voxels of overlap for the 3D watershed

    Returns
    -------
    labels : (Z, Y, X) uint32 dask array (reading persisted intermediates)
    info : SegmentInfo, with ``extra["rounds"]`` (reconstruction rounds) and
        ``extra["grey"]``: the reconstructed volume (dask)
    """
    mode = opts.mode
    volume = volume.astype(np.float32)
    if mode == "2d":
        z = volume.chunks[0][0]
        volume = volume.rechunk((z, volume.shape[1], volume.shape[2]))
    volume = ex.persist("volume", volume)
    lo, hi = value_range(volume, ex)
    edges = thresholds.histogram_edges(lo, hi)
    before = histogram(volume, edges, ex)
    rounds = 0
    if opts.method == "morphological":
        if mode == "2d":
            grey = ex.persist("grey", volume.map_blocks(_recon_2d, radius=opts.texture_radius, dtype=np.float32))
            rounds = 1
        else:
            dil = grey_dilation(volume, radius=opts.texture_radius, mode=mode)
            grey, rounds = reconstruct_by_erosion(dil, volume, ex, mode=mode)
    else:
        grey = volume
    t_env = ws.envelope_threshold(None, opts, edges, before)
    env_raw = volume > t_env if t_env is not None else da.ones(volume.shape, dtype=bool, chunks=volume.chunks)
    env = env_raw
    after_env = histogram(grey, edges, ex, where=env)
    t_obj = thresholds.pick(opts.threshold, after_env, edges, upper=True)
    info = ws.SegmentInfo(edges=edges, before=before, after=histogram(grey, edges, ex),
                          t_envelope=t_env, t_objects=t_obj)
    info.extra["rounds"] = rounds
    info.extra["grey"] = grey
    if opts.fill_holes:
        env = fill_holes(env, ex, mode=mode)
    if t_env is not None:
        env_lab, n_env = components(env, ex)
        keep = sizes(env_lab, n_env, ex) >= opts.min_size
        keep[0] = False
        env = env_lab.map_blocks(_apply_lut, lut=keep, dtype=bool)
    env = ex.persist("envelope", env)
    if mode == "2d":
        slabs = da.map_blocks(_slab_2d, volume, grey, t_env=t_env, t_obj=t_obj, opts=opts, dtype=np.int64)
        glob, n = unique_numbering(slabs, ex)
        pairs = face_pairs(glob, ex, axes=(0,), shifts=not ws.method_uses_watershed(opts))
        lut, k = union_lut(n, pairs)
        regions = ex.persist("regions", glob.map_blocks(_apply_lut, lut=lut, dtype=np.int64))
        (count,) = ex.compute([(regions > 0).sum()])
        info.extra["objects_voxels"] = int(count)
    else:
        t_ext = ws.extent_level(opts, after_env, edges, t_obj)
        info.extra["t_extent"] = t_ext
        obj = env_raw & (grey > (t_obj if t_ext is None else t_ext))
        if opts.fill_holes:
            obj = fill_holes(obj, ex, mode=mode)
        obj = ex.persist("objects", obj)
        if t_ext is not None and opts.fill_holes:
            obj = fill_slices(obj, env, ex)
        (count,) = ex.compute([(obj & (grey > t_obj)).sum()])
        info.extra["objects_voxels"] = int(count)
        if ws.method_uses_watershed(opts):
            markers, info.n_markers, k = markers_3d(obj, ex, opts)
            regions = watershed(volume, markers, obj, ex, mode=mode, halo=watershed_halo)
            if t_ext is not None:
                level = t_obj
                if opts.peel_level == "local":
                    level = local_levels(regions, volume, env, edges, k, ex)
                    info.extra["peel_levels"] = level[1:].tolist()
                regions = ex.persist("peeled", da.map_overlap(
                    _peel_block, regions, volume, env, depth=ws.PEEL_DEPTH, boundary="none", dtype=np.int64,
                    level=level))
                regions = drop_fragments(regions, ex, min_size=opts.min_size)
        else:
            regions, k = components(obj, ex)
    lut = ws.size_lut(sizes(regions, k, ex), min_size=opts.min_size)
    info.extra["n_labels"] = max(int(lut.max()), 1)
    labels = da.map_blocks(_final_block, regions, env, lut=lut, dtype=np.uint32)
    return labels, info
