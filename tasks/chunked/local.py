"""Chunked local operators: the :mod:`..kernels.segment.morphology` kernels under ``map_overlap``, exact.

Each runs with ``boundary="none"`` and a halo derived from its footprint
(:func:`.morphology.halo`), so every voxel sees the neighbourhood it has in one
array.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Sequence

import dask
import dask.array as da
import numpy as np
from scipy import ndimage as ndi

from ..kernels.segment import morphology
from .executor import Executor, _block_regions, _read_grown
from .reconstruction import recon_factors

#: voxels of one block of :func:`map_grown`, at most: whole chunks are merged along the axes where the halo
#: costs most, for a 16-voxel halo round a 32-voxel-thick chunk reads two and a half times the chunk
GROWN_BLOCK_VOXELS = 1 << 23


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


def _grown_task(region, *, fn, paths, shape, depth, combine, out):
    import zarr

    lo = [r.start for r in region]
    hi = [r.stop for r in region]
    boxes = [_read_grown(p, lo, hi, shape, depth) for p in paths]
    inner = boxes[0][1]
    v = boxes[0][0] if combine is None else combine(*(b for b, _ in boxes))
    zarr.open_array(out, mode="r+")[region] = fn(v)[inner]
    return 1


def map_grown(ex: Executor, name: str, fn: Callable[[np.ndarray], np.ndarray], sources: Sequence[da.Array], *,
              depth: Sequence[int], dtype, combine: Callable | None = None,
              block_voxels: int = GROWN_BLOCK_VOXELS, min_blocks: int | None = None) -> da.Array:
    """``map_overlap(fn, ..., depth, boundary="none")`` of persisted arrays, stored: exact.

    Each task reads its block (whole chunks merged up to ``block_voxels``,
    along the axes whose chunks are thinnest against the halo first, at least
    ``min_blocks`` blocks: the executor's parallelism by default) grown by
    ``depth`` straight from the sources' zarrs (``combine(*boxes)`` of several
    sources, else the one), and writes ``fn``'s centre into a scratch zarr in
    the sources' chunks. A task holds one grown block, and the graph has no
    edges between blocks.
    """
    paths = [ex.path_of(s) for s in sources]
    if None in paths or any(s.chunks != sources[0].chunks for s in sources):
        raise ValueError("map_grown: the sources must be persisted arrays with the same chunks")
    chunks = sources[0].chunks
    order = sorted(range(3), key=lambda a: (-depth[a] / chunks[a][0], -a))
    factors = recon_factors(chunks, block_voxels=block_voxels, order=order,
                            min_blocks=ex.parallelism() if min_blocks is None else min_blocks)
    blocks = tuple(tuple(sum(c[i:i + f]) for i in range(0, len(c), f)) for c, f in zip(chunks, factors, strict=True))
    out = ex.create(name, sources[0].shape, tuple(c[0] for c in chunks), dtype)
    tag = uuid.uuid4().hex[:8]
    tasks = [dask.delayed(_grown_task)(region, fn=fn, paths=paths, shape=sources[0].shape, depth=tuple(depth),
                                       combine=combine, out=out, dask_key_name=f"{name}-{i}-{tag}")
             for i, region in enumerate(_block_regions(blocks))]
    ex.compute(tasks)
    return ex.adopt(out, chunks)
