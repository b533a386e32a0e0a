"""Stripe (ring-artefact) removal on sinograms ``(n_angles, n_det)``.

Implemented from the papers:

* Vo, Atwood & Drakopoulos, "Superior techniques for eliminating ring
  artifacts in X-ray micro-tomography", Opt. Express 26 (2018) 28396:
  sorting-based removal of small and partial stripes (algorithm 3), removal
  of large stripes by sorting, smoothing and normalising (algorithm 5), and of
  dead/fluctuating stripes by detection and interpolation (algorithm 6), with
  the stripe detection of algorithm 4; ``remove_all_stripes`` chains 6, 5 and
  3 as the paper recommends.
* Münch, Trtik, Marone & Stampanoni, "Stripe and ring artifact removal with
  combined wavelet-Fourier filtering", Opt. Express 17 (2009) 8567.

Stripes are columns of a sinogram (a detector pixel that is off at every
angle); each function takes and returns one sinogram.

ctflow runs these kernels on attenuation (``-log``) sinograms, where a
detector gain error is an *additive* offset of its column and the background
is zero. These choices differ from the papers, which work on
flat-field-corrected intensities:

* the large-stripe correction subtracts a column offset rather than dividing
  by a gain ratio (``additive=True``; ``additive=False`` is the paper's ratio);
  a ratio is unstable where the smoothed profile is close to zero;
* the large-stripe step compares each column's mean with a robust local
  quadratic trend of the column means (Cleveland's LOWESS) instead of a
  running median of the sorted sinogram, and corrects a column only by the
  error that every run of angles agrees on: the running median took the
  object's own ridges and valleys for stripes and removed them at every
  angle, which left rings of its own (:func:`remove_large_stripes`);
* the sorting step adds back, by default, the running median (over ``twicing``
  columns) of what its smoothing took away (Tukey's "twicing"): the paper's
  running median clips the ridges of an attenuation profile in the sorted
  image, and this restores them, while a stripe narrower than half that window
  stays removed. ``twicing=None`` is the paper's filter. Windows are padded with
  the edge values ("nearest"), not mirrored: mirroring breaks the monotone
  profile at the detector edge and a median then moves it.
"""

from __future__ import annotations

from math import comb

import numpy as np
from scipy import ndimage

# ---------------------------------------------------------------- shared pieces

def _detect_stripes(values: np.ndarray, snr: float) -> np.ndarray:
    """Vo 2018, algorithm 4: outliers of a sorted, line-fitted 1-D profile.

    The middle half of the sorted profile is fitted by a line; its rise over
    the profile is the noise level, and the values beyond ``snr / 2`` noise
    levels past the line's ends are stripes (boolean mask).
    """
    n = values.size
    srt = np.sort(values)
    x = np.arange(n, dtype=float)
    drop = int(0.25 * n)
    sel = slice(drop, n - drop) if n - 2 * drop > 2 else slice(0, n)
    slope, intercept = np.polyfit(x[sel], srt[sel], 1)
    y_end = intercept + slope * (n - 1)
    noise = max(abs(y_end - intercept), 1e-6)
    mask = np.zeros(n, dtype=bool)
    if abs(srt[-1] - y_end) / noise >= snr:
        mask |= values > y_end + 0.5 * snr * noise
    if abs(intercept - srt[0]) / noise >= snr:
        mask |= values <= intercept - 0.5 * snr * noise
    return mask


def _sort(sino: np.ndarray):
    order = np.argsort(sino, axis=0, kind="stable")
    return order, np.take_along_axis(sino, order, axis=0)


def _unsort(values: np.ndarray, order: np.ndarray) -> np.ndarray:
    out = np.empty_like(values)
    np.put_along_axis(out, order, values, axis=0)
    return out


# ---------------------------------------------------------------- Vo 2018

