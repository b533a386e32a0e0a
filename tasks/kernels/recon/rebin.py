"""Exact rebinning of flat-detector fan-beam sinograms to parallel beam.

Geometry (as in :mod:`.backproject`, lengths in detector pixels): the source
sits at ``-R d(beta)`` with ``d = (-sin, cos)``, a flat detector at
``+D d(beta)``, and column ``u`` (from the central ray) sees the ray at fan
angle ``gamma = atan(u / (R + D))``. That ray is the parallel ray of angle and
offset

    theta = beta - gamma,        t = R sin(gamma),

so a parallel sample ``(theta, t)`` is the fan sample at
``u = (R + D) tan(asin(t / R))``, ``beta = theta + asin(t / R)``. The column
and the angle shift depend on ``t`` only, so the rebinning is two separable
interpolations with fixed weights: along the detector (the same fractional
columns for every angle), then along the angles (the same shift for every
angle of a column).

The choices, measured against exact fan-beam line integrals of the ellipse
phantom (RMSE of the rebinned gridrec over the direct fan FBP's, 256^2 with
720 views and a 9.8 deg half fan; 512^2 with 720 views and 4.8 deg):

* **Along the detector**, Lanczos-3 (six taps): the detector direction holds
  the sharp edges. Linear interpolation blurs them a second time (1.18x at
  256^2 and a narrow fan), Keys' cubic 1.08x, Lanczos-3 1.05x.
* **Along the angles**, linear: cubic and Lanczos kernels and a Fourier shift
  do no better (the views are the coarser sampling, and a sharper kernel only
  rings on them).
* **The parallel pitch** is the fan detector's at the axis, ``R / (R + D)``,
  times ``cos^3`` of the widest fan angle: ``dt/du = R / (R + D) cos^3 gamma``,
  so the parallel detector is as fine as the fan detector's finest sampling
  (1.09x -> 1.04x at 256^2 and a 9.8 deg fan).
* **Full scans** (2 pi): the parallel angles are the source angles, and the
  second half turn is shifted by half a view: the two measurements of each
  line interleave into ``n_angles`` distinct directions instead of repeating
  ``n_angles / 2`` of them (1.12x -> 1.05x at 512^2), each with weight
  ``pi / n_angles``.
* **Short scans** (pi plus the fan): Parker's weights
  (:func:`.backproject.parker_weights`) are applied to the fan rays first,
  then the parallel angles span the whole scan, from ``beta_0 - half_fan`` to
  ``beta_end + half_fan``, one view apart, each weighted by the view step:
  the two measurements of a line carry weights that sum to one.
"""

from __future__ import annotations

import numpy as np

from .backproject import parker_weights, scan_arc
from .coverage import ARC_TOLERANCE, check_uniform

#: the interpolation kernels along the detector and along the angles (see the module docstring):
#: "linear", "cubic" (Keys, a = -1/2) or "lanczos<a>"
COLUMN_KERNEL = "lanczos3"
ANGLE_KERNEL = "linear"


