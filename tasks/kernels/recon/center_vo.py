"""Vo's Fourier method for the rotation centre of a parallel-beam scan (see :mod:`.center`).

Vo, Atwood & Drakopoulou, Opt. Express 22 (2014) 19078: the half-turn
sinogram joined with its mirror about a trial centre is a full-turn sinogram;
at the right centre its 2-D Fourier transform has (almost) no energy in the
double wedge, and a wrong centre puts the jump between the halves there. The
search runs coarse to fine over the whole detector (:func:`find_center_vo`).
"""

from __future__ import annotations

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
