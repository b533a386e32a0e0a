"""The study's segmentation on one in-memory array: the reference for the chunked stage.

The pipeline (``method="morphological"``), on a volume ``v`` in 1/mm:

1. ``d = grey_dilation(v, ball(texture_radius))`` and
   ``R = reconstruct_by_erosion(d, v)``: closing by reconstruction, which
   fills the dark texture enclosed by bright structure (marrow between
   trabeculae, inside a cortical shell) and turns a unimodal bone histogram
   bimodal;
2. the *envelope* ``E = v > t_env`` (air against material) and the objects'
   *extent* ``O = E & (R > t_ext)``; ``t_env`` is by default the lower of the
   three-class Otsu thresholds of ``v`` (air | tissue or part | bone or
   insert); of those of ``R`` inside ``E`` (tissue | marrow that the
   reconstruction lifted, partial volume | bone or insert) ``t_ext`` is the
   lower and ``t_obj`` the upper. The extent takes in the filled marrow even
   where a thin, blurred end cap leaves the cortex open (binary hole filling
   fails there), at the cost of the partial-volume voxels around the surface:
   step 7 peels those. With ``extent_threshold=None`` the extent is
   ``E & (R > t_obj)`` and nothing is peeled;
3. ``fill_holes`` on both masks; envelope components under ``min_size`` go;
   with an extent, also the holes of each slice that hold envelope only
   (:func:`fill_slices`). Where the closing ran (3D, three phases), a hole
   the fills closed stays filled only if the closing lifted more than half
   of its voxels, or if it is smaller than the closing's ball
   (:func:`.morphology.lifted_holes`): marrow holds a texture the closing
   bridged; a cavity of plain tissue (a brain in a skull) stays envelope;
4. markers, one per object even where two objects touch (a blurred 1.5-voxel
   gap leaves no dip in ``v``, only a neck in ``O``), chosen by ``markers``:

   * ``"auto"`` (the default) and ``"distance"``: the peaks of ``O``'s 3D
     distance transform that stand ``marker_h`` voxels and ``relative_h`` of
     their height above their saddles,
     flooded on ``-distance`` inside ``O`` (:mod:`.distance`): touching blobs
     are cut at their necks, whatever their orientation. ``"auto"`` then joins
     neighbouring peak regions that are the bulges of one elongated object
     (a flared bone end): a saddle at least ``neck_ratio`` of the lower peak,
     and peaks further apart than ``bulge_separation`` times their sum, where
     two convex objects in contact have them about their sum apart
     (:func:`.distance.merge_lut`). Steps 5 and 6 are then not needed.
     In two phases (grains in air) the distance transform is taken on the
     grains' *core* instead, ``O & (v > t_core)`` with holes filled, where
     ``t_core`` lies ``CORE_FRACTION`` of the way from the air's level to the
     grains' (:func:`core_level`): the blur fills the neck between two
     touching grains up to about half height, and a small grain beside a
     larger one then has no distance peak of its own in ``O``. The core's
     specks under ``marker_min_size`` voxels (noise) are dropped, and a
     component of ``O`` with no core left is its own core
     (:func:`with_no_core`). The flood still fills ``O``. In three phases ``O`` is an extent whose inside (the
     marrow that step 1 lifted) is no plateau, and its own transform stands;
   * ``"study"``: in each slice, the
     in-plane distance to the background has one dome per object, and a dome
     standing ``neck_depth`` voxels above its neck seeds an in-plane watershed of
     the distance (:func:`.slicelinks.slice_regions`); regions of nearby slices are linked
     when each is the other's largest overlap, and a region that straddles two
     objects is left out (:func:`.slicelinks.link_lut`); linked pieces under
     ``fragment_fraction`` of the largest join the object they touch most
     (:func:`.slicelinks.absorb_lut`). The markers are these objects inside ``O`` eroded by
     ``marker_erosion`` voxels, those under ``marker_min_size`` dropped. This
     assumes objects that run along z: objects stacked along z merge;
5. (``"study"``) the gradient ``G``: dilation minus erosion of the *original* ``v`` over the
   unit neighbourhood (the reconstruction has filled the texture, but its
   plateaus hide the edges);
6. (``"study"``) a marker-controlled watershed of ``G`` inside ``O`` (6-connected; 4 in 2D):
   lines on the gradient's crests between the markers;
7. the surface (:func:`.peel.peel`): within two voxels of the envelope, object
   voxels under a level go. ``peel_level="objects"``: ``t_obj``, the half
   height between tissue and bone. ``"local"``: per object, half way
   between its plateau (the upper quartile of its voxels) and the
   envelope's material (the median outside the objects)
   (:func:`.peel.local_levels`), for dense, thick objects such as a steel
   insert whose beam-hardened plateau spans far more than the three
   classes' split. ``"auto"`` (the default) decides per object
   (:func:`.peel.auto_levels`): a **solid** object gets its local level, a
   shell round a darker core (a cortex round marrow), which never shows its
   plateau through the blur, keeps ``t_obj``. An object is solid when at
   least ``.peel.SOLID_INSIDE`` of its voxels lie beyond the peel's reach
   (its inside), and the inside's median lies at least
   ``.peel.SOLID_FRACTION`` of the way from the envelope's material to the
   inside's upper decile (:func:`.peel.solid_objects`). A **faint** object
   (fewer than ``.peel.FAINT_DENSE`` of its voxels reach ``t_obj``: a bone of
   lower density beside denser ones, :func:`.peel.faint_objects`) is peeled
   at the half height of its own top, at most ``t_obj``;
8. objects under ``min_size`` voxels go; the rest are numbered 2, 3, … by
   decreasing size; the envelope outside them is 1, air 0.

``mode="2d"`` does steps 1 and 3–6 slice by slice (footprints are discs in
the (y, x) plane) with the study's markers (the components of ``O`` eroded by
``marker_erosion``), then links each slice's regions to the regions they
overlap in the next slice, as the study did: two objects that touch in any
slice are merged. ``method="threshold"`` is the plain baseline: the objects
are the connected components of ``E & (v > t_obj)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from . import distance, morphology, thin, thresholds
from .peel import drop_fragments, histogram_quantile, interior, label_histograms, peel, peel_levels
from .slicelinks import (
    FULL_2D,
    absorb_lut,
    count_pairs,
    link_lut,
    ordered_pairs,
    slice_overlaps,
    slice_regions,
    sum_pairs,
)

#: background connectivity for hole filling, foreground connectivity for components
FULL_3D = np.ones((3, 3, 3), dtype=bool)


@dataclass(frozen=True)
class SegmentOptions:
    """The options of :func:`segment_array` (see the module docstring)."""

    mode: str = "3d"
    method: str = "morphological"
    texture_radius: int = 3
    threshold: str | float = "multi-otsu"
    envelope_threshold: str | float | None = "multi-otsu"
    min_size: int = 100
    fill_holes: bool | str = True  # "all": every enclosed cavity, lifted or not
    marker_erosion: int = 1
    marker_min_size: int = 8
    neck_depth: float = 1.0
    fragment_fraction: float = 0.2
    extent_threshold: str | float | None = "multi-otsu"
    peel_level: str = "auto"
    markers: str = "auto"
    marker_h: float = 0.1
    relative_h: float = 0.1
    ridge_tolerance: float = 1.0
    units: str | None = None
    distance_halo: float = 16.0
    neck_ratio: float = 0.7
    bulge_separation: float = 2.0
    spacing: tuple[float, float, float] | None = None
    phases: str | int = "auto"


@dataclass
class SegmentInfo:
    """What :func:`segment_array` found along the way."""

    edges: np.ndarray
    before: np.ndarray
    after: np.ndarray
    t_envelope: float | None
    t_objects: float
    n_markers: int = 0
    extra: dict = field(default_factory=dict)


def components(mask: np.ndarray, *, mode: str = "3d") -> tuple[np.ndarray, int]:
    """Connected components, 26-connected (3D) or 8-connected per slice (2D): (labels int64, n)."""
    if mode == "2d":
        out = np.zeros(mask.shape, dtype=np.int64)
        n = 0
        for z in range(mask.shape[0]):
            lab, k = ndi.label(mask[z], structure=FULL_2D)
            out[z] = np.where(lab > 0, lab + n, 0)
            n += k
        return out, n
    lab, n = ndi.label(mask, structure=FULL_3D)
    return lab.astype(np.int64), int(n)


def drop_small(labels: np.ndarray, n: int, min_size: int) -> np.ndarray:
    """Set the components of ``labels`` (1..n) with fewer than ``min_size`` voxels to 0."""
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    keep = sizes >= min_size
    keep[0] = False
    return np.where(keep[labels], labels, 0)


def markers_from_mask(objects: np.ndarray, *, mode: str, erosion: int, min_size: int) -> tuple[np.ndarray, int]:
    """Watershed markers: components of ``objects`` eroded by ``erosion`` voxels (int64, n)."""
    core = objects
    if erosion > 0:
        core = ndi.binary_erosion(objects, structure=morphology.footprint(erosion, mode), border_value=1)
    lab, n = components(core, mode=mode)
    return drop_small(lab, n, min_size), n


def watershed(gradient: np.ndarray, markers: np.ndarray, mask: np.ndarray, *, mode: str = "3d") -> np.ndarray:
    """Marker-controlled watershed of ``gradient`` inside ``mask`` (6- or 4-connected): int64 labels."""
    from skimage.segmentation import watershed as sk_watershed

    if mode == "2d":
        out = np.zeros(markers.shape, dtype=np.int64)
        for z in range(markers.shape[0]):
            if markers[z].any():
                out[z] = sk_watershed(gradient[z], markers[z], mask=mask[z])
        return out
    if not markers.any():
        return np.zeros(markers.shape, dtype=np.int64)
    return sk_watershed(gradient, markers, mask=mask).astype(np.int64)


def link_slices(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Join each slice's regions with those they overlap in the next slice (2D mode).

    Parameters
    ----------
    labels : (Z, Y, X) int ndarray, regions numbered uniquely over the volume

    Returns
    -------
    (labels, n): 3D objects numbered 1..n
    """
    uniq, inv = np.unique(labels, return_inverse=True)
    inv = inv.reshape(labels.shape)
    n = len(uniq)
    a, b = inv[:-1], inv[1:]
    both = (labels[:-1] > 0) & (labels[1:] > 0)
    rows, cols = a[both], b[both]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    # number the objects 1..k, background stays 0
    bg = comp[0] if uniq[0] == 0 else -1
    order = {}
    lut = np.zeros(n, dtype=np.int64)
    for i, c in enumerate(comp):
        if c == bg and uniq[i] == 0:
            continue
        lut[i] = order.setdefault(c, len(order) + 1)
    return lut[inv], len(order)


