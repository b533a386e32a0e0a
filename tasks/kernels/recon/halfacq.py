"""Half acquisition: 360 deg scans with the rotation axis near one edge of the detector.

Geometry (parallel beam, as in :mod:`.backproject`; columns in index units)
---------------------------------------------------------------------------
A point ``(x, y)`` projects at angle ``theta`` to column ``x cos + y sin +
center``. The view at ``theta + pi`` sees the same lines mirrored about the
axis::

    p(theta + pi, center + s) = p(theta, center - s)

With the axis near the right edge (``center > (n_det - 1) / 2``) a view
covers ``s`` in ``[-center, h]``, ``h = n_det - 1 - center``, and its partner
at ``theta + pi``, mirrored, covers ``[-h, center]``: together the pair is one
view of width ``2 center`` about the axis, the two overlapping on ``[-h, h]``.

* **The overlap** is the width of that shared interval in columns, ``2 h``::

      side "right":  center = n_det - 1 - overlap / 2
      side "left":   center = overlap / 2

  algotom counts the shared columns instead (``overlap + 1``); its
  ``find_center_360`` gives ``n_det - overlap_algotom / 2 - 0.5``, the same
  centre.
* **Redundancy weights** ``w(s)`` share each line between its two
  measurements, ``w(s) + w(-s) = 1``: 1 where only one view sees the line, a
  ramp across the overlap (:func:`blend_weights`). In fan and cone beam the
  ramp runs over the fan angle ``gamma = atan(u / (R + D))``, as RTK's
  ``DisplacedDetectorImageFilter`` (Wang 2002) does:
  ``w = (1 + sin(pi/2 gamma / gamma_h)) / 2`` with ``gamma_h`` the fan angle of
  the overlap's edge; the conjugate of ray ``(beta, gamma)`` is
  ``(beta + pi + 2 gamma, -gamma)``, so the same rule holds.

Two ways to reconstruct
-----------------------
* :func:`stitch_half_acquisition` pairs each view of ``[theta_0, theta_0 +
  pi)`` with the one at ``theta + pi``, mirrors the latter and blends the
  overlap: a full-width 180 deg sinogram for :func:`.fbp.fbp_parallel`.
* :func:`weight_displaced_detector` multiplies the 360 deg projections by
  ``2 w`` and zero-pads them on the side near the axis. The full-scan
  reconstructions give each view half weight (:func:`.fbp.fan_weights`
  returns 1/2 for a 2 pi scan, and :func:`.fbp.fbp_parallel` spreads pi over
  the 2 pi of views), so the 2 cancels that half and the weighted views go to
  :func:`.fbp.fdk`, :func:`.fbp.fbp_fan` or :func:`.fbp.fbp_parallel` as they
  are, with the axis column it returns and a ``shape`` as wide as the padded
  views. This is the way for fan and cone beam, whose redundant rays lie in
  different views.

:func:`find_overlap` finds the overlap, the side and the centre from the
sinogram itself (Vo, Atwood, Drakopoulos and Connolley 2021, Opt. Express 29,
17849): the views of the first half turn against the mirrored views of the
second, matched over trial overlaps.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
from scipy import ndimage

from .backproject import scan_arc
from .coverage import check_angles
from .fbp import FULL_SCAN_TOLERANCE

SIDES = ("left", "right")
BLENDS = ("cosine", "linear")

#: the overlap a half acquisition may have at most, as a fraction of the detector's width
#: (``2 min(center, n_det - 1 - center) / (n_det - 1)``): beyond it the axis is near the
#: middle, and a centred 360 deg scan reconstructs as it is
MAX_OVERLAP = 0.5

#: the widest gap that may close the turn of :func:`stitch_half_acquisition` and
#: :func:`find_overlap`, in widest steps of the scan: the views half a turn on are interpolated
#: across it as across any other step
TURN_GAP = 1.5

#: the match metric's floor, a fraction of the sinogram's mean square: strips of air match
#: each other exactly, and the floor scores them as no evidence (a metric of 1) rather than
#: a perfect match (the far edges of both half turns often hold only air)
MATCH_FLOOR = 1e-2

#: the narrowest trial overlap of :func:`find_overlap`, columns (three shared columns)
MIN_OVERLAP = 2.0


class Overlap(NamedTuple):
    """What :func:`find_overlap` found."""

    overlap: float
    """Width of the interval both half turns see, columns (see the module docstring)."""
    side: str
    """``"right"`` or ``"left"``: the detector edge the axis is near."""
    center: float
    """Detector column of the rotation axis, ``(n_det - 1) / 2`` geometric."""
    confidence: float
    """``1 - best / median`` of the match metric over the trial overlaps, in [0, 1]: near 1 a
    sharp match (0.98-0.99 on simulated scans, with or without 5% noise); 0 when the best
    trial is an end of the searched range, where the overlap may lie beyond it (widen
    ``overlaps`` or ``max_overlap``), as on a centred 360 deg scan; under 0.5 doubtful."""


def axis_side(n_det: int, center: float, *, max_overlap: float = MAX_OVERLAP) -> tuple[str, float]:
    """The side of the detector the axis is near, and half the overlap.

    Parameters
    ----------
    n_det : int
        Detector columns.
    center : float
        Column of the rotation axis (of the central ray in fan and cone beam).
    max_overlap : float
        The widest overlap accepted, a fraction of the detector's width.

    Returns
    -------
    side : {"left", "right"}
    half : float
        Half the overlap, columns: ``min(center, n_det - 1 - center)``.

    >>> axis_side(128, 120.0)
    ('right', 7.0)
    >>> axis_side(128, 63.5)
    Traceback (most recent call last):
    ...
    ValueError: center = 63.5 on 128 columns: an overlap of 127 columns (100% of the detector); half acquisition takes an axis within 31.75 columns of an edge (center <= 31.75 or >= 95.25, an overlap of at most max_overlap = 50%); a centred 360 deg scan reconstructs as it is with fbp_parallel or fdk
    """
    center = float(center)
    if not np.isfinite(center) or not 0 <= center <= n_det - 1:
        raise ValueError(f"center = {center:g} is off the detector: half acquisition takes a column in "
                         f"[0, {n_det - 1}], near one edge")
    half = min(center, n_det - 1 - center)
    width = n_det - 1
    if 2 * half > max_overlap * width + 1e-9:
        edge = 0.5 * max_overlap * width
        raise ValueError(
            f"center = {center:g} on {n_det} columns: an overlap of {2 * half:g} columns "
            f"({100 * 2 * half / width:.0f}% of the detector); half acquisition takes an axis within "
            f"{edge:g} columns of an edge (center <= {edge:g} or >= {width - edge:g}, an overlap of at most "
            f"max_overlap = {100 * max_overlap:.0f}%); a centred 360 deg scan reconstructs as it is with "
            "fbp_parallel or fdk")
    return ("right" if center > width / 2 else "left"), float(half)


def blend_weights(s: np.ndarray, half: float, *, side: str, blend: str = "cosine") -> np.ndarray:
    """Redundancy weights of the columns at offsets ``s`` from the axis.

    Parameters
    ----------
    s : ndarray
        Offsets from the axis, columns (or fan angles, with ``half`` the overlap's edge).
    half : float
        Half the overlap, in the unit of ``s``.
    side : {"left", "right"}
        The edge the axis is near: the weight falls to 0 towards it.
    blend : {"cosine", "linear"}
        ``(1 - sin(pi s / 2 half)) / 2`` (RTK's ramp, smooth at both ends) or
        ``(half - s) / (2 half)``, for ``side="right"``; mirrored for ``"left"``.

    Returns
    -------
    w : ndarray, the shape of ``s``
        In [0, 1], with ``w(s) + w(-s) = 1``.

    >>> blend_weights(np.array([-2.0, -1.0, 0.0, 1.0, 2.0]), 1.0, side="right", blend="linear")
    array([1. , 1. , 0.5, 0. , 0. ])
    """
    if side not in SIDES:
        raise ValueError(f"side = {side!r}: pick one of {', '.join(SIDES)}")
    if blend not in BLENDS:
        raise ValueError(f"blend = {blend!r}: pick one of {', '.join(BLENDS)}")
    s = np.asarray(s, dtype=np.float64)
    x = np.sign(s) if half <= 0 else np.clip(s / half, -1.0, 1.0)
    rising = 0.5 * (1.0 + (np.sin(0.5 * np.pi * x) if blend == "cosine" else x))
    return rising if side == "left" else 1.0 - rising


def displaced_detector_weights(
    n_det: int,
    center: float,
    *,
    r_src: float = 0.0,
    r_det: float = 0.0,
    max_overlap: float = MAX_OVERLAP,
) -> np.ndarray:
    """Redundancy weights of a displaced detector, per column.

    RTK's ``DisplacedDetectorImageFilter`` weights over 2: a sine ramp across
    the overlap, in the fan angle for fan and cone beam (see the module
    docstring).

    Parameters
    ----------
    n_det : int
        Detector columns.
    center : float
        Column of the rotation axis (parallel) or of the central ray (fan, cone).
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels;
        ``r_src = 0`` is parallel beam.
    max_overlap : float
        See :func:`axis_side`.

    Returns
    -------
    w : (n_det,) float64 ndarray
        In [0, 1]: 1 on the side away from the axis, 0 at the edge near it.

    >>> displaced_detector_weights(10, 7.0).round(3).tolist()
    [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.854, 0.5, 0.146, 0.0]
    """
    if r_src < 0 or r_det < 0 or (r_src == 0 and r_det != 0):
        raise ValueError(f"r_src = {r_src:g}, r_det = {r_det:g}: give both >= 0 for fan or cone beam, "
                         "or neither (r_src = 0) for parallel beam")
    side, half = axis_side(n_det, center, max_overlap=max_overlap)
    u = np.arange(n_det) - float(center)
    if r_src == 0:
        return blend_weights(u, half, side=side)
    mag = r_src + r_det
    return blend_weights(np.arctan(u / mag), float(np.arctan(half / mag)), side=side)


def weight_displaced_detector(
    projections: np.ndarray,
    theta: np.ndarray,
    *,
    center: float,
    r_src: float = 0.0,
    r_det: float = 0.0,
    max_overlap: float = MAX_OVERLAP,
) -> tuple[np.ndarray, float]:
    """A 360 deg displaced-detector scan weighted and padded for ctflow's full-scan reconstructions.

    Each column is multiplied by ``2 w`` (:func:`displaced_detector_weights`):
    the full-scan FDK and fan FBP weight every ray by 1/2, and the parallel FBP
    gives each of the 2 pi of views half the weight of a 180 deg scan's, so
    the 2 cancels that half and the two measurements of a line sum to one.
    The views are then zero-padded on the side near the axis to the width
    their mirror images reach (as RTK pads), so that the ramp filter's
    response beyond the detector is kept and back-projected: without it the
    reconstruction's error is several times larger. Reconstruct with the
    returned column::

        q, c = weight_displaced_detector(proj, theta, center=center, r_src=R, r_det=D)
        vol = fdk(q, theta, r_src=R, r_det=D, center=c, shape=(nz, n, n))

    with ``n`` up to ``q.shape[-1]`` (times ``R / (R + D)`` over the voxel
    size in cone beam), or ``fbp_parallel(q, theta, center=c)`` for parallel
    beam.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_det) ndarray
        Line integrals (a parallel-beam sinogram stack, or fan or cone-beam views).
    theta : (n_angles,) ndarray
        Angles in radians, increasing, covering 2 pi.
    center, r_src, r_det, max_overlap
        See :func:`displaced_detector_weights`.

    Returns
    -------
    weighted : (n_angles, n_rows, n_wide) float32 ndarray
        ``n_wide = n_det + floor(|2 center - (n_det - 1)|)`` columns, the
        padding zero.
    center_wide : float
        The axis' (central ray's) column in ``weighted``: ``center`` with the
        axis on the right, ``center + n_wide - n_det`` on the left.
    """
    proj = np.asarray(projections, dtype=np.float32)
    if proj.ndim != 3 or proj.shape[0] != np.size(theta):
        raise ValueError(f"expected projections of shape (n_angles, n_rows, n_det) with n_angles = "
                         f"{np.size(theta)} angles, got {proj.shape}")
    _check_full_scan(theta)
    n_det = proj.shape[-1]
    w = displaced_detector_weights(n_det, center, r_src=r_src, r_det=r_det, max_overlap=max_overlap)
    side, _ = axis_side(n_det, center, max_overlap=max_overlap)
    extra = _extra_columns(n_det, float(center))
    out = np.zeros(proj.shape[:-1] + (n_det + extra,), dtype=np.float32)
    at = 0 if side == "right" else extra
    out[..., at:at + n_det] = proj * (2.0 * w).astype(np.float32)
    return out, float(center) + at


def stitch_half_acquisition(
    sinograms: np.ndarray,
    theta: np.ndarray,
    *,
    center: float,
    side: Literal["left", "right"] | None = None,
    blend: Literal["cosine", "linear"] = "cosine",
    max_overlap: float = MAX_OVERLAP,
) -> tuple[np.ndarray, np.ndarray, float]:
    """A 360 deg offset-axis scan as the full-width 180 deg parallel scan it amounts to.

    Each view at ``theta`` in ``[theta_0, theta_0 + pi)`` is joined with the
    view at ``theta + pi`` (interpolated linearly in angle where the scan has
    none there), mirrored about the axis; the overlap is blended with
    :func:`blend_weights`. The first half turn's columns are kept as they
    are; the mirrored ones fall ``frac(2 center)`` of a column off that grid
    and are resampled with a Lanczos-3 kernel (:func:`_resample`).

    Parameters
    ----------
    sinograms : (n_angles, n_slices, n_det) ndarray
        Parallel-beam line integrals over 2 pi.
    theta : (n_angles,) ndarray
        Angles in radians, increasing (uneven steps are fine), covering 2 pi.
    center : float
        Column of the rotation axis, fractional, near one edge (:func:`find_overlap`).
    side : {"left", "right"}, optional
        Checked against ``center`` when given.
    blend : {"cosine", "linear"}
        The ramp across the overlap (:func:`blend_weights`).
    max_overlap : float
        See :func:`axis_side`.

    Returns
    -------
    sinograms180 : (n_180, n_slices, n_wide) float32 ndarray
        ``n_wide = n_det + floor(|2 center - (n_det - 1)|)`` columns.
    theta180 : (n_180,) ndarray
        The angles of ``[theta_0, theta_0 + pi)``, radians.
    center180 : float
        The axis' column in ``sinograms180``: ``center`` (axis on the right)
        or ``center + n_wide - n_det`` (on the left). Reconstruct with
        ``fbp_parallel(sinograms180, theta180, center=center180)``.

    Examples
    --------
    >>> theta = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    >>> sino = np.ones((8, 1, 10))
    >>> s180, t180, c180 = stitch_half_acquisition(sino, theta, center=8.0)
    >>> s180.shape, t180.size, c180
    ((4, 1, 17), 4, 8.0)
    """
    sino = np.asarray(sinograms, dtype=np.float32)
    if sino.ndim != 3 or sino.shape[0] != np.size(theta):
        raise ValueError(f"expected sinograms of shape (n_angles, n_slices, n_det) with n_angles = "
                         f"{np.size(theta)} angles, got {sino.shape}")
    n_det = sino.shape[-1]
    found, _ = axis_side(n_det, center, max_overlap=max_overlap)
    if side is not None and side != found:
        raise ValueError(f"side = {side!r}, but center = {center:g} on {n_det} columns is near the {found} edge")
    theta180, first, second = _half_turns(sino, theta)
    if found == "left":  # mirror the detector: the same scan with the axis on the right
        out, c = _stitch_right(first[..., ::-1], second[..., ::-1], n_det - 1 - float(center), blend)
        return np.ascontiguousarray(out[..., ::-1]), theta180, float(out.shape[-1] - 1 - c)
    out, c = _stitch_right(first, second, float(center), blend)
    return out, theta180, c


def find_overlap(
    sinogram: np.ndarray,
    theta: np.ndarray,
    *,
    side: Literal["left", "right"] | None = None,
    overlaps: tuple[float, float] | None = None,
    smooth: float = 1.0,
    max_overlap: float = MAX_OVERLAP,
) -> Overlap:
    """The overlap, side and centre of a 360 deg offset-axis scan (Vo et al. 2021).

    The first half turn's views are compared with the second's, mirrored
    (:func:`_half_turns`), both smoothed first (``smooth``): for each trial
    overlap of a whole number of columns
    the shared strips' squared difference over their power (all trials at
    once through one cross-correlation, :func:`_match_curve`); the best is then
    refined to a twentieth of a column on a fixed strip, the first half
    resampled (:func:`_resample`), and a parabola through the best three.

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
        One parallel-beam sinogram (a row's, or the sum of several rows').
    theta : (n_angles,) ndarray
        Angles in radians, increasing, covering 2 pi.
    side : {"left", "right"}, optional
        Search only this side; both by default.
    overlaps : (lo, hi), optional
        The trial overlaps, columns; ``(MIN_OVERLAP, max_overlap * (n_det - 1))`` by default.
    smooth : float
        The Gaussian's sigma, in views and columns, that both half turns are
        smoothed with (Vo et al. smooth too); 0 for none. Without it, noise
        dominates the sub-column match: resampling the noise averages it by
        an amount that depends on the fraction of a column, which a shift of
        the signal barely changes. Measured on 256 columns, 720 views, 10
        seeds, overlaps of 5-30%, the centre's error, median (max):
        noise-free 0.002 (0.007) px unsmoothed, 0.005 (0.007) with sigma 1;
        with noise of 1% of the sinogram's maximum 0.084 (0.18) against 0.009
        (0.016); 5%: 0.11 (0.36) against 0.053 (0.12). Sigma 1.5 does no
        better. The strip refined leaves out ``ceil(2 smooth)`` columns at
        each detector edge, which the smoothing bends; an overlap under 8
        columns is too narrow for that and keeps about 0.07 px of bias.
    max_overlap : float
        See :func:`axis_side`.

    Returns
    -------
    Overlap
        ``(overlap, side, center, confidence)``; see :class:`Overlap`.
    """
    sino = np.asarray(sinogram, dtype=np.float64)
    if sino.ndim != 2 or sino.shape[0] != np.size(theta):
        raise ValueError(f"expected one sinogram of shape (n_angles, n_det) with n_angles = {np.size(theta)} "
                         f"angles, got {sino.shape}")
    n_det = sino.shape[1]
    widest = max_overlap * (n_det - 1)
    lo, hi = overlaps if overlaps is not None else (MIN_OVERLAP, widest)
    if not 2 <= lo <= hi <= widest:
        raise ValueError(f"overlaps = ({lo:g}, {hi:g}): trial overlaps must satisfy 2 <= lo <= hi <= "
                         f"max_overlap * (n_det - 1) = {widest:g} columns")
    if side is not None and side not in SIDES:
        raise ValueError(f"side = {side!r}: pick one of {', '.join(SIDES)}, or None for both")
    _, first, second = _half_turns(sino[:, None, :], theta)
    first, second = first[:, 0], second[:, 0]
    if smooth > 0:
        first, second = ndimage.gaussian_filter(first, smooth), ndimage.gaussian_filter(second, smooth)
    trials = np.arange(int(np.ceil(lo)), int(np.floor(hi)) + 1)
    curves = {}
    for s in (side,) if side else SIDES:
        a, b = (first, second) if s == "right" else (first[:, ::-1], second[:, ::-1])
        curves[s] = _match_curve(a, b, trials)
    best_side = min(curves, key=lambda s: curves[s].min())
    metric = np.concatenate(list(curves.values()))
    confidence = float(np.clip(1.0 - metric.min() / max(np.median(metric), 1e-30), 0.0, 1.0))
    best = int(np.argmin(curves[best_side]))
    if trials.size > 1 and best in (0, trials.size - 1):
        confidence = 0.0  # the best trial is an end of the range: the overlap may lie beyond it
    a, b = (first, second) if best_side == "right" else (first[:, ::-1], second[:, ::-1])
    overlap = _refine(a, b, int(trials[best]), lo, hi, trim=int(np.ceil(2 * smooth)))
    center = n_det - 1 - overlap / 2 if best_side == "right" else overlap / 2
    return Overlap(float(overlap), best_side, float(center), confidence)


# ---------------------------------------------------------------- helpers


def _check_full_scan(theta) -> None:
    """Raise unless ``theta`` increases and covers 2 pi as :func:`.fbp.fan_weights` sees a full scan.

    The weighted reconstructions rely on it: a shorter scan gets Parker's
    weights there instead of the full scan's 1/2.
    """
    theta = np.asarray(theta, dtype=np.float64)
    check_angles(theta, min_arc=0.0, need="half acquisition")
    arc = scan_arc(theta)
    if arc < 2 * np.pi - FULL_SCAN_TOLERANCE:
        raise ValueError(f"the angles cover {np.degrees(arc):.2f} deg; half acquisition needs a 360 deg scan "
                         f"(to {FULL_SCAN_TOLERANCE:g} rad, counting one mean step past the last view), so that "
                         "every view has its partner half a turn on; a 180 deg scan with a centred axis "
                         "reconstructs as it is with fbp_parallel")


def _check_turn(theta) -> None:
    """Raise unless ``theta`` increases and goes round a whole turn, its closing gap no wider than
    :data:`TURN_GAP` times the widest step (views past the turn are left out by :func:`_half_turns`)."""
    theta = np.asarray(theta, dtype=np.float64)
    check_angles(theta, min_arc=0.0, need="half acquisition")
    turn = theta[theta < theta[0] + 2 * np.pi * (1 - 1e-9)]
    widest = float(np.diff(turn).max()) if turn.size > 1 else 2 * np.pi
    closing = theta[0] + 2 * np.pi - turn[-1]
    if closing > TURN_GAP * widest:
        raise ValueError(f"the angles cover {np.degrees(turn[-1] - theta[0] + widest):.2f} deg; half acquisition "
                         f"needs a 360 deg scan (the turn closes with a gap of {np.degrees(closing):.2f} deg, "
                         f"over {TURN_GAP:g} times the widest step, {np.degrees(widest):.2f} deg), so that every "
                         "view has its partner half a turn on; a 180 deg scan with a centred axis reconstructs "
                         "as it is with fbp_parallel")


def _half_turns(sino: np.ndarray, theta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The views of ``[theta_0, theta_0 + pi)`` and, for each, the view half a turn on.

    Parameters
    ----------
    sino : (n_angles, n_slices, n_det) ndarray
    theta : (n_angles,) ndarray, radians, covering 2 pi

    Returns
    -------
    theta180 : (n_180,) ndarray
    first : (n_180, n_slices, n_det) ndarray
        The views themselves.
    second : (n_180, n_slices, n_det) ndarray
        The views at ``theta180 + pi``, linear in angle between the nearest
        two, periodic over 2 pi (exact where the scan has a view there).
    """
    _check_turn(theta)
    theta = np.asarray(theta, dtype=np.float64)
    t0 = theta[0]
    eps = 1e-9 * 2 * np.pi
    top = theta < t0 + np.pi - eps
    turn = np.flatnonzero(theta < t0 + 2 * np.pi - eps)  # one turn; a repeated end view is left out
    table = np.append(theta[turn], t0 + 2 * np.pi)
    target = theta[top] + np.pi
    k = np.clip(np.searchsorted(table, target, side="right") - 1, 0, turn.size - 1)
    frac = (target - table[k]) / (table[k + 1] - table[k])
    k = np.where(frac > 1 - 1e-9, k + 1, k)  # a view within rounding of the target is the target
    frac = np.where(frac > 1 - 1e-9, 0.0, np.where(frac < 1e-9, 0.0, frac))
    i0 = turn[k % turn.size]
    i1 = turn[(k + 1) % turn.size]
    f = frac[:, None, None].astype(sino.dtype)
    second = (1 - f) * sino[i0] + f * sino[i1]
    return theta[top], sino[top], second


