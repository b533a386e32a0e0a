"""Projection-domain corrections: flat/dark normalisation, bad pixels, zingers,
detector deconvolution and beam-hardening linearisation.

Projections are ``(n_angles, n_rows, n_cols)``; the 2-D filters here work in
the detector plane ``(rows, cols)`` of each projection, so a caller that
splits the rows needs a halo of ``size // 2`` rows (:func:`halo_rows`).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def halo_rows(*, median_size: int = 1, psf_sigma: float = 0.0) -> int:
    """Rows of halo a row block needs for a median of ``median_size`` and a Gaussian PSF of ``psf_sigma``."""
    return max(int(median_size) // 2, int(np.ceil(4 * psf_sigma)) if psf_sigma > 0 else 0)


#: the transmission that values at or below the dark are clipped to (an attenuation of 13.8)
TRANSMISSION_FLOOR = 1e-6

#: the kinds of bad values :func:`normalize` counts, in the order its warning names them
BAD_VALUES = ("non_finite", "no_gain", "saturated", "above_one", "at_zero")


def field_mean(frames: np.ndarray) -> tuple[np.ndarray, int]:
    """The mean of flat or dark frames over their finite values.

    Parameters
    ----------
    frames : (n_frames, n_rows, n_cols) ndarray, counts

    Returns
    -------
    mean : (n_rows, n_cols) float32 ndarray
        NaN where no frame has a finite value.
    non_finite : int
        How many values (NaN or inf) were left out.

    Examples
    --------
    >>> mean, left_out = field_mean(np.array([[[1.0, np.nan]], [[3.0, np.nan]]]))
    >>> mean.tolist(), left_out
    ([[2.0, nan]], 2)
    """
    f = np.asarray(frames, dtype=np.float32)
    finite = np.isfinite(f)
    n = finite.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(finite, f, 0).sum(axis=0, dtype=np.float64) / n
    return mean.astype(np.float32), int(f.size - finite.sum())


def transmission_ceiling(flats: np.ndarray, darks: np.ndarray, *, sigmas: float = 4.0) -> np.ndarray:
    """The largest transmission that noise explains, per pixel: ``1 + sigmas`` standard deviations.

    A projection value in the open beam has the noise of one flat frame, and
    the mean flat it is divided by has that noise over ``sqrt(n_flats)``;
    the standard deviation of one frame is the flats' own, frame to frame,
    or (one flat, or flats that do not vary) that of Poisson counts,
    ``sqrt(F - D)``. Transmissions up to the ceiling are noise about one and
    are kept: clipping them at one would raise the mean of the open beam
    (and of the object's thin parts) above zero attenuation.

    Parameters
    ----------
    flats, darks : (n_frames, n_rows, n_cols) ndarray, counts

    Returns
    -------
    ceiling : (n_rows, n_cols) float32 ndarray
        Infinite where the flat is not above the dark.
    """
    f = np.asarray(flats, dtype=np.float64)
    finite = np.isfinite(f)
    n = finite.sum(axis=0)
    flat, _ = field_mean(f)
    dark, _ = field_mean(darks)
    gain = flat.astype(np.float64) - dark
    with np.errstate(invalid="ignore", divide="ignore"):
        spread = np.where(finite, (f - flat) ** 2, 0.0).sum(axis=0)
        frame_sd = np.sqrt(np.where(n > 1, spread / (n - 1), 0.0))
        frame_sd = np.where(frame_sd > 0, frame_sd, np.sqrt(np.maximum(gain, 1.0)))
        rel = frame_sd * np.sqrt(1.0 + 1.0 / np.maximum(n, 1)) / gain
        ceiling = np.where(gain > 0, 1.0 + sigmas * rel, np.inf)
    return ceiling.astype(np.float32)


def interpolate_columns(data: np.ndarray, bad: np.ndarray, *, fill: float) -> np.ndarray:
    """Replace the ``bad`` values of each detector row by linear interpolation across its good columns.

    Each row of each projection is interpolated on its own (no other row or
    angle is read, so blocks of rows give the result of the whole); past the
    last good column the nearest good value is taken, and a row with no
    good value is set to ``fill``.

    Parameters
    ----------
    data : (n_angles, n_rows, n_cols) float32 ndarray
        Changed in place.
    bad : (n_angles, n_rows, n_cols) or (n_rows, n_cols) bool ndarray
        The latter: the same pixels at every angle.

    Returns
    -------
    data : (n_angles, n_rows, n_cols) float32 ndarray

    Examples
    --------
    >>> row = np.array([[[1.0, np.nan, 3.0, np.nan]]], np.float32)
    >>> interpolate_columns(row, np.isnan(row), fill=1.0).tolist()
    [[[1.0, 2.0, 3.0, 3.0]]]
    """
    cols = np.arange(data.shape[-1])
    per_pixel = bad.ndim == 2
    for r in np.nonzero(bad.any(axis=-1) if per_pixel else bad.any(axis=(0, 2)))[0]:
        if per_pixel or (bad[:, r] == bad[0, r]).all():  # the same columns at every angle: one set of weights
            mask = bad[r] if per_pixel else bad[0, r]
            good = cols[~mask]
            if good.size == 0:
                data[:, r, :] = fill
                continue
            miss = cols[mask]
            right = np.clip(np.searchsorted(good, miss), 0, good.size - 1)
            left = np.clip(right - 1, 0, good.size - 1)
            lo, hi = good[left], good[right]
            w = np.where(hi > lo, (miss - lo) / np.maximum(hi - lo, 1), 0.0).astype(np.float32)
            w = np.where(miss > hi, 1.0, np.where(miss < lo, 0.0, w)).astype(np.float32)
            data[:, r, miss] = (1 - w) * data[:, r, lo] + w * data[:, r, hi]
            continue
        for a in np.nonzero(bad[:, r].any(axis=-1))[0]:
            mask = bad[a, r]
            if mask.all():
                data[a, r] = fill
            else:
                data[a, r, mask] = np.interp(cols[mask], cols[~mask], data[a, r, ~mask])
    return data


def normalize(projections: np.ndarray, flat: np.ndarray, dark: np.ndarray, *, saturation: float | None = None
              ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Flat/dark correction to transmission, ``(P - D) / (F - D)``, with bad values clipped and counted.

    What real data hold, and what becomes of it (each kind counted per detector row):

    * ``non_finite``: a projection value that is NaN or infinite; interpolated
      across the columns of its row (:func:`interpolate_columns`);
    * ``no_gain``: the values of a pixel whose mean flat is at or below its
      mean dark, not finite, or saturated (a dead pixel, a flat that missed
      the beam, a pixel that has no finite flat or dark frame): the pixel
      measures nothing, so it is interpolated from its row's neighbours;
    * ``saturated``: a projection value at or above ``saturation`` (the
      detector's maximum count): it saw at least the open beam, so its
      transmission is one;
    * ``at_zero``: a value at or below the dark (no transmission at all),
      clipped to :data:`TRANSMISSION_FLOOR`.

    Transmissions above one are kept: noise puts half the open beam there,
    and zingers are for their own filter; :func:`clip_transmission` clips
    what is left above the noise.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_cols) ndarray, counts
    flat, dark : (n_rows, n_cols) ndarray, counts
        The mean flat and dark fields (:func:`field_mean`; NaN where unknown).
    saturation : float, optional
        The detector's maximum count; none: no value is taken for saturated.

    Returns
    -------
    transmission : (n_angles, n_rows, n_cols) float32 ndarray
        Finite and positive everywhere.
    counts : dict of (n_rows,) int64 ndarrays
        The values of each kind above (``non_finite``, ``no_gain``,
        ``saturated``, ``at_zero``), per detector row.

    Examples
    --------
    >>> p = np.array([[[550.0, np.nan, 4095.0, 1500.0, 90.0]]])
    >>> t, n = normalize(p, np.full((1, 5), 1100.0), np.full((1, 5), 100.0), saturation=4095)
    >>> [float(f"{x:.3g}") for x in t.ravel()]
    [0.45, 0.725, 1.0, 1.4, 1e-06]
    >>> {k: int(v[0]) for k, v in n.items()}
    {'non_finite': 1, 'no_gain': 0, 'saturated': 1, 'at_zero': 1}
    """
    p = np.asarray(projections, dtype=np.float32)
    d = np.asarray(dark, dtype=np.float32)
    gain = np.asarray(flat, dtype=np.float32) - d
    no_gain = ~(gain > 0)  # NaN too
    if saturation is not None:
        no_gain |= np.asarray(flat) >= saturation
    finite = np.isfinite(p)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (p - d) / np.where(no_gain, 1.0, gain)
    measured = finite & ~no_gain[None]
    saturated = measured & (p >= saturation) if saturation is not None else np.zeros_like(measured)
    at_zero = measured & ~(t > 0)
    t[saturated] = 1.0
    t[at_zero] = TRANSMISSION_FLOOR
    unknown = ~measured
    if unknown.any():
        interpolate_columns(t, unknown if (~finite).any() else no_gain, fill=1.0)
    counts = {"non_finite": ~finite & ~no_gain[None], "no_gain": np.broadcast_to(no_gain, p.shape),
              "saturated": saturated, "at_zero": at_zero}
    return t, {k: v.sum(axis=(0, 2)).astype(np.int64) for k, v in counts.items()}


def clip_transmission(transmission: np.ndarray, ceiling: np.ndarray | float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Clip to one the transmissions above ``ceiling``: more than noise explains.

    A flat from a weaker beam, a source that drifts or a zinger that its
    filter left make them; values between one and the ceiling are the open
    beam's noise and stay (:func:`transmission_ceiling`).

    Parameters
    ----------
    transmission : (n_angles, n_rows, n_cols) float32 ndarray
        Changed in place.
    ceiling : (n_rows, n_cols) ndarray or float

    Returns
    -------
    transmission : (n_angles, n_rows, n_cols) float32 ndarray
    above_one : (n_rows,) int64 ndarray
        How many values were clipped, per detector row.
    """
    above = transmission > np.asarray(ceiling, dtype=np.float32)
    transmission[above] = 1.0
    return transmission, above.sum(axis=(0, 2)).astype(np.int64)


def bad_data_warning(counts: dict[str, int], *, saturation: float | None = None, frames: dict[str, int] | None = None,
                     bad_pixels: int = 0, after_corrections: int = 0) -> str | None:
    """One line that says what was clipped or replaced, or None when nothing was.

    Parameters
    ----------
    counts : dict
        Totals of the kinds of :data:`BAD_VALUES` (values of the projections).
    saturation : float, optional
        The maximum count the saturated values were at.
    frames : dict, optional
        ``{"flats": n, "darks": n}``: non-finite values left out of the mean fields.
    bad_pixels : int
        Pixels of the bad-pixel map, in-painted.
    after_corrections : int
        NaN or infinite values that later steps made (interpolated).

    Examples
    --------
    >>> bad_data_warning({"non_finite": 3, "no_gain": 180, "saturated": 0, "above_one": 0, "at_zero": 2})
    'bad data: 3 NaN or infinite projection values (interpolated), 180 values of pixels whose flat is at or below the dark (interpolated), 2 values at or below the dark (clipped to transmission 1e-06)'
    """
    c = {k: int(counts.get(k, 0)) for k in BAD_VALUES}
    frames = frames or {}
    parts = []
    if c["non_finite"]:
        parts.append(f"{c['non_finite']} NaN or infinite projection values (interpolated)")
    for what in ("flats", "darks"):
        if frames.get(what):
            parts.append(f"{frames[what]} NaN or infinite values in the {what} (left out of their mean)")
    if c["no_gain"]:
        parts.append(f"{c['no_gain']} values of pixels whose flat is at or below the dark (interpolated)")
    if c["saturated"]:
        at = f" at {saturation:g} counts" if saturation is not None else ""
        parts.append(f"{c['saturated']} saturated values{at} (set to transmission 1)")
    if c["above_one"]:
        parts.append(f"{c['above_one']} transmissions above one beyond the noise (clipped to 1)")
    if c["at_zero"]:
        parts.append(f"{c['at_zero']} values at or below the dark (clipped to transmission {TRANSMISSION_FLOOR:g})")
    if bad_pixels:
        parts.append(f"{bad_pixels} dead or hot pixels in the bad-pixel map (in-painted)")
    if after_corrections:
        parts.append(f"{after_corrections} NaN or infinite values after the corrections (interpolated)")
    return "bad data: " + ", ".join(parts) if parts else None


def minus_log(transmission: np.ndarray) -> np.ndarray:
    """Attenuation line integrals ``-ln T`` (dimensionless), float32."""
    return (-np.log(np.asarray(transmission, dtype=np.float32))).astype(np.float32, copy=False)


def bad_pixel_map(flats: np.ndarray, darks: np.ndarray, *, size: int = 3, threshold: float = 0.3,
                  hot_sigma: float = 10.0) -> np.ndarray:
    """Dead, hot and unstable detector pixels, from the flat and dark fields.

    A pixel is bad when its gain (mean flat minus mean dark) differs from the
    median gain of its ``size x size`` neighbourhood by more than ``threshold``
    of it (dead, stuck or hot in the flats), or when its mean dark lies more
    than ``hot_sigma`` robust standard deviations (1.4826 MAD) above the dark
    field's median (hot in the darks).

    Parameters
    ----------
    flats : (n_flats, n_rows, n_cols) ndarray, counts
    darks : (n_darks, n_rows, n_cols) ndarray, counts

    Returns
    -------
    bad : (n_rows, n_cols) bool ndarray
    """
    flat, _ = field_mean(flats)
    dark, _ = field_mean(darks)
    gain = flat - dark
    unknown = ~np.isfinite(gain)
    local = ndimage.median_filter(np.where(unknown, np.nanmedian(gain) if (~unknown).any() else 0, gain),
                                  size=max(3, size), mode="nearest")
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(gain - local) / np.abs(local)
    bad = ~(rel <= threshold)  # an unknown gain (no finite flat or dark frame) too
    if np.isfinite(dark).any():
        med = np.nanmedian(dark)
        mad = 1.4826 * np.nanmedian(np.abs(dark - med))
        if mad > 0:
            bad |= dark > med + hot_sigma * mad
    return bad


def inpaint_bad_pixels(projections: np.ndarray, bad: np.ndarray, *, size: int = 3) -> np.ndarray:
    """Replace bad pixels by the median of the good pixels around them.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_cols) ndarray
    bad : (n_rows, n_cols) bool ndarray
    size : int
        The neighbourhood's width; it grows by 2 until it holds a good pixel.

    Returns
    -------
    out : (n_angles, n_rows, n_cols) float32 ndarray
    """
    out = np.array(projections, dtype=np.float32, copy=True)
    n_rows, n_cols = bad.shape
    for r, c in zip(*np.nonzero(bad), strict=True):
        h = max(1, size // 2)
        while True:
            r0, r1, c0, c1 = max(0, r - h), min(n_rows, r + h + 1), max(0, c - h), min(n_cols, c + h + 1)
            good = ~bad[r0:r1, c0:c1]
            if good.any() or h > max(n_rows, n_cols):
                break
            h += 1
        if good.any():
            out[:, r, c] = np.median(out[:, r0:r1, c0:c1][:, good], axis=1)
    return out


def remove_zingers(projections: np.ndarray, *, threshold: float = 0.1, size: int = 3) -> tuple[np.ndarray, int]:
    """Selective median filter: replace only the bright outliers of each projection.

    A pixel is a zinger when it exceeds the median ``m`` of its
    ``size x size`` detector neighbourhood by more than ``threshold`` times
    that median: ``value > (1 + threshold) m``. It works on transmission (or
    counts) where zingers are positive spikes; ``threshold`` is relative, so
    ``0.1`` means 10 % above the local median.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_cols) ndarray
    threshold : float
        Relative excess over the local median.
    size : int
        Width of the detector neighbourhood.

    Returns
    -------
    out : (n_angles, n_rows, n_cols) float32 ndarray
    replaced : int
        How many values were replaced.
    """
    p = np.asarray(projections, dtype=np.float32)
    med = ndimage.median_filter(p, size=(1, size, size), mode="nearest")
    hit = p > (1.0 + threshold) * med
    out = np.where(hit, med, p).astype(np.float32, copy=False)
    return out, int(hit.sum())


def wiener_deconvolve(projections: np.ndarray, *, sigma: float, noise: float = 0.01) -> np.ndarray:
    """Wiener deconvolution of each projection by a Gaussian detector PSF.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_cols) ndarray
        Transmission (or counts).
    sigma : float
        The PSF's standard deviation in detector pixels.
    noise : float
        Noise-to-signal power ratio ``K`` of ``H* / (|H|^2 + K)``.

    Returns
    -------
    out : (n_angles, n_rows, n_cols) float32 ndarray
        Edges are reflected by ``4 sigma`` before the FFT.
    """
    p = np.asarray(projections, dtype=np.float32)
    pad = int(np.ceil(4 * sigma))
    q = np.pad(p, ((0, 0), (pad, pad), (pad, pad)), mode="reflect") if pad else p
    fr = np.fft.fftfreq(q.shape[1])[:, None]
    fc = np.fft.rfftfreq(q.shape[2])[None, :]
    H = np.exp(-2 * (np.pi * sigma) ** 2 * (fr**2 + fc**2))
    G = H / (H**2 + noise)
    spec = np.fft.rfft2(q, axes=(1, 2)) * G
    out = np.fft.irfft2(spec, s=q.shape[1:], axes=(1, 2))
    if pad:
        out = out[:, pad:-pad, pad:-pad]
    return out.astype(np.float32)


# ---------------------------------------------------------------- beam hardening

def apply_polynomial(attenuation: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """Water-style linearisation ``p(x) = x + a2 x^2 + a3 x^3 + ...``.

    Parameters
    ----------
    attenuation : ndarray
        Measured (polychromatic) line integrals.
    coefficients : (order - 1,) ndarray
        ``[a2, a3, ...]``.

    Returns
    -------
    linearised : ndarray, float32
    """
    x = np.asarray(attenuation, dtype=np.float64)
    out = x.copy()
    for k, a in enumerate(np.asarray(coefficients, dtype=float), start=2):
        out += a * x**k
    return out.astype(np.float32)


def fit_polynomial(measured: np.ndarray, ideal: np.ndarray, *, order: int = 3) -> np.ndarray:
    """Least-squares ``[a2 .. a_order]`` with ``measured + sum a_k measured^k ~ ideal``.

    Parameters
    ----------
    measured, ideal : (n,) ndarray
        Polychromatic line integrals and the monochromatic ones they should become.

    Returns
    -------
    coefficients : (order - 1,) ndarray
    """
    m = np.asarray(measured, dtype=float).ravel()
    y = np.asarray(ideal, dtype=float).ravel() - m
    A = np.stack([m**k for k in range(2, order + 1)], axis=1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    return coef


def spectrum_curve(energy_kev: np.ndarray, weight: np.ndarray, mu_per_mm: np.ndarray, *,
                   mu_reference: float, max_path_mm: float, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Polychromatic and monochromatic line integrals of one material over path lengths.

    Parameters
    ----------
    energy_kev, weight, mu_per_mm : (n_energies,) ndarray
        The spectrum's bins, normalised weights, and the material's attenuation.
    mu_reference : float
        The monochromatic attenuation (1/mm) the linearisation aims at.
    max_path_mm : float
        The longest path to fit over.

    Returns
    -------
    measured, ideal : (n,) ndarray
        ``-ln sum w exp(-mu L)`` and ``mu_reference L`` for ``L`` in ``[0, max_path_mm]``.
    """
    L = np.linspace(0.0, max_path_mm, n)
    w = np.asarray(weight, dtype=float) / np.sum(weight)
    measured = -np.log(np.exp(-np.outer(L, mu_per_mm)) @ w)
    return measured, mu_reference * L


def fit_polynomial_from_paths(measured: np.ndarray, paths: np.ndarray, *, order: int = 3) -> tuple[np.ndarray, float]:
    """Fit ``p(m) = mu0 L`` for an unknown ``mu0`` from measured values and path lengths.

    Linear least squares in ``(mu0, a2, ..., a_order)`` of
    ``m = mu0 L - sum a_k m^k``: a single-material object's measured line
    integrals and its path lengths (from a calibration wedge, or from a
    forward projection of its segmented reconstruction) fix the curve.

    Returns
    -------
    coefficients : (order - 1,) ndarray
    mu0 : float
        The attenuation (per unit of ``paths``) the linearised data have.
    """
    m = np.asarray(measured, dtype=float).ravel()
    L = np.asarray(paths, dtype=float).ravel()
    A = np.stack([L] + [-(m**k) for k in range(2, order + 1)], axis=1)
    sol, *_ = np.linalg.lstsq(A, m, rcond=None)
    return sol[1:], float(sol[0])
