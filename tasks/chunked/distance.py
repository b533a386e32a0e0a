"""Chunked distance-transform markers: :func:`distance_regions`, equal to :func:`.kernels.distance.distance_regions`.

* the capped distance map is a ``map_overlap`` with the halo that the cap
  needs (:func:`.kernels.distance.halo`): exact;
* the h-maxima come from the chunked grey-scale reconstruction (exact), their
  tops are chunked connected components, and each top's highest dome is a
  per-chunk maximum reduced over the array: exact;
* the flooding of ``-distance`` (:func:`flood`) runs in each connected
  component's box: exact. A distance peak or two per object leaves most
  chunks, halo and all, without a marker, so a per-chunk flood would lose or
  mislabel the objects that cross them;
* the merge reads per-chunk tables (peaks, marker centroids, saddles over the
  faces of each chunk and the faces it shares with its upper neighbours),
  reduced over the array: exact for the regions it is given.
"""

from __future__ import annotations

import uuid

import dask
import dask.array as da
import numpy as np
from scipy import ndimage as ndi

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


#: voxels of component boxes that one flooding task holds (a larger component gets a task of its own)
FLOOD_BATCH = 1 << 23
#: voxels: a box this large is written as a 3D array of its own, so that each chunk reads only its part
OWN_ARRAY = 1 << 18


def _boxes_summary(block, lab):
    return ndi.find_objects(lab)


def component_boxes(lab, lut: np.ndarray, k: int, chunks) -> np.ndarray:
    """(k + 1, 2, 3) int64: each component's bounding box (lower, upper corner) from the chunks' boxes."""
    box = np.zeros((k + 1, 2, 3), dtype=np.int64)
    box[:, 0], box[:, 1] = np.iinfo(np.int64).max, -1
    for off, region, found in zip(lab.offsets.ravel(), _block_regions(chunks), lab.summaries, strict=True):
        start = np.array([r.start for r in region])
        for i, sl in enumerate(found):
            if sl is not None:
                c = int(lut[int(off) + i + 1])
                box[c, 0] = np.minimum(box[c, 0], start + [x.start for x in sl])
                box[c, 1] = np.maximum(box[c, 1], start + [x.stop for x in sl])
    return box


def _flood_batch(batch, *, dist: str, markers: str, comp: str) -> int:
    """:func:`.kernels.distance.flood` in each component's box, written where ``batch`` says.

    ``batch``: (c, lo, hi, path, at): a 3D array of the box's shape at ``path``
    (``at`` None), or the flattened box at ``path[at:]`` (a 1-D array shared by the batch's small boxes).
    """
    import zarr

    arrays = {k: zarr.open_array(v, mode="r") for k, v in (("d", dist), ("m", markers), ("c", comp))}
    opened: dict[str, object] = {}
    for c, lo, hi, path, at in batch:
        box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
        inside = arrays["c"][box] == c
        regions = kd.flood(arrays["d"][box], np.where(inside, arrays["m"][box], 0), inside)
        if path not in opened:  # the batch's small boxes share one array
            opened[path] = zarr.open_array(path, mode="r+")
        dest = opened[path]
        if at is None:
            dest[...] = regions
        else:
            dest[at: at + regions.size] = regions.ravel()
    return 1


def _assemble_block(comp_block, *, pieces, block_info=None):
    """One chunk of the regions from the flooded boxes that reach it (``pieces``: (c, lo, hi, path, at))."""
    import zarr

    loc = block_info[0]["array-location"]
    start, stop = np.array([a for a, _ in loc]), np.array([b for _, b in loc])
    out = np.zeros(comp_block.shape, dtype=np.int64)
    opened: dict[str, object] = {}
    for c, lo, hi, path, at in pieces:
        a, b = np.maximum(lo, start), np.minimum(hi, stop)
        if np.any(a >= b):
            continue
        mine = tuple(slice(int(x - s), int(y - s)) for x, y, s in zip(a, b, start, strict=True))
        theirs = tuple(slice(int(x - s), int(y - s)) for x, y, s in zip(a, b, lo, strict=True))
        if path not in opened:
            opened[path] = zarr.open_array(path, mode="r")
        src = opened[path]
        if at is None:
            part = src[theirs]
        else:
            shape = tuple(int(x) for x in hi - lo)
            part = src[at: at + int(np.prod(shape))].reshape(shape)[theirs]
        take = comp_block[mine] == c
        out[mine][take] = part[take]
    return out


def flood(dist: da.Array, markers: da.Array, mask: da.Array, ex: Executor) -> da.Array:
    """The marker-controlled watershed of ``-dist`` inside ``mask``, one connected component at a time (exact).

    A flood never crosses from one 26-connected component of the mask to
    another, so each component is flooded in its own box: tasks of up to
    :data:`FLOOD_BATCH` voxels of boxes each (a larger component alone), and
    the chunks are assembled from the boxes that reach them. A task holds
    about 21 bytes a voxel of its boxes (the distance, the int64 markers and
    regions, the mask) besides scikit-image's queue: the largest object's box,
    not the volume, bounds the memory.
    """
    lab, lut, k = components(mask, ex, name="flood-parts", summary=_boxes_summary)
    comp = ex.persist("flood-components", lab.lookup(lut))
    box = component_boxes(lab, lut, k, mask.chunks)
    paths = {"dist": ex.path_of(dist), "markers": ex.path_of(markers), "comp": ex.path_of(comp)}
    batches: list[list[tuple]] = [[]]
    held = 0
    for c in range(1, k + 1):
        size = int(np.prod(box[c, 1] - box[c, 0]))
        if batches[-1] and held + size > FLOOD_BATCH:
            batches.append([])
            held = 0
        batches[-1].append((c, box[c, 0], box[c, 1], size))
        held += size
    pieces, tasks = [], []
    for i, batch in enumerate(b for b in batches if b):
        small = sum(size for *_, size in batch if size < OWN_ARRAY)
        shared = ex.create(f"flood-{i}", (small,), (min(small, 1 << 20),), np.int64) if small else None
        at = 0
        mine = []
        for c, lo, hi, size in batch:
            if size >= OWN_ARRAY:
                shape = tuple(int(x) for x in hi - lo)
                mine.append((c, lo, hi, ex.create(f"flood-{i}-{c}", shape, tuple(min(x, 64) for x in shape),
                                                  np.int64), None))
            else:
                mine.append((c, lo, hi, shared, at))
                at += size
        pieces += mine
        tasks.append(dask.delayed(_flood_batch)(mine, **paths, dask_key_name=f"distance-flood-{i}-{uuid.uuid4().hex[:8]}"))
    ex.compute(tasks)
    regions = comp.map_blocks(_assemble_block, pieces=pieces, dtype=np.int64)
    return ex.persist("distance-flood", regions)


def distance_regions(obj: da.Array, ex: Executor, *, h: float, cap: float, merge: bool, neck_ratio: float,
                     separation: float, relative_h: float = 0.1, spacing=None,
                     core: da.Array | None = None) -> tuple[da.Array, int, int]:
    """Chunked :func:`.kernels.distance.distance_regions` on the persisted objects' mask ``obj`` (the distance
    map taken on ``core & obj`` where a core is given).

    Returns
    -------
    (regions, n_markers, k): int64 regions 1..k (persisted, in ``obj``'s chunks), the markers, k
    """
    depth = kd.halo(cap, spacing)
    dist = ex.persist("distance", da.map_overlap(_distance_block, obj if core is None else core & obj, depth=depth,
                                                  boundary="none", dtype=np.float32, cap=float(cap),
                                                  spacing=spacing))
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

