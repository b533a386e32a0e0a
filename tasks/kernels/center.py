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

#: the coarse level of Vo's search has at most this many columns; each finer level has 4x more
COARSE_COLUMNS = 128
#: views the coarse levels and the last one resample the half turn to, at most
COARSE_VIEWS, FINE_VIEWS = 256, 1024
#: Gaussian sigmas (views, columns) of the coarse level and of the finer ones: the coarse
#: level is smoothed harder along the views, against noise in the few columns a truncated
#: scan has in common with its mirror
COARSE_SMOOTH, FINE_SMOOTH = (3.0, 1.0), (1.0, 1.0)
#: the width (columns of a level) over which a window falls to zero: a coarse trial's window (which
#: moves with the trial, so a soft edge would favour some trials), and the fixed window of the
#: finer searches (softer: where it cuts through a truncated object's data leaks less into the
#: wedge; 8 rather than 3 halved the largest error on truncated 512-column scans, 0.9 to 0.4 px)
TAPER, FIXED_TAPER = 3.0, 8.0
#: the finer levels search at least this far (px) about the last estimate
REACH = 4.0
#: a coarse trial whose common columns hold less than this share of the half turn's variance
#: along the angle (of its column gradient, summed over the detector) is no evidence for a centre
#: (0.05 let a window on background win on a real scan cropped so that the axis sits at 86 %)
EVIDENCE = 0.2
#: the coarse centre is the trial whose metric lies deepest below the lower of its neighbours
#: this many trials (two columns of the level) either side
DIP_STEPS = 4
#: Vo's coarse minimum is convincing when it lies this far (a fraction) below the lower of its
#: neighbours DIP_STEPS trials away: 0.78-1.0 a row on the test phantoms (truncated, noisy, with
#: flat-field errors, axis at 15-85 %), 0.62-0.99 on the bundled real scans and their crops
#: (0.94-0.99 the median row); 0.21-0.26 on 360-degree scans whose axis sits at 10 % of the width
VO_MIN_DEPTH = 0.5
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
#: a fan or cone scan's opposite views start the sharpness search, which then spans this far (px)
#: either side
CONE_PAIR_REACH = 8.0
#: a sharpness peak is clear when the sharpness falls at least this much 2 px either side
#: (about 0.5 on the test phantoms' full scans, 0.01 on a short scan, where it still peaks right)
SHARP_MIN_FALL = 0.05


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


def find_center_vo(
    sinogram: np.ndarray,
    theta: np.ndarray | None = None,
    *,
    start: float | None = None,
    stop: float | None = None,
    step: float = 0.25,
    ratio: float = 2.0,
) -> float:
    """The rotation axis' detector column by Vo et al.'s (2014) Fourier method.

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
        Parallel-beam line integrals (after ``-log``).
    theta : (n_angles,) ndarray, optional
        Angles in radians, increasing, covering at least 180 degrees (180,
        180 plus one step, 360); the views of ``[theta0, theta0 + pi)`` are
        used, resampled to even steps if they are uneven. Without it the
        sinogram is taken as an even half turn.
    start, stop : float, optional
        The range of trial centres (columns); the whole detector by default.
    step : float
        The last level's step, px (then refined by a parabola through the
        three lowest points).
    ratio : float
        The double wedge's radius ``R`` as a multiple of the half width of the
        columns both halves measure at a trial (the largest radius that an
        object which never leaves the field of view can have). 2 by default: a
        truncated object is larger, and too small an ``R`` counts its own
        energy as a wrong centre's. (Vo's paper fixes ``R`` at a quarter of the
        detector width.)

    Returns
    -------
    center : float
        Detector column, ``(n_det - 1) / 2`` geometric.

    Examples
    --------
    >>> theta = np.arange(90) * np.pi / 90
    >>> t = np.arange(64)[None, :] - 30.0 - 8 * np.cos(theta)[:, None]
    >>> sino = 2 * np.sqrt(np.clip(36 - t**2, 0, None))  # a disc 8 px off an axis at column 30
    >>> round(find_center_vo(sino, theta), 1)
    30.0
    """
    return _vo(sinogram, theta, start=start, stop=stop, step=step, ratio=ratio)[0]


