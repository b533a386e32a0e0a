"""The chunked segmentation pipeline: :func:`segment`, equal to :func:`.kernels.segment.watershed.segment_array`.

The steps are those of the single-array pipeline, each in its chunked form
from the modules beside this one; the 2D mode works on slabs of whole slices,
linked across slab faces.
"""

from __future__ import annotations

import functools

import dask.array as da
import numpy as np
from scipy import ndimage as ndi

from ..kernels.segment import morphology, thresholds
from ..kernels.segment import peel as pl
from ..kernels.segment import watershed as ws
from .distance import _boxes_summary, distance_regions
from .executor import Executor
from .flooding import watershed
from .labelling import (
    chunk_pairs,
    components,
    drop_fragments,
    fill_holes,
    fill_slices,
    label_chunks,
    lifted_holes,
    union_lut,
)
from .local import map_grown
from .markers import markers_3d
from .reconstruction import closing_by_reconstruction
from .reductions import _histogram_sum, histogram, sizes
from .thin import join_thin


def _surround_histogram(grey: da.Array, edges: np.ndarray, ex: Executor, *, t_dense: float) -> np.ndarray:
    """The histogram of :func:`.thresholds.surround_shell`'s voxels, the shell made block by block with its
    halo (:func:`.local.map_grown`)."""
    if ex.path_of(grey) is None:
        grey = ex.persist("grey", grey)
    depth = int(np.ceil(thresholds.SURROUND[1])) + 1
    shell = map_grown(ex, "surround", functools.partial(thresholds.surround_shell, t_dense=t_dense), [grey],
                      depth=(depth,) * 3, dtype=bool)
    return histogram(grey, edges, ex, where=shell)


def _slab_2d(volume, grey, *, t_env, t_obj, opts):
    """2D mode, one slab of whole slices: masks, markers, watershed, linked within the slab."""
    env = volume > t_env if t_env is not None else np.ones(volume.shape, dtype=bool)
    obj = env & (grey > t_obj)
    if opts.fill_holes:
        obj = morphology.fill_holes(obj, mode="2d")
    if ws.method_uses_watershed(opts):
        markers, _ = ws.markers_from_mask(obj, mode="2d", erosion=opts.marker_erosion,
                                          min_size=opts.marker_min_size)
        grad = morphology.morphological_gradient(volume, mode="2d")
        regions = ws.watershed(grad, markers, obj, mode="2d")
        regions, _ = ws.link_slices(regions)
    else:
        regions, _ = ndi.label(obj, structure=ws.FULL_3D)
    return regions.astype(np.int64)


def _recon_2d(volume, *, radius):
    return morphology.reconstruct_by_erosion(morphology.grey_dilation(volume, radius=radius, mode="2d"),
                                             volume, mode="2d")


def _label_hist_block(regions, volume, *, edges, n):
    return pl.label_histograms(regions, volume, edges, n=n)[None, None, None]


def peel_levels(kind: str, regions: da.Array, volume: da.Array, env: da.Array, edges: np.ndarray, n: int,
                ex: Executor, *, t_obj: float) -> np.ndarray:
    """Chunked :func:`.kernels.segment.peel.peel_levels` (``kind``): the per-label histograms, of the objects'
    insides (:func:`.kernels.segment.peel.interior`, for ``"auto"``) and of the envelope outside the objects, in one
    compute (the arrays they share are read once)."""
    nb = len(edges) - 1
    hists = [regions] if kind != "auto" else [regions, da.map_overlap(  # (a chunk thinner than the depth
        _interior_block, regions, env, depth=pl.PEEL_DEPTH, boundary="none", dtype=np.int64,  # is merged)
    ).rechunk(regions.chunks)]
    parts = [da.map_blocks(_label_hist_block, r, volume, edges=edges, n=n, dtype=np.int64,
                           new_axis=(3, 4), chunks=(1, 1, 1, n + 1, nb)).sum(axis=(0, 1, 2)) for r in hists]
    *hists, outside = ex.compute([*parts, _histogram_sum(volume, edges, env & (regions == 0))])
    hist = np.asarray(hists[0])
    return pl.peel_levels(kind, hist, np.asarray(hists[-1]), np.asarray(outside, dtype=np.int64), edges, t_obj)


