"""The spine of a tubular object: section centroids, a smoothing spline, rotation-minimising frames.

Coordinates are mm relative to the volume's origin, ``(x, y, z)`` order
(``x = sx * ix`` with ``ix`` the last array axis). The spine follows the
object's principal axis, so objects that are not aligned with z work too:
sections are sampled normal to it from the labels, by linear interpolation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class SpineError(ValueError):
    """The object is not a tube that a swept template can mesh (the message says why)."""


def voxel_points(mask: np.ndarray, spacing_xyz: np.ndarray) -> np.ndarray:
    """Centres of the mask's voxels, ``(N, 3)`` mm, ``(x, y, z)``."""
    k, j, i = np.nonzero(mask)
    return np.stack([i, j, k], axis=1) * spacing_xyz


def principal_axis(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid ``(3,)`` and unit principal axis ``(3,)`` (largest variance) of ``points (N, 3)``."""
    c = points.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((points - c).T))
    a = v[:, np.argmax(w)]
    # a canonical sign: the largest component positive
    return c, a * np.sign(a[np.argmax(np.abs(a))])


@dataclass
class Spine:
    """A smoothing spline by arc length. ``points(s)``/``tangents(s)`` take ``s`` in mm, ``[0, length]``."""

    tck: tuple
    length: float
    _u_of_s: tuple  # (s samples, u samples)

    def _u(self, s):
        return np.interp(s, *self._u_of_s)

    def points(self, s) -> np.ndarray:
        from scipy.interpolate import splev

        return np.stack(splev(self._u(np.asarray(s, float)), self.tck), axis=-1)

    def tangents(self, s) -> np.ndarray:
        from scipy.interpolate import splev

        d = np.stack(splev(self._u(np.asarray(s, float)), self.tck, der=1), axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


def fit_spine(centroids: np.ndarray, *, tolerance: float) -> Spine:
    """A cubic smoothing spline through ``centroids (M, 3)`` (mm, ordered along the object).

    ``tolerance`` is the RMS distance (mm) the spline may keep from the centroids.
    """
    from scipy.interpolate import splev, splprep

    c = np.asarray(centroids, float)
    if len(c) < 2:
        raise SpineError("fewer than two sections along the principal axis")
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]
    keep = np.r_[True, np.diff(chord) > 1e-9]
    c, chord = c[keep], chord[keep]
    k = 3 if len(c) > 3 else 1
    tck, _ = splprep(c.T, u=chord / chord[-1], k=k, s=len(c) * tolerance ** 2)
    u = np.linspace(0, 1, 2001)
    p = np.stack(splev(u, tck), axis=1)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    return Spine(tck=tck, length=float(s[-1]), _u_of_s=(s, u))


def rotation_minimising_frames(points: np.ndarray, tangents: np.ndarray, n0: np.ndarray | None = None):
    """Rotation-minimising frames by double reflection (Wang, Jüttler, Zheng, Liu 2008).

    Parameters
    ----------
    points, tangents : (S, 3) stations and unit tangents along the spine
    n0 : (3,) first normal (orthogonalised against the first tangent); default a stable choice

    Returns
    -------
    n1, n2 : (S, 3) unit normals with ``n1 x n2 = tangent`` (right-handed frames)
    """
    t = np.asarray(tangents, float)
    x = np.asarray(points, float)
    if n0 is None:
        n0 = np.eye(3)[np.argmin(np.abs(t[0]))]
    r = n0 - (n0 @ t[0]) * t[0]
    r /= np.linalg.norm(r)
    n1 = np.empty_like(t)
    n1[0] = r
    for i in range(len(t) - 1):
        v1 = x[i + 1] - x[i]
        c1 = v1 @ v1
        if c1 < 1e-24:
            n1[i + 1] = n1[i]
            continue
        rl = n1[i] - (2 / c1) * (v1 @ n1[i]) * v1
        tl = t[i] - (2 / c1) * (v1 @ t[i]) * v1
        v2 = t[i + 1] - tl
        c2 = v2 @ v2
        r = rl - (2 / c2) * (v2 @ rl) * v2 if c2 > 1e-24 else rl
        r = r - (r @ t[i + 1]) * t[i + 1]
        n1[i + 1] = r / np.linalg.norm(r)
    n2 = np.cross(t, n1)
    return n1, n2


def sample_section(mask_f: np.ndarray, spacing_xyz: np.ndarray, centre: np.ndarray, n1: np.ndarray,
                   n2: np.ndarray, *, half_width: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """The mask on a square grid in the plane ``centre + u n1 + v n2``.

    Parameters
    ----------
    mask_f : (Z, Y, X) float32, 1 inside
    half_width, step : mm

    Returns
    -------
    section : (M, M) float, linear interpolation of the mask (rows v, columns u)
    coords : (M,) the u (= v) coordinates of the grid, mm
    """
    from scipy.ndimage import map_coordinates

    g = np.arange(-half_width, half_width + step / 2, step)
    uu, vv = np.meshgrid(g, g)  # rows: v, columns: u
    p = centre + uu[..., None] * n1 + vv[..., None] * n2  # (M, M, 3) mm xyz
    idx = p / spacing_xyz  # (ix, iy, iz)
    sec = map_coordinates(mask_f, [idx[..., 2], idx[..., 1], idx[..., 0]], order=1, mode="constant", cval=0.0)
    return sec, g


def section_contours(section: np.ndarray, coords: np.ndarray, *, where: str):
    """The section's outer contour and its hole's, as ``(P, 2)`` (u, v) mm polygons.

    Raises :class:`SpineError` when the section has several parts (branching)
    or more than one hole, or touches the sampling window.

    Returns
    -------
    centroid : (2,) the region's centroid (u, v), mm
    outer : (P, 2)
    inner : (P, 2) or None
    """
    from skimage.measure import find_contours, label, regionprops

    step = coords[1] - coords[0]
    binary = section > 0.5
    lab = label(binary, connectivity=1)
    props = [r for r in regionprops(lab) if r.area >= 4]
    if len(props) == 0:
        raise SpineError(f"{where}: the section is empty (the spine leaves the object)")
    if len(props) > 1:
        raise SpineError(f"{where}: the section has {len(props)} separate parts (the object branches)")
    reg = props[0]
    if reg.euler_number < 0:
        raise SpineError(f"{where}: the section has {1 - reg.euler_number} holes")
    cv, cu = reg.centroid  # rows v, columns u
    centroid = np.array([coords[0] + cu * step, coords[0] + cv * step])
    conts = [c for c in find_contours(np.pad(section, 1), 0.5) if len(c) >= 4]
    polys = []
    for c in conts:
        uv = np.stack([coords[0] + (c[:, 1] - 1) * step, coords[0] + (c[:, 0] - 1) * step], axis=1)
        a = 0.5 * np.sum(uv[:-1, 0] * uv[1:, 1] - uv[1:, 0] * uv[:-1, 1])
        polys.append((abs(a), uv))
    polys.sort(key=lambda t: -t[0])
    outer = polys[0][1]
    inner = polys[1][1] if reg.euler_number == 0 and len(polys) > 1 else None
    return centroid, outer, inner


def star_radius(poly: np.ndarray, centre: np.ndarray, angles: np.ndarray, *, where: str) -> np.ndarray:
    """Radius of a star-shaped polygon about ``centre`` at ``angles`` (radians), mm.

    Raises :class:`SpineError` when a ray from the centre crosses the polygon
    more than once (the contour is not star-shaped about its centroid).
    """
    d = poly - centre
    theta = np.arctan2(d[:, 1], d[:, 0])
    r = np.hypot(d[:, 0], d[:, 1])
    dth = np.angle(np.exp(1j * np.diff(theta)))
    total = dth.sum()
    sign = np.sign(total)
    if abs(abs(total) - 2 * np.pi) > 0.1 or np.any(dth * sign < -1e-3) or r.min() < 1e-9:
        raise SpineError(f"{where}: the contour is not star-shaped about its centroid")
    th = np.unwrap(theta)
    if sign < 0:
        th, r = th[::-1], r[::-1]
    th0 = th[0]
    th = th - th0
    a = np.mod(angles - th0, 2 * np.pi)
    return np.interp(a, th, r, period=None) if th[-1] >= 2 * np.pi - 1e-9 else np.interp(
        a, np.r_[th, 2 * np.pi], np.r_[r, r[0]])