def _vo(sinogram, theta, *, start, stop, step=0.25, ratio=2.0) -> tuple[float, float]:
    """Vo's centre and the depth of its coarse minimum (see :class:`CenterResult`)."""
    sino = _half_turn(sinogram, theta)
    n_det = sino.shape[1]
    if not ratio > 0:
        raise ValueError(f"ratio = {ratio}: must be positive (the wedge's radius over the measured "
                         "half width)")
    if not 0 < step <= 1:
        raise ValueError(f"step = {step}: must be in (0, 1] px")
    lo = 0.0 if start is None else float(start)
    hi = n_det - 1.0 if stop is None else float(stop)
    if not 0 <= lo < hi <= n_det - 1:
        raise ValueError(f"start, stop = {start}, {stop}: need 0 <= start < stop <= {n_det - 1} (n_det - 1)")
    factors = _pyramid(n_det)
    level = _VoLevel(sino, factor=factors[0], views=COARSE_VIEWS, ratio=ratio, smooth=COARSE_SMOOTH)
    # the whole range, each trial on the columns both halves measure at it
    trials = np.arange(lo, hi + 1e-9, 0.5 * factors[0])
    metric = np.array([level.metric(c) for c in trials])
    if not np.isfinite(metric).any():
        raise ValueError("the sinogram holds nothing to find a centre from (no trial window has any signal)")
    # the deepest dip rather than the lowest value: a window on columns that hold little but
    # background can score low, but moving the mirror changes it little
    dips = _dip(metric, DIP_STEPS)
    k = int(np.argmin(dips))
    center, depth = float(trials[k]), float(1.0 - dips[k]) if np.isfinite(dips[k]) else 0.0
    # then on fixed windows, which do not move with the trial
    center = _descend(level, center, reach=REACH * factors[0], step=0.5 * factors[0], lo=lo, hi=hi)
    for i, f in enumerate(factors[1:], start=1):
        last = i == len(factors) - 1
        level = _VoLevel(sino, factor=f, views=FINE_VIEWS if last else COARSE_VIEWS, ratio=ratio,
                         smooth=FINE_SMOOTH)
        center = _descend(level, center, reach=max(factors[i - 1], REACH),
                          step=step if last else 0.5 * f, lo=lo, hi=hi, refine=last)
    return center, depth


def _dip(metric: np.ndarray, steps: int) -> np.ndarray:
    """Each trial's metric over the lower of its neighbours ``steps`` trials either side (inf at the ends)."""
    padded = np.concatenate([np.full(steps, np.inf), metric, np.full(steps, np.inf)])
    side = np.minimum(padded[: metric.size], padded[2 * steps :])
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = metric / side
    ratio[~(np.isfinite(ratio) & np.isfinite(metric))] = np.inf
    return ratio