def _cored_block(parts, core, *, n):
    has = np.zeros(n + 1, dtype=bool)
    has[parts[core]] = True
    return has[None, None, None]


def _with_no_core(obj_parts, core: da.Array, ex: Executor) -> da.Array:
    """Chunked :func:`.watershed.with_no_core` over the components ``obj_parts`` of the objects."""
    lab, lut, k = obj_parts
    parts = lab.lookup(lut)
    cored = da.map_blocks(_cored_block, parts, core, n=k, dtype=bool, new_axis=3, chunks=(1, 1, 1, k + 1))
    (has,) = ex.compute([cored.any(axis=(0, 1, 2))])
    has = np.asarray(has)
    has[0] = True
    return parts.map_blocks(lambda b: ~has[b], dtype=bool)


def _interior_block(regions, envelope):
    return pl.interior(regions, envelope)


def _peel_block(regions, volume, envelope, *, level):
    return pl.peel(regions, volume, envelope, level=level)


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
    volume, _, (lo, hi) = ex.store("volume", volume, also=[volume.min(), volume.max()])
    lo, hi = float(lo), float(hi)
    ws.check_range(lo, hi, count_nan=lambda: ex.compute([da.isnan(volume).sum()])[0])
    edges = thresholds.histogram_edges(lo, hi)
    before = histogram(volume, edges, ex)
    rounds = 0
    if opts.method == "morphological" and opts.texture_radius > 0:
        if mode == "2d":
            grey = ex.persist("grey", volume.map_blocks(_recon_2d, radius=opts.texture_radius, dtype=np.float32))
            rounds = 1
        else:
            grey, rounds = closing_by_reconstruction(volume, ex, radius=opts.texture_radius, mode=mode)
    else:
        grey = volume
    after = before if grey is volume else histogram(grey, edges, ex)
    t_dense = ws.surround_level(opts, after, edges)
    shell_hist = None if t_dense is None else _surround_histogram(grey, edges, ex, t_dense=t_dense)
    opts, n_phases = ws.resolve_phases(opts, after, edges, shell_hist)
    if n_phases == 2:
        grey, after = volume, before
    t_env = ws.envelope_threshold(None, opts, edges, before)
    env_raw = volume > t_env if t_env is not None else da.ones(volume.shape, dtype=bool, chunks=volume.chunks)
    env = env_raw
    after_env = after if t_env is None else histogram(grey, edges, ex, where=env)
    t_obj = ws.objects_level(opts, n_phases, t_env, after_env, edges)
    t_ext = ws.extent_level(opts, after_env, edges, t_obj)
    info = ws.SegmentInfo(edges=edges, before=before, after=after, t_envelope=t_env, t_objects=t_obj)
    info.extra["rounds"] = rounds
    info.extra["grey"] = grey
    info.extra["phases"] = n_phases
    if opts.fill_holes:
        env = fill_holes(env, ex, mode=mode)
    # two phases: the objects' mask is the envelope's own (one threshold, the same volume), filled once
    same_mask = n_phases == 2 and t_obj == t_env and grey is volume and t_ext is None
    filled_env = env
    if t_env is not None:
        parts, lut, k = components(env, ex, name="envelope-parts")
        keep = np.bincount(lut, weights=parts.sizes, minlength=k + 1) >= opts.min_size
        keep[0] = False
        env = parts.lookup(keep[lut])
    env = ex.persist("envelope", env)
    region_sizes = None
    if mode == "2d":
        slabs = da.map_blocks(_slab_2d, volume, grey, t_env=t_env, t_obj=t_obj, opts=opts, dtype=np.int64)
        lab = label_chunks(slabs, ex, label=np.asarray, name="slab-regions")
        pairs, _ = chunk_pairs(lab, ex, axes=(0,), shifts=not ws.method_uses_watershed(opts))
        lut, k = union_lut(lab.n, pairs)
        regions = ex.persist("regions", lab.lookup(lut))
        region_sizes = np.bincount(lut, weights=lab.sizes, minlength=k + 1).astype(np.int64)
        info.extra["objects_voxels"] = int(lab.sizes[1:].sum())
    else:
        info.extra["t_extent"] = t_ext
        unfilled = None
        if same_mask:
            obj = filled_env
        else:
            obj = unfilled = env_raw & (grey > (t_obj if t_ext is None else t_ext))
            if opts.fill_holes:
                obj = fill_holes(obj, ex, mode=mode)
        lifted = opts.fill_holes not in (False, "all") and unfilled is not None and grey is not volume  # plain envelope's stay
        if t_ext is not None and opts.fill_holes:  # then the cavities that the slices' rings close
            filled = fill_holes(fill_slices(ex.persist("objects", obj), env, ex), ex, mode=mode)
            if lifted:
                filled = lifted_holes(unfilled, filled, grey, volume, ex, radius=opts.texture_radius)
            obj, _, (count,) = ex.store("extent-filled", filled, also=[(filled & (grey > t_obj)).sum()])
        else:  # the count from the same compute as the mask's write
            if lifted:
                obj = lifted_holes(unfilled, obj, grey, volume, ex, radius=opts.texture_radius)
            obj, _, (count,) = ex.store("objects", obj, also=[(obj & (grey > t_obj)).sum()])
        info.extra["objects_voxels"] = int(count)
        if ws.method_uses_watershed(opts) and opts.markers != "study":
            core = obj_parts = None
            if n_phases == 2:  # the grains' core (:func:`.watershed.core_level`)
                info.extra["t_core"] = t_core = ws.core_level(before, edges, t_obj)
                core = obj & (volume > t_core)
                core = ex.persist("core", fill_holes(core, ex, mode=mode) if opts.fill_holes else core)
                parts, lut, kc = components(core, ex, name="core-specks")  # the noise's specks are no core
                keep = np.bincount(lut, weights=parts.sizes, minlength=kc + 1) >= opts.marker_min_size
                keep[0] = False
                core = ex.persist("core-kept", parts.lookup(keep[lut]))
                # the objects' components, read by the flood too (with their boxes)
                obj_parts = components(obj, ex, name="object-parts", summary=_boxes_summary)
                core = ex.persist("core-all", core | _with_no_core(obj_parts, core, ex))
            regions, info.n_markers, k = distance_regions(
                obj, ex, h=opts.marker_h, cap=opts.distance_halo, merge=opts.markers == "auto",
                neck_ratio=opts.neck_ratio, separation=opts.bulge_separation, relative_h=opts.relative_h,
                ridge_tolerance=opts.ridge_tolerance, spacing=opts.spacing, core=core, parts=obj_parts)
            if opts.markers == "auto":  # thin objects: the dense mask's components decide
                regions = join_thin(regions, obj & (volume > t_obj), ex, n=k, ridge_tolerance=opts.ridge_tolerance,
                                    spacing=opts.spacing)
        elif ws.method_uses_watershed(opts):
            markers, info.n_markers, k = markers_3d(obj, ex, opts)
            regions = watershed(volume, markers, obj, ex, mode=mode, halo=watershed_halo)
        if ws.method_uses_watershed(opts):
            if t_ext is not None:
                level = t_obj
                if opts.peel_level != "objects":
                    level = peel_levels(opts.peel_level, regions, volume, env, edges, k, ex, t_obj=t_obj)
                    info.extra["peel_levels"] = level[1:].tolist()
                # labelled into pieces as it is made (never stored), back in the regions' chunks (a chunk
                # thinner than the depth is merged by map_overlap)
                peeled = da.map_overlap(_peel_block, regions, volume, env, depth=pl.PEEL_DEPTH, boundary="none",
                                        dtype=np.int64, level=level).rechunk(regions.chunks)
                regions, region_sizes = drop_fragments(peeled, ex, min_size=opts.min_size)
                region_sizes = np.pad(region_sizes, (0, max(0, k + 1 - len(region_sizes))))[: k + 1]
        else:
            lab, lut, k = components(obj, ex)
            regions = lab.lookup(lut)
            region_sizes = np.bincount(lut, weights=lab.sizes, minlength=k + 1).astype(np.int64)
    if region_sizes is None:
        region_sizes = sizes(regions, k, ex)
    lut = ws.size_lut(region_sizes, min_size=opts.min_size)
    info.extra["n_labels"] = max(int(lut.max()), 1)
    labels = da.map_blocks(_final_block, regions, env, lut=lut, dtype=np.uint32)
    return labels, info
