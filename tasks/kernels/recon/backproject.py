"""Voxel-driven back-projectors (numba) for parallel, fan and cone beam.

Geometry (all lengths in detector-pixel units, so a kernel never sees mm)
-------------------------------------------------------------------------
* The rotation axis is the volume's z axis and passes through the image
  centre: pixel ``(i, j)`` of an ``(ny, nx)`` slice sits at
  ``x = (j - (nx - 1) / 2) * pixel``, ``y = ((ny - 1) / 2 - i) * pixel``: row 0
  lies at the largest y, as in ASTRA, algotom and TomoPy, so that the same
  sinogram and angles give the same slice as theirs, without a flip.
* At projection angle ``theta`` the detector axis is ``u = (cos, sin)`` and the
  rays run along ``d = (-sin, cos)``; increasing angles turn the object
  counter-clockwise in that (x, y) frame (ASTRA's convention). In parallel beam a point projects to
  detector column ``x cos + y sin + center``; ``center`` is the column of the
  rotation axis, ``(n_det - 1) / 2`` when it is geometric.
* In fan and cone beam the source sits at ``-R d`` and a flat detector at
  ``+D d``; a point projects to column ``(P.u) (R + D) / (R + P.d) + center``
  and, in cone beam, to row ``z (R + D) / (R + P.d) + center_row``.

The projections passed in are already filtered (and, for fan and cone beam,
cosine weighted); each kernel adds ``weight[k] * q_k(point)`` over the angles,
with linear interpolation along the detector and zero outside it.
"""

from __future__ import annotations

import numba
import numpy as np

#: bytes of the accumulator that a tile of slice rows keeps in a core's L2 cache
TILE_BYTES = 1 << 18


#: parallel-beam blocks of fewer slices are back-projected slice by slice (the geometry per
#: slice costs less than the slice loop's overhead there)
STACK_MIN = 2

#: fan blocks of fewer slices go row by row, the geometry computed on the fly
#: (:func:`_fan_rows`); from 8 slices on, the block kernel's shared geometry wins
#: (512^2, 720 views, one thread: 0.38-0.51 s per slice against 0.55-1.35 s
#: below 8 slices; 0.41 s against 0.28 s at 8)
FAN_FUSED_BELOW = 8


