"""Chunked distance-transform markers: :func:`distance_regions`, equal to :func:`.kernels.segment.distance.distance_regions`.

* the capped distance map is a ``map_overlap`` with the halo that the cap
  needs (:func:`.kernels.segment.distance.halo`): exact;
* the h-maxima come from the chunked grey-scale reconstruction (exact, its
  start and mask made from the distance's zarr by its tasks), their tops are
  chunked connected components labelled with each top's highest dome in the
  same pass, reduced over the array: exact. The markers are a look-up of the
  tops' chunk labels that the tasks read (:class:`.labelling.LabelSource`),
  never stored;
* the flooding of ``-distance`` (:func:`flood`) runs per connected component
  of the mask: exact. A component inside one chunk is flooded in that chunk's
  task, which also writes the chunk; a component across chunks in its own box
  (a distance peak or two per object leaves most chunks, halo and all,
  without a marker, so a per-chunk flood would lose or mislabel them);
* the merge reads per-chunk tables (peaks, marker centroids, saddles over the
  faces of each chunk and the faces it shares with its upper neighbours),
  reduced over the array: exact for the regions it is given.
"""

from __future__ import annotations

import functools
import itertools
import uuid

import dask
import dask.array as da
import numpy as np
from scipy import ndimage as ndi

from ..kernels.segment import distance as kd
from .executor import Executor, _block_regions, _chunk_starts
from .labelling import Labelled, LabelSource, chunk_pairs, components, label_chunks, union_lut
from .local import map_grown
from .reconstruction import lowered
from .reductions import _lookup


def _distance_block(mask, *, cap, spacing):
    return kd.distance_map(mask, cap=cap, spacing=spacing)


def _tops_block(dome):
    lab, _ = ndi.label(kd.dome_tops(dome, np.float32(0)), structure=kd.FULL_3D)
    return lab


def _dome_summary(dome, lab):
    """The highest h-dome of each of the chunk's top labels 0..k (the label pass's own summary)."""
    out = np.zeros(int(lab.max()) + 1 if lab.size else 1)
    inside = lab > 0
    np.maximum.at(out, lab[inside], dome[inside])
    return out


def _table_task(region, *, regions, dist, markers: LabelSource, n, shape):
    """One chunk's peak table and its saddles, the faces towards its upper neighbours included."""
    import zarr

    lo = [s.start for s in region]
    hi = [min(n_, s.stop + 1) for s, n_ in zip(region, shape, strict=True)]
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    inner = tuple(slice(0, s.stop - s.start) for s in region)
    r = zarr.open_array(regions, mode="r")[box]
    d = zarr.open_array(dist, mode="r")[box]
    m = markers.box(lo, [s.stop for s in region])
    peaks = kd.peak_table(r[inner], d[inner], m, n=n, origin=lo)
    within = tuple(s.stop - s.start for s in region)
    return peaks, kd.saddle_table(r, d, within=within)


#: voxels of component boxes that one flooding task holds (a larger component gets a task of its own)
FLOOD_BATCH = 1 << 23
#: voxels: a box this large is written as a 3D array of its own, so that each chunk reads only its part
OWN_ARRAY = 1 << 18
#: elements per zarr chunk of a batch's small boxes (flattened one after the other): a chunk reads little more
#: than the boxes that reach it
SHARED_CHUNK = 1 << 16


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


def _flood_batch(batch, *, dist: str, markers: LabelSource, comps: LabelSource, name: str, root: str) -> list:
    """:func:`.kernels.segment.distance.flood` in each component's box (``batch``: (c, lo, hi) rows).

    A large box is written as a 3D array of its own; the small ones one after
    the other into one flat array, written once. A component with no marker
    stays 0 and is written nowhere.

    Returns
    -------
    [(c, lo, hi, path, at)]: where each flooded box lies (``at`` None: a 3D array; else its offset in the flat one)
    """
    import zarr

    d_arr = zarr.open_array(dist, mode="r")
    pieces, small, at = [], [], 0
    flat = f"{root}/{name}-flat.zarr"
    for c, lo, hi in batch:
        inside = comps.box(lo, hi) == c
        m = np.where(inside, markers.box(lo, hi), 0)
        if not m.any():
            continue
        box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
        regions = kd.flood(d_arr[box], m, inside)
        if regions.size >= OWN_ARRAY:
            path = f"{root}/{name}-{c}.zarr"
            zarr.create_array(store=path, shape=regions.shape, chunks=tuple(min(x, 64) for x in regions.shape),
                              dtype=np.int64, fill_value=0, compressors=None, zarr_format=3)[...] = regions
            pieces.append((c, lo, hi, path, None))
        else:
            small.append(regions.ravel())
            pieces.append((c, lo, hi, flat, at))
            at += regions.size
    if small:
        zarr.create_array(store=flat, shape=(at,), chunks=(min(at, SHARED_CHUNK),), dtype=np.int64, fill_value=0,
                          compressors=None, zarr_format=3)[...] = np.concatenate(small)
    return pieces


