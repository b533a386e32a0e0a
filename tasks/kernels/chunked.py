"""The chunk-parallel layer of the segmentation: thin dask wrappers of the kernels.

Unlike the other kernel modules this one speaks dask: it wraps the NumPy
kernels of :mod:`.morphology` and :mod:`.watershed` so that the stage's result
equals :func:`.watershed.segment_array`'s on one array:

* local operators run with ``map_overlap``, ``boundary="none"`` and a halo
  derived from their footprint (:func:`.morphology.halo`): exact;
* histograms, sizes and tables are per-chunk counts summed (reductions): exact;
* grey-scale reconstruction iterates a per-chunk reconstruction with a
  one-voxel halo until no chunk changes (:func:`reconstruct_by_erosion`): exact,
  because every round gives values between the true result and the last
  round's, and a round without changes is a fixed point;
* connected components label each chunk, then join labels across chunk faces
  with union-find (:func:`components`): exact up to numbering;
* the watershed floods each chunk plus a halo of ``watershed_halo`` voxels
  from the global markers: an approximation, measured in the tests.

Intermediate arrays go to zarr under a scratch directory (:class:`Executor`),
so a worker holds a few chunks with their halos, never the volume.
"""

from __future__ import annotations

import itertools
import shutil
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

import dask
import dask.array as da
import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from . import morphology, thresholds
from . import watershed as ws

CROSS_3D = ndi.generate_binary_structure(3, 1)


