"""Where chunked work is computed and where its intermediates live; the regions that tasks read.

:class:`Executor` computes dask collections (the stage passes ``ctx.compute``)
and stores intermediate arrays as zarr under a scratch directory, so a worker
holds a few chunks with their halos, never the volume. The helpers give the
regions of an array's blocks, a chunk's box grown by a halo (clipped at the
array's faces as ``map_overlap``'s ``boundary="none"`` is), and slabs of whole
slices read straight from a scratch zarr (:func:`slabs_of`, at most
:data:`SLAB_BYTES` of int64 per slab).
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

from ctflow import paths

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


def _chunk_starts(chunks) -> list[list[int]]:
    """The first index of every chunk along each axis."""
    return [np.concatenate([[0], np.cumsum(c)[:-1]]).astype(int).tolist() for c in chunks]


def _box(loc, starts, chunks, depth, shape):
    """The chunk ``loc``'s region grown by ``depth`` (clipped to the array): (lo, hi) per axis."""
    lo = [max(0, starts[a][loc[a]] - depth[a]) for a in range(3)]
    hi = [min(shape[a], starts[a][loc[a]] + chunks[a][loc[a]] + depth[a]) for a in range(3)]
    return lo, hi


def _read_grown(path, lo, hi, shape, grow):
    """The box [lo, hi) of a zarr grown by ``grow`` voxels per axis, clipped at the array's faces as
    ``map_overlap``'s boundary="none" is: (the grown box, the slices of [lo, hi) within it)."""
    import zarr

    glo = [max(0, a - d) for a, d in zip(lo, grow, strict=True)]
    ghi = [min(n, b + d) for b, d, n in zip(hi, grow, shape, strict=True)]
    v = zarr.open_array(path, mode="r")[tuple(slice(a, b) for a, b in zip(glo, ghi, strict=True))]
    return v, tuple(slice(a - g, b - g) for a, b, g in zip(lo, hi, glo, strict=True))


def slabs_of(arr: da.Array, ex: Executor) -> da.Array:
    """``arr`` in slabs of whole slices, at most :data:`SLAB_BYTES` of int64 per slab (thinner for larger
    slices, so that a task's memory does not grow with the volume), read straight from its scratch zarr
    when ``ex`` persisted it (a rechunk would hold every chunk that a row of slabs touches)."""
    z = max(1, min(arr.chunks[0][0], SLAB_BYTES // (8 * arr.shape[1] * arr.shape[2])))
    slabs = (z, arr.shape[1], arr.shape[2])
    path = ex.path_of(arr)
    return arr.rechunk(slabs) if path is None else da.from_zarr(path, chunks=slabs)
