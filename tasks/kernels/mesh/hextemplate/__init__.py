"""The template method: an O-grid (or annulus) swept along a tubular object's spine, fitted to its surface.

The steps, one module each, in the order they run:

1. :mod:`.stations` -- the spine through section centroids and the stations along it;
2. :mod:`.sections` -- the object cut at each station, its contours, the stretch that can be swept;
3. :mod:`.caps` -- which ends are rounded, where their caps begin (the butterfly itself is built in 4);
4. :mod:`.sweep` -- the template sized to the sections, swept into hexahedra, closed by the caps;
5. :mod:`.fit` -- boundary nodes onto the surface, interior nodes carried with them, relaxed,
   then the volume kept: each station's rings set so that they enclose the voxels' own section
   area, each cap so that it holds the voxels beyond its base (the mesh keeps the voxels'
   volume, not the surface's; see ``docs/design/hexmesh-template.md``);
6. :mod:`.quality` -- the floor of the scaled Jacobian.

Every step raises :class:`ctflow.tasks.kernels.mesh.spine.SpineError` with one line
that says why the object cannot be swept. Coordinates are mm ``(x, y, z)``
relative to the volume's origin.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import hexfit, spine
from .caps import choose_caps
from .fit import fit_to_surface, keep_cap_volumes, keep_section_areas, relax
from .quality import check_floor
from .sections import cut_sections, sweepable_stretch
from .stations import spine_stations
from .sweep import choose_template, sweep_sections

__all__ = ["template_hexes"]


def template_hexes(mask: np.ndarray, verts: np.ndarray, faces: np.ndarray, *, spacing: Sequence[float],
                   element_size: float | None = None, core: float = 0.55, relax_iterations: int = 10,
                   floor: float = 0.3, origin: Sequence[float] = (0.0, 0.0, 0.0)):
    """The swept template's hexahedra of one object.

    Parameters
    ----------
    mask : (Z, Y, X) bool, the object
    verts : (V, 3) mm ``(x, y, z)``, its extracted surface (absolute: ``origin`` included)
    faces : (F, 3) triangles
    spacing, origin : (3,) mm, array-axis order ``(z, y, x)``
    element_size : mm along the spine and around the section; default a 40th of the mean circumference
    core : half-width of the O-grid's square core, in section radii
    relax_iterations : smoothing passes of interior (and, along the surface, boundary) nodes
    floor : the least scaled Jacobian an element may have

    Returns
    -------
    points : (N, 3) mm ``(x, y, z)``, absolute
    hexes : (H, 8) VTK hexahedra
    point_sets : {"end0", "end1", "surface": node ids}

    Raises
    ------
    SpineError
        one line: why the object cannot be swept.
    """
    spacing_xyz = np.asarray(spacing, float)[::-1]
    origin_xyz = np.asarray(origin, float)[::-1]
    verts = np.asarray(verts, float) - origin_xyz
    surf = hexfit.TriangleSurface(verts, np.asarray(faces, np.int64))
    stations = spine_stations(mask, spacing_xyz, element_size=element_size)
    sections, errors, areas = cut_sections(mask, stations, spacing_xyz)
    first, last, _ = sweepable_stretch(errors, areas, stations)
    caps = choose_caps(sections, areas, stations, first, last, surf)
    first = caps[0]["k"] if 0 in caps else 0
    last = caps[1]["k"] if 1 in caps else len(stations) - 1
    if last - first < 1:
        raise spine.SpineError("the object is too short between its rounded ends to sweep a template")
    sections, stations = sections[first:last + 1], stations.take(first, last)
    tpl = choose_template(sections, element_size=stations.element_size, core=core)
    block = sweep_sections(tpl, sections, stations, caps, surf, core=core)
    x = fit_to_surface(block, surf, voxel=stations.voxel)
    on_surface = block.side | block.end
    x = relax(x, block.hexes, on_surface, block.side & ~block.end, surf, iterations=relax_iterations,
              tangents=block.tangents)
    x = keep_section_areas(x, block)
    x = keep_cap_volumes(x, block, mask, spacing_xyz)
    check_floor(x, block.hexes, floor=floor, origin_xyz=origin_xyz)
    sets = {"end0": block.end_sets[0], "end1": block.end_sets[1], "surface": np.nonzero(on_surface)[0]}
    return origin_xyz + x, block.hexes, sets