def order_by_size(labels: np.ndarray, *, min_size: int, first: int = 2) -> np.ndarray:
    """Numbers ``first``, ``first + 1``, … for the objects of ``labels`` by decreasing size.

    Objects under ``min_size`` voxels get 0. Returns the look-up table (int64)
    from old to new numbers.
    """
    sizes = np.bincount(labels.ravel())
    return size_lut(sizes, min_size=min_size, first=first)


def size_lut(sizes: np.ndarray, *, min_size: int, first: int = 2) -> np.ndarray:
    """Look-up table from component numbers to ``first``, … by decreasing size (0: dropped)."""
    sizes = np.asarray(sizes).copy()
    sizes[0] = 0
    ids = np.flatnonzero(sizes >= max(1, min_size))
    ids = ids[np.lexsort((ids, -sizes[ids]))]
    lut = np.zeros(len(sizes), dtype=np.int64)
    lut[ids] = np.arange(first, first + len(ids))
    return lut


def check_range(lo: float, hi: float, *, count_nan=None) -> None:
    """One line for a volume that cannot be segmented: NaNs or infinities in it, or a constant volume.

    ``count_nan()`` counts the NaN voxels (called only when the range is not finite).
    """
    if not (np.isfinite(lo) and np.isfinite(hi)):
        n = int(count_nan()) if count_nan is not None else 0
        what = f"{n} NaN voxels" if n else "infinite values"
        raise ValueError(f"input: the volume holds {what}; segment needs finite attenuation values "
                         f"(check the reconstruction, or mask the NaNs to 0 first)")
    if hi <= lo:
        raise ValueError(f"input: the volume is constant ({lo:.6g} everywhere); there is nothing to segment")


