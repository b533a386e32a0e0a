"""The chunk-parallel layer of the segment stage: thin dask wrappers of the segmentation kernels.

It wraps the NumPy kernels of :mod:`.kernels.morphology` and
:mod:`.kernels.watershed` (which know nothing of dask) so that the stage's
result equals :func:`.kernels.watershed.segment_array`'s on one array:

* local operators run with ``map_overlap``, ``boundary="none"`` and a halo
  derived from their footprint (:func:`.morphology.halo`): exact;
* histograms, sizes and tables are per-chunk counts summed (reductions): exact;
* grey-scale reconstruction iterates a per-block reconstruction with a
  one-voxel halo until no block changes (:func:`reconstruct_by_erosion`): exact,
  because every value read lies between the true result and the start, and a
  round without changes is a fixed point. Blocks are whole chunks merged up to
  :data:`RECON_BLOCK_VOXELS` (at least one block per worker). Each round is one
  compute; only the blocks next to a changed border run again, on the worker
  that keeps their state in memory, and they only propagate from the halo
  voxels that fell (read from their neighbours' faces);
* the 3D markers (:func:`markers_3d`) are found on slabs of whole slices and
  linked with tables summed over slabs and slab faces: exact;
* connected components label each chunk in one pass that also stores its
  border planes, sizes and tables (:func:`label_chunks`), then join labels
  across chunk faces with union-find (:func:`components`): exact up to numbering;
* the watershed floods each chunk plus a halo of ``watershed_halo`` voxels
  from the global markers: an approximation, measured in the tests.

Intermediate arrays go to zarr under a scratch directory (:class:`Executor`),
so a worker holds a few chunks with their halos, never the volume.
"""

from __future__ import annotations

import functools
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

    def parallelism(self) -> int:
        """How many tasks run at once: the distributed cluster's threads when there is a client, else the CPUs."""
        import os

        try:
            from distributed import get_client

            return max(1, sum(get_client().nthreads().values()))
        except (ImportError, ValueError):
            return os.cpu_count() or 1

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
        return self.store(name, arr, chunks=chunks)[0]

    def store(self, name: str, arr: da.Array, *, chunks: tuple[int, ...] | None = None,
              summary: Callable[[np.ndarray], object] | None = None, also: Sequence = ()):
        """:meth:`persist`, with more from the same compute: ``(array, summaries, also)``.

        ``summary(block)`` runs on each block as it is written (the list of
        results is in block order, None without ``summary``); ``also`` are
        collections computed in the same graph, so what they share with
        ``arr`` is computed once.
        """
        stored = tuple(c[0] for c in arr.chunks)
        if chunks is not None:
            stored = tuple(math.gcd(a, b) for a, b in zip(stored, chunks, strict=True))
        path = self.create(name, arr.shape, stored, arr.dtype)
        regions = _block_regions(arr.chunks)
        writes = [dask.delayed(_write_block)(path, b, r, summary)
                  for b, r in zip(arr.to_delayed().ravel(), regions, strict=True)]
        results = self.compute([*writes, *also])
        out = da.from_zarr(path, chunks=arr.chunks if chunks is None else chunks)
        self._paths[out.name] = path
        return out, (results[: len(writes)] if summary else None), results[len(writes):]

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


def _write_block(path: str, block, region, summary=None):
    import zarr

    zarr.open_array(path, mode="r+")[region] = block
    return summary(block) if summary else 1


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




#: voxels of one block of the chunked reconstruction, at most: whole chunks are merged into blocks
#: (along x, then y, then z) up to this size, for fewer blocks mean fewer rounds and less halo
RECON_BLOCK_VOXELS = 1 << 22

#: bytes of reconstruction state (blocks with their halos, marker and mask, float32) that one process
#: keeps between rounds: about two blocks, so that it does not grow with the volume; beyond it the
#: least recently used blocks are dropped and read back from zarr when they run again
STATE_BYTES = 20 * RECON_BLOCK_VOXELS


