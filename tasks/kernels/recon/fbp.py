"""Filtered back-projection for parallel, fan and cone beam, and the rotation centre.

Lengths are in detector-pixel units (see :mod:`.backproject` for the
geometry); the results are attenuation per detector pixel, so a sinogram of
exact line integrals in pixel units reconstructs the attenuation image
itself. Divide by the detector pitch in mm for attenuation per mm.
"""

from __future__ import annotations

import numpy as np

from .backproject import (
    angle_weights,
    backproject_cone,
    backproject_fan,
    backproject_parallel,
    parker_weights,
    scan_arc,
)
from .filters import FilterSpec, filter_projections

FULL_SCAN_TOLERANCE = 1e-3  # radians: a scan within this of 2 pi is a full scan


def fbp_parallel(
    sinograms: np.ndarray,
    theta: np.ndarray,
    *,
    shape: tuple[int, int] | None = None,
    pixel: float = 1.0,
    filter: FilterSpec | str = "ramp",
    center: float | None = None,
) -> np.ndarray:
    """Parallel-beam filtered back-projection of a stack of sinograms.

    Parameters
    ----------
    sinograms : (n_angles, n_slices, n_det) ndarray
        Line integrals in detector-pixel units.
    theta : (n_angles,) ndarray
        Angles in radians, increasing, covering pi (or 2 pi).
    shape : (ny, nx), optional
        Slice shape; ``(n_det, n_det)`` by default.
    pixel : float
        Slice pixel size in detector pixels.
    filter : FilterSpec or str
        The window, its cut-off as a fraction of Nyquist and its order
        (:class:`.filters.FilterSpec`; a name alone takes the defaults).
    center : float, optional
        Detector column of the rotation axis; ``(n_det - 1) / 2`` by default.

    Returns
    -------
    slices : (n_slices, ny, nx) float32 ndarray
        Attenuation per detector pixel.
    """
    sino = _check(sinograms, theta)
    n_det = sino.shape[-1]
    ny, nx = shape or (n_det, n_det)
    center = (n_det - 1) / 2.0 if center is None else float(center)
    theta = np.asarray(theta, dtype=np.float64)
    weights = angle_weights(theta, total=np.pi)
    q = filter_projections(sino, filter=filter)
    return backproject_parallel(q, np.cos(theta), np.sin(theta), weights, center, ny, nx, float(pixel))


def fan_weights(theta: np.ndarray, u: np.ndarray, *, r_src: float, r_det: float) -> tuple[np.ndarray, np.ndarray]:
    """Redundancy weights of a fan-beam scan and the angular quadrature.

    Parameters
    ----------
    theta : (n_angles,) ndarray
        Source angles in radians.
    u : (n_det,) ndarray
        Detector column positions from the central ray, detector pixels.
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.

    Returns
    -------
    redundancy : (n_angles, n_det) ndarray
        1/2 everywhere for a full (2 pi) scan; Parker's weights for a short one.
    quadrature : (n_angles,) ndarray
        Angular weights, summing to the arc.
    """
    theta = np.asarray(theta, dtype=np.float64)
    arc = scan_arc(theta)
    gamma = np.arctan(np.asarray(u, dtype=float) / (r_src + r_det))
    quad = angle_weights(theta, total=arc)
    if arc >= 2 * np.pi - FULL_SCAN_TOLERANCE:
        return np.full((theta.size, np.size(u)), 0.5), quad
    half_fan = 0.5 * (arc - np.pi)
    if half_fan < np.abs(gamma).max() - 1e-9:
        raise ValueError(
            f"a short scan of {np.degrees(arc):.1f} deg is under 180 deg plus the fan angle "
            f"({np.degrees(2 * np.abs(gamma).max()):.1f} deg): some rays are never measured"
        )
    return parker_weights(theta - theta[0], gamma, half_fan=half_fan), quad