def surround_level(opts: SegmentOptions, closed: np.ndarray, edges: np.ndarray) -> float | None:
    """The dense class's threshold (the upper of ``closed``'s three classes) where :func:`resolve_phases`
    needs to know what surrounds it (``phases = "auto"`` and the histogram says 3), else None."""
    if opts.phases != "auto" or is_hounsfield(opts.units) or thresholds.phases(closed, edges) != 3:
        return None
    return float(thresholds.multi_otsu(closed, edges)[1])


def resolve_phases(opts: SegmentOptions, closed: np.ndarray, edges: np.ndarray,
                   shell_hist: np.ndarray | None = None) -> tuple[SegmentOptions, int]:
    """The options for the volume's number of materials (``phases``; ``"auto"``: :func:`.thresholds.phases`
    of ``closed``, the histogram of the volume after the reconstruction, and where it says 3, the objects
    must be surrounded by a material: :func:`.thresholds.surrounded_by_material` of ``shell_hist``, the
    histogram of :func:`.thresholds.surround_shell` at the upper of ``closed``'s three-class thresholds).

    With three (air, an envelope material such as tissue or a part, the dense
    objects) the options stand. With two (grains in air) there is no envelope
    material: thresholds left at ``"multi-otsu"`` become the volume's Otsu
    threshold, for the envelope and the objects alike (:func:`objects_level`),
    the extent ``None`` (nothing to peel against), and the
    texture is not filled (``texture_radius = 0``: with no tissue as dark as a
    marrow, the closing would only fill the pores between grains). Numbers given
    by the user stand either way.
    """
    if opts.phases != "auto":
        n = int(opts.phases)
    elif is_hounsfield(opts.units):  # the physical scale: soft tissue is a material of its own
        n = thresholds.hounsfield_phases(closed, edges)
    else:
        n = thresholds.phases(closed, edges)
        if n == 3 and shell_hist is not None and not thresholds.surrounded_by_material(shell_hist, closed, edges):
            n = 2
    if n == 3:
        return opts, 3
    return replace(opts, texture_radius=0,
                   envelope_threshold="otsu" if opts.envelope_threshold == "multi-otsu" else opts.envelope_threshold,
                   threshold="otsu" if opts.threshold == "multi-otsu" else opts.threshold,
                   extent_threshold=None if opts.extent_threshold == "multi-otsu" else opts.extent_threshold), 2