class _States:
    """Per-process cache of the blocks under reconstruction: ``(run, block) -> (version, seen, ErosionState)``.

    A block's state stays on the worker that ran it (the next round's task is
    sent there), so a round reads only the neighbours' changed faces, not the
    box. A task that finds no state, or an older version, reads the box back
    from the buffers, which always hold every block's latest version.
    """

    def __init__(self, budget: int):
        import threading

        self.budget = budget
        self._items: dict = {}
        self._lock = threading.Lock()

    def get(self, key, version):
        with self._lock:
            item = self._items.pop(key, None)
            if item is None or item[0] != version:
                return None
            self._items[key] = item  # most recently used last
            return item

    def put(self, key, item) -> None:
        with self._lock:
            self._items.pop(key, None)
            self._items[key] = item
            total = sum(i[2].nbytes for i in self._items.values())
            for k in list(self._items):
                if total <= self.budget or k == key:
                    break
                total -= self._items.pop(k)[2].nbytes

    def release(self, run: str) -> int:
        with self._lock:
            gone = [k for k in self._items if k[0] == run]
            for k in gone:
                del self._items[k]
            return len(gone)


_STATES = _States(STATE_BYTES)


def _release_states(run):
    return _STATES.release(run)


def _worker_address():
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


def _face_region(d, c0, n):
    """The halo of a box (chunk at ``c0``, ``n`` voxels per axis, box coordinates) facing direction ``d``."""
    return tuple(slice(c, c + k) if e == 0 else (slice(c - 1, c) if e < 0 else slice(c + k, c + k + 1))
                 for e, c, k in zip(d, c0, n, strict=True))


def _face_values(faces, version, q, d, nq):
    """The voxels of chunk ``q``'s border facing ``-d`` (the halo of its neighbour at ``-d``), from its faces."""
    a = next(ax for ax in range(3) if d[ax])
    side = 1 if d[a] < 0 else 0  # a neighbour below reads this block's upper face
    plane = faces[version % 2, q[0], q[1], q[2], a, side]
    sel = tuple(slice(0, nq[b]) if d[b] == 0 else (slice(nq[b] - 1, nq[b]) if d[b] < 0 else slice(0, 1))
                for b in range(3) if b != a)
    return np.expand_dims(plane[sel], a)


def _write_faces(faces, version, loc, centre_values):
    """Store a chunk's six border planes (what its neighbours' halos hold) in the faces buffer of ``version``."""
    p = faces.shape[-1]
    planes = np.zeros((3, 2, p, p), dtype=faces.dtype)
    for a in range(3):
        for side, idx in enumerate((0, -1)):
            plane = np.take(centre_values, idx, axis=a)
            planes[a, side, : plane.shape[0], : plane.shape[1]] = plane
    faces[version % 2, loc[0], loc[1], loc[2]] = planes


def _read_grown(path, lo, hi, shape, grow):
    """The box [lo, hi) of a zarr grown by ``grow`` voxels per axis, clipped at the array's faces as
    ``map_overlap``'s boundary="none" is: (the grown box, the slices of [lo, hi) within it)."""
    import zarr

    glo = [max(0, a - d) for a, d in zip(lo, grow, strict=True)]
    ghi = [min(n, b + d) for b, d, n in zip(hi, grow, shape, strict=True)]
    v = zarr.open_array(path, mode="r")[tuple(slice(a, b) for a, b in zip(glo, ghi, strict=True))]
    return v, tuple(slice(a - g, b - g) for a, b, g in zip(lo, hi, glo, strict=True))


def _initial_box(mask_path, lo, hi, shape, *, radius, mode):
    """The start of a box [lo, hi): the grey-scale dilation of the mask by ``radius`` (read with its own halo),
    and the mask."""
    v, inner = _read_grown(mask_path, lo, hi, shape, morphology.halo(radius, mode))
    mask = v[inner]
    return np.maximum(morphology.grey_dilation(v, radius=radius, mode=mode)[inner], mask), mask


