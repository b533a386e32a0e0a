"""Forward projectors (numba): exact line integrals of analytic bodies, and Joseph's
ray-driven projector for voxel volumes, in parallel, fan and cone beam.

Geometry (the same as :mod:`ctflow.tasks.kernels.recon.backproject`)
---------------------------------------------------------------
* World coordinates are mm. The rotation axis is the volume's z axis through
  its centre: voxel ``(k, i, j)`` of a ``(nz, ny, nx)`` volume of voxel size
  ``v`` sits at ``x = (j - (nx - 1) / 2) v``, ``y = ((ny - 1) / 2 - i) v``,
  ``z = (k - (nz - 1) / 2) v``: row 0 lies at the largest y, as in ASTRA,
  algotom and TomoPy.
* At angle ``theta`` the detector's column axis is ``u = (cos, sin, 0)`` and
  the rays run along ``d = (-sin, cos, 0)``.
* **parallel:** the ray of column ``c`` and row ``r`` passes through
  ``s u + z e_z`` with ``s = (c - center_col) pitch_col`` and
  ``z = (r - center_row) pitch_row``; a point projects to column
  ``x cos + y sin`` (in pitches) ``+ center_col``.
* **fan** (multi-slice, flat detector): the source sits at ``-R d`` and the
  detector at ``+D d``; row ``r`` is the fan in the plane
  ``z = (r - center_row) pitch_row / M`` with ``M = (R + D) / R``.
* **cone** (flat panel): the source sits at ``-R d`` (z = 0) and detector
  pixel ``(r, c)`` at ``D d + (c - center_col) pitch_col u + (r - center_row) pitch_row e_z``.

A ray is described by its origin ``o`` and unit direction ``w`` (mm); a line
integral is ``int f(o + t w) dt`` in mm.
"""

from __future__ import annotations

import math

import numba
import numpy as np

PARALLEL, FAN, CONE = 0, 1, 2
ELLIPSOID, CYLINDER, TORUS = 0, 1, 2
#: columns of a body row: type, channel, weight, label, centre (x, y, z), sizes (a, b, c), rotation (9)
BODY_FIELDS = 19


@numba.njit(cache=True, nogil=True, inline="always")
def ray(kind, cos_t, sin_t, row, col, center_row, center_col, pitch_row, pitch_col, r_src, r_det):
    """Origin (mm) and unit direction of one ray: see the module docstring."""
    ux, uy = cos_t, sin_t
    dx, dy = -sin_t, cos_t
    s = (col - center_col) * pitch_col
    zr = (row - center_row) * pitch_row
    if kind == PARALLEL:
        return s * ux, s * uy, zr, dx, dy, 0.0
    sx, sy = -r_src * dx, -r_src * dy
    px, py = r_det * dx + s * ux, r_det * dy + s * uy
    if kind == FAN:
        z0 = zr * r_src / (r_src + r_det)
        wx, wy, wz = px - sx, py - sy, 0.0
    else:
        z0 = 0.0
        wx, wy, wz = px - sx, py - sy, zr
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    return sx, sy, z0, wx / n, wy / n, wz / n


# ---------------------------------------------------------------- analytic bodies


