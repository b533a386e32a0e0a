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

__all__ = ["Section", "cut_sections", "sweepable_stretch"]

MIN_AREA_FRACTION = 0.5  # sections below this fraction of the median area are end caps, not sweep stations
_PROBE_ANGLES = 64  # rays on which a contour is checked to be star-shaped


@dataclass
class Section:
    """One station's cut of the object, mm in the station's plane ``(u, v)``.

    centroid : (2,) the region's centroid
    outer : (P, 2) the outer contour
    inner : (Q, 2) the hole's contour, or None
    where : the words that place it in an error message
    """

    centroid: np.ndarray
    outer: np.ndarray
    inner: np.ndarray | None
    where: str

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
            sections.append(Section(centroid, outer, inner, where))
            errors.append(None)
        except spine.SpineError as err:
            sections.append(None)
            errors.append(err)
    return sections, errors, np.asarray(areas)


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
