"""Step 1, the stations: a spine through the object and the places along it where sections are cut.

Coordinates are mm relative to the volume's origin, ``(x, y, z)`` (see
:mod:`ctflow.tasks.kernels.mesh.spine`). The spine runs through the centroids of
slabs normal to the object's principal axis (two voxels thick), is extended
straight to the voxels' own ends (the planes that bound the voxel cubes, not
the surface's extreme points: a smoothed surface bulges past a flat end, by
0.1 voxel after the surface stage's Taubin passes), and is cut into
``layers`` equal steps of about one element size. An object nearly aligned with an array axis is cut in
planes normal to that axis (the study's per-slice sections, so that flat ends
cut by the scan stay flat); any other in planes normal to the spine, with
rotation-minimising frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import spine

__all__ = ["Stations", "spine_stations"]

_ALIGNED = 0.9  # |axis . e_k| above which the sections are planes normal to the array axis k


@dataclass
class Stations:
    """Where the sections are cut, station by station.

    Attributes
    ----------
    arc : (S,) mm along the extended spine; the spine's first point is at ``start``
    start : mm (<= 0), the arc position where the spine's straight extension begins
    centres : (S, 3) mm, each section plane's origin
    samples : (S, 3) mm, where each section is sampled: the centre kept a voxel inside the ends
    tangents, normal_u, normal_v : (S, 3) each station's right-handed frame
    element_size : mm along the spine and around the section
    voxel : mm, the largest voxel spacing
    half_window : mm, half the width of the square on which a section is sampled
    """

    arc: np.ndarray
    start: float
    centres: np.ndarray
    samples: np.ndarray
    tangents: np.ndarray
    normal_u: np.ndarray
    normal_v: np.ndarray
    element_size: float
    voxel: float
    half_window: float

    def __len__(self) -> int:
        return len(self.arc)

    def where(self, k: int) -> str:
        """The words that place station ``k`` in an error message."""
        return f"section {k} of {len(self)} at {self.arc[k] - self.start:.2f} mm along the spine"

    def take(self, first: int, last: int) -> Stations:
        """The stations ``first`` to ``last``, both included."""
        sl = slice(first, last + 1)
        return Stations(self.arc[sl], self.start, self.centres[sl], self.samples[sl], self.tangents[sl],
                        self.normal_u[sl], self.normal_v[sl], self.element_size, self.voxel, self.half_window)


def slab_centroids(points: np.ndarray, centre: np.ndarray, axis: np.ndarray, *, voxel: float) -> np.ndarray:
    """Centroids ``(M, 3)`` of the voxel centres ``points (N, 3)`` in slabs two voxels thick along ``axis``."""
    along = (points - centre) @ axis
    n_slabs = max(2, int(np.ceil((along.max() - along.min()) / (2 * voxel))))
    slab = np.minimum(((along - along.min()) / (along.max() - along.min() + 1e-12) * n_slabs).astype(int),
                      n_slabs - 1)
    count = np.bincount(slab, minlength=n_slabs)
    sums = np.stack([np.bincount(slab, weights=points[:, i], minlength=n_slabs) for i in range(3)], axis=1)
    filled = count > 0
    return sums[filled] / count[filled, None]


def extended_points(line: spine.Spine, arc) -> tuple[np.ndarray, np.ndarray]:
    """Points and tangents of the spine at ``arc`` (mm), continued straight past both of its ends."""
    arc = np.asarray(arc, float)
    t0, t1 = line.tangents(0.0), line.tangents(line.length)
    inside = np.clip(arc, 0.0, line.length)
    p = line.points(inside) + np.where(arc[:, None] < 0, arc[:, None] * t0, 0) + np.where(
        arc[:, None] > line.length, (arc - line.length)[:, None] * t1, 0)
    return p, line.tangents(inside)


def spine_stations(mask: np.ndarray, spacing_xyz: np.ndarray, *, element_size: float | None) -> Stations:
    """The stations of a tubular object.

    Parameters
    ----------
    mask : (Z, Y, X) bool, the object
    spacing_xyz : (3,) mm
    element_size : mm; default a 40th of the mean circumference

    Raises
    ------
    spine.SpineError
        when the spine folds back on itself.
    """
    voxel_centres = spine.voxel_points(mask, spacing_xyz)
    centre, axis = spine.principal_axis(voxel_centres)
    voxel = float(spacing_xyz.max())
    centroids = slab_centroids(voxel_centres, centre, axis, voxel=voxel)
    line = spine.fit_spine(centroids, tolerance=0.5 * float(spacing_xyz.min()))
    if np.min(line.tangents(np.linspace(0, line.length, 200)) @ axis) < 0.2:
        raise spine.SpineError("the spine folds back on itself")
    # extend the spine to the voxels' own ends: the furthest reach of their cubes along the end tangents
    p0, t0 = line.points(0.0), line.tangents(0.0)
    p1, t1 = line.points(line.length), line.tangents(line.length)
    start = min(-_reach(voxel_centres, p0, -t0, spacing_xyz), 0.0)
    beyond = max(_reach(voxel_centres, p1, t1, spacing_xyz), 0.0)
    total = line.length + beyond - start
    # the sampling window: the widest voxel's distance from the axis, the spine's sway, 3 voxels
    d = voxel_centres - centre
    off_axis = np.sqrt(np.maximum((d ** 2).sum(1) - (d @ axis) ** 2, 0))
    sway = np.sqrt(np.maximum(((centroids - centre) ** 2).sum(1) - ((centroids - centre) @ axis) ** 2, 0)).max()
    half_window = float(off_axis.max() + sway + 3 * voxel)
    mean_radius = float(np.sqrt(mask.sum() * np.prod(spacing_xyz) / np.pi / max(total, voxel)))
    h = float(element_size) if element_size else 2 * np.pi * mean_radius / 40
    k_axis = int(np.argmax(np.abs(axis)))
    if abs(axis[k_axis]) > _ALIGNED:
        arc, centres, samples, tangents, nu, nv = _axis_planes(line, voxel_centres, spacing_xyz, k_axis, start,
                                                               total, h, voxel)
    else:
        layers = max(2, int(round(total / h)))
        arc = start + np.linspace(0, total, layers + 1)
        samples, tangents = extended_points(line, np.clip(arc, start + voxel, start + total - voxel))
        centres, _ = extended_points(line, arc)
        nu, nv = spine.rotation_minimising_frames(samples, tangents)
    return Stations(arc, start, centres, samples, tangents, nu, nv, h, voxel, half_window)


def _reach(points: np.ndarray, origin: np.ndarray, direction: np.ndarray, spacing_xyz: np.ndarray) -> float:
    """How far beyond ``origin`` along the unit ``direction`` the voxel cubes centred at ``points`` reach, mm."""
    return float(np.max((points - origin) @ direction)) + 0.5 * float(np.abs(direction) @ spacing_xyz)


def _axis_planes(line, voxel_centres, spacing_xyz, k_axis, start, total, h, voxel):
    """Stations in planes normal to the array axis ``k_axis``, their centres on the extended spine."""
    e = np.eye(3)[k_axis]
    p_dense, _ = extended_points(line, np.linspace(start, start + total, 2001))
    w_dense = p_dense @ e
    if np.any(np.diff(w_dense) <= 0):
        raise spine.SpineError("the spine folds back on itself")
    half = 0.5 * float(spacing_xyz[k_axis])
    w0, w1 = float(voxel_centres[:, k_axis].min()) - half, float(voxel_centres[:, k_axis].max()) + half
    layers = max(2, int(round((w1 - w0) / h)))
    w_st = np.linspace(w0, w1, layers + 1)
    samples = _centres_on_planes(np.clip(w_st, w0 + voxel, w1 - voxel), p_dense, w_dense, k_axis)
    centres = _centres_on_planes(w_st, p_dense, w_dense, k_axis)
    tangents = np.repeat(e[None], len(w_st), axis=0)
    nu = np.repeat(np.eye(3)[(k_axis + 1) % 3][None], len(w_st), axis=0)
    nv = np.repeat(np.eye(3)[(k_axis + 2) % 3][None], len(w_st), axis=0)
    return w_st - w0 + start, centres, samples, tangents, nu, nv


def _centres_on_planes(w, p_dense, w_dense, k_axis):
    """Where the planes ``x[k_axis] = w`` cut the densely sampled spine, straight on past its ends."""
    e = np.eye(3)[k_axis]
    c = np.stack([np.interp(w, w_dense, p_dense[:, i], left=np.nan, right=np.nan)
                  if i != k_axis else w for i in range(3)], axis=1)
    for past, i0, i1 in ((w < w_dense[0], 0, 1), (w > w_dense[-1], -2, -1)):
        if past.any():
            d = p_dense[i1] - p_dense[i0]
            d = d / (d @ e)
            ref = p_dense[i0 if i0 == 0 else i1]
            c[past] = ref + (w[past] - ref @ e)[:, None] * d
    return c
