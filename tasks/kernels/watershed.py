"""The study's segmentation on one in-memory array: the reference for the chunked stage.

The pipeline (``method="morphological"``), on a volume ``v`` in 1/mm:

1. ``d = grey_dilation(v, ball(texture_radius))`` and
   ``R = reconstruct_by_erosion(d, v)``: closing by reconstruction, which
   fills the dark texture enclosed by bright structure (marrow between
   trabeculae, inside a cortical shell) and turns a unimodal bone histogram
   bimodal;
2. the *envelope* ``E = v > t_env`` (air against material) and the *objects* mask
   ``O = E & (R > t_obj)`` (``t_obj`` from the histogram of ``R`` inside ``E``);
   ``t_env`` is by default the lower of the three-class Otsu thresholds of
   ``v`` (air | tissue or part | bone or insert);
3. ``fill_holes`` on both masks; envelope components under ``min_size`` go;
4. markers: the connected components (26-connected; 8 in 2D) of ``O`` eroded
   by a ball of ``marker_erosion`` voxels, those under ``marker_min_size``
   voxels dropped: the erosion cuts the thin bridges where two objects touch;
5. the gradient ``G``: dilation minus erosion of ``R`` over the unit
   neighbourhood;
6. a marker-controlled watershed of ``G`` inside ``O`` (6-connected; 4 in 2D);
7. objects under ``min_size`` voxels go; the rest are numbered 2, 3, … by
   decreasing size; the envelope outside them is 1, air 0.

``mode="2d"`` does steps 1 and 3–6 slice by slice (footprints are discs in
the (y, x) plane), then links each slice's regions to the regions they
overlap in the next slice, as the study did: two objects that touch in any
slice are merged. ``method="threshold"`` is the plain baseline: the objects
are the connected components of ``E & (v > t_obj)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from . import morphology, thresholds

#: background connectivity for hole filling, foreground connectivity for components
FULL_3D = np.ones((3, 3, 3), dtype=bool)
FULL_2D = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True)
class SegmentOptions:
    """The options of :func:`segment_array` (see the module docstring)."""

    mode: str = "3d"
    method: str = "morphological"
    texture_radius: int = 3
    threshold: str | float = "otsu"
    envelope_threshold: str | float | None = "multi-otsu"
    min_size: int = 100
    fill_holes: bool = True
    marker_erosion: int = 1
    marker_min_size: int = 8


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


def envelope_threshold(volume: np.ndarray, opts: SegmentOptions, edges: np.ndarray, before: np.ndarray):
    if opts.envelope_threshold is None:
        return None
    return thresholds.pick(opts.envelope_threshold, before, edges)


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
    edges = thresholds.histogram_edges(float(v.min()), float(v.max()))
    before = thresholds.histogram(v, edges)
    if opts.method == "morphological":
        grey = morphology.reconstruct_by_erosion(
            morphology.grey_dilation(v, radius=opts.texture_radius, mode=mode), v, mode=mode)
    else:
        grey = v
    t_env = envelope_threshold(v, opts, edges, before)
    env = v > t_env if t_env is not None else np.ones(v.shape, dtype=bool)
    after = thresholds.histogram(grey, edges, where=env)
    t_obj = thresholds.pick(opts.threshold, after, edges)
    obj = env & (grey > t_obj)
    if opts.fill_holes:
        env = morphology.fill_holes(env, mode=mode)
        obj = morphology.fill_holes(obj, mode=mode)
    if t_env is not None:
        lab, n = components(env, mode="3d")
        env = drop_small(lab, n, opts.min_size) > 0
    info = SegmentInfo(edges=edges, before=before, after=thresholds.histogram(grey, edges),
                       t_envelope=t_env, t_objects=t_obj)
    info.extra["objects_voxels"] = int(obj.sum())
    if method_uses_watershed(opts):
        markers, _ = markers_from_mask(obj, mode=mode, erosion=opts.marker_erosion,
                                       min_size=opts.marker_min_size)
        info.n_markers = int(len(np.unique(markers)) - 1)
        grad = morphology.morphological_gradient(grey, mode=mode)
        regions = watershed(grad, markers, obj, mode=mode)
        if mode == "2d":
            regions, _ = link_slices(regions)
    else:
        regions, _ = components(obj, mode="3d")
    lut = order_by_size(regions, min_size=opts.min_size)
    labels = lut[regions]
    labels = np.where(labels > 0, labels, np.where(env, 1, 0)).astype(np.uint32)
    return labels, info


def method_uses_watershed(opts: SegmentOptions) -> bool:
    return opts.method == "morphological"