def _resample(a: np.ndarray, start: float, count: int) -> np.ndarray:
    """``a`` along its last axis at ``start, start + 1, ..., start + count - 1`` (Lanczos-3).

    The fraction is the same at every sample, so the interpolation is one
    six-tap filter (normalised to sum to one); samples past the ends repeat
    the end values. Lanczos-3 as in :mod:`.rebin`, and measured here too: the
    stitched reconstruction of a 96-column scan at fractional centres, RMSE
    over a full-detector scan's, 1.05-1.08 against Keys' cubic's 1.09-1.17,
    linear's 1.20-1.35 and a Fourier shift's 1.05-1.13 (which rings at the
    sinogram's kinks).
    """
    base = int(np.floor(start))
    d = (start - base) - np.arange(-2, 4)
    taps = np.sinc(d) * np.sinc(d / 3.0)
    taps /= taps.sum()
    n = a.shape[-1]
    out = np.zeros(a.shape[:-1] + (count,), dtype=np.result_type(a.dtype, np.float32))
    for offset, w in zip(range(-2, 4), taps, strict=True):
        if abs(w) > 1e-12:
            idx = np.clip(base + offset + np.arange(count), 0, n - 1)
            out += a[..., idx] * a.dtype.type(w)
    return out


def _extra_columns(n_det: int, center: float) -> int:
    """Columns the mirrored views add beyond the detector: ``floor(|2 center - (n_det - 1)|)``."""
    return int(np.floor(abs(2 * center - (n_det - 1)) + 1e-6))