def objects_level(opts: SegmentOptions, n_phases: int, t_env: float | None, after: np.ndarray,
                  edges: np.ndarray) -> float:
    """The objects' threshold: :func:`.thresholds.pick` of ``opts.threshold`` on the histogram inside the
    envelope, or, in a two-phase volume at ``"otsu"``, the envelope's own (the volume's Otsu threshold)."""
    if n_phases == 2 and t_env is not None and opts.threshold == "otsu":
        return t_env
    t = thresholds.pick(opts.threshold, after, edges, upper=True)
    return _physical("objects", t, opts.threshold, opts)


def envelope_threshold(volume: np.ndarray, opts: SegmentOptions, edges: np.ndarray, before: np.ndarray):
    """Air against material: :func:`.thresholds.pick` on the volume's histogram, out of the air's noise
    (:func:`.thresholds.above_peak`; a number given by the user stands). None: no envelope."""
    if opts.envelope_threshold is None:
        return None
    t = thresholds.pick(opts.envelope_threshold, before, edges)
    if isinstance(opts.envelope_threshold, str):  # the air's peak: the highest under t
        t = thresholds.above_peak(t, before, edges, below=t)
    return _physical("envelope", t, opts.envelope_threshold, opts)


def _physical(kind: str, t: float, given, opts: SegmentOptions, at_most: float | None = None) -> float:
    """``t``, or in a volume in Hounsfield units (``opts.units``) with the threshold left to the histogram,
    :func:`.thresholds.hounsfield`'s check of it (a number given by the user stands)."""
    if not isinstance(given, str) or not is_hounsfield(opts.units):
        return t
    return thresholds.hounsfield(kind, t, at_most=at_most)[0]


def is_hounsfield(units: str | None) -> bool:
    """Whether a volume's units attribute names Hounsfield units (``"HU"``, any case)."""
    return (units or "").strip().lower() in ("hu", "hounsfield", "hounsfield units")