def _tile_rows(nx: int, n_slices: int) -> int:
    """Slice rows per tile: the (rows, nx, n_slices) float64 accumulator within :data:`TILE_BYTES`."""
    return max(1, TILE_BYTES // max(1, nx * n_slices * 8))


def _by_column(filtered: np.ndarray) -> np.ndarray:
    """(n_angles, n_det, n_slices) float32: each detector column's values of all slices together."""
    return np.ascontiguousarray(np.asarray(filtered, dtype=np.float32).transpose(0, 2, 1))


def _with_threads(threads: int, kernel, *args):
    """``kernel(*args)`` on ``threads`` numba threads (at most numba's pool), the caller's count restored."""
    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        return kernel(*args)
    finally:
        numba.set_num_threads(before)


def backproject_parallel(filtered, cos, sin, weight, center, ny, nx, pixel):
    """Back-project parallel-beam projections onto slices.

    The geometry of each (angle, pixel) is computed once for all the slices of
    the block, and the slices are the innermost, contiguous loop.

    Parameters
    ----------
    filtered : (n_angles, n_slices, n_det) float32 ndarray
        Filtered projections, one detector row per slice.
    cos, sin, weight : (n_angles,) float64 ndarray
        Cosine and sine of each angle and its quadrature weight (radians).
    center : float
        Detector column of the rotation axis.
    ny, nx : int
        Slice shape.
    pixel : float
        Slice pixel size in detector pixels.

    Returns
    -------
    out : (n_slices, ny, nx) float32 ndarray
    """
    n_slices = filtered.shape[1]
    if n_slices < STACK_MIN:
        return _parallel_one_by_one(np.ascontiguousarray(filtered, dtype=np.float32), cos, sin, weight,
                                    float(center), int(ny), int(nx), float(pixel))
    return _parallel(_by_column(filtered), cos, sin, weight, float(center), int(ny), int(nx), float(pixel),
                     _tile_rows(nx, n_slices))


@numba.njit(cache=True, fastmath=False)
def _parallel(q, cos, sin, weight, center, ny, nx, pixel, tile):
    n_angles, n_det, n_slices = q.shape
    out = np.zeros((n_slices, ny, nx), dtype=np.float32)
    acc = np.zeros((tile, nx, n_slices), dtype=np.float64)
    cx = (nx - 1) / 2.0
    cy = (ny - 1) / 2.0
    for i0 in range(0, ny, tile):
        i1 = min(ny, i0 + tile)
        acc[:, :, :] = 0.0
        for k in range(n_angles):
            c = cos[k] * pixel
            sn = sin[k] * pixel
            w = weight[k]
            for i in range(i0, i1):
                t = (0.0 - cx) * c + (cy - i) * sn + center
                ii = i - i0
                for j in range(nx):
                    fl = np.floor(t)
                    idx = int(fl)
                    if idx >= 0 and idx < n_det - 1:
                        f = t - fl
                        g = 1.0 - f
                        for s in range(n_slices):
                            acc[ii, j, s] += w * (g * q[k, idx, s] + f * q[k, idx + 1, s])
                    elif idx == n_det - 1 and t == fl:
                        for s in range(n_slices):
                            acc[ii, j, s] += w * q[k, idx, s]
                    t += c
        for i in range(i0, i1):
            for j in range(nx):
                for s in range(n_slices):
                    out[s, i, j] = acc[i - i0, j, s]
    return out


def backproject_fan(filtered, cos, sin, weight, center, ny, nx, pixel, r_src, r_det, *, threads=1):
    """Back-project fan-beam projections (flat detector) with the ``1/U^2`` weight.

    A block of :data:`FAN_FUSED_BELOW` slices or more computes each (angle,
    pixel)'s column and distance weight once for all its slices (the fan slices
    share the geometry), the slices innermost. A smaller block goes row by row:
    for each (angle, slice row) a vectorised pass gives every pixel's column
    and weight (one division), then each slice's row is interpolated, with the
    row's accumulator in L1; the rows can be split among ``threads``. Both do
    the same operations in the same order: the same bits, whatever the block.

    Parameters
    ----------
    filtered : (n_angles, n_slices, n_det) float32 ndarray
        Weighted, filtered projections, one detector row per slice.
    cos, sin, weight : (n_angles,) float64 ndarray
        Source angle cosines, sines and quadrature weights (radians).
    center : float
        Detector column of the central ray.
    ny, nx : int
        Slice shape.
    pixel : float
        Slice pixel size in detector pixels.
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.
    threads : int
        numba threads for a block under :data:`FAN_FUSED_BELOW` slices, each a
        band of rows (the same result for any number); 1 by default, as in the
        stage, whose parallelism is dask's.

    Returns
    -------
    out : (n_slices, ny, nx) float32 ndarray
    """
    n_slices = filtered.shape[1]
    if n_slices < FAN_FUSED_BELOW:
        q = np.ascontiguousarray(filtered, dtype=np.float32)
        args = (q, cos, sin, weight, float(center), int(ny), int(nx), float(pixel), float(r_src), float(r_det))
        if threads > 1:
            return _with_threads(int(threads), _fan_fused_parallel, *args, min(int(threads), int(ny)))
        return _fan_fused(*args)
    return _fan(_by_column(filtered), cos, sin, weight, float(center), int(ny), int(nx), float(pixel),
                float(r_src), float(r_det), _tile_rows(nx, n_slices))


@numba.njit(cache=True, fastmath=False)
def _fan(q, cos, sin, weight, center, ny, nx, pixel, r_src, r_det, tile):
    n_angles, n_det, n_slices = q.shape
    out = np.zeros((n_slices, ny, nx), dtype=np.float32)
    acc = np.zeros((tile, nx, n_slices), dtype=np.float64)
    cx = (nx - 1) / 2.0
    cy = (ny - 1) / 2.0
    mag = r_src + r_det
    for i0 in range(0, ny, tile):
        i1 = min(ny, i0 + tile)
        acc[:, :, :] = 0.0
        for k in range(n_angles):
            c = cos[k]
            sn = sin[k]
            w = weight[k]
            for i in range(i0, i1):
                y = (cy - i) * pixel
                ii = i - i0
                for j in range(nx):
                    x = (j - cx) * pixel
                    pu = x * c + y * sn
                    pd = r_src - x * sn + y * c
                    if pd <= 0.0:
                        continue
                    t = pu * mag / pd + center
                    fl = np.floor(t)
                    idx = int(fl)
                    if idx >= 0 and idx < n_det - 1:
                        f = t - fl
                        g = 1.0 - f
                        wg = w * (r_src * r_src / (pd * pd))
                        for s in range(n_slices):
                            acc[ii, j, s] += wg * (g * q[k, idx, s] + f * q[k, idx + 1, s])
        for i in range(i0, i1):
            for j in range(nx):
                for s in range(n_slices):
                    out[s, i, j] = acc[i - i0, j, s]
    return out


def backproject_cone(filtered, row0, cos, sin, weight, center, center_row, z, ny, nx, pixel, r_src, r_det):
    """FDK back-projection of weighted, filtered cone-beam projections.

    Everything that does not depend on the slice height (each (angle, pixel)'s
    magnification, column, column weights and distance weight) is computed once
    for all the slices of the block; the slice loop is the innermost.

    Parameters
    ----------
    filtered : (n_angles, n_rows, n_det) float32 ndarray
        A window of detector rows, starting at absolute row ``row0``.
    row0 : int
        Absolute detector row of ``filtered[:, 0]``.
    cos, sin, weight : (n_angles,) float64 ndarray
    center, center_row : float
        Detector column and row of the central ray (absolute indices).
    z : (n_slices,) float64 ndarray
        Height of each slice above the central plane, in detector pixels.
    ny, nx : int
    pixel : float
        Slice pixel size in detector pixels.
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.

    Returns
    -------
    out : (n_slices, ny, nx) float32 ndarray
    """
    z = np.ascontiguousarray(z, dtype=np.float64)
    return _cone(np.ascontiguousarray(filtered, dtype=np.float32), int(row0), cos, sin, weight, float(center),
                 float(center_row), z, int(ny), int(nx), float(pixel), float(r_src), float(r_det),
                 _tile_rows(nx, z.size))


@numba.njit(cache=True, fastmath=False)
def _cone(filtered, row0, cos, sin, weight, center, center_row, z, ny, nx, pixel, r_src, r_det, tile):
    n_angles, n_rows, n_det = filtered.shape
    n_slices = z.shape[0]
    out = np.zeros((n_slices, ny, nx), dtype=np.float32)
    acc = np.zeros((tile, nx, n_slices), dtype=np.float64)
    cx = (nx - 1) / 2.0
    cy = (ny - 1) / 2.0
    mag = r_src + r_det
    for i0 in range(0, ny, tile):
        i1 = min(ny, i0 + tile)
        acc[:, :, :] = 0.0
        for k in range(n_angles):
            c = cos[k]
            sn = sin[k]
            w = weight[k]
            for i in range(i0, i1):
                y = (cy - i) * pixel
                ii = i - i0
                for j in range(nx):
                    x = (j - cx) * pixel
                    pu = x * c + y * sn
                    pd = r_src - x * sn + y * c
                    if pd <= 0.0:
                        continue
                    m = mag / pd
                    t = pu * m + center
                    ft = np.floor(t)
                    it = int(ft)
                    if it < 0 or it >= n_det - 1:
                        continue
                    a = t - ft
                    ga = 1.0 - a
                    wg = w * (r_src * r_src / (pd * pd))
                    for s in range(n_slices):
                        v = z[s] * m + center_row - row0
                        fv = np.floor(v)
                        iv = int(fv)
                        if iv >= 0 and iv < n_rows - 1:
                            b = v - fv
                            val = ((1.0 - b) * (ga * filtered[k, iv, it] + a * filtered[k, iv, it + 1])
                                   + b * (ga * filtered[k, iv + 1, it] + a * filtered[k, iv + 1, it + 1]))
                            acc[ii, j, s] += wg * val
        for i in range(i0, i1):
            for j in range(nx):
                for s in range(n_slices):
                    out[s, i, j] = acc[i - i0, j, s]
    return out


@numba.njit(cache=True, fastmath=False)
def _parallel_one_by_one(filtered, cos, sin, weight, center, ny, nx, pixel):
    """Slice by slice, the geometry recomputed for each: faster for a single slice (the same sums)."""
    n_angles, n_slices, n_det = filtered.shape
    out = np.zeros((n_slices, ny, nx), dtype=np.float32)
    acc = np.zeros((ny, nx), dtype=np.float64)
    cx = (nx - 1) / 2.0
    cy = (ny - 1) / 2.0
    for s in range(n_slices):
        acc[:, :] = 0.0
        for k in range(n_angles):
            row = filtered[k, s]
            c = cos[k] * pixel
            sn = sin[k] * pixel
            w = weight[k]
            for i in range(ny):
                t = (0.0 - cx) * c + (cy - i) * sn + center
                for j in range(nx):
                    fl = np.floor(t)
                    idx = int(fl)
                    if idx >= 0 and idx < n_det - 1:
                        f = t - fl
                        acc[i, j] += w * ((1.0 - f) * row[idx] + f * row[idx + 1])
                    elif idx == n_det - 1 and t == fl:
                        acc[i, j] += w * row[idx]
                    t += c
        for i in range(ny):
            for j in range(nx):
                out[s, i, j] = acc[i, j]
    return out


@numba.njit(cache=True, error_model="numpy")
def _fan_columns(icol, fcol, wcol, xs, y, c, sn, w, center, r_src, mag, n_det):
    """One (angle, slice row)'s detector column (index and fraction) and ``1/U^2`` weight per pixel.

    The expressions of :func:`_fan`, operation for operation, so that both give
    the same bits. Branch-free, so that the loop vectorises; ``error_model=
    "numpy"`` drops the zero-division checks that would keep the divisions
    scalar. A pixel whose ray misses the detector gets weight 0 and column 0.
    """
    last = n_det - 1.0
    r2 = r_src * r_src
    yu = y * sn
    yd = y * c
    for j in range(xs.shape[0]):
        x = xs[j]
        pd = r_src - x * sn + yd
        t = (x * c + yu) * mag / pd + center
        fl = np.floor(t)
        inside = (pd > 0.0) & (fl >= 0.0) & (fl < last)
        icol[j] = np.int32(fl) if inside else np.int32(0)
        fcol[j] = t - fl if inside else 0.0
        wcol[j] = w * (r2 / (pd * pd)) if inside else 0.0


@numba.njit(cache=True, error_model="numpy")
def _fan_rows(filtered, cos, sin, weight, center, pixel, r_src, r_det, i0, i1, out):
    """Rows ``i0 .. i1 - 1`` of every slice of ``out``, one row at a time over all the angles."""
    n_angles, n_slices, n_det = filtered.shape
    ny, nx = out.shape[1], out.shape[2]
    xs = (np.arange(nx) - (nx - 1) / 2.0) * pixel
    cy = (ny - 1) / 2.0
    mag = r_src + r_det
    acc = np.zeros((n_slices, nx), dtype=np.float64)
    icol = np.empty(nx, dtype=np.int32)
    fcol = np.empty(nx, dtype=np.float64)
    wcol = np.empty(nx, dtype=np.float64)
    for i in range(i0, i1):
        y = (cy - i) * pixel
        acc[:, :] = 0.0
        for k in range(n_angles):
            _fan_columns(icol, fcol, wcol, xs, y, cos[k], sin[k], weight[k], center, r_src, mag, n_det)
            for s in range(n_slices):
                row = filtered[k, s]
                a = acc[s]
                for j in range(nx):
                    idx = icol[j]
                    f = fcol[j]
                    a[j] += wcol[j] * ((1.0 - f) * row[idx] + f * row[idx + 1])  # as _fan's g * q0 + f * q1
        for s in range(n_slices):
            for j in range(nx):
                out[s, i, j] = acc[s, j]


@numba.njit(cache=True)
def _fan_fused(filtered, cos, sin, weight, center, ny, nx, pixel, r_src, r_det):
    out = np.zeros((filtered.shape[1], ny, nx), dtype=np.float32)
    _fan_rows(filtered, cos, sin, weight, center, pixel, r_src, r_det, 0, ny, out)
    return out


@numba.njit(cache=True, parallel=True)
def _fan_fused_parallel(filtered, cos, sin, weight, center, ny, nx, pixel, r_src, r_det, parts):
    """:func:`_fan_fused` with the rows split into ``parts`` bands, one per thread (the same sums)."""
    out = np.zeros((filtered.shape[1], ny, nx), dtype=np.float32)
    for b in numba.prange(parts):
        _fan_rows(filtered, cos, sin, weight, center, pixel, r_src, r_det, b * ny // parts, (b + 1) * ny // parts,
                  out)
    return out


def angle_weights(theta: np.ndarray, *, total: float) -> np.ndarray:
    """Quadrature weights for (possibly uneven) increasing angles that sum to ``total``.

    Each angle gets half the gap to each neighbour; the end angles get the
    neighbouring gap in full, as for a uniform scan whose last view is one step
    short of the end of the arc.

    Parameters
    ----------
    theta : (n_angles,) ndarray, radians, increasing
    total : float
        The sum of the weights (pi for parallel beam).

    Returns
    -------
    w : (n_angles,) float64 ndarray

    >>> angle_weights(np.linspace(0, np.pi, 4, endpoint=False), total=np.pi)
    array([0.78539816, 0.78539816, 0.78539816, 0.78539816])
    """
    theta = np.asarray(theta, dtype=float)
    if theta.size == 1:
        return np.array([total])
    gaps = np.diff(theta)
    if np.any(gaps <= 0):
        raise ValueError("angles must be strictly increasing")
    w = np.empty_like(theta)
    w[1:-1] = 0.5 * (gaps[:-1] + gaps[1:])
    w[0] = gaps[0]
    w[-1] = gaps[-1]
    return w * (total / w.sum())


def scan_arc(theta: np.ndarray) -> float:
    """The angular range a scan covers, one mean step past its last view (radians)."""
    theta = np.asarray(theta, dtype=float)
    if theta.size < 2:
        return 0.0
    return float(theta[-1] - theta[0] + (theta[-1] - theta[0]) / (theta.size - 1))


def parker_weights(beta: np.ndarray, gamma: np.ndarray, *, half_fan: float) -> np.ndarray:
    """Parker's short-scan weights in this module's geometry.

    A fan ray at source angle ``beta`` and fan angle ``gamma`` (``gamma > 0``
    towards ``+u``) is the same line as the ray at ``beta + pi - 2 gamma``,
    ``-gamma``; the weights of the two add up to one.

    Parameters
    ----------
    beta : (n_angles,) ndarray
        Source angles from the start of the scan, radians, in [0, pi + 2 half_fan].
    gamma : (n_det,) ndarray
        Fan angle of each detector column, radians.
    half_fan : float
        Half the scan's excess over pi: the scan covers ``pi + 2 half_fan``;
        at least ``max |gamma|``.

    Returns
    -------
    w : (n_angles, n_det) float64 ndarray
    """
    b = np.asarray(beta, dtype=float)[:, None]
    g = np.asarray(gamma, dtype=float)[None, :]
    d = float(half_fan)
    w = np.ones(np.broadcast(b, g).shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = np.sin(np.pi / 4 * b / (d + g)) ** 2
        fall = np.sin(np.pi / 4 * (np.pi + 2 * d - b) / (d - g)) ** 2
    w = np.where(b < 2 * (d + g), rise, w)
    w = np.where(b > np.pi + 2 * g, fall, w)
    w = np.where((b < 0) | (b > np.pi + 2 * d), 0.0, w)
    return np.nan_to_num(w, nan=0.0)


@numba.njit(cache=True, fastmath=False)
def project_parallel(image, cos, sin, center, n_det, pixel):
    """Pixel-driven parallel-beam forward projection (the back-projector's adjoint).

    Parameters
    ----------
    image : (ny, nx) float32 ndarray
        Attenuation per slice pixel.
    cos, sin : (n_angles,) float64 ndarray
    center : float
        Detector column of the rotation axis.
    n_det : int
    pixel : float
        Slice pixel size in detector pixels.

    Returns
    -------
    sinogram : (n_angles, n_det) float32 ndarray
        Line integrals in detector-pixel units, each pixel's mass split
        linearly between the two nearest detector columns.
    """
    ny, nx = image.shape
    n_angles = cos.shape[0]
    out = np.zeros((n_angles, n_det), dtype=np.float32)
    cx = (nx - 1) / 2.0
    cy = (ny - 1) / 2.0
    for k in range(n_angles):
        c = cos[k] * pixel
        sn = sin[k] * pixel
        for i in range(ny):
            for j in range(nx):
                v = image[i, j]
                if v == 0.0:
                    continue
                t = (j - cx) * c + (cy - i) * sn + center
                fl = np.floor(t)
                idx = int(fl)
                f = t - fl
                if idx >= 0 and idx < n_det:
                    out[k, idx] += v * (1.0 - f)
                if idx + 1 >= 0 and idx + 1 < n_det:
                    out[k, idx + 1] += v * f
    out *= pixel * pixel
    return out
