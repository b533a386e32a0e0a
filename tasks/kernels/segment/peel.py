"""The objects' surfaces towards the envelope: the peel and the levels it peels at.

The objects' extent comes from a lower threshold than the objects' own (it
takes in the cavities that the reconstruction filled) and so also holds the
blurred rim outside their surfaces. :func:`peel` drops the rim's voxels near
the envelope that stay under a level: the objects' threshold, or per object
(:func:`peel_levels`) half way to its own plateau (:func:`local_levels`),
for the objects that :func:`solid_objects` finds solid, or half way to its own
top for those that :func:`faint_objects` finds faint (``"auto"``).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

#: voxels: how deep :func:`peel` reaches into the objects from the envelope
PEEL_DEPTH = 2


def label_histograms(regions: np.ndarray, volume: np.ndarray, edges: np.ndarray, *, n: int) -> np.ndarray:
    """(n + 1, B) counts of ``volume`` in the bins ``edges`` for each label 0..n of ``regions``."""
    nb = len(edges) - 1
    b = np.clip(np.searchsorted(edges, np.asarray(volume).ravel(), side="right") - 1, 0, nb - 1)
    r = np.asarray(regions).ravel().astype(np.int64)
    return np.bincount(r * nb + b, minlength=(n + 1) * nb).reshape(n + 1, nb)


def histogram_quantile(counts: np.ndarray, edges: np.ndarray, q: float) -> float:
    """The centre of the bin that holds the ``q`` quantile of ``counts`` (NaN when empty)."""
    c = np.cumsum(counts)
    if c[-1] == 0:
        return float("nan")
    i = int(np.searchsorted(c, q * c[-1]))
    return float(0.5 * (edges[i] + edges[i + 1]))


PEEL_QUANTILE = 0.75


def local_levels(label_hist: np.ndarray, outside_hist: np.ndarray, edges: np.ndarray, *,
                 quantile: float = PEEL_QUANTILE) -> np.ndarray:
    """Each object's surface level: half way between its plateau and the envelope's material.

    Parameters
    ----------
    label_hist : (n + 1, B) :func:`label_histograms` of the objects (row 0 is ignored)
    outside_hist : (B,) the volume's histogram inside the envelope and outside the objects
    edges : (B + 1,) the bins

    Returns
    -------
    (n + 1,) float: ``level[label]``; row 0 and empty labels get ``-inf`` (nothing peeled)
    """
    low = histogram_quantile(outside_hist, edges, 0.5)
    out = np.full(len(label_hist), -np.inf)
    for lab in range(1, len(label_hist)):
        if label_hist[lab].sum() and np.isfinite(low):
            out[lab] = 0.5 * (histogram_quantile(label_hist[lab], edges, quantile) + low)
    return out


#: an object is solid when its inside's median lies this far from the envelope's material towards its upper decile
SOLID_FRACTION = 0.8
#: ... and this fraction of its voxels lie beyond the peel's reach (it is thicker than its blurred rim)
SOLID_INSIDE = 1 / 3


def solid_objects(label_hist: np.ndarray, inside_hist: np.ndarray, outside_hist: np.ndarray,
                  edges: np.ndarray) -> np.ndarray:
    """(n + 1,) bool: the objects thicker than their blurred rim whose inside is their plateau.

    ``inside_hist`` holds each object's voxels beyond the peel's reach
    (:func:`interior`), ``label_hist`` all of them. An object is solid when
    at least ``SOLID_INSIDE`` of its voxels are inside (an object not much
    thicker than the blur never shows its plateau), and the inside's median
    lies at least ``SOLID_FRACTION`` of the way from the envelope's median
    (outside the objects) to the inside's upper decile. A metal insert or a
    pin is its plateau there; a shell round a darker core (a cortex round
    marrow) has its median far below its upper decile. Row 0 and empty
    labels are False.
    """
    low = histogram_quantile(outside_hist, edges, 0.5)
    out = np.zeros(len(inside_hist), dtype=bool)
    for lab in range(1, len(inside_hist)):
        if inside_hist[lab].sum() >= SOLID_INSIDE * label_hist[lab].sum() > 0 and np.isfinite(low):
            q50, q90 = (histogram_quantile(inside_hist[lab], edges, q) for q in (0.5, 0.9))
            out[lab] = q90 > low and q50 - low >= SOLID_FRACTION * (q90 - low)
    return out


#: an object is faint when fewer than this fraction of its voxels reach the objects' threshold
FAINT_DENSE = 0.25
#: a faint object's top: this quantile of its voxels
FAINT_QUANTILE = 0.95


def faint_objects(label_hist: np.ndarray, edges: np.ndarray, t_obj: float) -> np.ndarray:
    """(n + 1,) bool: the objects of their own lower density, which the objects' threshold would peel away.

    The threshold ``t_obj`` is the half height of the dense class (a skull,
    a jaw). A bone of lower density beside them (a vertebra's cancellous
    body at a few mm per voxel) is found by the extent, but lies mostly
    under ``t_obj``, and being thin, within the peel's reach: peeled at
    ``t_obj`` it would be lost to the envelope. An object is faint when
    fewer than ``FAINT_DENSE`` of its voxels reach ``t_obj``; the blurred
    rim of a dense object (a cortex round marrow, a thin tube) holds
    0.38-0.55 of them above it. Row 0 and empty labels are False.
    """
    h = np.asarray(label_hist)
    total = h.sum(axis=1)
    dense = h[:, np.searchsorted(edges, t_obj, side="right") - 1:].sum(axis=1)
    out = (total > 0) & (dense < FAINT_DENSE * np.maximum(total, 1))
    out[0] = False
    return out


def auto_levels(label_hist: np.ndarray, inside_hist: np.ndarray, outside_hist: np.ndarray, edges: np.ndarray,
                t_obj: float) -> np.ndarray:
    """Each object's surface level for ``peel_level = "auto"``: :func:`local_levels` for the
    :func:`solid_objects`, at most ``t_obj`` at the half height of its own top for the
    :func:`faint_objects`, ``t_obj`` for the others (row 0 and empty labels: ``-inf``)."""
    solid = solid_objects(label_hist, inside_hist, outside_hist, edges)
    faint = faint_objects(label_hist, edges, t_obj) & ~solid
    top = local_levels(label_hist, outside_hist, edges, quantile=FAINT_QUANTILE)  # half way to its upper 5 %
    out = np.where(solid, local_levels(label_hist, outside_hist, edges),
                   np.where(faint, np.minimum(top, t_obj), t_obj))
    out[0] = -np.inf
    out[np.asarray(label_hist).sum(axis=1) == 0] = -np.inf
    return out


def peel_levels(kind: str, label_hist: np.ndarray, inside_hist: np.ndarray, outside_hist: np.ndarray,
                edges: np.ndarray, t_obj: float) -> np.ndarray:
    """The per-object levels of ``peel_level = kind`` (``"local"`` or ``"auto"``); ``inside_hist``: the
    :func:`label_histograms` of :func:`interior`."""
    if kind == "local":
        return local_levels(label_hist, outside_hist, edges)
    if kind == "auto":
        return auto_levels(label_hist, inside_hist, outside_hist, edges, t_obj)
    raise ValueError(f"peel_level {kind!r}: must be 'objects', 'local' or 'auto'")


def peel(regions: np.ndarray, volume: np.ndarray, envelope: np.ndarray, *, level,
         depth: int = PEEL_DEPTH) -> np.ndarray:
    """Drop the objects' voxels within ``depth`` voxels (6-connected) of the envelope where ``volume < level``.

    The objects' extent comes from the lower threshold, which takes in the
    cavities that the reconstruction filled, but at a blurred surface it
    also takes the partial-volume voxels outside it. Near the envelope
    (tissue around a bone, metal around an insert) a voxel belongs to the
    object when it reaches the objects' threshold ``level``, the half height
    between the two classes. Surfaces towards air, where the half height is
    lower, and between two objects are kept; deeper voxels (marrow) too.

    Parameters
    ----------
    regions : (Z, Y, X) int labels, 0 outside the objects
    volume : (Z, Y, X) float, the attenuation
    envelope : (Z, Y, X) bool
    level : a float, or an array indexed by label (:func:`local_levels`)
    """
    obj = regions > 0
    near = _near_envelope(obj, envelope, depth)
    if not np.isscalar(level):
        level = np.asarray(level)[regions]
    return np.where(obj & near & (volume < level), 0, regions)


def _near_envelope(obj: np.ndarray, envelope: np.ndarray, depth: int) -> np.ndarray:
    return ndi.binary_dilation(envelope & ~obj, structure=ndi.generate_binary_structure(3, 1), iterations=depth)


def interior(regions: np.ndarray, envelope: np.ndarray, *, depth: int = PEEL_DEPTH) -> np.ndarray:
    """``regions`` beyond the reach of :func:`peel` (more than ``depth`` voxels from the envelope), 0 elsewhere."""
    return np.where(_near_envelope(regions > 0, envelope, depth), 0, regions)


def drop_fragments(regions: np.ndarray, *, min_size: int) -> np.ndarray:
    """Set to 0 the pieces of each object (face-connected voxels of one label) under ``min_size`` voxels.

    What the peel cuts loose, or leaves hanging by an edge or a corner, would
    be a floating part in a hexahedral mesh of that object, whose elements
    connect through faces.
    """
    from skimage.measure import label

    pieces = label(regions, background=0, connectivity=1)
    sizes = np.bincount(pieces.ravel())
    keep = sizes >= min_size
    keep[0] = False
    return np.where(keep[pieces], regions, 0)
