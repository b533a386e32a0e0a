"""All-hex volume meshes of labelled objects: a swept O-grid template, or smoothed voxels.

``method = "template"`` (the study's way, for tubular parts): a spine through
the centroids of sections normal to the object's principal axis (a smoothing
spline by arc length, with rotation-minimising frames), an O-grid ("butterfly")
quad section -- or an annulus for tubes -- scaled to each station's contour and
swept into hexahedra, boundary nodes projected to the closest points of the
extracted surface's triangles, interior nodes moved with them (transfinite
blending along each radial line) and relaxed. Where an object cannot be
swept (it branches, a contour is not star-shaped about its centroid, or the
spine folds) the stage fails with one line that says why and suggests
``method = "voxel"``.

``method = "voxel"``: one C3D8 per voxel, or per ``coarsen``-cube block by
majority; labels share nodes at their interfaces; hierarchical Taubin
smoothing of outer surfaces and interfaces with local back-off, so that every
element keeps ``min_scaled_jacobian`` in mm (see :mod:`ctflow.tasks.kernels.mesh.voxelhex`).

Both are repaired below the floor (:mod:`ctflow.tasks.kernels.mesh.hexrepair`); a mesh
still below it fails in one line (count, worst, labels, box in mm, what to try), or
with ``on_low_quality = "warn"`` is written with the line in its metrics' ``warnings``.

Output ``mesh/hex``: one mesh ``hex`` (VTK hexahedra, points in mm ``(x, y, z)``
like the surface: ``x = origin_x + sx * ix``) with cell data ``label``,
``scaled_jacobian``, ``edge_ratio``, ``skew``; point sets ``end0``, ``end1``
(the spine's end faces; for voxels the bounding-box faces across the longest
extent), ``surface`` (outer boundary), and for voxels ``xmin`` ... ``zmax``;
cell sets ``label-<id>``. Exports: ``.vtu`` (stored), ``.xdmf``, and an
Abaqus ``.inp`` that CalculiX ``ccx`` reads as it is (C3D8, ``.12e``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from ctflow import Params, StageContext, Task
from ctflow.errors import StageError

from ._lazy import lazy_module
from .kernels.mesh import abaqus, hexquality, hexrepair, hextemplate, spine
from .kernels.mesh.hexquality import boundary_faces, euler_characteristic

voxelhex = lazy_module("ctflow.tasks.kernels.mesh.voxelhex")

__all__ = ["voxel_mesh", "template_mesh", "HexmeshError", "task"]


class HexmeshError(StageError):
    """A mesh that cannot be made as asked; the message says why and what to try."""


# ----------------------------------------------------------------- helpers


def _finish(points_mm: np.ndarray, hexes: np.ndarray, cell_label: np.ndarray, point_sets: dict) -> meshio.Mesh:  # noqa: F821
    import meshio

    q = hexquality.quality(points_mm[hexes])
    cell_sets = {f"label-{int(v)}": [np.nonzero(cell_label == v)[0].astype(np.int64)] for v in np.unique(cell_label)}
    mesh = meshio.Mesh(points_mm, [("hexahedron", hexes.astype(np.int64))],
                       cell_data={"label": [cell_label.astype(np.int64)],
                                  "scaled_jacobian": [q["scaled_jacobian"]], "edge_ratio": [q["edge_ratio"]],
                                  "skew": [q["skew"]]},
                       point_sets={k: np.asarray(v, np.int64) for k, v in point_sets.items()},
                       cell_sets=cell_sets)
    return mesh


def mesh_report(mesh, *, floor: float) -> dict:
    """The sidecar figures of a hex mesh: quality, counts, volume per label (mm^3), Euler characteristics."""
    hexes = mesh.cells_dict["hexahedron"]
    lab = mesh.cell_data["label"][0]
    vol = hexquality.hex_volume(mesh.points[hexes])
    per_label = {}
    for v in np.unique(lab):
        sel = lab == v
        per_label[f"label-{int(v)}"] = {"elements": int(sel.sum()), "volume_mm3": float(vol[sel].sum()),
                                        "euler_boundary": euler_characteristic(boundary_faces(hexes[sel]))}
    return {"scaled_jacobian": hexquality.summary(mesh.cell_data["scaled_jacobian"][0], floor=floor),
            "edge_ratio_max": float(mesh.cell_data["edge_ratio"][0].max()),
            "skew_max": float(mesh.cell_data["skew"][0].max()),
            "elements": int(len(hexes)), "nodes": int(len(mesh.points)),
            "volume_mm3": float(vol.sum()), "labels": per_label,
            "euler_boundary": euler_characteristic(boundary_faces(hexes)),
            "point_sets": {k: int(len(v)) for k, v in mesh.point_sets.items()}}


def _default_include(labels: np.ndarray) -> list[int]:
    return [int(v) for v in np.unique(labels) if v > 1]


# ----------------------------------------------------------------- voxel method


def voxel_mesh(
    labels: np.ndarray,
    *,
    spacing: Sequence[float],
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    include: Sequence[int] | None = None,
    coarsen: int = 1,
    smoothing: str = "taubin",
    iterations: int = 20,
    pin: Sequence[str] = (),
    flat_width: int = 8,
    min_scaled_jacobian: float = 0.3,
):
    """One hexahedron per voxel (or block), shared nodes between labels, smoothed boundaries.

    Parameters
    ----------
    labels : (Z, Y, X) integer array
        0 air, 1 the envelope, 2+ objects.
    spacing, origin : (3,) floats, mm, array-axis order ``(z, y, x)``
    include : labels to mesh; default all but 0 and 1
    coarsen : voxels per element edge (a block's label is its majority)
    smoothing : ``"taubin"``, ``"laplace"`` or ``"none"``
    iterations : smoothing passes
    pin : names of node sets that must not move (``"zmin"``, ``"end1"``, ...)
    flat_width : flat voxel faces at least this many elements wide stay flat (0: off)
    min_scaled_jacobian : the floor that every element keeps after smoothing, in mm: the back-off measures
        it on the scaled points, and :func:`~ctflow.tasks.kernels.mesh.hexrepair.repair` then backs off towards
        the voxel grid (SJ 1) wherever an element is still below it

    Returns
    -------
    meshio.Mesh
        ``hexahedron`` cells, points in mm ``(x, y, z)``, cell data and sets as
        described in the module docstring.

    Examples
    --------
    >>> lab = np.zeros((4, 4, 4), np.uint32); lab[1:3, 1:3, 1:3] = 2
    >>> m = voxel_mesh(lab, spacing=(1, 1, 1), smoothing="none")
    >>> m.cells_dict["hexahedron"].shape, len(m.points)
    ((8, 8), 27)
    """
    lab = np.asarray(labels)
    if lab.ndim != 3:
        raise ValueError(f"labels must be (Z, Y, X); got shape {lab.shape}")
    include = _default_include(lab) if include is None else [int(v) for v in include]
    el = voxelhex.block_labels(lab, include=include, coarsen=coarsen)
    if not el.any():
        raise HexmeshError(f"no voxels of labels {include} to mesh (present: {np.unique(lab).tolist()})")
    pts, hexes, cell_label, cell_index = voxelhex.hex_grid(el, coarsen=coarsen)
    quads = voxelhex.boundary_quads(el, hexes, cell_index)
    pos = np.rint((pts + 0.5) / coarsen).astype(np.int64)
    sets: dict[str, np.ndarray] = {}
    for a, name in enumerate("xyz"):
        sets[f"{name}min"] = np.nonzero(pos[:, a] == pos[:, a].min())[0]
        sets[f"{name}max"] = np.nonzero(pos[:, a] == pos[:, a].max())[0]
    long_axis = int(np.argmax(np.ptp(pos, axis=0)))
    sets["end0"] = sets[f"{'xyz'[long_axis]}min"]
    sets["end1"] = sets[f"{'xyz'[long_axis]}max"]
    sets["surface"] = np.unique(quads["quads"][quads["kind"] == 0])
    unknown = [p for p in pin if p not in sets]
    if unknown:
        raise ValueError(f"pin names unknown node sets {unknown}; known: {', '.join(sorted(sets))}")
    pinned = np.unique(np.concatenate([sets[p] for p in pin])) if pin else np.zeros(0, np.int64)
    sp = np.asarray(spacing, float)[::-1]
    org = np.asarray(origin, float)[::-1]
    smoothed, _info = voxelhex.smooth_voxel_mesh(pts, hexes, quads, iterations=iterations, method=smoothing,
                                                 pinned=pinned, flat_width=flat_width,
                                                 min_scaled_jacobian=min_scaled_jacobian, spacing=sp)
    points, _repaired = hexrepair.repair(org + smoothed * sp, hexes, floor=min_scaled_jacobian,
                                         reference=org + pts * sp, fixed=np.isin(np.arange(len(pts)), pinned))
    return _finish(points, hexes, cell_label, sets)


# ----------------------------------------------------------------- template method


def _surface_arrays(surface) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(surface, tuple):
        return np.asarray(surface[0], float), np.asarray(surface[1], np.int64)
    return np.asarray(surface.points, float), np.asarray(surface.cells_dict["triangle"], np.int64)


def template_mesh(
    labels: np.ndarray,
    surface,
    *,
    spacing: Sequence[float],
    label: int,
    element_size: float | None = None,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    core: float = 0.55,
    relax_iterations: int = 10,
    min_scaled_jacobian: float = 0.3,
    on_low_quality: Literal["error", "warn"] = "error",
):
    """The study's template mesh of one tubular label: an O-grid swept along its spine.

    Parameters
    ----------
    labels : (Z, Y, X) integer array
    surface : meshio.Mesh with ``triangle`` cells, or ``(verts (V, 3), faces (F, 3))``
        The label's extracted surface, mm ``(x, y, z)`` (same convention as the points here).
    spacing, origin : (3,) floats, mm, array-axis order ``(z, y, x)``
    label : the label to mesh
    element_size : mm along the spine and around the section; default a 40th of the
        mean circumference
    core : half-width of the O-grid's square core, in section radii
    relax_iterations : smoothing passes of interior (and, along the surface, boundary) nodes
    min_scaled_jacobian : the floor; elements below it are repaired (interior nodes moved,
        :func:`~ctflow.tasks.kernels.mesh.hexrepair.repair`; the surface nodes stay on the surface)
    on_low_quality : ``"error"``: a mesh that still misses the floor is an error; ``"warn"``: it is returned

    Returns
    -------
    meshio.Mesh with ``hexahedron`` cells (see the module docstring)

    Raises
    ------
    HexmeshError
        one line: why the object cannot be swept, or which elements miss the floor, suggesting
        ``method = "voxel"``.
    """
    try:
        mesh = _template_mesh(np.asarray(labels), surface, spacing=spacing, label=int(label),
                              element_size=element_size, origin=origin, core=core,
                              relax_iterations=relax_iterations, floor=min_scaled_jacobian)
    except spine.SpineError as e:
        raise HexmeshError(f"label {label}: cannot sweep a template: {e}; use method = \"voxel\" "
                           "or split the label into tubular parts") from e
    low = low_quality(mesh, floor=min_scaled_jacobian)
    if low and on_low_quality == "error":
        raise HexmeshError(f"label {label}: the swept template has {low}; {TEMPLATE_HINT}")
    return mesh


def _template_mesh(labels, surface, *, spacing, label, element_size, origin, core, relax_iterations, floor):
    mask = labels == label
    if not mask.any():
        raise HexmeshError(f"label {label} is not in the labels (present: {np.unique(labels).tolist()})")
    verts, faces = _surface_arrays(surface)
    # the template's own floor is off (-1): the floor is held here, after the repair
    points, hexes, sets = hextemplate.template_hexes(mask, verts, faces, spacing=spacing, origin=origin,
                                                     element_size=element_size, core=core,
                                                     relax_iterations=relax_iterations, floor=-1.0)
    fixed = np.isin(np.arange(len(points)), sets["surface"])  # the surface nodes stay on the surface
    points, _repaired = hexrepair.repair(points, hexes, floor=floor, fixed=fixed)
    return _finish(points, hexes, np.full(len(hexes), label, np.int64), sets)


TEMPLATE_HINT = "try a larger element_size, a lower min_scaled_jacobian or method = \"voxel\""
VOXEL_HINT = "try fewer smoothing.iterations, fewer pin sets or a lower min_scaled_jacobian"


def low_quality(mesh, *, floor: float) -> str | None:
    """One line on the mesh's elements below ``floor`` (count, worst, labels, box in mm), or None."""
    return hexrepair.low_quality_line(mesh.points, mesh.cells_dict["hexahedron"],
                                      mesh.cell_data["scaled_jacobian"][0], floor=floor,
                                      labels=mesh.cell_data["label"][0])


# ----------------------------------------------------------------- the stage


class Smoothing(Params):
    method: Literal["taubin", "laplace", "none"] = Field(
        "taubin", description="'taubin' (keeps the volume), 'laplace' (shrinks) or 'none' (the voxel grid)")
    iterations: int = Field(20, ge=0, le=1000, description="smoothing passes")


class HexmeshParams(Params):
    method: Literal["template", "voxel"] = Field("voxel", description="swept template or smoothed voxels")
    include: list[int] | None = Field(None, description="labels to mesh; default all but 0 and 1")
    element_size: float | None = Field(None, gt=0, description="template: mm along the spine and around")
    section: Literal["ogrid"] = Field("ogrid", description="template: the cross-section (annulus for tubes)")
    coarsen: int = Field(1, ge=1, le=16, description="voxel: voxels per element edge")
    smoothing: Smoothing = Field(Smoothing(), description="voxel: how the mesh's boundary nodes are smoothed")
    pin: list[str] = Field(default_factory=list, description="voxel: node sets that stay put")
    flat_width: int = Field(8, ge=0, description="voxel: flat faces this many elements wide stay flat")
    min_scaled_jacobian: float = Field(0.3, gt=-1, lt=1, description="the quality floor (scaled Jacobian, in mm)")
    on_low_quality: Literal["error", "warn"] = Field(
        "error", description="a mesh that misses the floor after repair: fail, or write it with a warning")


def _merge(meshes: list):
    """Concatenate meshes (no shared nodes), their sets and cell data."""
    import meshio

    if len(meshes) == 1:
        return meshes[0]
    off_p = np.cumsum([0] + [len(m.points) for m in meshes])
    off_c = np.cumsum([0] + [len(m.cells_dict["hexahedron"]) for m in meshes])
    ps: dict[str, list] = {}
    cs: dict[str, list] = {}
    for m, op, oc in zip(meshes, off_p, off_c, strict=False):
        for k, v in m.point_sets.items():
            ps.setdefault(k, []).append(np.asarray(v) + op)
        for k, v in m.cell_sets.items():
            cs.setdefault(k, []).append(np.asarray(v[0]) + oc)
    hexes = np.concatenate([m.cells_dict["hexahedron"] + op for m, op in zip(meshes, off_p, strict=False)])
    return meshio.Mesh(np.concatenate([m.points for m in meshes]), [("hexahedron", hexes)],
                       cell_data={k: [np.concatenate([m.cell_data[k][0] for m in meshes])]
                                  for k in ("label", "scaled_jacobian", "edge_ratio", "skew")},
                       point_sets={k: np.concatenate(v) for k, v in ps.items()},
                       cell_sets={k: [np.concatenate(v)] for k, v in cs.items()})


def run(ctx: StageContext):
    p: HexmeshParams = ctx.params
    art = ctx.input("labels")
    labels_da = art.array("labels") if "labels" in set(art.group().array_keys()) else art.array()
    (labels,) = ctx.compute([labels_da], label="labels")
    attrs = dict(art.group().attrs)
    spacing = [float(s) for s in attrs.get("spacing_mm", (1.0, 1.0, 1.0))]
    origin = [float(o) for o in attrs.get("origin_mm", (0.0, 0.0, 0.0))]
    include = p.include if p.include is not None else _default_include(labels)
    where = f"stage {ctx.stage!r}"
    if p.method == "voxel":
        mesh = voxel_mesh(labels, spacing=spacing, origin=origin, include=include, coarsen=p.coarsen,
                          smoothing=p.smoothing.method, iterations=p.smoothing.iterations, pin=p.pin,
                          flat_width=p.flat_width, min_scaled_jacobian=p.min_scaled_jacobian)
    else:
        if "surface" not in ctx.inputs:
            raise HexmeshError(f"{where}: method = \"template\" needs a surface input "
                               "(inputs = {{ labels = ..., surface = ... }}); or use method = \"voxel\"")
        surfaces = ctx.input("surface").open()
        if not isinstance(surfaces, Mapping):
            surfaces = {f"label-{include[0]}": surfaces} if len(include) == 1 else {}
        meshes = []
        for lab in include:
            name = f"label-{lab}"
            if name not in surfaces:
                raise HexmeshError(f"{where}: the surface input has no mesh {name!r}; it has "
                                   f"{', '.join(sorted(surfaces))}")
            try:
                meshes.append(template_mesh(labels, surfaces[name], spacing=spacing, origin=origin, label=lab,
                                            element_size=p.element_size, on_low_quality="warn",
                                            min_scaled_jacobian=p.min_scaled_jacobian))
            except HexmeshError as e:
                raise HexmeshError(f"{where}: {e}") from e
        mesh = _merge(meshes)
    low = low_quality(mesh, floor=p.min_scaled_jacobian)
    hint = VOXEL_HINT if p.method == "voxel" else TEMPLATE_HINT
    if low and p.on_low_quality == "error":
        raise ctx.fail(f"{low} after repair; {hint}, or on_low_quality = \"warn\" to write it",
                       key="min_scaled_jacobian")
    report = mesh_report(mesh, floor=p.min_scaled_jacobian)
    report.update({"method": p.method, "include": include, "spacing_mm": spacing, "origin_mm": origin,
                   "convention": "points in mm, (x, y, z) = origin + spacing * (ix, iy, iz); VTK hexahedra"})
    ctx.write_meshes({"hex": mesh}, report, ext=".vtu")
    sj = report["scaled_jacobian"]
    return {"elements": report["elements"], "nodes": report["nodes"], "min_scaled_jacobian": sj["min"],
            "scaled_jacobian_floor": sj["floor"], "elements_below_floor": sj["below_floor"],
            **({"warnings": [f"{low} (on_low_quality = \"warn\"); {hint}"]} if low else {})}


# ----------------------------------------------------------------- exports


def _open_hex(entry_dir):
    from ctflow import artifacts

    meshes = artifacts.open_meshes(entry_dir)
    return meshes["hex"] if "hex" in meshes else next(iter(meshes.values()))


def export_inp(entry_dir, out) -> list[Path]:
    """The hex mesh as an Abaqus/CalculiX deck (C3D8, ``.12e``, ``*NSET``/``*ELSET``)."""
    mesh = _open_hex(entry_dir)
    cell_sets = {k: v[0] for k, v in mesh.cell_sets.items() if len(v)}
    return [abaqus.write_inp(out, mesh.points, mesh.cells_dict["hexahedron"], point_sets=mesh.point_sets,
                             cell_sets=cell_sets)]


def export_xdmf(entry_dir, out) -> list[Path]:
    """The hex mesh as XDMF with its cell data (sets are in the .inp and the store)."""
    import meshio

    mesh = _open_hex(entry_dir)
    plain = meshio.Mesh(mesh.points, mesh.cells, cell_data={k: list(v) for k, v in mesh.cell_data.items()})
    meshio.write(out, plain)
    return [Path(out)]


task = Task(
    name="hexmesh",
    version="2",
    params=HexmeshParams,
    inputs={"labels": "zarr/labels", "surface": "mesh/surface"},
    optional_inputs=("surface",),
    output="mesh/hex",
    run=run,
    libraries=("numpy", "scipy", "scikit-image", "numba", "meshio"),
    exporters={".inp": export_inp, ".xdmf": export_xdmf},
    headline=("elements", "min_scaled_jacobian", "scaled_jacobian_floor", "elements_below_floor"),
    opens={"ParaView (scaled Jacobian)": "meshes/hex.vtu"},
    uses_chunks=False,
    quality_fields=("scaled_jacobian",),
    description="all-hex meshes: a swept O-grid template along a spine, or smoothed voxels",
)
