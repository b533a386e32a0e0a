"""Chunked 3D markers: the study's slice regions, linked across slices, on slabs of whole slices: exact."""

from __future__ import annotations

import functools

import dask.array as da
import numpy as np

from ..kernels.segment import slicelinks as sl
from ..kernels.segment import watershed as ws
from .executor import Executor, slabs_of
from .labelling import label_chunks
from .local import erosion
from .reductions import _bincount, _lookup


def _slab_regions(objects, *, depth):
    return sl.slice_regions(objects, depth=depth)[0]


def _slab_tables(objects, regions):
    overlaps, inplane, _ = ws.region_tables(regions, n=int(regions.max()) if regions.size else 0)
    return overlaps, inplane


def markers_3d(obj: da.Array, ex: Executor, opts: ws.SegmentOptions) -> tuple[da.Array, int, int]:
    """Chunked :func:`.kernels.segment.watershed.markers_3d`: exact.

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
    reach = max(sl.LINK_STEPS)
    windows = [(max(0, b - reach), min(obj.shape[0], b + reach)) for b in bounds]
    across = []
    prev = 0
    planes = ex.batches([regions[lo:hi] for lo, hi in windows])
    for b, (lo, _), win in zip(bounds, windows, planes, strict=True):
        # the pairs (i, j) with prev <= i < b <= j <= i + reach: each pair once, at the first boundary after i
        for i in range(max(lo, prev), b):
            for step in sl.LINK_STEPS:
                j = i + step
                if b <= j < lo + len(win):
                    p = sl.count_pairs(win[i - lo], win[j - lo])
                    across.append(np.concatenate([np.full((len(p), 1), step, dtype=np.int64), p], axis=1))
        prev = b
    overlaps = sl.sum_rows([p[0] for p in parts] + across, 4)
    inplane = sl.sum_pairs([p[1] for p in parts])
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
