"""Chunked grey-scale reconstruction by erosion, with the blocks' state kept on the workers: exact.

A per-block reconstruction with a one-voxel halo is iterated until no block
changes (:func:`reconstruct_by_erosion`, :func:`closing_by_reconstruction`).
It is exact because every value read lies between the true result and the
start, and a round without changes is a fixed point. Blocks are whole chunks
merged up to :data:`RECON_BLOCK_VOXELS` (at least one block per worker,
:func:`recon_factors`). Each round is one compute; only the blocks next to a
changed border run again, on the worker that keeps their state in memory
(:class:`_States`, at most :data:`STATE_BYTES` a process), and they only
propagate from the halo voxels that fell (read from their neighbours' faces).

After the first round (every block at once) the rounds are sweeps along the
grid's longest axis, forward and back in turn: a block runs after its
neighbours on the side the sweep comes from and reads what they changed in the
same round, so a value carried along the axis (the darkest level of a
background that spans the volume) crosses the whole grid in one round instead
of one block per round. The blocks of one slab of the sweep still run at once.
"""

from __future__ import annotations

import itertools
import math
import uuid

import dask
import dask.array as da
import numpy as np

from ..kernels.segment import morphology
from .executor import Executor, _box, _chunk_starts, _read_grown

#: voxels of one block of the chunked reconstruction, at most: whole chunks are merged into blocks
#: (along x, then y, then z) up to this size, for fewer blocks mean fewer rounds and less halo
RECON_BLOCK_VOXELS = 1 << 22

#: bytes of reconstruction state (blocks with their halos, marker and mask, float32) that one process
#: keeps between rounds: about two blocks, so that it does not grow with the volume; beyond it the
#: least recently used blocks keep only their halo's values and mask (a few percent of the box) and read their
#: centre back from zarr when they run again, propagating only from the halo voxels that fell since
STATE_BYTES = 20 * RECON_BLOCK_VOXELS


def _neighbours(loc, grid, mode):
    ranges = [(0,) if (mode == "2d" and a == 0) else (-1, 0, 1) for a in range(3)]
    for d in itertools.product(*ranges):
        q = tuple(int(x + dx) for x, dx in zip(loc, d, strict=True))
        if all(0 <= q[a] < grid[a] for a in range(3)):
            yield q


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