def fbp_fan(
    sinograms: np.ndarray,
    theta: np.ndarray,
    *,
    r_src: float,
    r_det: float,
    shape: tuple[int, int] | None = None,
    pixel: float = 1.0,
    filter: FilterSpec | str = "ramp",
    center: float | None = None,
    threads: int = 1,
) -> np.ndarray:
    """Fan-beam (flat detector) weighted filtered back-projection, Kak & Slaney 3.4.2.

    The projections are cosine weighted, redundancy weighted (1/2 for a full
    scan, Parker for a short one), filtered on the virtual detector through the
    axis, and back-projected with the ``1/U^2`` distance weight; no rebinning.

    Parameters
    ----------
    sinograms : (n_angles, n_slices, n_det) ndarray
        Line integrals; each detector row is one fan slice.
    theta : (n_angles,) ndarray
        Source angles in radians.
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.
    shape, pixel, filter, center
        As for :func:`fbp_parallel`; ``center`` is the column of the central ray.
    threads : int
        numba threads for a stack of fewer than
        :data:`.backproject.FAN_FUSED_BELOW` slices (the same result for any
        number); 1 by default, as in the reconstruct stage, whose parallelism
        is dask's.

    Returns
    -------
    slices : (n_slices, ny, nx) float32 ndarray
        Attenuation per detector pixel (lengths measured in detector pitches).
    """
    sino = _check(sinograms, theta)
    if int(threads) < 1:
        raise ValueError(f"threads = {threads}: must be a whole number of at least 1")
    n_det = sino.shape[-1]
    ny, nx = shape or (n_det, n_det)
    center = (n_det - 1) / 2.0 if center is None else float(center)
    theta = np.asarray(theta, dtype=np.float64)
    q = _weighted_filtered(sino, theta, None, r_src=r_src, r_det=r_det, center=center,
                           center_row=0.0, filter=filter)
    _, quad = fan_weights(theta, np.arange(n_det) - center, r_src=r_src, r_det=r_det)
    return backproject_fan(q, np.cos(theta), np.sin(theta), quad, center, ny, nx, float(pixel),
                           float(r_src), float(r_det), threads=int(threads))


def _weighted_filtered(sino, theta, rows, *, r_src, r_det, center, center_row, filter):
    """Cosine- and redundancy-weight fan/cone projections, then filter them (1/a scaled)."""
    n_det = sino.shape[-1]
    mag = r_src + r_det
    u = np.arange(n_det) - center
    v = np.zeros(sino.shape[1]) if rows is None else np.asarray(rows, dtype=float) - center_row
    cosw = mag / np.sqrt(mag**2 + u[None, :] ** 2 + v[:, None] ** 2)  # (n_rows, n_det)
    redundancy, _ = fan_weights(theta, u, r_src=r_src, r_det=r_det)  # (K, n_det)
    g = sino * cosw[None, :, :] * redundancy[:, None, :]
    # filtering on the virtual detector through the axis, of spacing a = R / (R + D)
    return filter_projections(g, filter=filter) * np.float32(mag / r_src)


def fdk_filter(
    projections: np.ndarray,
    theta: np.ndarray,
    *,
    rows: np.ndarray,
    r_src: float,
    r_det: float,
    center: float,
    center_row: float,
    filter: FilterSpec | str = "ramp",
) -> np.ndarray:
    """FDK's weighting and row-wise filtering of a window of cone-beam detector rows.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_det) ndarray
        Line integrals of the detector rows ``rows``.
    rows : (n_rows,) ndarray
        Absolute index of each row.
    theta, r_src, r_det, center, center_row, filter
        See :func:`fdk`.

    Returns
    -------
    filtered : (n_angles, n_rows, n_det) float32 ndarray
    """
    sino = _check(projections, theta)
    return _weighted_filtered(sino, np.asarray(theta, float), rows, r_src=r_src, r_det=r_det,
                              center=center, center_row=center_row, filter=filter)


def fdk_backproject(
    filtered: np.ndarray,
    theta: np.ndarray,
    *,
    row0: int,
    z: np.ndarray,
    r_src: float,
    r_det: float,
    center: float,
    center_row: float,
    shape: tuple[int, int],
    pixel: float = 1.0,
) -> np.ndarray:
    """FDK back-projection of filtered rows ``row0 ...`` onto slices at heights ``z``.

    Parameters
    ----------
    filtered : (n_angles, n_rows, n_det) ndarray
        Output of :func:`fdk_filter` for the rows ``row0 .. row0 + n_rows - 1``,
        which must hold every row that the slices project to.
    z : (n_slices,) ndarray
        Slice heights above the central plane, in detector pixels.
    shape : (ny, nx)
    pixel : float
        Slice pixel size in detector pixels.

    Returns
    -------
    slices : (n_slices, ny, nx) float32 ndarray
    """
    theta = np.asarray(theta, dtype=np.float64)
    n_det = filtered.shape[-1]
    _, quad = fan_weights(theta, np.arange(n_det) - center, r_src=r_src, r_det=r_det)
    return backproject_cone(np.ascontiguousarray(filtered, dtype=np.float32), int(row0), np.cos(theta),
                            np.sin(theta), quad, float(center), float(center_row),
                            np.asarray(z, dtype=np.float64), int(shape[0]), int(shape[1]), float(pixel),
                            float(r_src), float(r_det))


