"""The chunked marker-controlled watershed: each chunk flooded in its box, from the global markers.

Each task floods its chunk plus a halo of ``halo`` voxels (the gradient made
in the task from the volume) and keeps the chunk: an approximation of the
watershed of one array, measured in the tests.
"""

from __future__ import annotations

import uuid

import dask
import dask.array as da
import numpy as np

from ..kernels.segment import morphology
from ..kernels.segment import watershed as ws
from .executor import Executor, _box, _chunk_starts, _read_grown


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
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    v, inner = _read_grown(volume, lo, hi, shape, (1, 1, 1))  # the gradient's own halo
    grad = morphology.morphological_gradient(v, mode=mode)[inner]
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
