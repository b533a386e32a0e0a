"""A Fourier (gridrec-class) reconstruction of parallel-beam slices through a NUFFT.

By the Fourier-slice theorem, filtered back-projection is

    f(x) = (pi / K) sum_k q_k(x . u_k)
         = (pi / (K n_pad)) sum_k sum_m P_k(rho_m) H(rho_m) exp(2 pi i rho_m u_k . x),

with ``P_k`` the DFT of projection ``k`` (padded to ``n_pad``, phase referred to
the rotation axis), ``rho_m = m / n_pad`` cycles per pixel and ``H`` the
windowed ramp of :mod:`.filters`. The double sum is one type-1 non-uniform
FFT from the polar points ``2 pi rho_m u_k`` onto the image grid, which
``finufft`` evaluates to a set tolerance in O(N^2 log N + K n_pad). The
interpolation along the detector is therefore exact (band-limited) where a
back-projector interpolates linearly; to give both algorithms the same
resolution (and the cut-off the same meaning) the ramp here is apodised by
``sinc(rho)^2``, the frequency response of that linear interpolation. Without
it the sharper, ringing edges raise the RMSE against a pixel-averaged phantom
by a third.
"""

from __future__ import annotations

import numpy as np

from .filters import FilterSpec, padded_length


def _finufft():
    try:
        import finufft
    except ImportError as e:  # pragma: no cover - finufft is a dependency
        raise ImportError("algorithm 'gridrec' needs finufft: pip install finufft") from e
    return finufft


def gridrec(
    sinograms: np.ndarray,
    theta: np.ndarray,
    *,
    shape: tuple[int, int] | None = None,
    pixel: float = 1.0,
    filter: FilterSpec | str = "ramp",
    center: float | None = None,
    weights: np.ndarray | None = None,
    eps: float = 1e-6,
    n_pad: int | None = None,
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
        The FFT length along the detector.

    Returns
    -------
    slices : (n_slices, ny, nx) float32 ndarray
        Attenuation per detector pixel.
    """
    finufft = _finufft()
    sino = np.asarray(sinograms, dtype=np.float64)
    n_angles, n_slices, n_det = sino.shape
    theta = np.asarray(theta, dtype=np.float64)
    ny, nx = shape or (n_det, n_det)
    center = (n_det - 1) / 2.0 if center is None else float(center)
    n_pad = n_pad or padded_length(n_det)
    if weights is None:
        weights = np.full(n_angles, np.pi / n_angles)
    # the windowed ramp on the full spectrum, in fftfreq order
    m = np.fft.fftfreq(n_pad) * n_pad
    rho = m / n_pad  # cycles per detector pixel
    H = FilterSpec.of(filter).response(n_pad)[np.abs(m).astype(int)] * np.sinc(rho) ** 2
    wy = 2 * np.pi * pixel * (np.sin(theta)[:, None] * rho[None, :])  # radians per slice pixel
    wx = 2 * np.pi * pixel * (np.cos(theta)[:, None] * rho[None, :])
    # the strengths: the ramp, the quadrature weight, the phase that refers the
    # columns to the rotation axis, and the one that moves finufft's mode
    # origin (n // 2) to the pixel-centre origin ((n - 1) / 2)
    oy = ny // 2 - (ny - 1) / 2.0
    ox = nx // 2 - (nx - 1) / 2.0
    factor = (np.asarray(weights, dtype=np.float64)[:, None] * (H / n_pad)[None, :]
              * np.exp(2j * np.pi * rho * center)[None, :]
              * np.exp(1j * (wy * oy + wx * ox)))
    keep = ((np.abs(wy) <= np.pi) & (np.abs(wx) <= np.pi) & (H[None, :] != 0)).ravel()
    pts_y = np.ascontiguousarray(wy.ravel()[keep])
    pts_x = np.ascontiguousarray(wx.ravel()[keep])
    factor = factor.ravel()[keep]
    out = np.empty((n_slices, ny, nx), dtype=np.float32)
    batch = 4
    for s0 in range(0, n_slices, batch):
        s1 = min(n_slices, s0 + batch)
        spec = np.fft.fft(sino[:, s0:s1], n=n_pad, axis=-1)  # (K, b, n_pad)
        c = np.moveaxis(spec, 1, 0).reshape(s1 - s0, -1)[:, keep] * factor[None, :]
        img = finufft.nufft2d1(pts_y, pts_x, np.ascontiguousarray(c if s1 - s0 > 1 else c[0]),
                               (ny, nx), isign=1, eps=eps, nthreads=1)
        out[s0:s1] = np.real(img).reshape(s1 - s0, ny, nx)
    return out