def cone_rows_needed(z: np.ndarray, *, radius: float, r_src: float, r_det: float, center_row: float,
                     n_rows: int) -> tuple[int, int]:
    """The detector rows ``[start, stop)`` that slices at heights ``z`` project onto.

    Parameters
    ----------
    z : (n_slices,) ndarray
        Slice heights in detector pixels.
    radius : float
        Radius of the reconstructed region about the axis, detector pixels.

    Returns
    -------
    start, stop : int
        Clipped to ``[0, n_rows]``; one row of margin on each side for the interpolation.
    """
    mag = r_src + r_det
    z = np.asarray(z, dtype=float)
    near, far = mag / max(r_src - radius, 1e-9), mag / (r_src + radius)
    ends = np.concatenate([z * near, z * far]) + center_row
    start = int(np.floor(ends.min())) - 1
    stop = int(np.ceil(ends.max())) + 2
    return max(0, start), min(n_rows, stop)


def fdk(
    projections: np.ndarray,
    theta: np.ndarray,
    *,
    r_src: float,
    r_det: float,
    shape: tuple[int, int, int] | None = None,
    pixel: float = 1.0,
    filter: FilterSpec | str = "ramp",
    center: float | None = None,
    center_row: float | None = None,
) -> np.ndarray:
    """Feldkamp-Davis-Kress reconstruction of a whole (small) cone-beam scan.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_det) ndarray
        Line integrals.
    theta : (n_angles,) ndarray
        Source angles in radians (a full or a Parker short scan).
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.
    shape : (nz, ny, nx), optional
        Volume shape; ``(n_rows, n_det, n_det)`` by default.
    pixel : float
        Voxel size in detector pixels.
    center, center_row : float, optional
        Detector column and row of the central ray; geometric by default.

    Returns
    -------
    volume : (nz, ny, nx) float32 ndarray
        Attenuation per detector pixel.
    """
    sino = _check(projections, theta)
    _, n_rows, n_det = sino.shape
    nz, ny, nx = shape or (n_rows, n_det, n_det)
    center = (n_det - 1) / 2.0 if center is None else float(center)
    center_row = (n_rows - 1) / 2.0 if center_row is None else float(center_row)
    q = fdk_filter(sino, theta, rows=np.arange(n_rows), r_src=r_src, r_det=r_det, center=center,
                   center_row=center_row, filter=filter)
    z = (np.arange(nz) - (nz - 1) / 2.0) * pixel
    return fdk_backproject(q, theta, row0=0, z=z, r_src=r_src, r_det=r_det, center=center,
                           center_row=center_row, shape=(ny, nx), pixel=pixel)


def find_center(sinogram: np.ndarray, theta: np.ndarray) -> float:
    """The rotation axis' detector column, from the sinusoid of the projections' centroids.

    For parallel beam every projection holds the same total, and its centroid
    is ``center + x_c cos(theta) + y_c sin(theta)`` with ``(x_c, y_c)`` the
    object's centre of mass; a least-squares fit of that sinusoid gives the
    centre, for any angular range of at least three views. The object must lie
    inside the field of view (no truncation).

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
        Parallel-beam line integrals.
    theta : (n_angles,) ndarray
        Angles in radians.

    Returns
    -------
    center : float
        Detector column, in the convention where ``(n_det - 1) / 2`` is geometric.
    """
    sino = np.clip(np.asarray(sinogram, dtype=np.float64), 0, None)
    theta = np.asarray(theta, dtype=np.float64)
    mass = sino.sum(axis=1)
    ok = mass > 0.05 * mass.max() if mass.size and mass.max() > 0 else np.zeros(0, bool)
    if ok.sum() < 3:
        raise ValueError("finding the centre needs at least three projections with an object in view")
    cols = np.arange(sino.shape[1])
    centroid = (sino[ok] @ cols) / mass[ok]
    A = np.stack([np.ones(ok.sum()), np.cos(theta[ok]), np.sin(theta[ok])], axis=1)
    coef, *_ = np.linalg.lstsq(A, centroid, rcond=None)
    return float(coef[0])


def _check(sinograms, theta) -> np.ndarray:
    sino = np.asarray(sinograms, dtype=np.float32)
    if sino.ndim != 3:
        raise ValueError(f"expected sinograms of shape (n_angles, n_slices, n_det), got {sino.shape}")
    if np.size(theta) != sino.shape[0]:
        raise ValueError(f"{np.size(theta)} angles for sinograms of shape {sino.shape}")
    return sino
