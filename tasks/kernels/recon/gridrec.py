"""A Fourier (gridrec-class) reconstruction of parallel-beam slices through a NUFFT.

By the Fourier-slice theorem, filtered back-projection is

    f(x) = (pi / K) sum_k q_k(x . u_k)
         = (pi / (K n_pad)) sum_k sum_m P_k(rho_m) H(rho_m) exp(2 pi i rho_m u_k . x),

with ``P_k`` the DFT of projection ``k`` (padded to ``n_pad``, phase referred to
the rotation axis), ``rho_m = m / n_pad`` cycles per pixel and ``H`` the
windowed ramp of :mod:`.filters`. The double sum is one type-1 non-uniform
FFT from the polar points ``2 pi rho_m u_k`` onto the image grid, which
``finufft`` evaluates to a set tolerance in O(N^2 log N + K n_pad).

What decides the accuracy, measured against exact line integrals of the
ellipse phantom (tests/tasks/analytic.py) and its pixel-averaged image
(512^2, 720 angles, ramp; RMSE over ctflow's ``fbp``):

* **Apodisation.** The NUFFT interpolates the filtered projections exactly
  (band-limited), where a back-projector interpolates linearly; the bare sum
  rings at edges (1.34x). The strengths are multiplied by ``sinc(f)^2``, the
  frequency response of linear interpolation, which gives the resolution of
  ``fbp`` and the cut-off the same meaning (1.045x). The NUFFT's own
  spreading kernel is deconvolved by finufft itself.
* **The replica.** A back-projector's linear interpolation passes, besides
  the baseband ``|f| <= 1/2``, the first replica of the sampled spectrum
  (``sinc^2`` is 0.41 at ``f = 1/2`` and 0.09 at ``3/4``), and the pixel grid
  aliases it as the pixel-averaged truth aliases its own edges. Summing the
  replica up to ``F_MAX = 3/4`` cycle per pixel, where ``P(f) = conj P(1 - f)``,
  brings the RMSE to 0.99x ``fbp``'s (0.5x more points; the whole replica
  to 1 changes the RMSE by 1e-3 of it). Only ``f >= 0`` is summed, twice: the
  image is real.
* **Tolerance.** Single precision with ``eps = 1e-3`` moves no pixel by more
  than 2.4e-4 of the phantom's unit contrast (the RMSE by under 1e-4 of it)
  against ``1e-4`` and spreads with a narrower kernel.
* **Density compensation** is the ramp itself: the polar points are uniform
  in angle and radius, so ``|f| df dtheta`` is the spatial-domain ramp times
  the angle weights, exact at DC (no ``f = 0`` hole).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .filters import FilterSpec, pad_with_ends

#: the NUFFT's relative tolerance, single precision (see the module docstring)
EPS = 1e-3
#: slices transformed together by one finufft plan
SLICE_BATCH = 8
#: the highest frequency summed, cycles per detector pixel (see the module docstring)
F_MAX = 0.75


def _finufft():
    try:
        import finufft
    except ImportError as e:  # pragma: no cover - finufft is a dependency
        raise ImportError("algorithm 'gridrec' needs finufft: pip install finufft") from e
    return finufft


def worker_threads() -> int:
    """Threads a kernel may use: the dask worker's own, or 1 outside a worker."""
    try:
        from distributed import get_worker

        return max(1, int(get_worker().state.nthreads))
    except (ImportError, ValueError, AttributeError):
        return 1