def _stitch_right(first: np.ndarray, second: np.ndarray, center: float, blend: str):
    """Join the half turns of a scan with its axis at ``center``, near the right edge."""
    n_det = first.shape[-1]
    half = n_det - 1 - center
    n_wide = n_det + _extra_columns(n_det, center)
    s = np.arange(n_wide) - center  # the stitched columns' offsets from the axis (the first turn's grid)
    # the mirrored view: column j of the stitched sinogram is column 2 center - j of the second turn
    j0 = max(0, int(np.ceil(2 * center - (n_det - 1) - 1e-6)))
    mirrored = _resample(second, 2 * center - (n_wide - 1), n_wide - j0)[..., ::-1]  # columns j0 .. n_wide - 1
    w = blend_weights(s, half, side="right", blend=blend).astype(np.float32)
    out = np.zeros(first.shape[:-1] + (n_wide,), dtype=np.float32)
    out[..., :n_det] = first * w[:n_det]
    out[..., j0:] += mirrored * (1 - w[j0:])
    return out, float(center)


def _match_curve(first: np.ndarray, second: np.ndarray, trials: np.ndarray) -> np.ndarray:
    """The mismatch of the shared strips for each whole-column trial overlap, axis on the right.

    For overlap ``ov`` the strips are ``a = first[:, n - 1 - ov:]`` and
    ``b = mirrored[:, :ov + 1]``; the metric is
    ``(mean (a - b)^2 + floor) / (mean (a^2 + b^2) / 2 + floor)``
    (:data:`MATCH_FLOOR`). The sums of squares come from cumulative sums and
    the cross terms of every trial from one FFT cross-correlation, so all the
    trials cost ``O(n_angles n_det log n_det)``.
    """
    n_angles, n_det = first.shape
    mirrored = second[:, ::-1]
    n_fft = 2 * n_det
    spectrum = (np.fft.rfft(first, n_fft, axis=1) * np.conj(np.fft.rfft(mirrored, n_fft, axis=1))).sum(axis=0)
    cross = np.fft.irfft(spectrum, n_fft)[n_det - 1 - trials]  # sum of a * b at lag n - 1 - ov
    energy_a = np.cumsum((first**2).sum(axis=0)[::-1])[trials]  # the last ov + 1 columns
    energy_b = np.cumsum((mirrored**2).sum(axis=0))[trials]  # the first ov + 1 columns
    count = n_angles * (trials + 1)
    floor = MATCH_FLOOR * max(float(np.mean(first**2)), 1e-30)
    squared = np.clip(energy_a + energy_b - 2 * cross, 0.0, None) / count
    return (squared + floor) / (0.5 * (energy_a + energy_b) / count + floor)