def remove_stripes_sorting(sinogram: np.ndarray, *, size: int = 21, twicing: int | None = 7) -> np.ndarray:
    """Vo 2018, algorithm 3: small and partial stripes, by sorting and a median across columns.

    Each column is sorted along the angles, which turns a stripe into a
    full-height line of the sorted image; the sorted image is median-filtered
    across the columns and put back in the original order. With ``twicing`` the
    running median (over ``twicing`` columns) of the change is subtracted from
    it: what the median removed over a broad band of columns (a clipped ridge
    of the object) is restored, a narrow stripe stays removed.

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
    size : int, optional
        Median window across the detector columns (the paper's 21 for small stripes).
    twicing : int or None, optional
        Window of the second median; stripes up to ``twicing // 2`` columns wide
        are removed. None: the paper's single median.

    Returns
    -------
    sinogram : (n_angles, n_det) float32 ndarray
    """
    sino = np.asarray(sinogram, dtype=np.float32)
    order, srt = _sort(sino)
    smooth = ndimage.median_filter(srt, size=(1, size), mode="nearest")
    if twicing:
        smooth += ndimage.median_filter(srt - smooth, size=(1, twicing), mode="nearest")
    return _unsort(smooth, order)


def _local_quadratic(values: np.ndarray, weights: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares quadratic about each point, over the ``2 half + 1`` points around it.

    The window is flat (every point in it counts by its weight alone): a
    tapered window such as LOWESS's tricube puts most of its weight on the
    middle points, so a stripe there carries the fit with it. The window's
    moments are correlations, so the fit costs a few passes over ``values``;
    it is cut at the ends (no padding). Returns the fit and where it is
    defined (a window holding weight enough for a quadratic); elsewhere the
    fit is NaN.
    """
    j = np.arange(-half, half + 1, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    moments = [ndimage.correlate1d(w, j**p, mode="constant") for p in range(5)]
    rhs = np.stack([ndimage.correlate1d(w * values, j**p, mode="constant") for p in range(3)], axis=-1)
    normal = np.stack([np.stack(moments[a:a + 3], axis=-1) for a in range(3)], axis=-2)
    det = np.linalg.det(normal)
    ok = np.abs(det) > 1e-9 * np.maximum(moments[0], 1e-300) ** 3 * half**6
    fit = np.full(w.shape, np.nan)
    fit[ok] = np.linalg.solve(normal[ok], rhs[ok][..., None])[:, 0, 0]
    return fit, ok


def _robust_trend(values: np.ndarray, half: int, *, fits: int = 5) -> np.ndarray:
    """The trend of a 1-D profile without its outliers: Cleveland's robust local regression (1979).

    The first fit weighs every point alike (:func:`_local_quadratic`); each
    next one weighs a point by the bisquare of its residual over six times
    the median absolute residual, ``fits`` fits in all. A quadratic follows
    the curvature of the object's profile (its ridges and valleys, which a
    running median cuts), and a stripe narrower than about half the window
    drops out (a running median, in contrast, follows a stripe that sits on a
    monotone slope).
    """
    y = np.asarray(values, dtype=np.float64)
    weights = np.ones_like(y)
    trend, ok = _local_quadratic(y, weights, half)
    trend[~ok] = y[~ok]  # fewer than three points: no trend to compare with
    floor = 1e-9 * max(float(np.max(np.abs(y))), 1e-30)  # noise-free data: residuals of round-off
    for _ in range(fits - 1):
        resid = y - trend
        u = resid / max(6.0 * float(np.median(np.abs(resid))), floor)
        weights = np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0)
        fit, ok = _local_quadratic(y, weights, half)
        trend[ok] = fit[ok]  # a window whose points all dropped out keeps the last trend
    return trend


def _column_error(sino: np.ndarray, *, half: int, drop: float, additive: bool) -> np.ndarray:
    """Each column's trimmed mean against the robust trend of its neighbours: a difference or a ratio."""
    k = sino.shape[0]
    cut = int(0.5 * drop * k)
    means = np.sort(sino, axis=0)[cut:k - cut].mean(axis=0, dtype=np.float64)
    trend = _robust_trend(means, half)
    if additive:
        return means - trend
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(trend != 0, means / trend, 1.0)