def threshold_sources(opts: SegmentOptions, info: SegmentInfo) -> dict:
    """Where each threshold came from: ``"histogram"``, ``"given"`` or ``"HU scale"`` (by :func:`_physical`)."""
    out = {}
    for kind, given, t in (("envelope", opts.envelope_threshold, info.t_envelope),
                           ("objects", opts.threshold, info.t_objects),
                           ("extent", opts.extent_threshold, info.extra.get("t_extent"))):
        if t is None or given is None:
            continue
        if not isinstance(given, str):
            out[kind] = "given"
        elif is_hounsfield(opts.units):
            out[kind] = "HU scale" if t == thresholds.HU_BANDS[kind][2] else "histogram (checked against HU)"
        else:
            out[kind] = "histogram"
    return out


def segment_array(volume: np.ndarray, opts: SegmentOptions = SegmentOptions()) -> tuple[np.ndarray, SegmentInfo]:
    """Segment one in-memory volume (see the module docstring).

    Parameters
    ----------
    volume : (Z, Y, X) float ndarray, attenuation in 1/mm
    opts : SegmentOptions

    Returns
    -------
    labels : (Z, Y, X) uint32 ndarray: 0 air, 1 envelope, 2+ objects by decreasing size
    info : SegmentInfo: histograms before/after the reconstruction and the thresholds
    """
    v = np.asarray(volume, dtype=np.float32)
    if v.ndim != 3:
        raise ValueError(f"volume of shape {v.shape}: must be (Z, Y, X)")
    mode = opts.mode
    lo, hi = float(v.min()), float(v.max())
    check_range(lo, hi, count_nan=lambda: np.isnan(v).sum())
    edges = thresholds.histogram_edges(lo, hi)
    before = thresholds.histogram(v, edges)
    if opts.method == "morphological" and opts.texture_radius > 0:
        grey = morphology.reconstruct_by_erosion(
            morphology.grey_dilation(v, radius=opts.texture_radius, mode=mode), v, mode=mode)
        closed = thresholds.histogram(grey, edges)
    else:
        grey, closed = v, before
    t_dense = surround_level(opts, closed, edges)
    shell_hist = None if t_dense is None else thresholds.histogram(
        grey, edges, where=thresholds.surround_shell(grey, t_dense))
    opts, n_phases = resolve_phases(opts, closed, edges, shell_hist)
    if n_phases == 2:
        grey, closed = v, before
    t_env = envelope_threshold(v, opts, edges, before)
    env = v > t_env if t_env is not None else np.ones(v.shape, dtype=bool)
    after = thresholds.histogram(grey, edges, where=env)
    t_obj = objects_level(opts, n_phases, t_env, after, edges)
    t_ext = extent_level(opts, after, edges, t_obj)
    obj = unfilled = env & (grey > (t_obj if t_ext is None else t_ext))
    if opts.fill_holes:
        env = morphology.fill_holes(env, mode=mode)
        obj = morphology.fill_holes(obj, mode=mode)
    if t_env is not None:
        lab, n = components(env, mode="3d")
        env = drop_small(lab, n, opts.min_size) > 0
    if t_ext is not None and opts.fill_holes:
        filled = fill_slices(obj, env)
        if filled is not obj:  # a slice's filled ring can close a cavity in 3D
            filled = morphology.fill_holes(filled, mode=mode)
        obj = filled
    if opts.fill_holes not in (False, "all") and grey is not v and mode == "3d":  # plain envelope material's holes stay
        obj = morphology.lifted_holes(unfilled, obj, grey, v, radius=opts.texture_radius)
    info = SegmentInfo(edges=edges, before=before, after=closed,
                       t_envelope=t_env, t_objects=t_obj)
    info.extra["t_extent"] = t_ext
    info.extra["phases"] = n_phases
    info.extra["grey"] = grey
    # what the objects' threshold finds (the extent alone does not make an object)
    info.extra["objects_voxels"] = int((obj & (grey > t_obj)).sum())
    if method_uses_watershed(opts):
        if mode == "3d" and opts.markers != "study":
            core = None
            if n_phases == 2:  # the grains' core: their necks open again
                info.extra["t_core"] = t_core = core_level(before, edges, t_obj)
                core = morphology.fill_holes(obj & (v > t_core), mode=mode) if opts.fill_holes else obj & (v > t_core)
                lab, n = components(core, mode="3d")  # the noise's specks above the level are no core
                core = drop_small(lab, n, opts.marker_min_size) > 0
                lab, n = components(obj, mode="3d")
                core |= with_no_core(lab, n, core)
            regions, info.n_markers, _ = distance.distance_regions(
                obj, h=opts.marker_h, cap=opts.distance_halo, merge=opts.markers == "auto",
                neck_ratio=opts.neck_ratio, separation=opts.bulge_separation, relative_h=opts.relative_h,
                ridge_tolerance=opts.ridge_tolerance,
                spacing=opts.spacing, core=core)
            if opts.markers == "auto":  # thin objects: the dense mask's components decide (:mod:`.thin`)
                regions = thin.join_thin(regions, obj & (v > t_obj), ridge_tolerance=opts.ridge_tolerance,
                                         spacing=opts.spacing)
        else:
            if mode == "2d":
                markers, _ = markers_from_mask(obj, mode=mode, erosion=opts.marker_erosion,
                                               min_size=opts.marker_min_size)
            else:
                markers = markers_3d(obj, opts)
            info.n_markers = int(len(np.unique(markers)) - 1)
            grad = morphology.morphological_gradient(v, mode=mode)
            regions = watershed(grad, markers, obj, mode=mode)
        if t_ext is not None:
            level = t_obj
            if opts.peel_level != "objects":
                n = int(regions.max())
                level = peel_levels(opts.peel_level, label_histograms(regions, v, edges, n=n),
                                    label_histograms(interior(regions, env), v, edges, n=n),
                                    thresholds.histogram(v, edges, where=env & (regions == 0)), edges, t_obj)
                info.extra["peel_levels"] = level[1:].tolist()
            regions = drop_fragments(peel(regions, v, env, level=level), min_size=opts.min_size)
        if mode == "2d":
            regions, _ = link_slices(regions)
    else:
        regions, _ = components(obj, mode="3d")
    lut = order_by_size(regions, min_size=opts.min_size)
    labels = lut[regions]
    labels = np.where(labels > 0, labels, np.where(env, 1, 0)).astype(np.uint32)
    return labels, info