def _recon_task(loc, *, run, paths, faces, mask_path, versions, starts, chunks, shape, depth, mode, first,
                radius):
    """One block, one round: reconstruct it against its latest halo; write it and its faces if it changed.

    In the first round the box (block and halo) is read, or with ``radius``
    made from the mask (its dilation), reconstructed in full and always
    written. Later, the block's state is taken from this process's cache when it
    holds the block's current version; only the halo voxels whose neighbours
    changed since are refreshed (from the neighbours' faces) and propagated
    from (Vincent's FIFO phase). Without a cached state the box is read back
    from the buffers and propagated from its whole halo. A chunk is written to
    the buffer that its neighbours do not read this round (by version parity),
    so no read sees a half-written chunk.

    Returns
    -------
    (chunk, changed, sides, worker): the border regions (-1, 0, 1 per axis)
    that changed, and the address of the worker holding the state (or None)
    """
    import zarr

    lo, hi = _box(loc, starts, chunks, depth, shape)
    c0 = [starts[a][loc[a]] - lo[a] for a in range(3)]
    n = [chunks[a][loc[a]] for a in range(3)]
    centre = tuple(slice(c, c + k) for c, k in zip(c0, n, strict=True))
    grid = [len(c) for c in chunks]
    around = [q for q in _neighbours(loc, grid, "2d" if not depth[0] else "3d") if q != loc]
    version = versions.get(loc, 0)
    faces_arr = zarr.open_array(faces, mode="r+")
    item = None if first else _STATES.get((run, loc), version)
    if item is None:
        if first and radius is not None:
            current, mask = _initial_box(mask_path, lo, hi, shape, radius=radius, mode=mode)
        else:
            latest = {q: v % 2 for q, v in versions.items()}
            current = _read_box(paths, latest, lo, hi, starts, chunks)
            mask = zarr.open_array(mask_path, mode="r")[tuple(slice(x, y) for x, y in zip(lo, hi, strict=True))]
        state = morphology.ErosionState(current, mask, mode=mode)
        before = current[centre]
        if first:
            state.reconstruct()
        else:
            halo = np.ones(current.shape, dtype=bool)
            halo[centre] = False
            state.seed(halo)
            state.propagate()
        seen = {q: versions.get(q, 0) for q in around}
    else:
        _, seen, state = item
        before = state.result(centre)
        fell = 0
        for q in around:
            v = versions.get(q, 0)
            if v > seen.get(q, 0):
                d = tuple(x - y for x, y in zip(q, loc, strict=True))
                nq = [chunks[a][q[a]] for a in range(3)]
                fell += state.lower(_face_region(d, c0, n), _face_values(faces_arr, v, q, d, nq))
                seen[q] = v
        if fell > state.voxels // 40:
            state.reconstruct()  # a border that fell wholesale: the scans cost less than the queue
        else:
            state.propagate()
    after = state.result(centre)
    moved = after != before
    changed = bool(moved.any())
    version += changed
    if changed or first:  # the first round's start is not stored anywhere else
        region = tuple(slice(starts[a][loc[a]], starts[a][loc[a]] + n[a]) for a in range(3))
        zarr.open_array(paths[version % 2], mode="r+")[region] = after
    if changed:
        _write_faces(faces_arr, version, loc, after)
    _STATES.put((run, loc), (version, seen, state))
    return loc, changed, _moved_sides(moved, depth) if changed else (), _worker_address()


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