def _pyramid(n_det: int) -> list[int]:
    """Column block sizes, from the coarse level's (at most COARSE_COLUMNS columns) down to 1."""
    f = max(1, int(np.ceil(n_det / COARSE_COLUMNS)))
    factors = [f]
    while f > 1:
        f = max(1, f // 4)
        factors.append(f)
    if len(factors) == 1:  # a narrow detector: the coarse pass at whole-column shifts, then the fine one
        factors.append(1)
    return factors


def _descend(level, center, *, reach, step, lo, hi, refine=False, max_moves=12) -> float:
    """The metric's minimum on one fixed window about ``center``, re-centred while it lies at an end."""
    for _ in range(max_moves):
        trials = np.arange(-reach, reach + 1e-9, step) + center
        trials = trials[(trials >= lo) & (trials <= hi)]
        window = level.window(center, reach)
        metric = np.array([level.metric(c, window) for c in trials])
        k = int(np.argmin(metric))
        at_range_end = (k == 0 and trials[k] - step < lo) or (k == trials.size - 1 and trials[k] + step > hi)
        if 0 < k < trials.size - 1 or at_range_end:
            break
        center = float(trials[k])
    center = float(trials[k])
    if refine and 0 < k < trials.size - 1:
        center += _parabola_vertex(metric[k - 1 : k + 2]) * step
    return center


class _VoLevel:
    """Vo's metric on one level of the pyramid: the half turn block-averaged, smoothed, differentiated."""

    def __init__(self, sino: np.ndarray, *, factor: int, views: int, ratio: float,
                 smooth: tuple[float, float]):
        n_views, n_det = sino.shape
        if n_views > views:
            sino = _resample_views(ndi.gaussian_filter1d(sino, 0.5 * n_views / views, axis=0), views)
        width = n_det // factor
        sino = sino[:, : width * factor].reshape(sino.shape[0], width, factor).mean(axis=2)
        # the column gradient (see the module's notes); the mirror of a gradient changes its sign
        self.sino = ndi.gaussian_filter(sino, smooth, order=(0, 1), mode="nearest")
        self.factor, self.ratio = factor, ratio
        self.length = sfft.next_fast_len(2 * width, real=True)
        self.mirror_hat = sfft.rfft(_periodic_extension(-self.sino[:, ::-1], self.length), axis=1)
        self.shift_freq = sfft.rfftfreq(self.length)
        height = 2 * sino.shape[0]  # the joined full turn
        self.m = np.abs(sfft.fftfreq(height) * height)[:, None]  # angular harmonic
        self.k = sfft.rfftfreq(width)[None, :]  # cycles per column
        # the lowest harmonics (smooth backgrounds, slow drifts) and detector frequencies are left out
        self.keep = (self.m > max(1, min(20, int(0.05 * height)))) & (self.k * width > 1.5)
        self.angular_variance = self.sino.var(axis=0)  # what varies with the angle, per column
        self.whole = float(self.angular_variance.sum())

    def level_column(self, center: float) -> float:
        return (center - 0.5 * (self.factor - 1)) / self.factor

    def window(self, center: float, reach: float) -> tuple[np.ndarray, float]:
        """A fixed window that both halves cover for every trial within ``reach`` px of ``center``."""
        width = self.sino.shape[1]
        c = self.level_column(center)
        half = max(min(c, width - 1 - c) - reach / self.factor - 1, 2.0)
        return _taper(np.arange(width) - c, half, FIXED_TAPER), half

    def metric(self, center: float, window: tuple[np.ndarray, float] | None = None) -> float:
        """The wedge's share of the joined turn's spectral energy at a trial centre (full-res columns).

        Without ``window`` both halves are windowed to the columns they both
        measure at this centre, and a window holding too little of what
        varies with the angle (:data:`EVIDENCE`) scores ``inf``; with one,
        that fixed window is used.
        """
        width = self.sino.shape[1]
        c = self.level_column(center)
        half = min(c, width - 1 - c)
        if half < 2:
            return np.inf
        if window is None:
            weights = _taper(np.arange(width) - c, half + 0.5, TAPER)
        else:
            weights, half = window
        if window is None and (weights**2 * self.angular_variance).sum() < EVIDENCE * self.whole:
            return np.inf
        wedge, total = self._energies(c, weights, half)
        if total <= 0:
            return np.inf
        return float(wedge / total)

    def _energies(self, c: float, weights: np.ndarray, half: float) -> tuple[float, float]:
        """The spectral energy in the wedge and in all of the windowed joined turn (mirror about ``c``)."""
        width = self.sino.shape[1]
        shift = 2.0 * c - (width - 1)  # mirror[:, j] = -sino[:, 2 c - j], shifted through the spectrum
        mirror = sfft.irfft(self.mirror_hat * np.exp(-2j * np.pi * self.shift_freq * shift),
                            n=self.length, axis=1)[:, :width]
        energy = np.abs(sfft.rfft2(np.vstack([self.sino * weights, mirror * weights]))) ** 2
        wedge = self.keep & (self.m > 2 * np.pi * self.ratio * half * self.k)
        return float(energy[wedge].sum()), float(energy.sum())


def _taper(x: np.ndarray, half: float, taper: float) -> np.ndarray:
    """1 for ``|x| <= half - taper``, a raised cosine down to 0 at ``|x| = half``, 0 beyond."""
    a = np.abs(x)
    t = max(min(taper, half), 1e-9)
    ramp = 0.5 * (1 + np.cos(np.pi * np.clip((a - (half - t)) / t, 0, 1)))
    return np.where(a < half, ramp, 0.0)


def _periodic_extension(a: np.ndarray, length: int) -> np.ndarray:
    """Rows of ``a`` padded to ``length`` by a linear ramp back to their start (no jump for a shift)."""
    n = a.shape[1]
    t = (np.arange(1, length - n + 1) / (length - n + 1))[None, :]
    return np.concatenate([a, a[:, -1:] * (1 - t) + a[:, :1] * t], axis=1)


def _parabola_vertex(y: np.ndarray) -> float:
    """Offset, in steps within [-0.5, 0.5], of the lowest point of the parabola through three even points."""
    den = y[0] - 2 * y[1] + y[2]
    return float(np.clip(0.5 * (y[0] - y[2]) / den, -0.5, 0.5)) if den > 0 else 0.0


def _resample_views(sino: np.ndarray, n_out: int, theta: np.ndarray | None = None) -> np.ndarray:
    """A half turn resampled to ``n_out`` even views over pi, linearly between neighbours.

    ``theta`` (radians from the first view, increasing) gives the views'
    angles; without it they are even.
    """
    n = sino.shape[0]
    where = np.arange(n) * (np.pi / n) if theta is None else np.asarray(theta, dtype=np.float64)
    pos = np.interp(np.arange(n_out) * (np.pi / n_out), where, np.arange(n))
    i0 = np.clip(np.floor(pos).astype(int), 0, n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    w = (pos - i0)[:, None]
    return sino[i0] * (1 - w) + sino[i1] * w


def _half_turn(sinogram: np.ndarray, theta: np.ndarray | None) -> np.ndarray:
    """The views of ``[theta0, theta0 + pi)`` as an even (n_views, n_det) float64 half turn."""
    sino = np.asarray(sinogram, dtype=np.float64)
    if sino.ndim != 2 or sino.shape[0] < 8 or sino.shape[1] < 16:
        raise ValueError(f"expected a sinogram of shape (n_angles >= 8, n_det >= 16), got {sino.shape}")
    if not np.isfinite(sino).all():
        raise ValueError("the sinogram holds NaN or inf: clip the transmission before the -log")
    if theta is None:
        return sino
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != (sino.shape[0],):
        raise ValueError(f"{theta.size} angles for a sinogram of shape {sino.shape}")
    steps = np.diff(theta)
    if np.any(steps <= 0):
        raise ValueError("angles must be strictly increasing (radians)")
    step = float(np.median(steps))
    rel = theta - theta[0]
    keep = rel < np.pi - 0.25 * step
    if rel[keep][-1] < np.pi - 1.5 * step:
        raise ValueError(f"the scan covers {np.degrees(rel[-1] + step):.1f} deg: the centre needs 180 deg "
                         "of views")
    sino, rel = sino[keep], rel[keep]
    if np.max(np.abs(rel - np.arange(rel.size) * (np.pi / rel.size))) > 0.05 * step:
        sino = _resample_views(sino, rel.size, rel)
    return sino


# ---------------------------------------------------------------- the 0/180 degree pair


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


def find_center_cone(
    projections: np.ndarray,
    theta: np.ndarray,
    *,
    r_src: float,
    r_det: float,
    center_row: float | None = None,
    beam: str = "cone",
    start: float | None = None,
    stop: float | None = None,
    step: float = 0.25,
    size: int = 128,
) -> CenterResult:
    """The detector column of a cone- or fan-beam scan's central ray, from the sharpest trial slices.

    Trial slices are reconstructed at trial centres (the central slice
    ``z = 0`` by :func:`.fbp.fdk` in cone beam, which only the rows next to
    ``center_row`` see; each row by :func:`.fbp.fbp_fan` in fan beam), and
    their sharpness, the gradient energy ``sum |grad f|^2``, is maximised (as
    CIL's ``image_sharpness``): a wrong centre doubles and blurs every edge.
    Coarse (``size / 2`` pixels, 25 trials over the range), then fine
    (``size`` pixels, ``step``), then a parabola through the three best. On a
    360-degree scan without a range, the central row's opposite views
    (:func:`find_center_pair`) give the start: in fan geometry the ray
    opposite column ``u`` at ``theta`` is column ``-u`` at ``theta + pi + 2
    gamma``, so they match only near the central ray, and the search spans
    :data:`CONE_PAIR_REACH` px either side.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_det) ndarray
        Line integrals (after ``-log``). Cone beam: detector rows about the
        central row (at least the two either side of ``center_row``); fan
        beam: any rows, each a fan slice.
    theta : (n_angles,) ndarray
        Source angles in radians: a full scan, or a short one of 180 degrees
        plus the fan (Parker-weighted; CIL finds sharpness less reliable there).
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.
    center_row : float, optional
        Cone beam: the central ray's row, in this array's row index;
        ``(n_rows - 1) / 2`` by default. Not used in fan beam.
    beam : {"cone", "fan"}
    start, stop : float, optional
        The range of trial centres; the middle quarter of the detector by
        default (or the pair's start on a 360-degree scan).
    step : float
        The fine step, px.
    size : int
        The trial slices' width in pixels, covering the field of view at the axis.

    Returns
    -------
    CenterResult
        ``center`` (the offset is ``center - (n_det - 1) / 2``), ``method``
        ``"sharpness"``, ``per_row`` (one centre per fan slice; the central
        slice's alone in cone beam), ``depth`` (``1 - s(2 px off) / s(peak)``,
        the sharpness' fall 2 px either side of its peak, the smaller),
        ``pair`` (the opposite views' start, or None) and ``confidence``: the
        share of slices within 0.5 px of the median (0.75 for one slice),
        times 1 where the peak lies inside the range and falls by at least
        :data:`SHARP_MIN_FALL` 2 px either side, else 0.
    """
    proj = np.asarray(projections, dtype=np.float32)
    theta = np.asarray(theta, dtype=np.float64)
    if proj.ndim != 3 or theta.shape != (proj.shape[0],):
        raise ValueError(f"expected projections (n_angles, n_rows, n_det) and one angle each, got "
                         f"{proj.shape} and {theta.shape}")
    if beam not in ("cone", "fan"):
        raise ValueError(f"beam = {beam!r}: pick one of ['cone', 'fan'] (parallel beam: find_center)")
    if not 0 < step <= 1 or size < 16:
        raise ValueError(f"step = {step}, size = {size}: need a step in (0, 1] px and a size of at least 16")
    _, n_rows, n_det = proj.shape
    if beam == "cone":
        center_row = (n_rows - 1) / 2.0 if center_row is None else float(center_row)
        if not 0 <= center_row <= n_rows - 1:
            raise ValueError(f"center_row = {center_row}: the central row must lie among the {n_rows} rows "
                             "given (cone beam needs the rows about it)")
        r0 = max(0, int(np.floor(center_row)) - 1)
        slices = [(proj[:, r0 : min(n_rows, int(np.floor(center_row)) + 3), :], center_row - r0)]
        middle_row = int(round(center_row))
    else:
        slices = [(proj[:, r : r + 1, :], None) for r in range(n_rows)]
        middle_row = n_rows // 2
    pair = None
    if start is None and stop is None:
        pairs = opposite_views(theta)
        if _full_turn(theta) and pairs.size:
            i, j = pairs[0]
            pair = find_center_pair(proj[i, middle_row], proj[j, middle_row])
            start, stop = pair - CONE_PAIR_REACH, pair + CONE_PAIR_REACH
        else:
            start, stop = 0.375 * (n_det - 1), 0.625 * (n_det - 1)
    lo = max(0.0, float(start))
    hi = min(n_det - 1.0, float(stop))
    if not lo < hi:
        raise ValueError(f"start, stop = {start}, {stop}: need start < stop within [0, {n_det - 1}]")
    found = [_sharpest(rows, theta, c_row, r_src=r_src, r_det=r_det, lo=lo, hi=hi, step=step, size=size)
             for rows, c_row in slices]
    per_row = np.array([f[0] for f in found])
    fall = float(np.median([f[1] for f in found]))
    center = float(np.median(per_row))
    agree = _agreement(per_row, center)
    peak = float(np.clip(fall / SHARP_MIN_FALL, 0.0, 1.0))
    notes = []
    if peak < 1:
        short = "" if _full_turn(theta) else "; on a short scan the sharpness varies little with the centre"
        notes.append(f"the sharpest slice is no clear peak inside [{lo:.1f}, {hi:.1f}] (its sharpness falls "
                     f"{fall:.1%} 2 px away, under {SHARP_MIN_FALL:.0%}{short})")
    spread = float(per_row.max() - per_row.min())
    if spread > PAIR_WARN_PX:
        notes.append(f"the slices' centres spread over {spread:.1f} px")
    return CenterResult(center=center, method="sharpness", confidence=agree * peak,
                        per_row=tuple(float(c) for c in per_row),
                        rows=(middle_row,) if beam == "cone" else tuple(range(n_rows)), spread=spread,
                        depth=fall, pair=pair, warning="; ".join(notes) or None)


def _sharpest(rows, theta, center_row, *, r_src, r_det, lo, hi, step, size) -> tuple[float, float]:
    """The centre of the sharpest trial slice in [lo, hi], and the sharpness' fall 2 px off (0 at an end)."""
    from .fbp import fbp_fan, fdk

    n_det = rows.shape[-1]
    mag = (r_src + r_det) / r_src

    def sharpness(center: float, width: int) -> float:
        pixel = n_det / (mag * width)  # the field of view at the axis
        try:
            if center_row is None:
                image = fbp_fan(rows, theta, r_src=r_src, r_det=r_det, shape=(width, width), pixel=pixel,
                                center=center)[0]
            else:
                image = fdk(rows, theta, r_src=r_src, r_det=r_det, shape=(1, width, width), pixel=pixel,
                            center=center, center_row=center_row)[0]
        except ValueError:  # a short scan that this centre leaves some rays unmeasured
            return -np.inf
        gy, gx = np.gradient(image.astype(np.float64))
        return float((gx**2 + gy**2).sum())

    coarse = max((hi - lo) / 24.0, step)
    trials = np.arange(lo, hi + 1e-9, coarse)
    score = np.array([sharpness(c, max(32, size // 2)) for c in trials])
    at_end = int(np.argmax(score)) in (0, trials.size - 1)
    best = float(trials[int(np.argmax(score))])
    reach = max(2 * coarse, 2.0 + step)
    trials = np.arange(best - reach, best + reach + 1e-9, step)
    trials = trials[(trials >= lo) & (trials <= hi)]
    score = np.array([sharpness(c, size) for c in trials])
    k = int(np.argmax(score))
    center = float(trials[k])
    if 0 < k < trials.size - 1 and np.all(np.isfinite(score[k - 1 : k + 2])):
        center += _parabola_vertex(-score[k - 1 : k + 2]) * step
    near = np.abs(np.abs(trials - trials[k]) - 2.0) < 0.5 * step
    if at_end or not near.any() or 0 in (k, trials.size - 1) or not score[k] > 0:
        return center, 0.0
    sides = [score[near & (trials < trials[k])], score[near & (trials > trials[k])]]
    if any(side.size == 0 for side in sides):
        return center, 0.0
    return center, float(1.0 - max(side.max() for side in sides) / score[k])
