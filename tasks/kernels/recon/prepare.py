"""One block of detector rows through the preprocess stage's steps (:mod:`ctflow.tasks.preprocess`).

A plain function of arrays and the stage's parameters, so that dask ships it
to workers and the tests call it on small arrays; the stage wraps it per
block of rows with its halo.
"""

from __future__ import annotations

import numpy as np


def _rings(sino: np.ndarray, r) -> np.ndarray:
    """Stripe removal on one sinogram by the ``rings`` step's method."""
    from . import rings

    if r.method == "none":
        return sino
    if r.method == "vo-all":
        return rings.remove_all_stripes(sino, snr=r.snr, large_size=r.large_size, small_size=r.small_size)
    if r.method == "sorting":
        return rings.remove_stripes_sorting(sino, size=r.small_size)
    return rings.remove_stripes_wavelet_fft(sino, levels=r.levels, sigma=r.sigma)


def count_names() -> tuple[str, ...]:
    """The per-row counts :func:`prepare_block` returns, written under ``qc/``."""
    from .correct import BAD_VALUES

    return (*BAD_VALUES, "non_finite_output", "zingers", "bad_pixels")


def prepare_block(projections, flat, dark, bad, *, params, halo: tuple[int, int],
                  coefficients=None, saturation: float | None = None, ceiling=None):
    """Preprocess one block of detector rows (with its halo rows).

    Parameters
    ----------
    projections : (n_angles, n_rows + halo rows, n_cols) ndarray, counts
    flat, dark : (n_rows + halo rows, n_cols) ndarray
        Mean flat and dark of the same rows (NaN where unknown).
    bad : (n_rows + halo rows, n_cols) bool ndarray or None
    params : PreprocessParams
        The stage's steps (:mod:`ctflow.tasks.preprocess`).
    halo : (before, after)
        Halo rows to trim from the result.
    coefficients : sequence of float, optional
        Beam-hardening coefficients ``[a2, ...]`` to apply; none to skip.
    saturation : float, optional
        The detector's maximum count (:func:`~ctflow.tasks.kernels.recon.correct.normalize`).
    ceiling : (n_rows + halo rows, n_cols) ndarray, optional
        The largest transmission kept per pixel; one by default.

    Returns
    -------
    sinograms : (n_angles, n_rows, n_cols) float32 ndarray
        Finite everywhere.
    counts : dict of (n_rows,) int64 ndarrays
        Per row: the kinds of bad values (:data:`~ctflow.tasks.kernels.recon.correct.BAD_VALUES`),
        ``non_finite_output`` (NaN or infinite values after the corrections, interpolated),
        ``zingers`` and ``bad_pixels``.
    """
    from . import correct

    p = params
    n_total = projections.shape[1]
    keep = slice(halo[0], n_total - halo[1])
    n_rows = n_total - sum(halo)
    counts = {name: np.zeros(n_rows, np.int64) for name in count_names()}
    if p.normalize:
        data, found = correct.normalize(projections, flat, dark, saturation=saturation)
        counts.update({k: v[keep] for k, v in found.items()})
    else:
        data = np.array(projections, dtype=np.float32, copy=True)
        non_finite = ~np.isfinite(data)
        if non_finite.any():
            correct.interpolate_columns(data, non_finite, fill=0.0)
            counts["non_finite"] = non_finite[:, keep].sum(axis=(0, 2)).astype(np.int64)
    if bad is not None and bad.any():
        data = correct.inpaint_bad_pixels(data, bad, size=p.bad_pixels.size)
        counts["bad_pixels"] = (bad[keep].sum(axis=1) * data.shape[0]).astype(np.int64)
    if p.zingers is not None:
        before = data
        data, _ = correct.remove_zingers(data, threshold=p.zingers.threshold, size=p.zingers.size)
        counts["zingers"] = (before != data)[:, keep].sum(axis=(0, 2)).astype(np.int64)
    if p.normalize:
        data, above = correct.clip_transmission(data, 1.0 if ceiling is None else ceiling)
        counts["above_one"] = above[keep]
    if p.deconvolve.method == "wiener":
        data = correct.wiener_deconvolve(data, sigma=p.deconvolve.sigma, noise=p.deconvolve.noise)
        data = np.clip(data, correct.TRANSMISSION_FLOOR, None) if p.normalize else data
    data = data[:, keep]
    if p.normalize:
        data = correct.minus_log(data)
    if p.rings.method != "none":
        data = np.stack([_rings(data[:, r], p.rings) for r in range(data.shape[1])], axis=1)
    if coefficients is not None:
        data = correct.apply_polynomial(data, coefficients)
    data = np.ascontiguousarray(data, dtype=np.float32)
    left = ~np.isfinite(data)
    if left.any():  # a guard: the steps above keep finite values finite
        correct.interpolate_columns(data, left, fill=0.0)
        counts["non_finite_output"] = left.sum(axis=(0, 2)).astype(np.int64)
    return data, counts