#: two phases: a grain's core reaches this fraction of the way from the air's level to the grains'
CORE_FRACTION = 0.8


def core_level(hist: np.ndarray, edges: np.ndarray, t: float) -> float:
    """The grains' core level in a two-phase volume: ``a + CORE_FRACTION (b - a)``, where ``a`` and ``b``
    are the medians of the volume's histogram ``hist`` under and over the threshold ``t``.

    The blur fills the neck between two touching grains up to about half
    height, so the distance transform of the thresholded mask has no saddle
    there, and a small grain beside a larger one no peak of its own. Inside
    the grains the volume is their plateau; their cores, the voxels near it,
    hold the necks open.
    """
    centres = 0.5 * (edges[:-1] + edges[1:])
    counts = np.asarray(hist)
    a = histogram_quantile(np.where(centres <= t, counts, 0), edges, 0.5)
    b = histogram_quantile(np.where(centres > t, counts, 0), edges, 0.5)
    if not (np.isfinite(a) and np.isfinite(b)):
        return float(t)
    return float(a + CORE_FRACTION * (b - a))


def with_no_core(parts: np.ndarray, n: int, core: np.ndarray) -> np.ndarray:
    """The voxels of the components 1..n of ``parts`` that hold no ``core`` voxel (bool).

    A grain too small or too dim to reach the core level is its own core, as
    without one: it still seeds its own object.
    """
    has = np.zeros(n + 1, dtype=bool)
    has[np.asarray(parts)[np.asarray(core, dtype=bool)]] = True
    has[0] = True
    return ~has[parts]


def extent_level(opts: SegmentOptions, after: np.ndarray, edges: np.ndarray, t_obj: float) -> float | None:
    """The objects' extent threshold on the reconstructed volume (3D watershed only), at most ``t_obj``.

    A threshold picked from the histogram is raised out of the envelope
    material's noise (:func:`.thresholds.above_peak`): where the objects are
    faint against the tissue, the lower Otsu class boundary falls inside the
    tissue's own peak, and the extent would take in the whole sleeve.
    ``None`` (option ``None``, 2D mode or the threshold method): the objects'
    threshold is their extent, and nothing is peeled.
    """
    if opts.extent_threshold is None or opts.mode == "2d" or not method_uses_watershed(opts):
        return None
    t = thresholds.pick(opts.extent_threshold, after, edges)
    if isinstance(opts.extent_threshold, str):  # the envelope material's peak: the highest under t_obj
        t = thresholds.above_peak(t, after, edges, below=t_obj)
    return min(_physical("extent", t, opts.extent_threshold, opts, at_most=t_obj), t_obj)