def _refine(first: np.ndarray, second: np.ndarray, coarse: int, lo: float, hi: float, *, trim: int) -> float:
    """The overlap near ``coarse`` to a twentieth of a column and a parabola, axis on the right.

    The mirrored second turn's columns ``trim .. coarse - 2 - trim`` are
    fixed (``trim`` columns off each end of the strip where it is wide enough:
    the smoothing bends the columns next to the detector's edges); the first
    turn is resampled where a trial overlap puts them.
    """
    n_det = first.shape[-1]
    mirrored = second[:, ::-1]
    m = max(2, coarse - 1)
    cut = trim if m - 2 * trim >= 3 else 0
    b = mirrored[:, cut:m - cut]
    grid = np.clip(coarse + np.linspace(-1.0, 1.0, 41), max(lo, m), hi)
    cost = np.array([np.mean((_resample(first, n_det - 1 - ov + cut, m - 2 * cut) - b) ** 2) for ov in grid])
    i = int(np.argmin(cost))
    if 0 < i < grid.size - 1 and grid[i - 1] < grid[i] < grid[i + 1]:
        c0, c1, c2 = cost[i - 1:i + 2]
        den = c0 - 2 * c1 + c2
        if den > 0:
            return float(grid[i] + 0.5 * (c0 - c2) / den * (grid[i + 1] - grid[i]))
    return float(grid[i])