@lru_cache(maxsize=8)
def _polar_points(theta_bytes: bytes, weight_bytes: bytes, n_pad: int, shape: tuple[int, int], pixel: float,
                  center: float, spec: FilterSpec, f_max: float, apodise: bool):
    """The NUFFT's points, the strengths' factor and the DFT bins that enter (cached per geometry).

    The frequencies are ``f = m / n_pad`` for ``m = 0 .. f_max n_pad``: the
    baseband (``f <= 1/2``) and, above it, the first replica of the sampled
    spectrum, ``P(f) = conj P(1 - f)`` by the DFT's period and symmetry.
    """
    theta = np.frombuffer(theta_bytes)
    weights = np.frombuffer(weight_bytes)
    ny, nx = shape
    half = n_pad // 2
    m = np.arange(int(np.floor(f_max * n_pad)) + 1)
    m = m[m < n_pad]
    f = m / n_pad  # cycles per detector pixel
    base = np.minimum(m, n_pad - m)  # the rfft bin of each frequency (conjugated above n_pad / 2)
    H = spec.response(n_pad)[base] * (np.sinc(f) ** 2 if apodise else (f <= 0.5))
    H[1:] *= 2.0  # f and -f: the image is real (DC once)
    if m[-1] >= half:
        H[half] /= 2.0  # the Nyquist bin's conjugate pair is itself
    bins = np.nonzero(H)[0]
    f, H, base = f[bins], H[bins], base[bins]
    wy = 2 * np.pi * pixel * (np.sin(theta)[:, None] * f[None, :])  # radians per slice pixel
    wx = 2 * np.pi * pixel * (np.cos(theta)[:, None] * f[None, :])
    # the ramp, the quadrature weight, the phase that refers the columns to the
    # rotation axis, and the one that moves finufft's mode origin (n // 2) to
    # the pixel-centre origin ((n - 1) / 2)
    oy = ny // 2 - (ny - 1) / 2.0
    ox = nx // 2 - (nx - 1) / 2.0
    factor = (weights[:, None] * (H / n_pad)[None, :] * np.exp(2j * np.pi * f * center)[None, :]
              * np.exp(1j * (wy * oy + wx * ox)))
    keep = ((np.abs(wy) < 3 * np.pi) & (np.abs(wx) < 3 * np.pi)).ravel()
    upper = m[bins] > half  # replica frequencies take the conjugate bin
    return (np.ascontiguousarray(wy.ravel()[keep], dtype=np.float32),
            np.ascontiguousarray(wx.ravel()[keep], dtype=np.float32),
            np.ascontiguousarray(factor.ravel()[keep], dtype=np.complex64), base, np.broadcast_to(upper, wy.shape).ravel()[keep],
            keep)


