"""Chunked :func:`.kernels.segment.thin.join_thin`: the same look-up table, from tables made chunk by chunk.

The dense mask's components are the chunked connected components (26, as in
one array); its distance map is a :func:`.local.map_grown` with the halo that
the map's cap needs (exact); each chunk's :func:`.kernels.segment.thin.part_table`
is combined over the array, so the table equals the one array's.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import dask.array as da
import numpy as np

from ..kernels.segment import distance as kd
from ..kernels.segment import thin as kt
from .executor import Executor
from .labelling import components
from .local import map_grown
from .reductions import _lookup


def _table_block(regions, parts, dist, *, k):
    out = np.empty((1, 1, 1), dtype=object)
    out[0, 0, 0] = kt.part_table(regions, parts, dist, k=k)
    return out


def join_thin(regions: da.Array, dense: da.Array, ex: Executor, *, n: int, ridge_tolerance: float,
              spacing: Sequence[float] | None = None) -> da.Array:
    """``regions`` (1..n, in ``dense``'s chunks) with the regions of each thin component of ``dense`` joined: a
    look-up of ``regions`` (:func:`.kernels.segment.thin.join_thin`)."""
    limit = kt.thin_limit(ridge_tolerance, spacing)
    if limit <= 0 or n < 2:
        return regions
    dense = ex.persist("dense", dense)
    lab, lut, k = components(dense, ex, name="dense-parts")
    if k == 0:
        return regions
    cap = limit + 1.0
    dist = map_grown(ex, "dense-distance", functools.partial(kd.distance_map, cap=cap, spacing=spacing), [dense],
                     depth=kd.halo(cap, spacing), dtype=np.float32)
    tables = da.map_blocks(_table_block, regions, lab.lookup(lut), dist, k=k, dtype=object, chunks=(1, 1, 1))
    (arr,) = ex.compute([tables])
    tops, pairs = kt.combine_part_tables(list(np.asarray(arr).ravel()))
    table = kt.thin_lut(tops, pairs, n=n, limit=limit)
    return regions.map_blocks(_lookup, table=table, dtype=np.int64)
