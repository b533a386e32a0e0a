"""Exact line integrals of ellipses and spheres, in ctflow's reconstruction geometry.

Geometry (see ``ctflow.tasks.kernels.recon.backproject``): pixel ``(i, j)`` of an
``(n, n)`` slice is at ``x = j - (n - 1) / 2``, ``y = (n - 1) / 2 - i`` (row 0 at the
largest y, as in ASTRA); the
parallel projection at angle ``theta`` integrates along ``(-sin, cos)`` and
lands at ``t = x cos + y sin``; a fan source sits at ``-R (-sin, cos)``.
No projector is involved, so reconstructions compared with these have no
inverse crime.
"""

from __future__ import annotations

import numpy as np

# (mu, x0, y0, a, b, phi): a small asymmetric phantom, in units of the half width
ELLIPSES = [
    (1.0, 0.0, 0.0, 0.69, 0.92, 0.0),
    (-0.6, 0.0, -0.0184, 0.6624, 0.874, 0.0),
    (0.4, 0.22, 0.0, 0.11, 0.31, -18.0),
    (0.3, -0.22, 0.0, 0.16, 0.41, 18.0),
    (0.2, 0.0, 0.35, 0.21, 0.25, 0.0),
    (0.25, 0.3, -0.5, 0.08, 0.08, 0.0),
]


def scaled(ellipses, half_width):
    return [(m, x * half_width, y * half_width, a * half_width, b * half_width, p)
            for m, x, y, a, b, p in ellipses]


def ellipse_projection(theta, t, ellipses):
    """Parallel line integrals at angles ``theta`` (K,) and offsets ``t`` (..., broadcast)."""
    theta = np.asarray(theta, dtype=float)
    t = np.asarray(t, dtype=float)
    out = np.zeros(np.broadcast(theta, t).shape)
    for mu, x0, y0, a, b, phi in ellipses:
        ph = np.radians(phi)
        tt = t - (x0 * np.cos(theta) + y0 * np.sin(theta))
        th = theta - ph
        a2 = (a * np.cos(th)) ** 2 + (b * np.sin(th)) ** 2
        inside = tt**2 < a2
        val = np.where(inside, 2 * mu * a * b / a2 * np.sqrt(np.clip(a2 - tt**2, 0, None)), 0.0)
        out += val
    return out


def ellipse_image(n, ellipses, *, supersample=4):
    """The phantom on an (n, n) grid, area-averaged over ``supersample**2`` points per pixel."""
    s = supersample
    off = (np.arange(s) + 0.5) / s - 0.5
    c = np.arange(n) - (n - 1) / 2
    x = (c[None, :, None, None] + off[None, None, None, :])
    y = (-c[:, None, None, None] + off[None, None, :, None])  # row 0 at the largest y
    img = np.zeros((n, n, s, s))
    for mu, x0, y0, a, b, phi in ellipses:
        ph = np.radians(phi)
        dx, dy = x - x0, y - y0
        u = dx * np.cos(ph) + dy * np.sin(ph)
        v = -dx * np.sin(ph) + dy * np.cos(ph)
        img += mu * ((u / a) ** 2 + (v / b) ** 2 <= 1)
    return img.mean(axis=(2, 3))


def parallel_sinogram(theta, n_det, ellipses, *, center=None):
    """(K, n_det) exact parallel-beam sinogram; columns at ``t = col - center``."""
    center = (n_det - 1) / 2 if center is None else center
    t = np.arange(n_det) - center
    return ellipse_projection(np.asarray(theta)[:, None], t[None, :], ellipses)


def fan_sinogram(theta, n_det, ellipses, *, r_src, r_det, center=None):
    """(K, n_det) exact flat-detector fan-beam sinogram."""
    center = (n_det - 1) / 2 if center is None else center
    u = np.arange(n_det) - center
    gamma = np.arctan(u / (r_src + r_det))
    phi = np.asarray(theta)[:, None] - gamma[None, :]
    t = r_src * np.sin(gamma)[None, :]
    return ellipse_projection(phi, np.broadcast_to(t, phi.shape), ellipses)


def cone_sphere_projections(theta, n_rows, n_det, spheres, *, r_src, r_det):
    """(K, n_rows, n_det) exact cone-beam line integrals through spheres (mu, x, y, z, r)."""
    theta = np.asarray(theta, dtype=float)
    u = np.arange(n_det) - (n_det - 1) / 2
    v = np.arange(n_rows) - (n_rows - 1) / 2
    out = np.zeros((theta.size, n_rows, n_det))
    for k, th in enumerate(theta):
        uhat = np.array([np.cos(th), np.sin(th), 0.0])
        dhat = np.array([-np.sin(th), np.cos(th), 0.0])
        src = -r_src * dhat
        pts = (r_det * dhat)[None, None, :] + u[None, :, None] * uhat + v[:, None, None] * np.array([0, 0, 1.0])
        e = pts - src
        e /= np.linalg.norm(e, axis=-1, keepdims=True)
        for mu, x0, y0, z0, r in spheres:
            w = np.array([x0, y0, z0]) - src
            proj = e @ w
            d2 = (w @ w) - proj**2
            out[k] += np.where(d2 < r * r, 2 * mu * np.sqrt(np.clip(r * r - d2, 0, None)), 0.0)
    return out