class _States:
    """Per-process cache of the blocks under reconstruction: ``(run, block) -> (version, seen, state, halo)``.

    A block's state stays on the worker that ran it (the next round's task is
    sent there), so a round reads only the neighbours' changed faces, not the
    box. Beyond the budget the least recently used blocks drop their
    :class:`.morphology.ErosionState` (None) and keep ``halo``: their halo's
    values and mask as the state held them (a few percent of the box): a task
    then reads back only its centre, from the buffers (which always hold every
    block's latest version) and from the mask, puts the halo back as it was
    and lowers it from the neighbours' faces that changed since: the state it
    dropped, updated, without reading the neighbours' chunks. A task that finds no
    entry, or an older version, reads the box and propagates from its whole halo.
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
            total = sum(i[2].nbytes for i in self._items.values() if i[2] is not None)
            for k in list(self._items):
                if total <= self.budget or k == key:
                    break
                version, seen, state, halo = self._items[k]
                if state is not None:
                    total -= state.nbytes
                    self._items[k] = (version, seen, None, halo)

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


def _read_mask(mask_path, box, negate):
    import zarr

    v = zarr.open_array(mask_path, mode="r")[box]
    return -v if negate else v  # negation is exact: -dist is the h-maxima's mask, never stored


def _initial_box(mask_path, lo, hi, shape, *, radius, raise_by, negate, mode):
    """The start of a box [lo, hi) made from the mask, and the mask: the mask's grey-scale dilation by
    ``radius`` (read with its own halo), or the mask raised by ``raise_by``."""
    if raise_by is not None:
        mask = _read_mask(mask_path, tuple(slice(a, b) for a, b in zip(lo, hi, strict=True)), negate)
        return (mask + mask.dtype.type(raise_by)).astype(mask.dtype), mask
    v, inner = _read_grown(mask_path, lo, hi, shape, morphology.halo(radius, mode))
    v = -v if negate else v
    mask = v[inner]
    return np.maximum(morphology.grey_dilation(v, radius=radius, mode=mode)[inner], mask), mask


def _recon_task(loc, *, run, paths, faces, mask_path, versions, starts, chunks, shape, depth, mode, first,
                radius, raise_by=None, negate=False, deps=(), woken=True):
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

    In a sweep, ``deps`` are the results of the neighbours that ran before
    this block in the same round: their changes count in ``versions``, and a
    block not ``woken`` at the round's start runs only if one of them changed
    a border it reads.

    Returns
    -------
    (chunk, changed, sides, worker): the border regions (-1, 0, 1 per axis)
    that changed, and the address of the worker holding the state (or None)
    """
    import zarr

    if deps:
        versions = dict(versions)
        for q, moved_, sides_, _ in deps:
            if moved_:
                versions[q] = versions.get(q, 0) + 1
                woken = woken or tuple(x - y for x, y in zip(loc, q, strict=True)) in sides_
    if not woken:
        return loc, False, (), None

    lo, hi = _box(loc, starts, chunks, depth, shape)
    c0 = [starts[a][loc[a]] - lo[a] for a in range(3)]
    n = [chunks[a][loc[a]] for a in range(3)]
    centre = tuple(slice(c, c + k) for c, k in zip(c0, n, strict=True))
    grid = [len(c) for c in chunks]
    around = [q for q in _neighbours(loc, grid, "2d" if not depth[0] else "3d") if q != loc]
    version = versions.get(loc, 0)
    halo = _halo_mask(tuple(h - x for x, h in zip(lo, hi, strict=True)), centre)
    faces_arr = zarr.open_array(faces, mode="r+")
    item = None if first else _STATES.get((run, loc), version)
    if item is None:
        if first and (radius is not None or raise_by is not None):
            current, mask = _initial_box(mask_path, lo, hi, shape, radius=radius, raise_by=raise_by,
                                         negate=negate, mode=mode)
        else:
            latest = {q: v % 2 for q, v in versions.items()}
            current = _read_box(paths, latest, lo, hi, starts, chunks)
            mask = _read_mask(mask_path, tuple(slice(x, y) for x, y in zip(lo, hi, strict=True)), negate)
        state = morphology.ErosionState(current, mask, mode=mode)
        mask_halo = mask[halo]  # the mask never changes: kept with the state, never taken from it again
        before = current[centre]
        if first:
            state.reconstruct()
        else:
            state.seed(halo)
            state.propagate()
        seen = {q: versions.get(q, 0) for q in around}
    else:
        _, seen, state, (kept, mask_halo) = item
        if state is None:  # dropped for the budget: its centre read back, its halo (and the mask's) as kept
            region = tuple(slice(starts[a][loc[a]], starts[a][loc[a]] + n[a]) for a in range(3))
            current = np.empty(halo.shape, dtype=kept.dtype)
            mask = np.empty_like(current)
            current[halo], mask[halo] = kept, mask_halo
            current[centre] = _read_box(paths, {loc: version % 2}, [r.start for r in region],
                                        [r.stop for r in region], starts, chunks)
            mask[centre] = _read_mask(mask_path, region, negate)
            state = morphology.ErosionState(current, mask, mode=mode)
            before = current[centre]
            fell = 0  # the halo voxels that fell since: from the neighbours' faces, below
        else:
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
    _STATES.put((run, loc), (version, seen, state, (state.values(halo), mask_halo)))
    return loc, changed, _moved_sides(moved, depth) if changed else (), _worker_address()


def _halo_mask(shape, centre):
    halo = np.ones(shape, dtype=bool)
    halo[centre] = False
    return halo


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