@numba.njit(cache=True, nogil=True)
def _chord(body, ox, oy, oz, wx, wy, wz):
    """Length (mm) of the ray ``o + t w`` inside one body."""
    cx, cy, cz = ox - body[4], oy - body[5], oz - body[6]
    R = body[10:19]
    # local coordinates: rows of R are the body's axes
    lx = R[0] * cx + R[1] * cy + R[2] * cz
    ly = R[3] * cx + R[4] * cy + R[5] * cz
    lz = R[6] * cx + R[7] * cy + R[8] * cz
    vx = R[0] * wx + R[1] * wy + R[2] * wz
    vy = R[3] * wx + R[4] * wy + R[5] * wz
    vz = R[6] * wx + R[7] * wy + R[8] * wz
    kind = int(body[0])
    a, b, c = body[7], body[8], body[9]
    if kind == ELLIPSOID:
        px, py, pz = lx / a, ly / b, lz / c
        qx, qy, qz = vx / a, vy / b, vz / c
        A = qx * qx + qy * qy + qz * qz
        B = 2.0 * (px * qx + py * qy + pz * qz)
        C = px * px + py * py + pz * pz - 1.0
        disc = B * B - 4.0 * A * C
        return math.sqrt(disc) / A if disc > 0.0 else 0.0
    if kind == CYLINDER:  # radius a, half-length b, axis local z
        A = vx * vx + vy * vy
        C = lx * lx + ly * ly - a * a
        if A < 1e-18:
            if C >= 0.0:
                return 0.0
            t0, t1 = -1e300, 1e300
        else:
            B = 2.0 * (lx * vx + ly * vy)
            disc = B * B - 4.0 * A * C
            if disc <= 0.0:
                return 0.0
            sq = math.sqrt(disc)
            t0, t1 = (-B - sq) / (2.0 * A), (-B + sq) / (2.0 * A)
        if abs(vz) < 1e-18:
            if abs(lz) >= b:
                return 0.0
        else:
            s0, s1 = (-b - lz) / vz, (b - lz) / vz
            if s0 > s1:
                s0, s1 = s1, s0
            t0, t1 = max(t0, s0), min(t1, s1)
        return max(0.0, t1 - t0)
    # torus: major radius a, minor radius b, axis local z; bracket the roots of
    # the implicit function on a fine grid, then bisect each sign change
    rb = a + b
    B = lx * vx + ly * vy + lz * vz
    C = lx * lx + ly * ly + lz * lz - rb * rb
    disc = B * B - C
    if disc <= 0.0:
        return 0.0
    sq = math.sqrt(disc)
    t0, t1 = -B - sq, -B + sq
    n = int((t1 - t0) / (b / 32.0)) + 2
    h = (t1 - t0) / n
    total = 0.0
    prev_t = t0
    prev_f = _torus_f(lx + t0 * vx, ly + t0 * vy, lz + t0 * vz, a, b)
    enter = t0 if prev_f < 0.0 else 0.0
    for i in range(1, n + 1):
        t = t0 + i * h
        f = _torus_f(lx + t * vx, ly + t * vy, lz + t * vz, a, b)
        if (f < 0.0) != (prev_f < 0.0):
            lo, hi, flo = prev_t, t, prev_f
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                fm = _torus_f(lx + mid * vx, ly + mid * vy, lz + mid * vz, a, b)
                if (fm < 0.0) == (flo < 0.0):
                    lo, flo = mid, fm
                else:
                    hi = mid
            root = 0.5 * (lo + hi)
            if f < 0.0:
                enter = root
            else:
                total += root - enter
        prev_t, prev_f = t, f
    return total


@numba.njit(cache=True, nogil=True, inline="always")
def _torus_f(x, y, z, a, b):
    q = x * x + y * y + z * z + a * a - b * b
    return q * q - 4.0 * a * a * (x * x + y * y)


@numba.njit(cache=True, nogil=True)
def inside(body, x, y, z):
    """Whether the point (mm) lies inside the body."""
    cx, cy, cz = x - body[4], y - body[5], z - body[6]
    R = body[10:19]
    lx = R[0] * cx + R[1] * cy + R[2] * cz
    ly = R[3] * cx + R[4] * cy + R[5] * cz
    lz = R[6] * cx + R[7] * cy + R[8] * cz
    kind = int(body[0])
    a, b, c = body[7], body[8], body[9]
    if kind == ELLIPSOID:
        return (lx / a) ** 2 + (ly / b) ** 2 + (lz / c) ** 2 < 1.0
    if kind == CYLINDER:
        return lx * lx + ly * ly < a * a and abs(lz) < b
    return _torus_f(lx, ly, lz, a, b) < 0.0


@numba.njit(cache=True, nogil=True)
def project_bodies(bodies, n_channels, kind, cos_t, sin_t, rows, n_cols, center_row, center_col,
                   pitch_row, pitch_col, r_src, r_det):
    """Exact path lengths of every ray through analytic bodies.

    Parameters
    ----------
    bodies : (n_bodies, 19) float64 ndarray
        One body a row (see ``BODY_FIELDS``); a body adds ``weight * chord`` to
        its channel, so a hole is a body of weight -1.
    n_channels : int
    kind : int
        PARALLEL, FAN or CONE.
    cos_t, sin_t : (n_angles,) float64 ndarray
    rows : (n_rows,) int64 ndarray
        Absolute detector rows to project.
    n_cols : int
    center_row, center_col, pitch_row, pitch_col, r_src, r_det : float
        Detector geometry (pitches and distances in mm).

    Returns
    -------
    (n_angles, n_rows, n_cols, n_channels) float64 ndarray of path lengths in mm.
    """
    na, nr = cos_t.shape[0], rows.shape[0]
    out = np.zeros((na, nr, n_cols, n_channels))
    for a in range(na):
        for r in range(nr):
            for c in range(n_cols):
                ox, oy, oz, wx, wy, wz = ray(kind, cos_t[a], sin_t[a], rows[r], c, center_row, center_col,
                                             pitch_row, pitch_col, r_src, r_det)
                for b in range(bodies.shape[0]):
                    length = _chord(bodies[b], ox, oy, oz, wx, wy, wz)
                    if length > 0.0:
                        out[a, r, c, int(bodies[b, 1])] += bodies[b, 2] * length
    return out


