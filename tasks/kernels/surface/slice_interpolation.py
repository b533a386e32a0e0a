"""Shape-based interpolation between slices: per-slice signed distances, interpolated along z.

A labels volume scanned with thick slices (slice spacing ``sz`` well above the
pixel size) is known well in each slice and poorly between them. Shape-based
interpolation (Raya & Udupa 1990; Herman, Zheng & Bucholtz 1992) replaces each
slice's mask by its signed distance function, interpolates those along z and
takes the zero crossing, so that a contour in one slice morphs into the
overlapping contour of the next, and one contour into two where the object
branches.

Conventions
    Arrays are ``(z, y, x)``; ``spacing`` and ``origin`` are mm in that order;
    signed distances are mm, negative inside. A slice's contour is the
    marching-squares polygon of its mask at level 0.5 (scikit-image's
    ``find_contours``, which passes through the midpoints of the pixel edges
    that cross it), so the signed distance is the distance to that polygon,
    with the mask's sign.

Ends (caps)
    Where a slice's component (4-connected) overlaps nothing in the next
    slice, the object ends between them. The next slice's distance over that
    component's footprint is lowered to the component's depth ``m`` (its
    deepest inside distance), so that the crossing leaves the slice at the
    component's rim and reaches furthest at its deepest point: a dome. With
    linear interpolation its top is half a slice out, like the half slice
    that each slice stands for (Cavalieri); the monotone cubic, flat at a
    slice where the section is widest, takes it to about 0.7 of a slice for a
    one-slice object, and less after a taper. Each stack gets a virtual empty
    slice beyond either end, so objects touching the first or last slice are
    capped the same way. (Measured over four slice phases on the benchmark's
    shapes, this cap kept the mean distance lowest; a linear cap, or one
    lowered to 0.5-0.7 ``m``, did worse on distance and no better on volume.)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["interpolate_labels", "interpolate_stack", "refine_factor", "signed_distance_stack",
           "slice_indicator", "slice_signed_distance"]

#: Gaussian (pixels) of the indicator whose 0.5 crossing gives each slice's contours;
#: 0, the mask's own marching squares: 0.7 px lowered the mean distance to a sphere
#: by about 5% but shrank tubes of radius 5 px by 2% in volume (1 px: 4%)
SIGMA = 0.0
#: each pixel's smoothed indicator stays at least this far on its own side of 0.5
SIDE = 0.02

#: samples per pixel along each contour segment when measuring distances
#: (the error at a pixel centre, >= 0.35 px from a binary mask's polygon, is below 0.01 px)
SAMPLES_PER_PIXEL = 10


def refine_factor(spacing: Sequence[float]) -> int:
    """Fine slices per input slice for near-isotropic voxels: ``round(sz / min(sy, sx))``, at least 1.

    >>> refine_factor((5.0, 1.0, 1.0)), refine_factor((1.5, 3.2, 3.2))
    (5, 1)
    """
    sz, sy, sx = (float(s) for s in spacing)
    return max(1, int(round(sz / min(sy, sx))))


def slice_indicator(mask: np.ndarray, *, sigma: float = SIGMA) -> np.ndarray:
    """The mask's smoothed indicator, kept on the mask's side of 0.5 at every pixel.

    A Gaussian of ``sigma`` pixels places the 0.5 crossing between an inside
    and an outside pixel at sub-pixel accuracy (where the pixels' coverage
    says it is); clamping each pixel to its own side (by :data:`SIDE`) keeps
    the contours' topology that of the mask, so no thin part is lost.

    >>> m = np.zeros((5, 5), bool); m[2, 2] = True
    >>> g = slice_indicator(m); bool(g[2, 2] > 0.5), bool((np.delete(g.ravel(), 12) < 0.5).all())
    (True, True)
    """
    from scipy import ndimage

    m = np.asarray(mask, dtype=bool)
    if sigma <= 0:
        return m.astype(np.float64)
    g = ndimage.gaussian_filter(m.astype(np.float64), sigma, mode="constant")
    return np.where(m, np.maximum(g, 0.5 + SIDE), np.minimum(g, 0.5 - SIDE))


def slice_signed_distance(mask: np.ndarray, *, spacing: Sequence[float] = (1.0, 1.0),
                          far: float | None = None, sigma: float = SIGMA) -> np.ndarray:
    """Signed distance (mm, negative inside) of each pixel to the slice's contour polygons.

    Parameters
    ----------
    mask : (Y, X) bool
    spacing : (2,) floats
        Pixel size ``(sy, sx)``, mm.
    far : float, optional
        Value of an empty slice (default: the slice's diagonal, mm).
    sigma : float
        Pixels; the contours are the 0.5 crossing of :func:`slice_indicator`
        (0: of the mask itself, through the pixel edges' midpoints).

    Returns
    -------
    (Y, X) float64

    Examples
    --------
    >>> m = np.zeros((7, 7), bool); m[2:5, 2:5] = True
    >>> d = slice_signed_distance(m, sigma=0)
    >>> float(d[3, 3]), float(d[3, 0])  # the square's edge is at 1.5 and 4.5
    (-1.5, 1.5)
    """
    from scipy.spatial import cKDTree
    from skimage.measure import find_contours

    m = np.asarray(mask, dtype=bool)
    sy, sx = (float(s) for s in spacing)
    if far is None:
        far = float(np.hypot(m.shape[0] * sy, m.shape[1] * sx))
    if not m.any():
        return np.full(m.shape, far)
    points = []
    for c in find_contours(np.pad(slice_indicator(m, sigma=sigma), 1), 0.5):
        c = c - 1.0
        a, b = c[:-1], c[1:]
        n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) * SAMPLES_PER_PIXEL)).astype(int)
        t = np.concatenate([np.arange(k) / k for k in n])
        seg = np.repeat(np.arange(len(a)), n)
        points.append(a[seg] + t[:, None] * (b[seg] - a[seg]))
    pts = np.concatenate(points) * (sy, sx)
    grid = np.stack(np.meshgrid(np.arange(m.shape[0]) * sy, np.arange(m.shape[1]) * sx,
                                indexing="ij"), axis=-1).reshape(-1, 2)
    d, _ = cKDTree(pts).query(grid)
    d = d.reshape(m.shape)
    return np.where(m, -d, d)


def _cap_ends(masks: np.ndarray, phi: np.ndarray) -> None:
    """Lower the distance beyond each component that ends between two slices (see the module docstring)."""
    from scipy import ndimage

    for k in range(len(masks) - 1):
        for here, there in ((k, k + 1), (k + 1, k)):
            comp, n = ndimage.label(masks[here])
            if not n:
                continue
            ends = np.setdiff1d(np.arange(1, n + 1), np.unique(comp[masks[there]]))
            if not len(ends):
                continue
            depth = ndimage.maximum(-phi[here], comp, ends)
            for c, m_c in zip(ends, np.atleast_1d(depth), strict=True):
                sel = comp == c
                phi[there][sel] = np.minimum(phi[there][sel], m_c)


def signed_distance_stack(mask: np.ndarray, *, spacing: Sequence[float],
                          sigma: float = SIGMA) -> np.ndarray:
    """Per-slice signed distances with the ends capped, and a virtual empty slice either side.

    Parameters
    ----------
    mask : (Z, Y, X) bool
    spacing : (3,) floats, mm, ``(sz, sy, sx)``

    Returns
    -------
    (Z + 2, Y, X) float64
        Slice ``k + 1`` is input slice ``k``; slices ``0`` and ``Z + 1`` lie one
        slice spacing beyond the first and last.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 3:
        raise ValueError(f"mask must be (Z, Y, X); got shape {m.shape}")
    sz, sy, sx = (float(s) for s in spacing)
    far = float(np.linalg.norm(np.asarray(m.shape) * (sz, sy, sx)))
    masks = np.concatenate([np.zeros((1, *m.shape[1:]), bool), m, np.zeros((1, *m.shape[1:]), bool)])
    phi = np.stack([slice_signed_distance(s, spacing=(sy, sx), far=far, sigma=sigma) for s in masks])
    _cap_ends(masks, phi)
    return phi


def interpolate_stack(phi: np.ndarray, factor: int, *, kind: str = "linear") -> np.ndarray:
    """Interpolate slice values along z onto ``factor`` fine slices per input slice.

    Parameters
    ----------
    phi : (Z, Y, X) float
    factor : int >= 1
    kind : "linear" or "pchip"
        ``pchip`` (scipy's monotone cubic) stays between the two slices' values
        on each interval, so it crosses zero exactly where linear does between
        the same pair of signs, but follows the profile's curvature.

    Returns
    -------
    ((Z - 1) * factor + 1, Y, X) float64
        Fine slice ``j`` is at input slice ``j / factor``.
    """
    if factor < 1:
        raise ValueError(f"factor must be >= 1; got {factor}")
    if kind not in ("linear", "pchip"):
        raise ValueError(f"kind = {kind!r}: pick one of linear, pchip")
    phi = np.asarray(phi, dtype=np.float64)
    if factor == 1:
        return phi.copy()
    z = np.arange(len(phi), dtype=np.float64)
    zf = np.arange((len(phi) - 1) * factor + 1) / factor
    if kind == "pchip" and len(phi) > 2:
        from scipy.interpolate import PchipInterpolator

        return PchipInterpolator(z, phi, axis=0)(zf)
    k = np.minimum(np.floor(zf).astype(int), len(phi) - 2)
    t = (zf - k)[:, None, None]
    return (1 - t) * phi[k] + t * phi[k + 1]


def interpolate_labels(
    labels: np.ndarray, *, spacing: Sequence[float], origin: Sequence[float] = (0.0, 0.0, 0.0),
    ids: Sequence[int] | None = None, kind: str = "pchip",
) -> tuple[np.ndarray, tuple[float, float, float], tuple[float, float, float]]:
    """Shape-based interpolation of a labels volume to near-isotropic voxels.

    Each label's per-slice signed distance (:func:`signed_distance_stack`) is
    interpolated along z (:func:`interpolate_stack`; ``kind = "linear"`` is
    the classic form, the default monotone cubic loses less volume between
    slices: -1.1% against +0.3% on a sphere of radius 20 pixels at 3-pixel
    slices, -4.7% against -1.3% at 5) onto :func:`refine_factor` fine slices
    per slice; a fine voxel takes the label whose distance there is lowest,
    if that is below zero.

    Parameters
    ----------
    labels : (Z, Y, X) int
    spacing, origin : (3,) floats, mm, ``(z, y, x)``
    ids : labels to interpolate (default every label >= 1); others become background
    kind : "pchip" or "linear", see :func:`interpolate_stack`

    Returns
    -------
    labels : ((Z + 1) * n + 1, Y, X) same dtype
        Including the capped ends, one input slice spacing beyond each end.
    spacing, origin : (3,) floats
        ``(sz / n, sy, sx)`` and ``(oz - sz, oy, ox)``.

    Examples
    --------
    >>> lab = np.zeros((3, 9, 9), np.uint8); lab[1, 2:7, 2:7] = 2
    >>> fine, sp, org = interpolate_labels(lab, spacing=(3.0, 1.0, 1.0))
    >>> fine.shape, sp, org, int((fine == 2).any(axis=(1, 2)).sum())
    ((13, 9, 9), (1.0, 1.0, 1.0), (-3.0, 0.0, 0.0), 3)
    """
    labels = np.asarray(labels)
    n = refine_factor(spacing)
    sz, sy, sx = (float(s) for s in spacing)
    wanted = [int(v) for v in np.unique(labels) if v >= 1] if ids is None else [int(i) for i in ids]
    shape = ((labels.shape[0] + 1) * n + 1, *labels.shape[1:])
    best = np.full(shape, 0.0)
    out = np.zeros(shape, dtype=labels.dtype)
    for lab in wanted:
        fine = interpolate_stack(signed_distance_stack(labels == lab, spacing=spacing), n, kind=kind)
        win = fine < best
        out[win] = lab
        best[win] = fine[win]
    return out, (sz / n, sy, sx), (float(origin[0]) - sz, float(origin[1]), float(origin[2]))
