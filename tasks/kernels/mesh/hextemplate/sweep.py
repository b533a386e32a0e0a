"""Step 3, the sweep: an O-grid (or, for a tube, an annulus) sized to the sections and swept into hexahedra.

The template's ring nodes are placed at the star radius of each station's
contour along their angle (:func:`ogrid.place_section`), and consecutive
stations are joined into hexahedra. The caps' nodes (:mod:`.caps`) follow the
swept ones in one :class:`SweptBlock`, which records for every node what the
fit (:mod:`.fit`) needs: which nodes lie on the side and the flat ends, each
swept node's station tangent, and each cap node's surface node and blend.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import hexfit, hexquality, ogrid, spine
from .caps import butterfly_cap
from .sections import Section
from .stations import Stations

__all__ = ["SweptBlock", "choose_template", "sweep_sections"]


def choose_template(sections: list[Section], *, element_size: float, core: float) -> dict:
    """The cross-section template whose elements are about ``element_size`` around and across.

    Raises
    ------
    spine.SpineError
        when some sections have a hole and others not.
    """
    holes = [s.inner is not None for s in sections]
    if any(holes) and not all(holes):
        raise spine.SpineError("the hole of the tube does not run through every section")
    r_outer = float(np.mean([s.mean_radius() for s in sections]))
    if all(holes):
        r_inner = float(np.mean([s.mean_radius(s.inner) for s in sections]))
        n_around = max(8, 4 * int(round(2 * np.pi * r_outer / element_size / 4)))
        layers = max(1, int(round((r_outer - r_inner) / element_size)))
        return ogrid.annulus_template(n_around, layers)
    n = max(2, int(round(2 * np.pi * r_outer / element_size / 4)))
    layers = max(1, int(round(r_outer * (1 - 1.15 * core) / element_size)))
    return ogrid.ogrid_template(n, layers, core=core)


def _right_handed(points: np.ndarray, hexes: np.ndarray) -> np.ndarray:
    """The hexahedra with their two faces swapped where most of them are left-handed."""
    if np.median(hexquality.scaled_jacobian(points[hexes])) < 0:
        return hexes[:, [4, 5, 6, 7, 0, 1, 2, 3]]
    return hexes


@dataclass
class SweptBlock:
    """The hexahedra before they are fitted: ``stations x template`` swept nodes, then the caps' nodes.

    Attributes
    ----------
    points : (N, 3) mm
    hexes : (H, 8) node ids
    template : the cross-section template (:mod:`ogrid`)
    n_stations : S; node ``k * T + i`` is template node ``i`` at station ``k``
    tube : whether the template is an annulus
    side : (N,) bool, nodes on the side surface (the caps' surface nodes included)
    end : (N,) bool, nodes on a flat end face
    tangents : (N, 3) the station tangent of each swept node (zero for cap nodes)
    cap_outer, cap_blend : (C,) each cap node's surface node and its weight
    cap_on_surface : (C,) bool
    end_sets : {0, 1: node ids of the end faces (the lid's outer layer for a cap)}
    areas : (S, 2) mm^2, the area each station's outer ring should enclose (the voxels' section
        and its hole) and the hole's (0 without one); see :func:`.sections.voxel_areas`
    cap_parts : {end: {"nodes", "hexes": id ranges, "centre": (3,) mm, "outward": (3,) unit}} per cap
    """

    points: np.ndarray
    hexes: np.ndarray
    template: dict
    n_stations: int
    tube: bool
    side: np.ndarray
    end: np.ndarray
    tangents: np.ndarray
    cap_outer: np.ndarray
    cap_blend: np.ndarray
    cap_on_surface: np.ndarray
    end_sets: dict
    areas: np.ndarray
    cap_parts: dict

    @property
    def n_swept(self) -> int:
        return self.n_stations * len(self.template["uv"])


def sweep_sections(tpl: dict, sections: list[Section], stations: Stations, caps: dict,
                   surf: hexfit.TriangleSurface, *, core: float) -> SweptBlock:
    """The template placed at every station, swept into hexahedra, and closed by the caps."""
    tube = tpl["kind"] == "annulus"
    if tube and caps:
        raise spine.SpineError("a tube with closed ends cannot be swept")
    theta = tpl["theta"]
    placed = np.empty((len(stations), len(tpl["uv"]), 3))
    for k, sec in enumerate(sections):
        r_outer = spine.star_radius(sec.outer, sec.centroid, theta, where=sec.where)
        r_inner = spine.star_radius(sec.inner, sec.centroid, theta, where=sec.where) if tube else None
        uv = ogrid.place_section(tpl, r_outer, r_inner) + sec.centroid
        placed[k] = stations.centres[k] + uv[:, :1] * stations.normal_u[k] + uv[:, 1:] * stations.normal_v[k]
    hexes = _right_handed(placed.reshape(-1, 3), ogrid.sweep(placed, tpl["quads"]))
    n_st, n_tpl = placed.shape[:2]
    station_of = np.repeat(np.arange(n_st), n_tpl)
    side = np.isin(np.tile(np.arange(n_tpl), n_st), np.r_[tpl["outer"], tpl["inner"]])
    end = ((station_of == 0) & (0 not in caps)) | ((station_of == n_st - 1) & (1 not in caps))
    end_sets = {0: np.nonzero(station_of == 0)[0], 1: np.nonzero(station_of == n_st - 1)[0]}
    points, hex_parts = [placed.reshape(-1, 3)], [hexes]
    cap_outer, cap_blend, cap_surface = [], [], []
    n_nodes, n_hexes, cap_parts = n_st * n_tpl, len(hexes), {}
    for e, cap in caps.items():
        k = 0 if e == 0 else n_st - 1
        c_pts, c_hex, c_outer, c_blend, c_surface, c_top = butterfly_cap(
            tpl, k * n_tpl + np.arange(n_tpl), n_nodes, cap["centre"], stations.normal_u[k],
            stations.normal_v[k], cap["dir"] * stations.tangents[k], surf,
            layers=max(1, int(round(core * cap["height"] / stations.element_size))))
        c_hex = _right_handed(np.concatenate(points + [c_pts]), c_hex)
        points.append(c_pts)
        hex_parts.append(c_hex)
        cap_outer.append(c_outer)
        cap_blend.append(c_blend)
        cap_surface.append(c_surface)
        end_sets[e] = c_top
        cap_parts[e] = {"nodes": np.arange(n_nodes, n_nodes + len(c_pts)),
                        "hexes": np.arange(n_hexes, n_hexes + len(c_hex)),
                        "centre": np.asarray(cap["centre"], float), "outward": cap["dir"] * stations.tangents[k]}
        n_nodes += len(c_pts)
        n_hexes += len(c_hex)
    n_cap = n_nodes - n_st * n_tpl
    cap_surface = np.concatenate(cap_surface) if caps else np.zeros(0, bool)
    return SweptBlock(
        points=np.concatenate(points), hexes=np.concatenate(hex_parts), template=tpl, n_stations=n_st,
        tube=tube, side=np.r_[side, cap_surface], end=np.r_[end, np.zeros(n_cap, bool)],
        tangents=np.r_[np.repeat(stations.tangents, n_tpl, axis=0), np.zeros((n_cap, 3))],
        cap_outer=np.concatenate(cap_outer) if caps else np.zeros(0, np.int64),
        cap_blend=np.concatenate(cap_blend) if caps else np.zeros(0),
        cap_on_surface=cap_surface, end_sets=end_sets,
        areas=np.array([[s.area + s.hole_area, s.hole_area] for s in sections], float), cap_parts=cap_parts)