class Executor:
    """Where chunked work is computed and where its intermediates are stored.

    Parameters
    ----------
    root : directory for zarr scratch arrays (removed by :meth:`cleanup`)
    compute : ``compute(list_of_collections) -> list_of_results``; the stage
        passes ``ctx.compute``; the default is ``dask.compute``.
    """

    def __init__(self, root: str | Path, compute: Callable[[list], list] | None = None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._compute = compute or (lambda cs: list(dask.compute(*cs)))
        self._paths: dict[str, str] = {}

    def compute(self, collections: Sequence) -> list:
        return self._compute(list(collections))

    def persist(self, name: str, arr: da.Array) -> da.Array:
        """Write ``arr`` to zarr in the scratch directory; return it read back lazily."""
        import zarr

        path = str(self.root / f"{name}-{uuid.uuid4().hex[:8]}.zarr")
        chunks = tuple(c[0] for c in arr.chunks)
        zarr.create_array(store=path, shape=arr.shape, chunks=chunks, dtype=arr.dtype, fill_value=0,
                          zarr_format=3)
        regions = _block_regions(arr.chunks)
        writes = [dask.delayed(_write_block)(path, b, r) for b, r in zip(arr.to_delayed().ravel(), regions, strict=True)]
        self.compute(writes)
        out = da.from_zarr(path, chunks=arr.chunks)
        self._paths[out.name] = path
        return out

    def drop(self, arr: da.Array) -> None:
        """Remove a persisted array's scratch files (when nothing reads it any more)."""
        path = self._paths.pop(arr.name, None)
        if path:
            shutil.rmtree(path, ignore_errors=True)

    def cleanup(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


def _block_regions(chunks) -> list[tuple[slice, ...]]:
    edges = []
    for c in chunks:
        starts = list(itertools.accumulate((0, *c)))
        edges.append([slice(a, b) for a, b in itertools.pairwise(starts)])
    return list(itertools.product(*edges))


def _write_block(path: str, block, region) -> int:
    import zarr

    zarr.open_array(path, mode="r+")[region] = block
    return 1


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


def _recon_block(current, mask, *, mode, active, block_info=None):
    loc = tuple(block_info[0]["chunk-location"]) if block_info else None
    if active is not None and loc not in active:
        return current
    return morphology.reconstruct_by_erosion(current, mask, mode=mode)


def _changed(new, old):
    return np.array([[[bool((new != old).any())]]])


def _neighbours(loc, grid, mode):
    ranges = [(0,) if (mode == "2d" and a == 0) else (-1, 0, 1) for a in range(3)]
    for d in itertools.product(*ranges):
        q = tuple(int(x + dx) for x, dx in zip(loc, d, strict=True))
        if all(0 <= q[a] < grid[a] for a in range(3)):
            yield q


def reconstruct_by_erosion(marker: da.Array, mask: da.Array, ex: Executor, *, mode: str,
                           max_rounds: int = 10_000) -> tuple[da.Array, int]:
    """Chunked grey-scale reconstruction by erosion: halo exchanges until nothing changes.

    Returns
    -------
    (result, rounds): the persisted result, equal to the single-array one, and
    the number of rounds that it took
    """
    mask = ex.persist("mask", mask)
    current = ex.persist("recon", da.maximum(marker, mask))
    grid = current.numblocks
    active = None  # every chunk in the first round
    depth = morphology.halo(1, mode)
    for rounds in range(1, max_rounds + 1):
        new = da.map_overlap(_recon_block, current, mask, depth=depth, boundary="none", dtype=current.dtype,
                             mode=mode, active=active,
                             name=f"reconstruct-round-{uuid.uuid4().hex}")
        new = ex.persist("recon", new)
        changed = da.map_blocks(_changed, new, current, dtype=bool, chunks=(1, 1, 1))
        (flags,) = ex.compute([changed])
        moved = [tuple(int(i) for i in loc) for loc in np.argwhere(flags)]
        ex.drop(current)
        current = new
        if not moved:
            return current, rounds
        active = set()
        for loc in moved:
            active.update(_neighbours(loc, grid, mode))
    raise RuntimeError(f"grey-scale reconstruction did not converge in {max_rounds} rounds")


# ------------------------------------------------------------------ reductions


def value_range(volume: da.Array, ex: Executor) -> tuple[float, float]:
    lo, hi = ex.compute([volume.min(), volume.max()])
    return float(lo), float(hi)


def _hist_block(values, where, *, edges):
    w = None if where is None else where
    return thresholds.histogram(values, edges, where=w)[None, None, None, :]


def histogram(values: da.Array, edges: np.ndarray, ex: Executor, where: da.Array | None = None) -> np.ndarray:
    """Counts of ``values`` (where ``where``) in the bins ``edges``, summed over chunks: (B,) int64."""
    nb = len(edges) - 1
    if where is None:
        parts = da.map_blocks(_hist_block, values, None, edges=edges, dtype=np.int64, new_axis=3,
                              chunks=(1, 1, 1, nb))
    else:
        parts = da.map_blocks(_hist_block, values, where, edges=edges, dtype=np.int64, new_axis=3,
                              chunks=(1, 1, 1, nb))
    (h,) = ex.compute([parts.sum(axis=(0, 1, 2))])
    return np.asarray(h, dtype=np.int64)


def _bincount_block(labels, *, n):
    return np.bincount(labels.ravel(), minlength=n + 1)[None, None, None, :]


def sizes(labels: da.Array, n: int, ex: Executor) -> np.ndarray:
    """Voxels per label 0..n, summed over chunks: (n + 1,) int64."""
    parts = da.map_blocks(_bincount_block, labels, n=n, dtype=np.int64, new_axis=3, chunks=(1, 1, 1, n + 1))
    (s,) = ex.compute([parts.sum(axis=(0, 1, 2))])
    return np.asarray(s, dtype=np.int64)


# ------------------------------------------------------------------ connected components


def _label_block(mask, *, structure):
    lab, _ = ndi.label(mask, structure=structure)
    return lab.astype(np.int64)


def _block_max(labels):
    return np.array([[[int(labels.max()) if labels.size else 0]]], dtype=np.int64)


def _offset_block(labels, *, offsets, block_info=None):
    loc = tuple(block_info[0]["chunk-location"])
    return np.where(labels > 0, labels + offsets[loc], 0)


def _apply_lut(labels, *, lut):
    return lut[labels]


def face_pairs(labels: da.Array, ex: Executor, *, axes: Sequence[int] = (0, 1, 2),
               shifts: bool = True) -> np.ndarray:
    """Pairs of labels that touch across chunk faces: (P, 2) int64.

    ``labels`` must be numbered uniquely over the whole array. With ``shifts``
    the pairs include diagonal neighbours (26-connectivity), else only voxels
    facing each other.
    """
    planes = []
    for ax in axes:
        bounds = np.cumsum(labels.chunks[ax])[:-1]
        for b in bounds:
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[ax] = int(b) - 1
            hi[ax] = int(b)
            planes.append((ax, labels[tuple(lo)], labels[tuple(hi)]))
    if not planes:
        return np.zeros((0, 2), dtype=np.int64)
    values = ex.compute([da.stack([a, b]) for _, a, b in planes])
    pairs = []
    for (_ax, _, _), ab in zip(planes, values, strict=True):
        a, b = ab[0], ab[1]
        offsets = itertools.product((-1, 0, 1), repeat=2) if shifts else [(0, 0)]
        for d0, d1 in offsets:
            sa = tuple(slice(max(0, -d), a.shape[k] - max(0, d)) for k, d in enumerate((d0, d1)))
            sb = tuple(slice(max(0, d), a.shape[k] + min(0, d)) for k, d in enumerate((d0, d1)))
            pa, pb = a[sa], b[sb]
            both = (pa > 0) & (pb > 0)
            if both.any():
                pairs.append(np.stack([pa[both], pb[both]], axis=1))
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    return np.unique(np.concatenate(pairs), axis=0)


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


def unique_numbering(local: da.Array, ex: Executor) -> tuple[da.Array, int]:
    """Offset per-chunk labels (each 1..n_chunk) so that they are unique over the array."""
    local = ex.persist("local", local)
    (maxes,) = ex.compute([da.map_blocks(_block_max, local, dtype=np.int64, chunks=(1, 1, 1))])
    counts = maxes.ravel()
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).reshape(maxes.shape)
    offsets = {tuple(int(i) for i in loc): int(starts[tuple(loc)]) for loc in np.ndindex(maxes.shape)}
    return local.map_blocks(_offset_block, offsets=offsets, dtype=np.int64), int(counts.sum())


def components(mask: da.Array, ex: Executor, *, structure: np.ndarray = ws.FULL_3D) -> tuple[da.Array, int]:
    """Chunked connected components of ``mask``: (int64 labels 1..n numbered by smallest chunk label, n)."""
    local = mask.map_blocks(_label_block, structure=structure, dtype=np.int64)
    glob, n = unique_numbering(local, ex)
    full = bool(structure.sum() > 7)
    pairs = face_pairs(glob, ex, shifts=full)
    lut, k = union_lut(n, pairs)
    return ex.persist("components", glob.map_blocks(_apply_lut, lut=lut, dtype=np.int64)), k


def _border_labels(labels: da.Array, ex: Executor) -> np.ndarray:
    faces = []
    for ax in range(3):
        for idx in (0, -1):
            s = [slice(None)] * 3
            s[ax] = idx
            faces.append(labels[tuple(s)].ravel())
    (u,) = ex.compute([da.unique(da.concatenate(faces))])
    return np.asarray(u)


def _fill_block(mask, bg, *, keep_bg):
    return mask | ((bg > 0) & ~keep_bg[bg])


def fill_holes(mask: da.Array, ex: Executor, *, mode: str) -> da.Array:
    """Chunked :func:`.morphology.fill_holes` (6-connected background in 3D; per slice in 2D)."""
    if mode == "2d":
        if mask.chunks[1] != (mask.shape[1],) or mask.chunks[2] != (mask.shape[2],):
            raise ValueError("2d hole filling needs chunks holding whole slices")
        return mask.map_blocks(morphology.fill_holes, mode="2d", dtype=bool)
    bg, n = components(~mask, ex, structure=CROSS_3D)
    outside = np.zeros(n + 1, dtype=bool)
    outside[_border_labels(bg, ex)] = True
    outside[0] = True
    return da.map_blocks(_fill_block, mask, bg, keep_bg=outside, dtype=bool)


# ------------------------------------------------------------------ watershed


def _ws_block(grad, markers, mask, *, mode):
    return ws.watershed(grad, markers, mask, mode=mode)


def watershed(grad: da.Array, markers: da.Array, mask: da.Array, *, mode: str, halo: int) -> da.Array:
    """Marker-controlled watershed per chunk plus ``halo`` voxels, from global markers."""
    return da.map_overlap(_ws_block, grad, markers, mask, depth=(0, halo, halo) if mode == "2d" else halo,
                          boundary="none", dtype=np.int64, mode=mode, trim=True)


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
        grad = morphology.morphological_gradient(grey, mode="2d")
        regions = ws.watershed(grad, markers, obj, mode="2d")
        regions, _ = ws.link_slices(regions)
    else:
        regions, _ = ndi.label(obj, structure=ws.FULL_3D)
    return regions.astype(np.int64)


def _recon_2d(volume, *, radius):
    return morphology.reconstruct_by_erosion(morphology.grey_dilation(volume, radius=radius, mode="2d"),
                                             volume, mode="2d")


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
    volume = ex.persist("volume", volume)
    lo, hi = value_range(volume, ex)
    edges = thresholds.histogram_edges(lo, hi)
    before = histogram(volume, edges, ex)
    rounds = 0
    if opts.method == "morphological":
        if mode == "2d":
            grey = ex.persist("grey", volume.map_blocks(_recon_2d, radius=opts.texture_radius, dtype=np.float32))
            rounds = 1
        else:
            dil = grey_dilation(volume, radius=opts.texture_radius, mode=mode)
            grey, rounds = reconstruct_by_erosion(dil, volume, ex, mode=mode)
    else:
        grey = volume
    t_env = ws.envelope_threshold(None, opts, edges, before)
    env_raw = volume > t_env if t_env is not None else da.ones(volume.shape, dtype=bool, chunks=volume.chunks)
    env = env_raw
    after_env = histogram(grey, edges, ex, where=env)
    t_obj = thresholds.pick(opts.threshold, after_env, edges)
    info = ws.SegmentInfo(edges=edges, before=before, after=histogram(grey, edges, ex),
                          t_envelope=t_env, t_objects=t_obj)
    info.extra["rounds"] = rounds
    info.extra["grey"] = grey
    if opts.fill_holes:
        env = fill_holes(env, ex, mode=mode)
    if t_env is not None:
        env_lab, n_env = components(env, ex)
        keep = sizes(env_lab, n_env, ex) >= opts.min_size
        keep[0] = False
        env = env_lab.map_blocks(_apply_lut, lut=keep, dtype=bool)
    env = ex.persist("envelope", env)
    if mode == "2d":
        slabs = da.map_blocks(_slab_2d, volume, grey, t_env=t_env, t_obj=t_obj, opts=opts, dtype=np.int64)
        glob, n = unique_numbering(slabs, ex)
        pairs = face_pairs(glob, ex, axes=(0,), shifts=not ws.method_uses_watershed(opts))
        lut, k = union_lut(n, pairs)
        regions = ex.persist("regions", glob.map_blocks(_apply_lut, lut=lut, dtype=np.int64))
        (count,) = ex.compute([(regions > 0).sum()])
        info.extra["objects_voxels"] = int(count)
    else:
        obj = env_raw & (grey > t_obj)
        if opts.fill_holes:
            obj = fill_holes(obj, ex, mode=mode)
        obj = ex.persist("objects", obj)
        (count,) = ex.compute([obj.sum()])
        info.extra["objects_voxels"] = int(count)
        if ws.method_uses_watershed(opts):
            core = erosion(obj, radius=opts.marker_erosion, mode=mode)
            mark, n_mark = components(core, ex)
            keep = sizes(mark, n_mark, ex) >= opts.marker_min_size
            keep[0] = False
            mlut = np.where(keep, np.arange(n_mark + 1), 0)
            markers = ex.persist("markers", mark.map_blocks(_apply_lut, lut=mlut, dtype=np.int64))
            info.n_markers = int(keep.sum())
            grad = gradient(grey, mode=mode)
            regions = ex.persist("regions", watershed(grad, markers, obj, mode=mode, halo=watershed_halo))
            k = n_mark
        else:
            regions, k = components(obj, ex)
    lut = ws.size_lut(sizes(regions, k, ex), min_size=opts.min_size)
    info.extra["n_labels"] = max(int(lut.max()), 1)
    labels = da.map_blocks(_final_block, regions, env, lut=lut, dtype=np.uint32)
    return labels, info