def _assemble_task(loc, region, *, local, table, is_local, dist, markers: LabelSource, pieces, out) -> int:
    """One chunk of the regions: its own components flooded here, then the boxes of the others that reach it.

    ``table`` maps the chunk's labels to the components, ``is_local`` says
    (per chunk label) which of those lie in this chunk alone (their whole flood is in the chunk:
    flooding them together gives each its own flood, for no flood crosses
    from one component to another).
    """
    import zarr

    lo = [s.start for s in region]
    hi = [s.stop for s in region]
    chunk_labels = zarr.open_array(local, mode="r")[region]
    comp = table[chunk_labels]
    mine = is_local[chunk_labels]
    out_block = np.zeros(comp.shape, dtype=np.int64)
    if mine.any():
        m = np.where(mine, markers.box(lo, hi), 0)
        if m.any():
            out_block = kd.flood(zarr.open_array(dist, mode="r")[region], m, mine)
    start, stop = np.array(lo), np.array(hi)
    opened: dict[str, object] = {}
    for c, plo, phi, path, at in pieces:
        a, b = np.maximum(plo, start), np.minimum(phi, stop)
        here = tuple(slice(int(x - s), int(y - s)) for x, y, s in zip(a, b, start, strict=True))
        theirs = tuple(slice(int(x - s), int(y - s)) for x, y, s in zip(a, b, plo, strict=True))
        if path not in opened:
            opened[path] = zarr.open_array(path, mode="r")
        src = opened[path]
        if at is None:
            part = src[theirs]
        else:
            shape = tuple(int(x) for x in phi - plo)
            part = src[at: at + int(np.prod(shape))].reshape(shape)[theirs]
        take = comp[here] == c
        out_block[here][take] = part[take]
    zarr.open_array(out, mode="r+")[region] = out_block
    return 1


def _grid_range(lo, hi, starts):
    """The chunks (first, last) per axis that the box [lo, hi) reaches."""
    return [(int(np.searchsorted(starts[a], lo[a], side="right") - 1),
             int(np.searchsorted(starts[a], hi[a] - 1, side="right") - 1)) for a in range(3)]


def flood(dist: da.Array, markers: LabelSource, parts: tuple[Labelled, np.ndarray, int], ex: Executor) -> da.Array:
    """The marker-controlled watershed of ``-dist`` inside the components ``parts`` of the mask (exact).

    A flood never crosses from one 26-connected component of the mask to
    another. A component inside one chunk is flooded by that chunk's task
    (which reads the chunk alone and writes its regions); a component across
    chunks in its own box, in tasks of up to :data:`FLOOD_BATCH` voxels of
    boxes each (a larger component alone), whose boxes the chunks' tasks then
    copy. A box's task holds about 21 bytes a voxel of its boxes (the
    distance, the int64 markers and regions, the mask) besides scikit-image's
    queue: the largest object's box, not the volume, bounds the memory.
    ``parts`` is :func:`.labelling.components` of the mask with
    :func:`_boxes_summary`.
    """
    lab, lut, k = parts
    chunks = lab.local.chunks
    starts = _chunk_starts(chunks)
    box = component_boxes(lab, lut, k, chunks)
    is_local = np.zeros(k + 1, dtype=bool)
    spanning = []
    for c in range(1, k + 1):
        reach = _grid_range(box[c, 0], box[c, 1], starts)
        if all(a == b for a, b in reach):
            is_local[c] = True
        else:
            spanning.append(c)
    batches: list[list[tuple]] = [[]]
    held = 0
    for c in spanning:
        size = int(np.prod(box[c, 1] - box[c, 0]))
        if batches[-1] and held + size > FLOOD_BATCH:
            batches.append([])
            held = 0
        batches[-1].append((c, box[c, 0], box[c, 1]))
        held += size
    comps = lab.source(lut)
    dist_path = ex.path_of(dist)
    tag = uuid.uuid4().hex[:8]
    tasks = [dask.delayed(_flood_batch)(batch, dist=dist_path, markers=markers, comps=comps,
                                        name=f"flood-{i}-{tag}", root=str(ex.root),
                                        dask_key_name=f"distance-flood-{i}-{tag}")
             for i, batch in enumerate(b for b in batches if b)]
    pieces = list(itertools.chain.from_iterable(ex.compute(tasks))) if tasks else []
    # each chunk gets the pieces that reach it, and its own labels' table
    reaching: dict[tuple[int, ...], list] = {}
    for piece in pieces:
        reach = _grid_range(piece[1], piece[2], starts)
        for q in itertools.product(*(range(a, b + 1) for a, b in reach)):
            reaching.setdefault(q, []).append(piece)
    out = ex.create("distance-flood", dist.shape, tuple(c[0] for c in chunks), np.int64)
    counts = np.diff(np.append(lab.offsets.ravel(), lab.n))  # each chunk's labels are 1..count
    tasks = []
    for loc, region, count in zip(np.ndindex(*lab.local.numblocks), _block_regions(chunks), counts, strict=True):
        off = int(lab.offsets[loc])
        table = lut[off: off + count + 1].copy()
        table[0] = 0
        tasks.append(dask.delayed(_assemble_task)(
            loc, region, local=lab.path, table=table, is_local=is_local[table], dist=dist_path, markers=markers,
            pieces=reaching.get(loc, []), out=out,
            dask_key_name=f"distance-assemble-{'-'.join(map(str, loc))}-{tag}"))
    ex.compute(tasks)
    return ex.adopt(out, chunks)


