"""The rotation centre: Vo's Fourier method, the 0/180 degree pair, several rows, and cone beam.

Conventions
-----------
* A parallel-beam sinogram is ``(n_angles, n_det)`` of attenuation line
  integrals (after ``-log``); a point ``(x, y)`` projects at angle ``theta`` to
  detector column ``x cos(theta) + y sin(theta) + center``. Columns are in index
  units and ``(n_det - 1) / 2`` is the geometric middle, as in ASTRA and
  algotom (TomoPy's default, ``ncol / 2``, is half a pixel off: TomoPy #409).
* Angles are radians, increasing; a scan covers 180 degrees (possibly plus
  one step) or 360. Since ``sinogram(theta + pi, col) = sinogram(theta, 2 center
  - col)``, the half turn ``[theta0, theta0 + pi)`` holds all that a parallel
  scan measures.

Methods
-------
* :func:`find_center_vo` (Vo, Atwood & Drakopoulou, Opt. Express 22, 19078,
  2014): the half turn joined with its mirror about a trial centre is a full
  turn. At the right centre its 2-D spectrum has (almost) no energy in the
  double wedge ``|m| > R |omega|`` (angular harmonic ``m`` above the object's
  radius ``R`` times the detector frequency ``omega``); a wrong centre puts the
  jump between the halves there. This implementation differs from algotom's
  and TomoPy's where they fail on real scans:

  - the search covers the whole detector. Each coarse trial compares only the
    columns that both halves measure at it (a window symmetric about it), as
    the share of the spectral energy in the wedge, so an axis at 15 % of the
    width is found as well as one in the middle; algotom's default range is
    ``ncol/2 +- ncol/16`` (algotom #7), and its filling of the unmeasured
    columns makes the detector's ends look best once the range is widened.
    The coarse centre is the trial whose metric dips deepest below its
    neighbours (a window on columns that hold mostly background can score
    low, but it hardly changes as the mirror moves), among the trials whose
    window holds a fair share of what varies with the angle;
  - the finer levels compare all their trials on one fixed window, so where
    a window cuts through a truncated object costs the same at every trial;
  - it works on the column gradient, in which a background up to quadratic
    across the detector (a flat-field error, after ``-log``) or a drift over
    time joins the mirror with a jump that is constant along the row, which
    the wedge leaves out: algotom is 1-5 px off on such scans;
  - the wedge's radius follows the measured width (see ``ratio``);
  - uneven angles are resampled, 180 deg plus one step and 360 deg scans give
    their first half turn.

* :func:`find_center_pair`: the view at ``theta + pi`` mirrored is the view at
  ``theta`` shifted by ``2 center - (n_det - 1)``. The integer shift maximises
  the normalised cross-correlation of the column gradients over the columns
  the two have in common; then least squares under a window centred on the
  estimate, which the mirror maps onto itself (without it the image edges
  dominate, as in TomoPy's ``find_center_pc``), refine it to 0.01 px.
* :func:`find_center`: Vo on several detector rows, their median and spread,
  checked with the pair where the scan has opposite views; a :class:`CenterResult`.
* :func:`find_center_cone`: the detector column of a cone-beam scan's
  central ray, as the sharpest of trial FDK central slices (as CIL's
  ``image_sharpness``), coarse to fine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft
from scipy import ndimage as ndi

from .center_vo import VO_MIN_DEPTH, _parabola_vertex, _taper, _vo, find_center_vo

__all__ = ["CenterResult", "find_center", "find_center_pair", "find_center_vo", "opposite_views"]

#: the pair's integer search needs this share of the row in common between the two views
PAIR_MIN_OVERLAP = 0.1
#: the least share of each view's energy that the pair's common columns count as holding
PAIR_EVIDENCE = 0.05
#: centres within AGREE_PX agree; a pair further than PAIR_WARN_PX from Vo's centre warns
AGREE_PX, PAIR_WARN_PX = 0.5, 2.0
#: what a check that could not be made (one row, no opposite views) is worth in the confidence
SINGLE_CHECK = 0.75
#: the confidence of a centre from the opposite views alone
PAIR_ONLY_CONFIDENCE = 0.25
#: rows searched at most, and the share of the busiest row's signal a row needs to be searched
MAX_ROWS, SIGNAL_SHARE = 9, 0.2


@dataclass(frozen=True)
class CenterResult:
    """The rotation centre of a scan and the evidence behind it.

    Attributes
    ----------
    center : float
        Detector column of the rotation axis (``(n_det - 1) / 2`` is geometric).
    method : str
        ``"vo"`` (Vo's method on the rows), ``"vo+pair"`` (Vo's, checked with
        the opposite views) or ``"pair"`` (the opposite views alone, where
        Vo's half-turn search found no convincing minimum), from
        :func:`find_center`; ``"sharpness"`` from :func:`find_center_cone`,
        whose confidence and depth are defined there.
    confidence : float
        In [0, 1], the product of three checks. The rows: the share of rows
        whose centre lies within 0.5 px of the median (times 0.75 when only
        one row was searched). The pair: 1 within 0.5 px of the median,
        falling linearly to 0 at 2 px (0.75 when the scan has no opposite
        views). Vo's minimum: 1 when convincing, 0.5 when not. So 1 means
        every row and the opposite views agree within 0.5 px, 0.75 that one
        check could not be made, 0 that the pair is 2 px or more away; a
        centre from the pair alone gets 0.25.
    per_row : tuple of float
        Vo's centre of each row searched.
    rows : tuple of int
        The rows searched (indices along the input's axis 1).
    spread : float
        The range (max - min) of ``per_row``, px.
    depth : float
        How convincing Vo's minimum is: the rows' median of ``1 - m(c) /
        min(m(c - d), m(c + d))``, the coarse metric ``m`` at the centre found
        against its neighbours two coarse columns away (0 flat, towards 1
        sharp; see :data:`VO_MIN_DEPTH`).
    pair : float or None
        The centre from the opposite views, or None where the scan has none.
    warning : str or None
        Why the centre may be wrong: the methods disagree by more than 2 px,
        the rows spread over more than 2 px, Vo's minimum is shallow.
    """

    center: float
    method: str
    confidence: float
    per_row: tuple[float, ...]
    rows: tuple[int, ...]
    spread: float
    depth: float
    pair: float | None
    warning: str | None = None


# ---------------------------------------------------------------- Vo's method


def find_center_pair(
    proj0: np.ndarray,
    proj180: np.ndarray,
    *,
    start: float | None = None,
    stop: float | None = None,
    smooth: float = 1.0,
) -> float:
    """The rotation axis' detector column from two opposite views.

    ``proj180`` mirrored left-right is ``proj0`` shifted by ``2 center -
    (n_det - 1)`` columns. On the column gradients (a background up to
    linear across the detector drops out), the integer shift maximises the
    normalised cross-correlation over the columns both views have in common
    (at least :data:`PAIR_MIN_OVERLAP` of the row); then least squares refine
    it to 0.01 px (the cross-correlation evaluated off the grid, and a
    parabola), twice, under a window centred on the estimate that the mirror
    maps onto itself.

    Parameters
    ----------
    proj0, proj180 : (n_rows, n_det) or (n_det,) ndarray
        Line integrals (after ``-log``) at ``theta`` and ``theta + pi``: whole
        projections or a few detector rows of them (several pairs may be
        stacked along the rows); the rows' evidence is pooled.
    start, stop : float, optional
        The range of centres considered; the whole detector by default.
    smooth : float
        Gaussian sigma along the rows (px) against noise.

    Returns
    -------
    center : float
        Detector column, ``(n_det - 1) / 2`` geometric.

    Examples
    --------
    >>> t = np.arange(64) - 40.0
    >>> p0 = np.exp(-((t - 5) / 4) ** 2)  # a blob 5 px right of an axis at column 40
    >>> p180 = np.exp(-((t + 5) / 4) ** 2)
    >>> round(find_center_pair(p0, p180), 2)
    40.0
    """
    a = np.atleast_2d(np.asarray(proj0, dtype=np.float64))
    b = np.atleast_2d(np.asarray(proj180, dtype=np.float64))
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] < 16:
        raise ValueError(f"expected two views of one shape (n_rows, n_det >= 16), got {a.shape} and "
                         f"{b.shape}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("the views hold NaN or inf: clip the transmission before the -log")
    n = a.shape[1]
    lo = 0.0 if start is None else float(start)
    hi = n - 1.0 if stop is None else float(stop)
    if not 0 <= lo < hi <= n - 1:
        raise ValueError(f"start, stop = {start}, {stop}: need 0 <= start < stop <= {n - 1} (n_det - 1)")
    grad0 = ndi.gaussian_filter1d(a, max(smooth, 0.5), axis=1, order=1)
    grad1 = ndi.gaussian_filter1d(b[:, ::-1], max(smooth, 0.5), axis=1, order=1)
    shifts, ncc = _overlap_correlation(grad0, grad1, min_overlap=max(16, int(PAIR_MIN_OVERLAP * n)))
    centers = 0.5 * (n - 1 + shifts)
    allowed = (centers >= lo) & (centers <= hi) & np.isfinite(ncc)
    if not allowed.any():
        raise ValueError(f"no centre in [{lo}, {hi}] leaves the two views {PAIR_MIN_OVERLAP:.0%} of the row "
                         "in common, or they hold no signal")
    center = float(centers[allowed][np.argmax(ncc[allowed])])
    length = sfft.next_fast_len(2 * n, real=True)
    freq = sfft.rfftfreq(length)
    fold = np.where((freq == 0) | (freq == 0.5), 1.0, 2.0)  # the one-sided spectrum's weights
    cols = np.arange(n)
    for _ in range(2):
        half = min(center, n - 1 - center) - 2.0
        if half < 4:
            break
        taper = min(0.25 * half, 16.0)
        w0 = _taper(cols - center, half, taper)
        w1 = _taper(cols - (n - 1 - center), half, taper)  # the same window, seen in the mirror
        cross = (sfft.rfft(grad0 * w0, n=length) * np.conj(sfft.rfft(grad1 * w1, n=length))).sum(axis=0)
        trial = 2 * center - (n - 1) + np.arange(-2.0, 2.0 + 1e-9, 0.05)
        score = (np.exp(2j * np.pi * np.outer(trial, freq)) * (cross * fold)).real.sum(axis=1)
        k = int(np.argmax(score))
        best = trial[k]
        if 0 < k < trial.size - 1:
            best += _parabola_vertex(-score[k - 1 : k + 2]) * 0.05
        center = float(np.clip(0.5 * (n - 1 + best), lo, hi))
    return center


def _overlap_correlation(grad0: np.ndarray, grad1: np.ndarray, *, min_overlap: int):
    """Normalised cross-correlation of ``grad1[:, j]`` with ``grad0[:, j + shift]`` over their common columns.

    Returns every integer shift in ``(-n, n)`` and its correlation, the rows
    pooled: NaN where fewer than ``min_overlap`` columns are common, and each
    side's energy over the common columns counts as at least
    :data:`PAIR_EVIDENCE` of its total (an overlap holding little of either
    view is little evidence).
    """
    n = grad0.shape[1]
    length = sfft.next_fast_len(2 * n, real=True)
    cross = (sfft.rfft(grad0, n=length) * np.conj(sfft.rfft(grad1, n=length))).sum(axis=0)
    shifts = np.arange(-(n - 1), n)
    numerator = sfft.irfft(cross, n=length)[shifts % length]
    c0 = np.concatenate([[0.0], np.cumsum((grad0**2).sum(axis=0))])
    c1 = np.concatenate([[0.0], np.cumsum((grad1**2).sum(axis=0))])
    a0, b0 = np.maximum(0, shifts), np.minimum(n, n + shifts)  # grad0's common columns
    a1, b1 = np.maximum(0, -shifts), np.minimum(n, n - shifts)  # grad1's
    e0 = np.maximum(c0[b0] - c0[a0], PAIR_EVIDENCE * c0[-1])
    e1 = np.maximum(c1[b1] - c1[a1], PAIR_EVIDENCE * c1[-1])
    with np.errstate(invalid="ignore", divide="ignore"):
        ncc = numerator / np.sqrt(e0 * e1)
    ncc[(b0 - a0 < min_overlap) | ~(e0 * e1 > 0)] = np.nan
    return shifts, ncc


# ---------------------------------------------------------------- several rows, cross-checked


def find_center(
    sinograms: np.ndarray,
    theta: np.ndarray,
    *,
    rows: np.ndarray | None = None,
    start: float | None = None,
    stop: float | None = None,
) -> CenterResult:
    """The rotation centre of a parallel-beam scan from several detector rows, cross-checked.

    Vo's method runs on each row (:func:`find_center_vo`); the centre is their
    median. Where the scan has opposite views (``theta + pi`` within a quarter
    step of a view, as in scans of 180 degrees plus one step, or 360), up to
    four such pairs of the same rows check it (:func:`find_center_pair`).
    Where Vo's minimum is shallow (see :data:`VO_MIN_DEPTH`), as on a
    360-degree scan whose axis is offset for a wider field of view, the
    pairs give the centre (``method = "pair"``) and ``warning`` says so.

    Parameters
    ----------
    sinograms : (n_angles, n_rows, n_det) or (n_angles, n_det) ndarray
        Line integrals (after ``-log``) of a few detector rows spread over the
        detector, 5 to 9 of them with the object in view.
    theta : (n_angles,) ndarray
        Angles in radians, increasing, covering at least 180 degrees.
    rows : sequence of int, optional
        Which of the rows to search (indices along axis 1); by default those
        with signal, at most :data:`MAX_ROWS` of them spread evenly.
    start, stop : float, optional
        The range of centres; the whole detector by default.

    Returns
    -------
    CenterResult
        ``center``, ``method``, ``confidence`` (its meaning: see
        :class:`CenterResult`), ``per_row``, ``rows``, ``spread``, ``depth``,
        ``pair`` and ``warning``.
    """
    sino = np.asarray(sinograms, dtype=np.float64)
    if sino.ndim == 2:
        sino = sino[:, None, :]
    if sino.ndim != 3:
        raise ValueError(f"expected sinograms of shape (n_angles, n_rows, n_det), got {sino.shape}")
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != (sino.shape[0],):
        raise ValueError(f"{theta.size} angles for sinograms of shape {sino.shape}")
    picked = _rows_with_signal(sino) if rows is None else np.asarray(rows, dtype=int).ravel()
    if picked.size == 0 or picked.min() < 0 or picked.max() >= sino.shape[1]:
        raise ValueError(f"rows = {rows}: need indices in [0, {sino.shape[1]}) of rows with the object "
                         "in view")
    fits = np.array([_vo(sino[:, r, :], theta, start=start, stop=stop) for r in picked])
    pairs = opposite_views(theta)
    pair = None
    if pairs.size:
        take = pairs[np.linspace(0, len(pairs) - 1, min(4, len(pairs))).round().astype(int)]
        pair = find_center_pair(np.concatenate([sino[i, picked, :] for i, _ in take]),
                                np.concatenate([sino[j, picked, :] for _, j in take]), start=start, stop=stop)
    return _verdict(fits[:, 0], picked, float(np.median(fits[:, 1])), pair, full_turn=_full_turn(theta))


def opposite_views(theta: np.ndarray, *, tolerance: float = 0.25) -> np.ndarray:
    """Pairs ``(i, j)`` of views with ``theta[j] - theta[i]`` within ``tolerance`` steps of pi.

    >>> opposite_views(np.arange(5) * np.pi / 4)
    array([[0, 4]])
    """
    theta = np.asarray(theta, dtype=np.float64)
    if theta.size < 2:
        return np.zeros((0, 2), dtype=int)
    step = float(np.median(np.diff(theta)))
    j = np.clip(np.searchsorted(theta, theta + np.pi), 1, theta.size - 1)
    j = np.where(np.abs(theta[j - 1] - theta - np.pi) < np.abs(theta[j] - theta - np.pi), j - 1, j)
    ok = np.abs(theta[j] - theta - np.pi) <= tolerance * step
    return np.stack([np.flatnonzero(ok), j[ok]], axis=1)


def _rows_with_signal(sino: np.ndarray) -> np.ndarray:
    """The rows whose sinogram varies (an object in view), at most MAX_ROWS spread evenly."""
    level = np.percentile(np.abs(np.diff(sino, axis=2)), 99, axis=(0, 2))
    rows = np.flatnonzero(level >= SIGNAL_SHARE * level.max()) if level.max() > 0 else np.arange(0)
    if rows.size > MAX_ROWS:
        rows = rows[np.linspace(0, rows.size - 1, MAX_ROWS).round().astype(int)]
    return rows


def _full_turn(theta: np.ndarray) -> bool:
    """Whether the views cover 360 degrees (one mean step past the last view)."""
    arc = float(theta[-1] - theta[0] + np.median(np.diff(theta))) if theta.size > 1 else 0.0
    return arc >= 2 * np.pi - 1e-3


def _agreement(per_row: np.ndarray, center: float) -> float:
    """The share of rows within AGREE_PX of ``center``; SINGLE_CHECK for a single row."""
    return float(np.mean(np.abs(per_row - center) <= AGREE_PX)) * (SINGLE_CHECK if per_row.size == 1 else 1.0)


def _verdict(per_row: np.ndarray, rows: np.ndarray, depth: float, pair: float | None, *,
             full_turn: bool) -> CenterResult:
    """The centre, its method, confidence and warnings from Vo's rows and the pair (see CenterResult)."""
    vo = float(np.median(per_row))
    spread = float(per_row.max() - per_row.min())
    convincing = depth >= VO_MIN_DEPTH
    disagree = pair is not None and abs(pair - vo) > PAIR_WARN_PX
    notes = []
    if not convincing:
        notes.append(f"Vo's half-turn search found no convincing minimum (depth {depth:.2f} < "
                     f"{VO_MIN_DEPTH})")
    if disagree:
        notes.append(f"Vo's method ({vo:.2f}) and the opposite views ({pair:.2f}) disagree by "
                     f"{abs(pair - vo):.1f} px")
    if full_turn and (disagree or not convincing):
        notes.append("the scan covers 360 deg: if its axis is offset for a wider field of view "
                     "(half acquisition), find the centre from the overlap of opposite views")
    if spread > PAIR_WARN_PX:
        notes.append(f"the rows' centres spread over {spread:.1f} px (a tilted axis, or rows with little "
                     "in view)")
    if pair is not None and not convincing:
        center, method, confidence = pair, "pair", PAIR_ONLY_CONFIDENCE
    else:
        center, method = vo, "vo" if pair is None else "vo+pair"
        agree = _agreement(per_row, vo)
        if pair is None:
            check = SINGLE_CHECK
        else:
            check = float(np.clip((PAIR_WARN_PX - abs(pair - vo)) / (PAIR_WARN_PX - AGREE_PX), 0.0, 1.0))
        confidence = agree * check * (1.0 if convincing else 0.5)
    return CenterResult(center=float(center), method=method, confidence=float(confidence),
                        per_row=tuple(float(c) for c in per_row), rows=tuple(int(r) for r in rows),
                        spread=spread, depth=depth, pair=pair, warning="; ".join(notes) or None)


# ---------------------------------------------------------------- fan and cone beam