def gridrec(
    sinograms: np.ndarray,
    theta: np.ndarray,
    *,
    shape: tuple[int, int] | None = None,
    pixel: float = 1.0,
    filter: FilterSpec | str = "ramp",
    center: float | None = None,
    weights: np.ndarray | None = None,
    eps: float = EPS,
    n_pad: int | None = None,
    threads: int | None = None,
    f_max: float = F_MAX,
    apodise: bool = True,
) -> np.ndarray:
    """Reconstruct parallel-beam slices with a NUFFT (gridrec-class).

    Parameters
    ----------
    sinograms : (n_angles, n_slices, n_det) ndarray
        Line integrals in detector-pixel units.
    theta : (n_angles,) ndarray
        Projection angles in radians.
    shape : (ny, nx), optional
        Slice shape; ``(n_det, n_det)`` by default.
    pixel : float
        Slice pixel size in detector pixels.
    filter : FilterSpec or str
        The window, cut-off and order (:class:`.filters.FilterSpec`).
    center : float, optional
        Detector column of the rotation axis; ``(n_det - 1) / 2`` by default.
    weights : (n_angles,) ndarray, optional
        Quadrature weights summing to pi; uniform by default.
    eps : float
        The NUFFT's relative tolerance.
    n_pad : int, optional
        The (even) FFT length along the detector; twice the detector, to a multiple of 16, by default.
    threads : int, optional
        finufft's threads; by default the dask worker's (1 outside a worker).

    Returns
    -------
    slices : (n_slices, ny, nx) float32 ndarray
        Attenuation per detector pixel.
    """
    finufft = _finufft()
    sino = np.asarray(sinograms, dtype=np.float32)
    n_angles, n_slices, n_det = sino.shape
    theta = np.ascontiguousarray(theta, dtype=np.float64)
    ny, nx = (int(v) for v in (shape or (n_det, n_det)))
    center = (n_det - 1) / 2.0 if center is None else float(center)
    # twice the detector, as for the FFT filter, but not rounded up to a power of
    # two: the number of NUFFT points goes with it (and numpy's FFT takes any length)
    n_pad = n_pad or 16 * int(np.ceil(2 * n_det / 16))
    if weights is None:
        weights = np.full(n_angles, np.pi / n_angles)
    # each view padded with its own level at either end, half the padding on either side (as the FBP's
    # filter pads: see filters.filter_projections), so the axis moves ``left`` columns on
    left = (n_pad - n_det) // 2
    pts_y, pts_x, factor, bins, upper, keep = _polar_points(
        theta.tobytes(), np.ascontiguousarray(weights, dtype=np.float64).tobytes(), int(n_pad), (ny, nx),
        float(pixel), center + left, FilterSpec.of(filter), float(f_max), bool(apodise))
    out = np.empty((n_slices, ny, nx), dtype=np.float32)
    plans: dict[int, object] = {}
    for s0 in range(0, n_slices, SLICE_BATCH):
        b = min(n_slices, s0 + SLICE_BATCH) - s0
        if b not in plans:  # one plan (and one sort of the points) per batch size
            plans[b] = finufft.Plan(1, (ny, nx), n_trans=b, eps=eps, isign=1, dtype="complex64",
                                    nthreads=int(threads or worker_threads()))
            plans[b].setpts(pts_y, pts_x)
        padded = pad_with_ends(sino[:, s0:s0 + b], left, n_pad - n_det - left)
        spec = np.fft.rfft(padded, axis=-1)[:, :, bins]  # (K, b, bins)
        strengths = np.ascontiguousarray(np.moveaxis(spec, 1, 0).reshape(b, -1)[:, keep])
        if upper.any():
            strengths[:, upper] = np.conj(strengths[:, upper])
        strengths *= factor[None, :]
        img = plans[b].execute(strengths if b > 1 else strengths[0])
        # finufft's mode i lies at y = i - (ny - 1) / 2: flip to row 0 at the largest y (ASTRA's)
        out[s0:s0 + b] = np.real(img).reshape(b, ny, nx)[:, ::-1]
    return out


def gridrec_fan(
    sinograms: np.ndarray,
    theta: np.ndarray,
    *,
    r_src: float,
    r_det: float,
    shape: tuple[int, int] | None = None,
    pixel: float = 1.0,
    filter: FilterSpec | str = "ramp",
    center: float | None = None,
    threads: int | None = None,
) -> np.ndarray:
    """Reconstruct flat-detector fan-beam slices: exact rebinning to parallel beam, then :func:`gridrec`.

    Parameters
    ----------
    sinograms : (n_angles, n_slices, n_det) ndarray
        Fan-beam line integrals, one detector row per slice.
    theta : (n_angles,) ndarray
        Source angles in radians, uniformly spaced: a full scan (2 pi) or a
        short one (pi plus the fan, Parker weighted).
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.
    shape, pixel, filter, center, threads
        As for :func:`.fbp.fbp_fan`; the cut-off keeps its meaning there, a
        fraction of the Nyquist frequency of the detector's pitch at the axis.

    Returns
    -------
    slices : (n_slices, ny, nx) float32 ndarray
        Attenuation per detector pixel (lengths measured in detector pitches).
    """
    from .rebin import fan_to_parallel

    n_det = np.shape(sinograms)[-1]
    ny, nx = shape or (n_det, n_det)
    parallel, theta_par, weights, pitch = fan_to_parallel(sinograms, theta, r_src=r_src, r_det=r_det,
                                                          center=center)
    spec = FilterSpec.of(filter)
    # the parallel pitch is finer than the fan detector's at the axis: scale the
    # cut-off so that it stays the same frequency in the object
    finer = pitch / (r_src / (r_src + r_det))
    spec = FilterSpec(spec.window, spec.cutoff * finer, spec.order)
    out = gridrec(parallel, theta_par, shape=(ny, nx), pixel=pixel / pitch, filter=spec, weights=weights,
                  threads=threads)
    return out / np.float32(pitch)
