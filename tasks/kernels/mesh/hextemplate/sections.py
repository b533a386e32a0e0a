"""Step 2, the sections: the object cut at each station, its contours, and the stretch that can be swept.

A section is the mask sampled on a square in the station's plane (half a
voxel apart), its outer contour and its hole's (for a tube), each star-shaped
about the section's centroid. Sections much smaller than the median are the
rounded ends, to be closed by caps (:mod:`.caps`), not swept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import spine
from .stations import Stations

__all__ = ["Section", "cut_sections", "sweepable_stretch", "voxel_areas"]

MIN_AREA_FRACTION = 0.5  # sections below this fraction of the median area are end caps, not sweep stations
_PROBE_ANGLES = 64  # rays on which a contour is checked to be star-shaped


@dataclass
class Section:
    """One station's cut of the object, mm in the station's plane ``(u, v)``.

    centroid : (2,) the region's centroid
    outer : (P, 2) the outer contour
    inner : (Q, 2) the hole's contour, or None
    where : the words that place it in an error message
    area : mm^2, the voxels' own area in the plane (the hole excluded), see :func:`voxel_areas`
    hole_area : mm^2, the hole's area in the plane (0 without one)
    """

    centroid: np.ndarray
    outer: np.ndarray
    inner: np.ndarray | None
    where: str
    area: float = 0.0
    hole_area: float = 0.0

    def mean_radius(self, contour: np.ndarray | None = None) -> float:
        """The mean distance of a contour (default the outer one) from the centroid, mm."""
        c = self.outer if contour is None else contour
        return float(np.mean(np.hypot(*(c - self.centroid).T)))


def cut_sections(mask: np.ndarray, stations: Stations, spacing_xyz: np.ndarray):
    """The section at every station.

    Returns
    -------
    sections : list of :class:`Section` or None where the cut is not sweepable
    errors : list of :class:`spine.SpineError` or None, why a cut is not sweepable
    areas : (S,) mm^2, the area of each cut
    """
    mask_f = mask.astype(np.float32)
    step = 0.5 * float(spacing_xyz.min())
    probe = np.linspace(0, 2 * np.pi, _PROBE_ANGLES, endpoint=False)
    sections, errors, areas = [], [], []
    for k in range(len(stations)):
        where = stations.where(k)
        cut, coords = spine.sample_section(mask_f, spacing_xyz, stations.samples[k], stations.normal_u[k],
                                           stations.normal_v[k], half_width=stations.half_window, step=step)
        areas.append(float((cut > 0.5).sum()) * step ** 2)
        try:
            centroid, outer, inner = spine.section_contours(cut, coords, where=where)
            spine.star_radius(outer, centroid, probe, where=where)
            if inner is not None:
                spine.star_radius(inner, centroid, probe, where=where)
            area, hole_area = voxel_areas(cut, step=step, holes=inner is not None)
            sections.append(Section(centroid, outer, inner, where, area, hole_area))
            errors.append(None)
        except spine.SpineError as err:
            sections.append(None)
            errors.append(err)
    return sections, errors, np.asarray(areas)


def voxel_areas(cut: np.ndarray, *, step: float, holes: bool) -> tuple[float, float]:
    """The voxels' area in a section plane and the hole's, mm^2, from the sampled mask.

    Parameters
    ----------
    cut : (M, M) float, the mask linearly interpolated on a square grid ``step`` mm apart
        (:func:`spine.sample_section`), 0 around its border
    step : mm
    holes : whether the section has a hole

    The area is the sum of the interpolated values times ``step^2``, not the
    count of samples above 0.5: linear interpolation weights are a partition of
    unity, so on a plane normal to an array axis, with ``step`` a whole fraction
    of the spacing, the sum is exactly the voxels' area (the slices either side
    of the plane weighed by their distance), wherever the grid lies. The
    0.5-level contour (and the marching-cubes surface) cuts each convex voxel
    corner and so holds less: 0.08 % less at R = 10 voxels. The hole's area is
    the same sum of ``1 - cut`` over the samples below 1 that do not reach the
    border (4-connected); where the wall is too thin to part them from the
    outside, the samples of the hole's 0.5-level region are counted instead.

    Examples
    --------
    >>> cut = np.zeros((9, 9)); cut[2:7, 2:7] = 1.0; cut[4, 4] = 0.0
    >>> voxel_areas(cut, step=0.5, holes=True)
    (6.0, 0.25)
    """
    from scipy.ndimage import binary_fill_holes, label

    area = float(cut.sum()) * step ** 2
    if not holes:
        return area, 0.0
    lab, _ = label(cut < 1.0 - 1e-9)
    border = np.unique(np.r_[lab[0], lab[-1], lab[:, 0], lab[:, -1]])
    hole = (lab > 0) & ~np.isin(lab, border)
    if not hole.any():
        solid = cut > 0.5
        hole = binary_fill_holes(solid) & ~solid
    return area, float((1.0 - cut[hole]).sum()) * step ** 2


def sweepable_stretch(errors: list, areas: np.ndarray, stations: Stations) -> tuple[int, int, np.ndarray]:
    """The first and last sweepable stations, and which stations are sweepable ``(S,)`` bool.

    Raises
    ------
    spine.SpineError
        when a full-sized section is not sweepable (it branches, is not star-shaped), when
        none is, or when the object necks between its ends.
    """
    median = float(np.median(areas))
    small = areas < MIN_AREA_FRACTION * median
    valid = np.array([e is None for e in errors]) & ~small
    for k in range(len(areas)):
        if errors[k] is not None and not small[k]:
            raise errors[k]
    if not valid.any():
        raise spine.SpineError("no section of the object is large enough to sweep")
    first, last = int(np.argmax(valid)), int(len(valid) - 1 - np.argmax(valid[::-1]))
    if not valid[first:last + 1].all():
        k = first + int(np.argmin(valid[first:last + 1]))
        raise spine.SpineError(f"{stations.where(k)} holds {areas[k] / median:.0%} of the median section "
                               "area (the object necks)")
    return first, last, valid