def remove_large_stripes(sinogram: np.ndarray, *, snr: float = 3.0, size: int = 51, drop_ratio: float = 0.1,
                         additive: bool = True, blocks: int = 4) -> np.ndarray:
    """Vo 2018, algorithm 5: large stripes, by comparing each column's mean with the trend of its neighbours.

    A column's error is its mean over the angles (the ``drop_ratio`` extreme
    values left out) against the trend of the column means across the
    detector: a difference for attenuation data (``additive=True``), a ratio
    for intensities. Columns whose error stands out (:func:`_detect_stripes`,
    then dilated by one column) are corrected by it; the others are left as
    they are. Two choices differ from the paper, whose trend is the median
    over ``size`` columns of the sorted sinogram:

    * the trend is Cleveland's robust local quadratic regression over a flat
      window of ``size`` columns (:func:`_robust_trend`). A running median
      follows a stripe that sits on a steep part of the object's profile (a
      median preserves a monotone run) and cuts the object's own ridges and
      valleys, which the detection then takes for stripes: on a textured
      phantom with no stripe at all, 150 of 512 columns;
    * the correction is the error that every one of ``blocks`` equal runs of
      angles agrees on: of the runs' errors, the smallest in magnitude when
      they all have one sign, else none. A detector's gain error is there at
      every angle; the object's share of a column mean comes from the angles
      where a feature passes the column, so it differs from run to run. A
      column flagged for the object's sake is then left (nearly) as it was,
      instead of having the object's structure taken out at every angle,
      which is a ring.

    Where the object's shadow begins, the column means have a kink that a
    quadratic does not follow, and a column or two there can be moved by a
    few per cent of the attenuation beside it (a ring at the object's rim).

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
    snr : float, optional
        Detection ratio of a stripe over the noise.
    size : int, optional
        Window across the columns (the paper's 51-61); stripes up to about half of it are found.
    drop_ratio : float, optional
        Fraction of the sorted values (half at each end) left out of the column means.
    additive : bool, optional
        Correct by subtracting an offset (``-log`` data, default) or by dividing by a gain (intensities).
    blocks : int, optional
        Runs of angles whose errors must agree; 1 corrects by the whole scan's error.

    Returns
    -------
    sinogram : (n_angles, n_det) float32 ndarray

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> sino = 1.0 + 0.01 * rng.standard_normal((360, 200))
    >>> sino[:, 90:105] += 0.1
    >>> out = remove_large_stripes(sino)
    >>> bool(abs(out[:, 90:105].mean() - 1.0) < 0.005)
    True
    """
    sino = np.array(sinogram, dtype=np.float32, copy=True)
    n_angles = sino.shape[0]
    drop = float(np.clip(drop_ratio, 0, 0.8))
    half = max(1, int(size) // 2)
    error = _column_error(sino, half=half, drop=drop, additive=additive)
    neutral = 0.0 if additive else 1.0
    mask = ndimage.binary_dilation(_detect_stripes(error, snr), iterations=1)
    if not additive:
        mask &= error > 0
    if not mask.any():
        return sino
    runs = max(1, min(int(blocks), n_angles // 8))
    if runs > 1:
        edges = np.linspace(0, n_angles, runs + 1).astype(int)
        errs = np.stack([_column_error(sino[a:b], half=half, drop=drop, additive=additive)
                         for a, b in zip(edges[:-1], edges[1:], strict=True)]) - neutral
        agree = np.all(np.sign(errs) == np.sign(errs[0]), axis=0)
        error = neutral + np.where(agree, np.sign(errs[0]) * np.abs(errs).min(axis=0), 0.0)
    if additive:
        sino[:, mask] -= error[None, mask].astype(np.float32)
    else:
        sino[:, mask] /= error[None, mask].astype(np.float32)
    return sino


def remove_dead_stripes(sinogram: np.ndarray, *, snr: float = 3.0, size: int = 51,
                        smooth_strength: int = 10) -> np.ndarray:
    """Vo 2018, algorithm 6: unresponsive and fluctuating stripes, detected and interpolated across.

    A column's fluctuation is the sum over the angles of its difference from
    its own smoothing along the angles (a uniform filter of ``smooth_strength``
    angles). Two tests find the bad columns:

    * the paper's: the fluctuation normalised by its running median over
      ``size`` columns, with the outliers of :func:`_detect_stripes` (too rough:
      fluctuating; too flat: dead);
    * unresponsive: a fluctuation ``snr`` times smaller than the median over the
      column and its two neighbours on each side. In an attenuation sinogram the
      object's own variation along the angles changes a lot across the
      detector, so a wide normalisation misses a dead column inside the object;
      this test still holds for two adjacent dead columns.

    The bad columns (dilated by one, never the two at each edge) are replaced
    by linear interpolation, at each angle, between the good columns on either
    side; nothing is changed when a third of the columns or more are bad.

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
    snr : float, optional
        Detection ratio.
    size : int, optional
        Running-median window across the columns for the paper's test (51-61).
    smooth_strength : int, optional
        Uniform-filter length along the angles.

    Returns
    -------
    sinogram : (n_angles, n_det) float32 ndarray
    """
    sino = np.array(sinogram, dtype=np.float32, copy=True)
    n_det = sino.shape[1]
    smooth = ndimage.uniform_filter1d(sino, smooth_strength, axis=0, mode="reflect")
    fluct = np.abs(sino - smooth).sum(axis=0, dtype=np.float64)
    background = ndimage.median_filter(fluct, size, mode="nearest")
    background[background == 0] = np.mean(np.abs(background)) or 1.0
    mask = _detect_stripes(fluct / background, snr)
    local = ndimage.median_filter(fluct, 5, mode="nearest")
    mask |= (local > 0) & (fluct * snr < local)
    mask = ndimage.binary_dilation(mask, iterations=1)
    mask[:2] = False
    mask[-2:] = False
    good = np.nonzero(~mask)[0]
    bad = np.nonzero(mask)[0]
    if 0 < bad.size < n_det // 3 and good.size >= 2:
        for row in range(sino.shape[0]):
            sino[row, bad] = np.interp(bad, good, sino[row, good])
    return sino


def remove_all_stripes(sinogram: np.ndarray, *, snr: float = 3.0, large_size: int = 51,
                       small_size: int = 21) -> np.ndarray:
    """Vo 2018's combination ("vo-all"): dead, then large, then small stripes.

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
    snr : float, optional
        Detection ratio of the dead and large steps.
    large_size, small_size : int, optional
        Windows for large and small stripes (the paper uses 51-61 and 21).

    Returns
    -------
    sinogram : (n_angles, n_det) float32 ndarray
    """
    sino = remove_dead_stripes(sinogram, snr=snr, size=large_size)
    sino = remove_large_stripes(sino, snr=snr, size=large_size)
    return remove_stripes_sorting(sino, size=small_size)


# ---------------------------------------------------------------- Münch 2009

def daubechies(order: int) -> np.ndarray:
    """Low-pass filter of the orthonormal Daubechies wavelet with ``order`` vanishing moments.

    Built by spectral factorisation (Daubechies, "Ten lectures on wavelets",
    ch. 6): the roots inside the unit circle of the half-band polynomial give
    the minimum-phase filter. ``order=1`` is Haar; the filter has ``2 * order`` taps
    summing to sqrt(2).

    Parameters
    ----------
    order : int
        Number of vanishing moments, 1 to 10 (larger orders lose accuracy).

    Returns
    -------
    h : (2 * order,) float64 ndarray
    """
    p = int(order)
    if not 1 <= p <= 10:
        raise ValueError("order must be between 1 and 10")
    # z^(p-1) * sum_k C(p-1+k, k) y^k with y = (2 - z - 1/z) / 4
    poly = np.zeros(2 * p - 1)
    for k in range(p):
        term = np.array([1.0])
        for _ in range(k):
            term = np.convolve(term, [1.0, -2.0, 1.0])
        poly[p - 1 - k:p + k] += comb(p - 1 + k, k) * (-0.25) ** k * term
    roots = np.roots(poly) if p > 1 else np.array([])
    h = np.array([1.0])
    for _ in range(p):
        h = np.convolve(h, [1.0, 1.0])
    for r in roots[np.abs(roots) < 1]:
        h = np.convolve(h, [1.0, -r])
    h = np.real(h)
    return h * np.sqrt(2) / h.sum()


def _dwt(x: np.ndarray, h: np.ndarray, g: np.ndarray, axis: int):
    """One periodic analysis step along ``axis`` (its length even)."""
    x = np.moveaxis(x, axis, -1)
    n = x.shape[-1]
    idx = (2 * np.arange(n // 2)[:, None] + np.arange(h.size)[None, :]) % n
    taps = x[..., idx]
    return np.moveaxis(taps @ h, -1, axis), np.moveaxis(taps @ g, -1, axis)


def _idwt(lo: np.ndarray, hi: np.ndarray, h: np.ndarray, g: np.ndarray, axis: int) -> np.ndarray:
    """The inverse (transpose) of :func:`_dwt`."""
    lo = np.moveaxis(lo, axis, -1)
    hi = np.moveaxis(hi, axis, -1)
    m = lo.shape[-1]
    n = 2 * m
    out = np.zeros(lo.shape[:-1] + (n,), dtype=np.result_type(lo, hi, h))
    base = 2 * np.arange(m)
    for k in range(h.size):
        out[..., (base + k) % n] += lo * h[k] + hi * g[k]
    return np.moveaxis(out, -1, axis)


def remove_stripes_wavelet_fft(sinogram: np.ndarray, *, levels: int = 4, sigma: float = 2.0,
                               wavelet_order: int = 5, pad: bool = True) -> np.ndarray:
    """Münch 2009: damp the vertical wavelet details at low frequencies along the angles.

    The sinogram is decomposed with an orthonormal Daubechies wavelet; at each
    level the band that is low-pass along the angles and high-pass across the
    columns holds the vertical stripes. It is Fourier transformed along the
    angles and multiplied by ``1 - exp(-k^2 / (2 sigma^2))``, which removes what
    is constant along the angles, and the sinogram is reconstructed.

    The wavelet needs vanishing moments: the object's own profile, averaged
    over the angles, is smooth and has no vertical details with a Daubechies
    wavelet of order 4-5, but with Haar (``wavelet_order=1``) its slopes are
    details and the filter removes them with the stripes. With ``pad`` the
    sinogram is mirrored along the angles (a period of ``2 n_angles``, no jump
    where the FFT wraps) and extended across the columns by its edge values to
    at least a quarter of its width on each side, so the periodic transforms
    do not mix its two edges.

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
    levels : int, optional
        Decomposition levels.
    sigma : float, optional
        Width of the Gaussian damping, in frequency bins of the (padded) angle axis.
    wavelet_order : int, optional
        Vanishing moments of the Daubechies wavelet (the paper's db5 by default).
    pad : bool, optional
        Pad the sinogram as described above.

    Returns
    -------
    sinogram : (n_angles, n_det) float32 ndarray
    """
    sino = np.asarray(sinogram, dtype=np.float64)
    n_angles, n_det = sino.shape
    levels = max(int(levels), 0)
    h = daubechies(wavelet_order)
    g = (-1.0) ** np.arange(h.size) * h[::-1]
    step = 2 ** levels
    a = np.vstack([sino, sino[::-1]]) if pad else sino
    margin = n_det // 4 if pad else 0
    rows = -a.shape[0] % step
    cols = -(n_det + 2 * margin) % step
    a = np.pad(a, ((0, rows), (margin, margin + cols)), mode="reflect" if pad else "edge")
    if pad:
        # edge values across the columns (the rows were mirrored above)
        a[:, :margin] = a[:, margin:margin + 1]
        a[:, margin + n_det:] = a[:, margin + n_det - 1:margin + n_det]
    details = []
    for _ in range(levels):
        lo_t, hi_t = _dwt(a, h, g, axis=0)  # along the angles
        a, vertical = _dwt(lo_t, h, g, axis=1)  # across the columns
        hl, hh = _dwt(hi_t, h, g, axis=1)
        spec = np.fft.rfft(vertical, axis=0)
        k = np.arange(spec.shape[0])[:, None]
        spec *= 1.0 - np.exp(-(k**2) / (2 * sigma**2))
        details.append((np.fft.irfft(spec, n=vertical.shape[0], axis=0), hl, hh))
    for vertical, hl, hh in reversed(details):
        a = _idwt(_idwt(a, vertical, h, g, axis=1), _idwt(hl, hh, h, g, axis=1), h, g, axis=0)
    return a[:n_angles, margin:margin + n_det].astype(np.float32)


METHODS = {
    "vo-all": remove_all_stripes,
    "sorting": remove_stripes_sorting,
    "wavelet-fft": remove_stripes_wavelet_fft,
}