# ---------------------------------------------------------------- voxel volumes


@numba.njit(cache=True, nogil=True)
def joseph_slices(slab, kind, cos_t, sin_t, n_cols, center_col, pitch_col, r_src, r_det, voxel, out):
    """Joseph's projector for parallel and fan beam: one ray path serves every slice.

    In parallel and (multi-slice) fan beam, the rays of one detector column
    follow the same path in every slice, so the kernel interpolates all the
    slab's slices and channels (its contiguous last axis) at each sample.

    Parameters
    ----------
    slab : (ny, nx, n_values) float32 ndarray
        Voxel values (1/mm, or a material's volume fraction) of several slices
        and channels, ``n_values = n_slices * n_channels``.
    kind : int
        PARALLEL or FAN.
    cos_t, sin_t : (n_angles,) float64 ndarray
    n_cols : int
    center_col, pitch_col, r_src, r_det : float
        Detector geometry (mm).
    voxel : float
        Voxel size, mm.
    out : (n_angles, n_cols, n_values) float32 ndarray
        Line integrals (mm times the value), written in place.
    """
    ny, nx, nv = slab.shape
    cx, cy = 0.5 * (nx - 1), 0.5 * (ny - 1)
    rad = 0.5 * max(nx, ny) + 1.0  # voxels: the circle that holds the volume's inscribed cylinder and more
    acc = np.zeros(nv, dtype=np.float32)
    for a in range(cos_t.shape[0]):
        for c in range(n_cols):
            ox, oy, _, wx, wy, _ = ray(kind, cos_t[a], sin_t[a], 0.0, c, 0.0, center_col, 1.0, pitch_col, r_src, r_det)
            oy, wy = -oy, -wy  # voxel rows run along -y (row 0 at the largest y)
            # to voxel-index coordinates
            x0, y0 = ox / voxel + cx, oy / voxel + cy
            # the ray's part inside the circle of radius ``rad`` about the centre
            px, py = x0 - cx, y0 - cy
            bb = px * wx + py * wy
            cc = px * px + py * py - rad * rad
            disc = bb * bb - cc
            acc[:] = 0.0
            if disc <= 0.0:
                out[a, c, :] = 0.0
                continue
            sq = math.sqrt(disc)
            t_in, t_out = -bb - sq, -bb + sq
            if abs(wx) >= abs(wy):
                step = voxel / abs(wx)
                lo = x0 + t_in * wx
                hi = x0 + t_out * wx
                if lo > hi:
                    lo, hi = hi, lo
                j0 = max(0, int(math.ceil(lo)))
                j1 = min(nx - 1, int(math.floor(hi)))
                slope = wy / wx
                for j in range(j0, j1 + 1):
                    y = y0 + (j - x0) * slope
                    i = int(math.floor(y))
                    f = np.float32(y - i)
                    g = np.float32(1.0) - f
                    if i >= 0 and i < ny - 1:
                        for v in range(nv):
                            acc[v] += g * slab[i, j, v] + f * slab[i + 1, j, v]
                    elif i == -1:
                        for v in range(nv):
                            acc[v] += f * slab[0, j, v]
                    elif i == ny - 1:
                        for v in range(nv):
                            acc[v] += g * slab[ny - 1, j, v]
            else:
                step = voxel / abs(wy)
                lo = y0 + t_in * wy
                hi = y0 + t_out * wy
                if lo > hi:
                    lo, hi = hi, lo
                i0 = max(0, int(math.ceil(lo)))
                i1 = min(ny - 1, int(math.floor(hi)))
                slope = wx / wy
                for i in range(i0, i1 + 1):
                    x = x0 + (i - y0) * slope
                    j = int(math.floor(x))
                    f = np.float32(x - j)
                    g = np.float32(1.0) - f
                    if j >= 0 and j < nx - 1:
                        for v in range(nv):
                            acc[v] += g * slab[i, j, v] + f * slab[i, j + 1, v]
                    elif j == -1:
                        for v in range(nv):
                            acc[v] += f * slab[i, 0, v]
                    elif j == nx - 1:
                        for v in range(nv):
                            acc[v] += g * slab[i, nx - 1, v]
            s32 = np.float32(step)
            for v in range(nv):
                out[a, c, v] = acc[v] * s32
    return out


