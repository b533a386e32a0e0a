"""Chunked distance-transform markers: :func:`distance_regions`, equal to :func:`.kernels.distance.distance_regions`.

* the capped distance map is a ``map_overlap`` with the halo that the cap
  needs (:func:`.kernels.distance.halo`): exact;
* the h-maxima come from the chunked grey-scale reconstruction (exact), their
  tops are chunked connected components, and each top's highest dome is a
  per-chunk maximum reduced over the array: exact;
* the flooding of ``-distance`` is one task over the whole mask
  (:func:`_flood_task`), reading the persisted distance, markers and mask and
  writing the regions chunk by chunk: exact. A distance peak or two per
  object leaves most chunks, halo and all, without a marker, so a per-chunk
  flood loses or mislabels the objects that cross them. The task holds about
  21 bytes a voxel (the distance, the int64 markers and regions, the mask)
  besides scikit-image's queue;
* the merge reads per-chunk tables (peaks, marker centroids, saddles over the
  faces of each chunk and the faces it shares with its upper neighbours),
  reduced over the array: exact for the regions it is given.
"""

from __future__ import annotations

import dask
import dask.array as da
import numpy as np

from ..kernels import distance as kd
from .executor import Executor, _block_regions
from .labelling import components
from .reconstruction import reconstruct_by_erosion
from .reductions import _lookup


def _distance_block(mask, *, cap, spacing):
    return kd.distance_map(mask, cap=cap, spacing=spacing)


def _dome_block(labels, dist, low, *, n):
    """The highest dome per label in one chunk: (labels present, their maxima)."""
    lab = np.asarray(labels).ravel()
    inside = lab > 0
    if not inside.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    ids, inv = np.unique(lab[inside], return_inverse=True)
    out = np.zeros(len(ids))
    np.maximum.at(out, inv, (np.asarray(dist) + np.asarray(low)).ravel()[inside])
    return ids.astype(np.int64), out


def _table_task(region, *, regions, dist, markers, n, shape):
    """One chunk's peak table and its saddles, the faces towards its upper neighbours included."""
    import zarr

    lo = [s.start for s in region]
    hi = [min(n_, s.stop + 1) for s, n_ in zip(region, shape, strict=True)]
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    inner = tuple(slice(0, s.stop - s.start) for s in region)
    r = zarr.open_array(regions, mode="r")[box]
    d = zarr.open_array(dist, mode="r")[box]
    m = zarr.open_array(markers, mode="r")[box][inner]
    peaks = kd.peak_table(r[inner], d[inner], m, n=n, origin=lo)
    within = tuple(s.stop - s.start for s in region)
    return peaks, kd.saddle_table(r, d, within=within)


def _flood_task(*, dist: str, markers: str, mask: str, out: str) -> int:
    """:func:`.kernels.distance.flood` of the whole arrays at these scratch paths, written to ``out``."""
    import zarr

    d = zarr.open_array(dist, mode="r")[...]
    m = zarr.open_array(markers, mode="r")[...]
    o = zarr.open_array(mask, mode="r")[...]
    regions = kd.flood(d, m, o)
    del d, m, o
    zarr.open_array(out, mode="r+")[...] = regions
    return 1


def flood(dist: da.Array, markers: da.Array, mask: da.Array, ex: Executor) -> da.Array:
    """The marker-controlled watershed of ``-dist`` inside ``mask`` as one task (all three persisted by ``ex``)."""
    out = ex.create("distance-flood", dist.shape, (c[0] for c in dist.chunks), np.int64)
    paths = {k: ex.path_of(a) for k, a in (("dist", dist), ("markers", markers), ("mask", mask))}
    ex.compute([dask.delayed(_flood_task)(**paths, out=out, dask_key_name=f"distance-flood-{out[-13:-5]}")])
    return ex.adopt(out, dist.chunks)


def distance_regions(obj: da.Array, ex: Executor, *, h: float, cap: float, merge: bool, neck_ratio: float,
                     separation: float, relative_h: float = 0.1, spacing=None) -> tuple[da.Array, int, int]:
    """Chunked :func:`.kernels.distance.distance_regions` on the persisted objects' mask ``obj``.

    Returns
    -------
    (regions, n_markers, k): int64 regions 1..k (persisted, in ``obj``'s chunks), the markers, k
    """
    depth = kd.halo(cap, spacing)
    dist = ex.persist("distance", da.map_overlap(_distance_block, obj, depth=depth, boundary="none",
                                                  dtype=np.float32, cap=float(cap), spacing=spacing))
    negative = ex.persist("neg-distance", -dist)
    low, _ = reconstruct_by_erosion((np.float32(h) - dist).astype(np.float32), negative, ex, mode="3d")
    # read from the reconstruction's buffers as they are (each read twice: a copy would cost a pass)
    tops = da.map_blocks(kd.dome_tops, dist, low, dtype=bool)
    lab, lut, k = components(tops, ex, name="dome-tops")
    numbered = lab.lookup(lut)
    parts = [dask.delayed(_dome_block)(b, dd, lo, n=k) for b, dd, lo in
             zip(numbered.to_delayed().ravel(), dist.to_delayed().ravel(), low.to_delayed().ravel(), strict=True)]
    highest = np.zeros(k + 1)
    for ids, vals in ex.compute(parts):
        np.maximum.at(highest, ids, vals)
    keep = highest >= h - kd.TOLERANCE
    keep[0] = False
    renumber = np.zeros(k + 1, dtype=np.int64)
    renumber[keep] = np.arange(1, int(keep.sum()) + 1)
    n = int(keep.sum())
    markers = ex.persist("distance-markers", numbered.map_blocks(_lookup, table=renumber, dtype=np.int64))
    regions = flood(dist, markers, obj if ex.path_of(obj) else ex.persist("objects", obj), ex)
    if n < 2:
        return regions, n, n
    paths = dict(regions=ex.path_of(regions), dist=ex.path_of(dist), markers=ex.path_of(markers))
    tasks = [dask.delayed(_table_task)(r, **paths, n=n, shape=obj.shape) for r in _block_regions(obj.chunks)]
    results = ex.compute(tasks)
    peaks = kd.combine_peaks([p for p, _ in results])
    saddles = kd.combine_saddles([s for _, s in results])
    table = kd.merge_lut(peaks, saddles, neck_ratio=neck_ratio, separation=separation, merge_bulges=merge,
                         relative_h=relative_h, spacing=spacing)
    merged = ex.persist("distance-regions", regions.map_blocks(_lookup, table=table, dtype=np.int64))
    return merged, n, int(table.max())