def _latest_block(*, paths, latest, factors, block_info=None):
    import zarr

    loc = tuple(int(i) // f for i, f in zip(block_info[None]["chunk-location"], factors, strict=True))
    region = tuple(slice(a, b) for a, b in block_info[None]["array-location"])
    return zarr.open_array(paths[latest.get(loc, 0)], mode="r")[region]




def recon_factors(chunks, *, block_voxels: int, min_blocks: int) -> tuple[int, int, int]:
    """Chunks per reconstruction block along each axis: merged along x, then y, then z while a block
    holds at most ``block_voxels`` and there are at least ``min_blocks`` blocks."""
    size = [c[0] for c in chunks]
    grid = [len(c) for c in chunks]
    f = [1, 1, 1]
    for a in (2, 1, 0):
        while f[a] < grid[a]:
            g = list(f)
            g[a] += 1
            blocks = math.prod(-(-n // k) for n, k in zip(grid, g, strict=True))
            if math.prod(s * k for s, k in zip(size, g, strict=True)) > block_voxels or blocks < min_blocks:
                break
            f = g
    return tuple(f)


def reconstruct_by_erosion(marker: da.Array, mask: da.Array, ex: Executor, *, mode: str, **kw) -> tuple[da.Array, int]:
    """Chunked grey-scale reconstruction by erosion of ``marker`` (>= ``mask``) over ``mask``: exact.

    See :func:`closing_by_reconstruction`, which makes the marker itself.
    """
    return _reconstruct(marker, mask, ex, mode=mode, radius=None, **kw)


def closing_by_reconstruction(volume: da.Array, ex: Executor, *, radius: int, mode: str,
                              **kw) -> tuple[da.Array, int]:
    """``reconstruct_by_erosion(grey_dilation(volume, radius), volume)``, the dilation made by the first round's
    tasks for their own boxes (it is never stored)."""
    return _reconstruct(None, volume, ex, mode=mode, radius=radius, **kw)


def _reconstruct(marker, mask, ex, *, mode, radius, max_rounds: int = 10_000,
                 block_voxels: int = RECON_BLOCK_VOXELS, min_blocks: int | None = None):
    """Chunked grey-scale reconstruction by erosion: halo exchanges until nothing changes.

    The work goes in blocks of whole chunks (:func:`recon_factors`, at least
    ``min_blocks``: the executor's parallelism by default). The state lives in
    two zarr buffers (and, between rounds, in the memory of the worker that ran
    each block, :class:`_States`). Each round is one compute: every active
    block reconstructs itself against its halo (its neighbours' latest faces),
    and writes itself and its faces only if it changed. A round without changes
    is the fixed point; only the neighbours of blocks whose border changed run
    again, on the worker that holds their state. Every value read lies between
    the result and the start, whatever the order of the tasks, so the result
    equals the single-array one exactly.

    Returns
    -------
    (result, rounds): the result (reading the buffers lazily, in ``mask``'s chunks) and the number of rounds
    """
    from contextlib import nullcontext

    mask_path = ex.path_of(mask)
    if mask_path is None:
        mask = ex.persist("mask", mask)
        mask_path = ex.path_of(mask)
    size = tuple(c[0] for c in mask.chunks)
    if marker is None:
        paths = [ex.create(f"recon-{i}", mask.shape, size, mask.dtype) for i in "ab"]
    else:
        first = ex.persist("recon", da.maximum(marker, mask).astype(mask.dtype).rechunk(mask.chunks))
        paths = [ex.path_of(first), ex.create("recon-b", mask.shape, size, mask.dtype)]
    factors = recon_factors(mask.chunks, block_voxels=block_voxels,
                            min_blocks=ex.parallelism() if min_blocks is None else min_blocks)
    chunks = tuple(tuple(sum(c[i:i + f]) for i in range(0, len(c), f)) for c, f in zip(mask.chunks, factors, strict=True))
    grid = tuple(len(c) for c in chunks)
    side = max(max(c) for c in chunks)
    faces = ex.create("recon-faces", (2, *grid, 3, 2, side, side), (1, 1, 1, 1, 1, 1, side, side), mask.dtype)
    run = uuid.uuid4().hex
    common = dict(run=run, paths=paths, faces=faces, mask_path=mask_path, starts=_chunk_starts(chunks),
                  chunks=chunks, shape=mask.shape, depth=morphology.halo(1, mode), mode=mode, radius=radius)
    versions: dict[tuple[int, ...], int] = {}
    homes: dict[tuple[int, ...], str] = {}
    active = list(np.ndindex(*grid))
    try:
        for rounds in range(1, max_rounds + 1):
            tasks = []
            for loc in active:
                home = homes.get(loc)
                with dask.annotate(workers=[home], allow_other_workers=True) if home else nullcontext():
                    tasks.append(dask.delayed(_recon_task)(
                        loc, versions=dict(versions), first=rounds == 1, **common,
                        dask_key_name=f"reconstruct-{rounds}-{'-'.join(map(str, loc))}-{run[:8]}"))
            results = ex.compute(tasks)
            for loc, changed, _, where in results:
                if where:
                    homes[loc] = where
                if changed:
                    versions[loc] = versions.get(loc, 0) + 1
            results = [r for r in results if r[1]]
            if not results:
                latest = {q: v % 2 for q, v in versions.items()}
                out = da.map_blocks(_latest_block, paths=paths, latest=latest, factors=factors, chunks=mask.chunks,
                                    dtype=mask.dtype, name=f"reconstructed-{uuid.uuid4().hex}")
                return out, rounds
            # only the neighbours facing a changed border run again (a block's own
            # interior is at its fixed point for the halo it has seen)
            nxt = set()
            for loc, _, sides, _ in results:
                for d in sides:
                    q = tuple(int(x + dx) for x, dx in zip(loc, d, strict=True))
                    if all(0 <= q[a] < grid[a] for a in range(3)):
                        nxt.add(q)
            active = sorted(nxt)
        raise RuntimeError(f"grey-scale reconstruction did not converge in {max_rounds} rounds")
    finally:
        releases = []
        for i, home in enumerate(sorted(set(homes.values())) or [None]):
            with dask.annotate(workers=[home], allow_other_workers=True) if home else nullcontext():
                releases.append(dask.delayed(_release_states)(run, dask_key_name=f"release-{i}-{run[:8]}"))
        ex.compute(releases)


# ------------------------------------------------------------------ reductions


def _hist_block(values, where, *, edges):
    w = None if where is None else where
    return thresholds.histogram(values, edges, where=w)[None, None, None, :]


def _histogram_sum(values: da.Array, edges: np.ndarray, where: da.Array | None) -> da.Array:
    nb = len(edges) - 1
    return da.map_blocks(_hist_block, values, where, edges=edges, dtype=np.int64, new_axis=3,
                         chunks=(1, 1, 1, nb)).sum(axis=(0, 1, 2))


def histograms(values: da.Array, edges: np.ndarray, ex: Executor,
               wheres: Sequence[da.Array | None] = (None,)) -> list[np.ndarray]:
    """Counts of ``values`` (where each of ``wheres``, None: everywhere) in the bins ``edges``, summed over
    chunks, in one compute (``values`` is read once): a (B,) int64 array each."""
    out = ex.compute([_histogram_sum(values, edges, w) for w in wheres])
    return [np.asarray(h, dtype=np.int64) for h in out]


def histogram(values: da.Array, edges: np.ndarray, ex: Executor, where: da.Array | None = None) -> np.ndarray:
    """Counts of ``values`` (where ``where``) in the bins ``edges``, summed over chunks: (B,) int64."""
    return histograms(values, edges, ex, [where])[0]


def _lookup(labels, *, table):
    return table[labels]


def _bincount(labels, *, n):
    return np.bincount(np.asarray(labels).ravel(), minlength=n + 1)[: n + 1]


def _bincount_block(labels, *, n):
    return _bincount(labels, n=n)[None, None, None, :]


def sizes(labels: da.Array, n: int, ex: Executor) -> np.ndarray:
    """Voxels per label 0..n, summed over chunks: (n + 1,) int64."""
    parts = da.map_blocks(_bincount_block, labels, n=n, dtype=np.int64, new_axis=3, chunks=(1, 1, 1, n + 1))
    (s,) = ex.compute([parts.sum(axis=(0, 1, 2))])
    return np.asarray(s, dtype=np.int64)


# ------------------------------------------------------------------ connected components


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

    def __init__(self, local, offsets, n, sizes, planes, summaries):
        self.local, self.offsets, self.n, self.sizes = local, offsets, n, sizes
        self.planes, self.summaries = planes, summaries

    def lookup(self, table: np.ndarray, dtype=None) -> da.Array:
        """``table[label]`` for every voxel (``table[0]`` for the background), lazily."""
        table = np.asarray(table)
        return self.local.map_blocks(_lookup_block, offsets=self.offsets, table=table,
                                     dtype=table.dtype if dtype is None else dtype)

    def numbered(self) -> da.Array:
        """The labels 1..n over the array (int64), lazily."""
        return self.lookup(np.arange(self.n + 1, dtype=np.int64))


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
    stored = tuple(math.gcd(*c) for c in arr.chunks)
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
    return Labelled(local, offsets, int(k.sum()), sizes_, plane_paths, [s for _, s in results])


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
               name: str = "components") -> tuple[Labelled, np.ndarray, int]:
    """Chunked connected components of ``mask``: (the chunks' labels, the LUT joining them, k).

    ``lab.lookup(lut)`` gives labels 1..k numbered by their smallest chunk label
    (chunk-independent up to renumbering); ``np.bincount(lut, lab.sizes)`` their sizes.
    """
    lab = label_chunks(mask, ex, label=functools.partial(_label_block, structure=structure), name=name)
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
    v, inner = _read_grown(volume, lo, hi, shape, (1, 1, 1))  # the gradient's own halo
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


def _slab_tables(objects, regions):
    overlaps, inplane, _ = ws.region_tables(regions, n=int(regions.max()) if regions.size else 0)
    return overlaps, inplane


def markers_3d(obj: da.Array, ex: Executor, opts: ws.SegmentOptions) -> tuple[da.Array, int, int]:
    """Chunked :func:`.kernels.watershed.markers_3d`: exact.

    The slice regions are found on slabs of whole slices (the in-plane
    distance transform is global within a slice); their tables (overlaps,
    contacts, sizes) are per-slab sums plus the overlaps across slab faces,
    so the links are those of one array.

    Returns
    -------
    (markers, n_markers, k): int64 markers chunked like ``obj``, how many, and the largest number
    """
    lab = label_chunks(slabs_of(obj, ex), ex, label=functools.partial(_slab_regions, depth=opts.neck_depth),
                       name="slice-regions", planes=False, summary=_slab_tables)
    regions = lab.numbered()
    parts = []
    for off, (ov, inpl) in zip(lab.offsets.ravel(), lab.summaries, strict=True):
        ov, inpl = ov.copy(), inpl.copy()
        ov[:, 1:3] += off
        inpl[:, :2] += off
        parts.append((ov, inpl))
    bounds = [int(b) for b in np.cumsum(regions.chunks[0])[:-1]]
    reach = max(ws.LINK_STEPS)
    windows = [(max(0, b - reach), min(obj.shape[0], b + reach)) for b in bounds]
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
    lut = ws.link_objects(overlaps, inplane, lab.sizes, fraction=opts.fragment_fraction)
    # the objects' linked regions inside the eroded objects, on the slabs; back to obj's chunks through
    # the disk (a rechunk of slabs would hold a row of them per chunk), counted as they are written; the
    # markers are stored again in obj's own chunks (the watershed's boxes read fewer, larger pieces)
    k = int(lut.max())
    core = erosion(slabs_of(obj, ex), radius=opts.marker_erosion, mode="3d")
    marked, counts, _ = ex.store("marked", da.where(core, lab.lookup(lut), 0), chunks=tuple(c[0] for c in obj.chunks),
                                 summary=functools.partial(_bincount, n=k))
    keep = np.sum(counts, axis=0) >= opts.marker_min_size
    keep[0] = False
    markers = ex.persist("markers", marked.map_blocks(_lookup, table=np.where(keep, np.arange(k + 1), 0),
                                                      dtype=np.int64))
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


def drop_fragments(regions: da.Array, ex: Executor, *, min_size: int) -> tuple[da.Array, np.ndarray]:
    """Chunked :func:`.kernels.watershed.drop_fragments`: exact.

    Each chunk's pieces (face-connected voxels of one label) are numbered over
    the array, pieces of the same label that face each other across chunk
    faces are joined (union-find), and the joined pieces under ``min_size``
    voxels go.

    Returns
    -------
    (kept, sizes): the regions left (lazily) and the voxels of each label 0..max
    """
    if ex.path_of(regions) is None:  # read twice below: computed once
        regions = ex.persist("fragments", regions)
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
    kept = da.map_blocks(_keep_block, regions, pieces.lookup(keep), dtype=regions.dtype)
    return kept, kept_sizes.astype(np.int64)


def _pieces_block(regions):
    from skimage.measure import label

    return label(regions, background=0, connectivity=1)


def _piece_labels(regions, pieces):
    both = distinct_pairs(pieces, regions)
    both = both[both[:, 0] > 0]
    return both[:, 0], both[:, 1]


def _keep_block(regions, keep):
    return np.where(keep, regions, 0)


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
    volume, _, (lo, hi) = ex.store("volume", volume, also=[volume.min(), volume.max()])
    lo, hi = float(lo), float(hi)
    edges = thresholds.histogram_edges(lo, hi)
    before = histogram(volume, edges, ex)
    rounds = 0
    if opts.method == "morphological":
        if mode == "2d":
            grey = ex.persist("grey", volume.map_blocks(_recon_2d, radius=opts.texture_radius, dtype=np.float32))
            rounds = 1
        else:
            grey, rounds = closing_by_reconstruction(volume, ex, radius=opts.texture_radius, mode=mode)
    else:
        grey = volume
    t_env = ws.envelope_threshold(None, opts, edges, before)
    env_raw = volume > t_env if t_env is not None else da.ones(volume.shape, dtype=bool, chunks=volume.chunks)
    env = env_raw
    after_env, after = histograms(grey, edges, ex, [env, None])
    t_obj = thresholds.pick(opts.threshold, after_env, edges, upper=True)
    info = ws.SegmentInfo(edges=edges, before=before, after=after, t_envelope=t_env, t_objects=t_obj)
    info.extra["rounds"] = rounds
    info.extra["grey"] = grey
    if opts.fill_holes:
        env = fill_holes(env, ex, mode=mode)
    if t_env is not None:
        parts, lut, k = components(env, ex, name="envelope-parts")
        keep = np.bincount(lut, weights=parts.sizes, minlength=k + 1) >= opts.min_size
        keep[0] = False
        env = parts.lookup(keep[lut])
    env = ex.persist("envelope", env)
    region_sizes = None
    if mode == "2d":
        slabs = da.map_blocks(_slab_2d, volume, grey, t_env=t_env, t_obj=t_obj, opts=opts, dtype=np.int64)
        lab = label_chunks(slabs, ex, label=np.asarray, name="slab-regions")
        pairs, _ = chunk_pairs(lab, ex, axes=(0,), shifts=not ws.method_uses_watershed(opts))
        lut, k = union_lut(lab.n, pairs)
        regions = ex.persist("regions", lab.lookup(lut))
        region_sizes = np.bincount(lut, weights=lab.sizes, minlength=k + 1).astype(np.int64)
        info.extra["objects_voxels"] = int(lab.sizes[1:].sum())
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
                peeled = ex.persist("peeled", da.map_overlap(_peel_block, regions, volume, env, depth=ws.PEEL_DEPTH,
                                                             boundary="none", dtype=np.int64, level=level))
                regions, region_sizes = drop_fragments(peeled, ex, min_size=opts.min_size)
                region_sizes = np.pad(region_sizes, (0, max(0, k + 1 - len(region_sizes))))[: k + 1]
        else:
            lab, lut, k = components(obj, ex)
            regions = lab.lookup(lut)
            region_sizes = np.bincount(lut, weights=lab.sizes, minlength=k + 1).astype(np.int64)
    if region_sizes is None:
        region_sizes = sizes(regions, k, ex)
    lut = ws.size_lut(region_sizes, min_size=opts.min_size)
    info.extra["n_labels"] = max(int(lut.max()), 1)
    labels = da.map_blocks(_final_block, regions, env, lut=lut, dtype=np.uint32)
    return labels, info
