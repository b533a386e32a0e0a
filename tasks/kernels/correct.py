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


def normalize(projections: np.ndarray, flat: np.ndarray, dark: np.ndarray) -> tuple[np.ndarray, int]:
    """Flat/dark correction to transmission, ``(P - D) / (F - D)``.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_cols) ndarray, counts
    flat, dark : (n_rows, n_cols) ndarray, counts
        The mean flat and dark fields.

    Returns
    -------
    transmission : (n_angles, n_rows, n_cols) float32 ndarray
        Non-positive values (and those whose flat is not above the dark) are
        clipped to the smallest positive float32 step, ``1e-6``.
    clipped : int
        How many values were clipped.
    """
    p = np.asarray(projections, dtype=np.float32)
    d = np.asarray(dark, dtype=np.float32)
    gain = np.asarray(flat, dtype=np.float32) - d
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (p - d) / gain
    bad = ~(t > 0) | ~np.isfinite(t)
    t[bad] = 1e-6
    return t, int(bad.sum())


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
    flat = np.asarray(flats, dtype=np.float32).mean(axis=0)
    dark = np.asarray(darks, dtype=np.float32).mean(axis=0)
    gain = flat - dark
    local = ndimage.median_filter(gain, size=max(3, size), mode="nearest")
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(gain - local) / np.abs(local)
    bad = ~(rel <= threshold)
    med = np.median(dark)
    mad = 1.4826 * np.median(np.abs(dark - med))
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