def fill_slices(extent: np.ndarray, envelope: np.ndarray) -> np.ndarray:
    """``extent`` with the holes of each (y, x) slice filled that are envelope throughout.

    A bone's flared end can leave its marrow open to the tissue in 3D, through
    a cap too thin to survive the blur, yet each slice's cortex is a closed
    ring: the marrow inside the ring is object. A hole that holds any air (a
    bore through a part, with its blurred rim) stays a hole.

    Parameters
    ----------
    extent, envelope : (Z, Y, X) bool ndarrays
    """
    holes = morphology.fill_holes(extent, mode="2d") & ~extent
    if not holes.any():
        return extent
    lab, _ = components(holes, mode="2d")
    airy = np.unique(lab[holes & ~envelope])
    return extent | (holes & ~np.isin(lab, airy[airy > 0]))


def markers_3d(objects: np.ndarray, opts: SegmentOptions) -> np.ndarray:
    """3D watershed markers: slice regions cut at necks, linked along z, fragments absorbed, eroded.

    Returns
    -------
    (Z, Y, X) int64 markers (numbers need not be consecutive)
    """
    regions, n = slice_regions(objects, depth=opts.neck_depth)
    overlaps, inplane, sizes = region_tables(regions, n=n)
    lut = link_objects(overlaps, inplane, sizes, fraction=opts.fragment_fraction)
    return core_markers(lut[regions], objects, erosion=opts.marker_erosion, min_size=opts.marker_min_size)


def region_tables(regions: np.ndarray, *, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What linking needs from a block of slice regions (1..n): overlaps between slices (:func:`slice_overlaps`),
    in-plane contacts (y and x faces between different regions) and sizes ((n + 1,) voxels)."""
    r = np.asarray(regions)
    inplane = []
    for ax in (1, 2):
        if r.shape[ax] > 1:
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[ax], hi[ax] = slice(0, -1), slice(1, None)
            inplane.append(ordered_pairs(count_pairs(r[tuple(lo)], r[tuple(hi)])))
    return slice_overlaps(r), sum_pairs(inplane), np.bincount(r.ravel(), minlength=n + 1)[: n + 1]


def link_objects(overlaps: np.ndarray, inplane: np.ndarray, sizes: np.ndarray, *, fraction: float) -> np.ndarray:
    """The look-up table from slice regions to 3D objects: :func:`.slicelinks.link_lut`, then :func:`.slicelinks.absorb_lut`.

    Contacts between objects are the regions' contacts (in-plane faces and
    overlaps with the next slice) mapped through the links, so a chunked caller that sums
    per-block tables gets the same table as one array.
    """
    n = len(sizes) - 1
    lut, k = link_lut(overlaps, n, sizes)
    obj_sizes = np.bincount(lut, weights=np.asarray(sizes, dtype=np.float64), minlength=k + 1).astype(np.int64)
    ov = np.asarray(overlaps, dtype=np.int64).reshape(-1, 4)
    pairs = np.concatenate([np.asarray(inplane, dtype=np.int64).reshape(-1, 3), ov[ov[:, 0] == 1][:, 1:]])
    mapped = np.concatenate([lut[pairs[:, :2]], pairs[:, 2:]], axis=1)
    mapped = mapped[(mapped[:, 0] != mapped[:, 1]) & (mapped[:, 0] > 0) & (mapped[:, 1] > 0)]
    alut = absorb_lut(obj_sizes, sum_pairs([ordered_pairs(mapped)]), fraction=fraction)
    return alut[lut]


def core_markers(linked: np.ndarray, objects: np.ndarray, *, erosion: int, min_size: int) -> np.ndarray:
    """``linked`` inside ``objects`` eroded by ``erosion`` voxels; markers under ``min_size`` voxels go."""
    core = objects
    if erosion > 0:
        core = ndi.binary_erosion(objects, structure=morphology.footprint(erosion, "3d"), border_value=1)
    markers = np.where(core, linked, 0)
    return drop_small(markers, int(markers.max()), min_size)


def method_uses_watershed(opts: SegmentOptions) -> bool:
    return opts.method == "morphological"