def _taps(pos: np.ndarray, n: int, *, periodic: bool, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices and weights of an interpolation at fractional positions ``pos`` of ``n`` samples.

    Off the samples (not ``periodic``) a tap's weight is zero and its index clipped.
    """
    base = np.floor(pos).astype(int)
    x = (pos - base)[..., None]
    if kind == "linear":
        offsets = np.array([0, 1])
        w = np.concatenate([1 - x, x], axis=-1)
    elif kind.startswith("lanczos"):
        a = int(kind[7:])
        offsets = np.arange(-a + 1, a + 1)
        d = x - offsets
        w = np.sinc(d) * np.sinc(d / a)
        w /= w.sum(axis=-1, keepdims=True)
    else:  # Keys' cubic convolution, a = -1/2: exact for quadratics
        offsets = np.array([-1, 0, 1, 2])
        d = np.abs(x - offsets)
        w = np.where(d <= 1, 1.5 * d**3 - 2.5 * d**2 + 1, np.where(d < 2, -0.5 * d**3 + 2.5 * d**2 - 4 * d + 2, 0.0))
    idx = base[..., None] + offsets
    if periodic:
        return idx % n, w
    w = np.where((idx >= 0) & (idx < n), w, 0.0)
    return np.clip(idx, 0, n - 1), w


def fan_to_parallel(
    sinograms: np.ndarray,
    theta: np.ndarray,
    *,
    r_src: float,
    r_det: float,
    center: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Rebin fan-beam sinograms to parallel beam.

    Parameters
    ----------
    sinograms : (n_angles, n_slices, n_det) ndarray
        Fan-beam line integrals, one detector row per slice.
    theta : (n_angles,) ndarray
        Source angles in radians, increasing and uniformly spaced.
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.
    center : float, optional
        Detector column of the central ray; ``(n_det - 1) / 2`` by default.

    Returns
    -------
    parallel : (n_par, n_slices, n_t) float32 ndarray
        Parallel-beam line integrals; column ``i`` at ``t = (i - (n_t - 1) / 2) * pitch``.
    theta_par : (n_par,) ndarray
        Parallel angles in radians.
    weights : (n_par,) ndarray
        Quadrature weights (radians) that sum to pi over every line.
    pitch : float
        The parallel detector's pitch in fan detector pixels (see the module docstring).
    """
    sino = np.asarray(sinograms, dtype=np.float32)
    n_angles, n_slices, n_det = sino.shape
    theta = np.asarray(theta, dtype=np.float64)
    center = (n_det - 1) / 2.0 if center is None else float(center)
    mag = r_src + r_det
    step = (theta[-1] - theta[0]) / (n_angles - 1)
    check_uniform(theta, need="rebinning to parallel beam")
    arc = scan_arc(theta)
    full = arc >= 2 * np.pi - ARC_TOLERANCE
    u_edge = max(center, n_det - 1 - center)
    gamma_edge = np.arctan(u_edge / mag)
    pitch = r_src / mag * np.cos(gamma_edge) ** 3
    n_t = 2 * int(np.ceil(r_src * np.sin(gamma_edge) / pitch)) + 1
    t = (np.arange(n_t) - (n_t - 1) / 2.0) * pitch
    gamma = np.arcsin(np.clip(t / r_src, -1, 1))
    col = mag * np.tan(gamma) + center  # fractional fan column of each parallel column
    u = np.arange(n_det) - center
    if not full:
        half_fan = 0.5 * (arc - np.pi)
        sino = sino * parker_weights(theta - theta[0], np.arctan(u / mag), half_fan=half_fan)[:, None, :].astype(
            np.float32)
    # along the detector: the same fractional columns for every angle; zero off the detector
    on = (col >= 0) & (col <= n_det - 1)
    idx, wts = _taps(col, n_det, periodic=False, kind=COLUMN_KERNEL)  # (n_t, taps)
    wts = (wts * on[:, None]).astype(np.float32)
    by_col = np.zeros((n_angles, n_slices, n_t), dtype=np.float32)
    for tap in range(idx.shape[-1]):
        by_col += sino[:, :, idx[:, tap]] * wts[:, tap]
    # along the angles: parallel angle theta_j + gamma_i is fan angle index (j0 + j) + gamma_i / step
    if full:
        # the second half turn is offset by half a step, so that the two
        # measurements of the lines interleave: n_angles distinct directions
        half = (np.arange(n_angles) >= n_angles // 2) * (0.5 if n_angles % 2 == 0 else 0.0)
        theta_par = theta + half * step
        j0 = half
        weights = np.full(n_angles, np.pi / n_angles)
    else:
        n_edge = int(np.ceil(half_fan / step))
        theta_par = theta[0] + step * np.arange(-n_edge, n_angles + n_edge)
        j0 = -n_edge
        weights = np.full(theta_par.size, step)
    pos = (j0 + np.arange(theta_par.size))[:, None] + gamma[None, :] / step  # (n_par, n_t) fan angle index
    idx, wts = _taps(pos, n_angles, periodic=full, kind=ANGLE_KERNEL)  # (n_par, n_t, taps)
    cols = np.arange(n_t)[None, :]
    parallel = np.zeros((theta_par.size, n_slices, n_t), dtype=np.float32)
    for tap in range(idx.shape[-1]):
        parallel += np.moveaxis(by_col[idx[..., tap], :, cols], -1, 1) * wts[..., tap][:, None, :].astype(np.float32)
    return np.ascontiguousarray(parallel, dtype=np.float32), theta_par, weights, float(pitch)