def recon_factors(chunks, *, block_voxels: int, min_blocks: int, order=(2, 1, 0),
                  cubic: bool = False) -> tuple[int, int, int]:
    """Chunks per reconstruction block along each axis: merged along x, then y, then z (or the axes in
    ``order``) while a block holds at most ``block_voxels`` and there are at least ``min_blocks`` blocks.

    With ``cubic`` each step merges along the axis where the block is thinnest instead, so that the blocks
    are as near cubes as the chunks allow: a change crosses a block per round (diagonals included), so the
    rounds follow the grid's longest side (8 for 512³ in blocks of 64 x 256 x 256, 16 in 32 x 256 x 512),
    and a cube has the least halo.
    """
    size = [c[0] for c in chunks]
    grid = [len(c) for c in chunks]
    f = [1, 1, 1]
    if cubic:
        while True:
            for a in sorted((a for a in range(3) if f[a] < grid[a]), key=lambda a: (size[a] * f[a], -a)):
                g = list(f)
                g[a] += 1
                blocks = math.prod(-(-n // k) for n, k in zip(grid, g, strict=True))
                if math.prod(s * k for s, k in zip(size, g, strict=True)) <= block_voxels and blocks >= min_blocks:
                    f = g
                    break
            else:
                return tuple(f)
    for a in order:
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


def lowered(dist: da.Array, ex: Executor, *, h: float, **kw) -> tuple[da.Array, int]:
    """Chunked :func:`.kernels.segment.distance.lowered` of the persisted ``dist``: the reconstruction by erosion of
    ``h - dist`` over ``-dist``, both made by the first round's tasks from ``dist``'s zarr (never stored)."""
    return _reconstruct(None, dist, ex, mode="3d", radius=None, raise_by=np.float32(h), negate=True, **kw)


def closing_by_reconstruction(volume: da.Array, ex: Executor, *, radius: int, mode: str,
                              **kw) -> tuple[da.Array, int]:
    """``reconstruct_by_erosion(grey_dilation(volume, radius), volume)``, the dilation made by the first round's
    tasks for their own boxes (it is never stored)."""
    return _reconstruct(None, volume, ex, mode=mode, radius=radius, **kw)


def _reconstruct(marker, mask, ex, *, mode, radius, raise_by=None, negate=False, max_rounds: int = 10_000,
                 block_voxels: int = RECON_BLOCK_VOXELS, min_blocks: int | None = None):
    """Chunked grey-scale reconstruction by erosion: halo exchanges until nothing changes.

    The work goes in blocks of whole chunks (:func:`recon_factors`, at least
    ``min_blocks``: the executor's parallelism by default). The state lives in
    two zarr buffers (and, between rounds, in the memory of the worker that ran
    each block, :class:`_States`). Each round is one compute: every active
    block reconstructs itself against its halo (its neighbours' latest faces),
    and writes itself and its faces only if it changed. The first round runs
    every block at once; the later ones sweep along the grid's longest axis,
    forward and back in turn, each block after its neighbours on the side the
    sweep comes from (it reads their changes of the same round, and runs if
    they changed its halo). Only the neighbours of blocks whose border changed
    after they read it run again, on the worker that holds their state; when
    there are none, that is the fixed point. Every value read lies between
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
    factors = recon_factors(mask.chunks, block_voxels=block_voxels, cubic=True,
                            min_blocks=ex.parallelism() if min_blocks is None else min_blocks)
    chunks = tuple(tuple(sum(c[i:i + f]) for i in range(0, len(c), f)) for c, f in zip(mask.chunks, factors, strict=True))
    grid = tuple(len(c) for c in chunks)
    side = max(max(c) for c in chunks)
    faces = ex.create("recon-faces", (2, *grid, 3, 2, side, side), (1, 1, 1, 1, 1, 1, side, side), mask.dtype)
    run = uuid.uuid4().hex
    common = dict(run=run, paths=paths, faces=faces, mask_path=mask_path, starts=_chunk_starts(chunks),
                  chunks=chunks, shape=mask.shape, depth=morphology.halo(1, mode), mode=mode, radius=radius,
                  raise_by=raise_by, negate=negate)
    versions: dict[tuple[int, ...], int] = {}
    homes: dict[tuple[int, ...], str] = {}
    blocks = list(np.ndindex(*grid))
    active = set(blocks)
    axis = max((a for a in range(3) if common["depth"][a]), key=lambda a: (grid[a], -a))  # the sweeps' axis
    try:
        for rounds in range(1, max_rounds + 1):
            sweep = 0 if rounds == 1 else (1 if rounds % 2 == 0 else -1)
            if sweep:  # every block from the first active slab on, in the sweep's order
                start = min(sweep * q[axis] for q in active)
                order = sorted((q for q in blocks if sweep * q[axis] >= start), key=lambda q: sweep * q[axis])
            else:
                order = blocks
            tasks: dict = {}
            before: dict = {}
            for loc in order:
                home = homes.get(loc)
                before[loc] = [q for q in _neighbours(loc, grid, mode) if q in tasks
                               and sweep * (q[axis] - loc[axis]) < 0] if sweep else []
                with dask.annotate(workers=[home], allow_other_workers=True) if home else nullcontext():
                    tasks[loc] = dask.delayed(_recon_task)(
                        loc, versions=dict(versions), first=rounds == 1, deps=[tasks[q] for q in before[loc]],
                        woken=loc in active, **common,
                        dask_key_name=f"reconstruct-{rounds}-{'-'.join(map(str, loc))}-{run[:8]}")
            results = ex.compute(list(tasks.values()))
            for loc, changed, _, where in results:
                if where:
                    homes[loc] = where
                if changed:
                    versions[loc] = versions.get(loc, 0) + 1
            # only the neighbours facing a changed border that they have not read yet run again (a block's
            # own interior is at its fixed point for the halo it has seen)
            active = set()
            for loc, _, sides, _ in results:  # (no sides where nothing changed)
                for d in sides:
                    q = tuple(int(x + dx) for x, dx in zip(loc, d, strict=True))
                    if all(0 <= q[a] < grid[a] for a in range(3)) and loc not in before.get(q, ()):
                        active.add(q)
            if not active:  # the fixed point
                latest = {q: v % 2 for q, v in versions.items()}
                out = da.map_blocks(_latest_block, paths=paths, latest=latest, factors=factors, chunks=mask.chunks,
                                    dtype=mask.dtype, name=f"reconstructed-{uuid.uuid4().hex}")
                return out, rounds
        raise RuntimeError(f"grey-scale reconstruction did not converge in {max_rounds} rounds")
    finally:
        releases = []
        for i, home in enumerate(sorted(set(homes.values())) or [None]):
            with dask.annotate(workers=[home], allow_other_workers=True) if home else nullcontext():
                releases.append(dask.delayed(_release_states)(run, dask_key_name=f"release-{i}-{run[:8]}"))
        ex.compute(releases)