@numba.njit(cache=True, nogil=True)
def joseph_cone(slab, z0, nz, cos_t, sin_t, rows, n_cols, center_row, center_col, pitch_row, pitch_col,
                r_src, r_det, voxel, out):
    """Joseph's projector for cone beam (bilinear in the minor axis and z).

    Parameters
    ----------
    slab : (ny, nx, n_slices, n_channels) float32 ndarray
        Slices ``z0 .. z0 + n_slices`` of an ``nz``-slice volume.
    z0, nz : int
    cos_t, sin_t : (n_angles,) float64 ndarray
    rows : (n_rows,) int64 ndarray
        Absolute detector rows to project; their rays must stay inside the slab
        (zero is assumed outside it).
    n_cols, center_row, center_col, pitch_row, pitch_col, r_src, r_det, voxel
        Detector geometry (mm) and voxel size (mm).
    out : (n_angles, n_rows, n_cols, n_channels) float32 ndarray
        Line integrals, written in place.
    """
    ny, nx, ns, nk = slab.shape
    cx, cy, cz = 0.5 * (nx - 1), 0.5 * (ny - 1), 0.5 * (nz - 1) - z0
    rad = 0.5 * max(nx, ny) + 1.0
    acc = np.zeros(nk)
    for a in range(cos_t.shape[0]):
        for r in range(rows.shape[0]):
            for c in range(n_cols):
                ox, oy, oz, wx, wy, wz = ray(CONE, cos_t[a], sin_t[a], rows[r], c, center_row, center_col,
                                             pitch_row, pitch_col, r_src, r_det)
                oy, wy = -oy, -wy  # voxel rows run along -y (row 0 at the largest y)
                x0, y0, zz0 = ox / voxel + cx, oy / voxel + cy, oz / voxel + cz
                h = math.sqrt(wx * wx + wy * wy)
                ex, ey = wx / h, wy / h  # in-plane unit direction
                px, py = x0 - cx, y0 - cy
                bb = px * ex + py * ey
                cc = px * px + py * py - rad * rad
                disc = bb * bb - cc
                acc[:] = 0.0
                if disc > 0.0:
                    sq = math.sqrt(disc)
                    t_in, t_out = -bb - sq, -bb + sq  # in-plane distance, voxels
                    major_x = abs(ex) >= abs(ey)
                    e_major = ex if major_x else ey
                    m0 = x0 if major_x else y0
                    lo, hi = m0 + t_in * e_major, m0 + t_out * e_major
                    if lo > hi:
                        lo, hi = hi, lo
                    n_major = nx if major_x else ny
                    n_minor = ny if major_x else nx
                    k0 = max(0, int(math.ceil(lo)))
                    k1 = min(n_major - 1, int(math.floor(hi)))
                    for k in range(k0, k1 + 1):
                        t = (k - m0) / e_major  # in-plane distance from the origin
                        minor = (y0 + t * ey) if major_x else (x0 + t * ex)
                        zz = zz0 + t * (wz / h)
                        i = int(math.floor(minor))
                        iz = int(math.floor(zz))
                        f = minor - i
                        fz = zz - iz
                        for di in range(2):
                            ii = i + di
                            if ii < 0 or ii >= n_minor:
                                continue
                            wi = f if di == 1 else 1.0 - f
                            for dz in range(2):
                                kz = iz + dz
                                if kz < 0 or kz >= ns:
                                    continue
                                wgt = wi * (fz if dz == 1 else 1.0 - fz)
                                if major_x:
                                    for m in range(nk):
                                        acc[m] += wgt * slab[ii, k, kz, m]
                                else:
                                    for m in range(nk):
                                        acc[m] += wgt * slab[k, ii, kz, m]
                    step = voxel / (abs(e_major) * h)
                    for m in range(nk):
                        out[a, r, c, m] = acc[m] * step
                else:
                    for m in range(nk):
                        out[a, r, c, m] = 0.0
    return out


def cone_slab_range(rows_lo: int, rows_hi: int, *, nz: int, center_row: float, pitch_row: float,
                    r_src: float, r_det: float, voxel: float, radius_mm: float) -> tuple[int, int]:
    """The slices ``[z_lo, z_hi)`` that the cone-beam rays of rows ``[rows_lo, rows_hi)`` cross.

    The rays cross the cylinder of radius ``radius_mm`` at in-plane distances
    from the source between ``R - radius`` and ``R + radius``.
    """
    zs = []
    for r in (rows_lo, rows_hi - 1):
        z_det = (r - center_row) * pitch_row
        for d in (r_src - radius_mm, r_src + radius_mm):
            zs.append(z_det * d / (r_src + r_det))
    cz = 0.5 * (nz - 1)
    lo = int(math.floor(min(zs) / voxel + cz)) - 1
    hi = int(math.ceil(max(zs) / voxel + cz)) + 2
    return max(0, lo), min(nz, hi)