def _and_block(obj, core):
    return obj & core


def distance_regions(obj: da.Array, ex: Executor, *, h: float, cap: float, merge: bool, neck_ratio: float,
                     separation: float, relative_h: float = 0.1, ridge_tolerance: float = 1.0, spacing=None,
                     core: da.Array | None = None,
                     parts: tuple[Labelled, np.ndarray, int] | None = None) -> tuple[da.Array, int, int]:
    """Chunked :func:`.kernels.segment.distance.distance_regions` on the persisted objects' mask ``obj`` (the distance
    map taken on ``core & obj`` where a persisted core is given). ``parts``: :func:`.labelling.components`
    of ``obj`` with :func:`_boxes_summary`, when the caller has them.

    Returns
    -------
    (regions, n_markers, k): int64 regions 1..k (in ``obj``'s chunks, a look-up of a persisted array), the
    markers, k
    """
    if ex.path_of(obj) is None:
        obj = ex.persist("objects", obj)
    depth = kd.halo(cap, spacing)
    sources = [obj] if core is None else [obj, core]
    dist = map_grown(ex, "distance", functools.partial(_distance_block, cap=float(cap), spacing=spacing),
                     sources, depth=depth, dtype=np.float32, combine=None if core is None else _and_block)
    low, _ = lowered(dist, ex, h=h)
    # the tops labelled on the h-dome itself, each chunk's highest dome per label from the same pass
    dome = da.map_blocks(np.add, dist, low, dtype=np.float32)
    tops = label_chunks(dome, ex, label=_tops_block, name="dome-tops", summary=_dome_summary)
    pairs, _ = chunk_pairs(tops, ex, shifts=True)
    lut, k = union_lut(tops.n, pairs)
    highest = np.zeros(k + 1)
    for off, top in zip(tops.offsets.ravel(), tops.summaries, strict=True):
        np.maximum.at(highest, lut[off + np.arange(1, len(top))], top[1:])
    keep = highest >= h - kd.TOLERANCE
    keep[0] = False
    renumber = np.zeros(k + 1, dtype=np.int64)
    renumber[keep] = np.arange(1, int(keep.sum()) + 1)
    n = int(keep.sum())
    markers = tops.source(renumber[lut])
    if parts is None:
        parts = components(obj, ex, name="flood-parts", summary=_boxes_summary)
    regions = flood(dist, markers, parts, ex)
    if n < 2:
        return regions, n, n
    paths = dict(regions=ex.path_of(regions), dist=ex.path_of(dist))
    tasks = [dask.delayed(_table_task)(r, **paths, markers=markers, n=n, shape=obj.shape)
             for r in _block_regions(obj.chunks)]
    results = ex.compute(tasks)
    peaks = kd.combine_peaks([p for p, _ in results])
    saddles = kd.combine_saddles([s for _, s in results])
    table = kd.merge_lut(peaks, saddles, neck_ratio=neck_ratio, separation=separation, merge_bulges=merge,
                         relative_h=relative_h, ridge_tolerance=ridge_tolerance, spacing=spacing)
    # a look-up of the persisted regions, read where it is needed (storing it would cost a pass)
    merged = regions.map_blocks(_lookup, table=table, dtype=np.int64)
    return merged, n, int(table.max())
