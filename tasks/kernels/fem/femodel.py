"""The finite-element model shared by both solvers: materials, loads and their checks.

A model is the mesh (``points`` (P, 3) in mm, ``cells`` (C, 8) hexahedra in
VTK/Abaqus order), one Young's modulus, Poisson ratio and density per element,
and the prescribed degrees of freedom and nodal forces. Units are consistent
for mm, N, MPa and tonnes: forces in N, stiffness in N/mm, stress in MPa;
densities are given in g/cm³ and converted to t/mm³ (× 1e-9) for the solvers.

Everything that can be wrong with a model (an unknown or empty node set, a
degree of freedom prescribed twice, a part that can move as a rigid body or
that carries no load between the fixed and the loaded nodes) is found here,
before any solve, and reported as one :class:`FEModelError` (see docs/design/fem-checks.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from ctflow import Params
from ctflow.errors import ModelError

Axis = Literal["x", "y", "z"]
AXES = {"x": 0, "y": 1, "z": 2}
G_PER_CM3_TO_T_PER_MM3 = 1e-9


class FEModelError(ModelError):
    """A finite-element model that cannot be solved as given, or a solve whose answer is no answer.

    One line. ``key`` is the stage parameter at fault (``"unloaded_parts"``,
    ``"load"``), when there is one, for the stage's error message.
    """

    def __init__(self, message: str, *, key: str | None = None):
        super().__init__(message)
        self.key = key


# ---------------------------------------------------------------- specifications


class Material(Params):
    """Linear elastic, isotropic: E and nu; density for modal analysis."""

    E: float = Field(gt=0, description="Young's modulus, MPa")
    nu: float = Field(0.3, gt=-1.0, lt=0.5, description="Poisson's ratio")
    rho: float = Field(1.0, gt=0, description="density, g/cm³ (modal analysis)")


class DensityMapping(Params):
    """Bonemat-style CT-density mapping: grey value -> density -> E = a·ρ^b.

    ``calibration`` is a list of ``[grey value, density g/cm³]`` points (at least
    two; piecewise linear between them, extrapolated linearly beyond).
    """

    volume: str | None = Field(None, description="the stage whose volume is sampled; None: the nearest upstream volume")
    law: Literal["power"] = Field("power", description="E = a·ρ^b (the only law offered)")
    a: float = Field(6850.0, gt=0, description="E = a·ρ^b, MPa")
    b: float = Field(1.49, gt=0, description="the exponent of E = a·ρ^b")
    calibration: list[tuple[float, float]] = Field(min_length=2, description="[grey value, g/cm³] points, grey rising")
    nu: float = Field(0.3, gt=-1.0, lt=0.5, description="Poisson's ratio of the mapped elements")
    E_min: float = Field(1.0, gt=0, description="floor of the mapped modulus, MPa (air, noise)")
    rho_min: float = Field(1e-3, gt=0, description="floor of the mapped density, g/cm³")
    bins: int = Field(256, ge=1, description="moduli are grouped into this many levels (Bonemat's gap), "
                                             "the same for both solvers")

    @model_validator(mode="after")
    def _increasing(self):
        grey = [c[0] for c in self.calibration]
        if any(b <= a for a, b in zip(grey, grey[1:], strict=False)):
            raise ValueError(f"calibration grey values must increase: {grey}")
        return self


class Constraint(Params):
    """Fix a node set: all axes, or the ones named."""

    set: str = Field(description="a node set of the mesh")
    axis: Axis | list[Axis] | None = Field(None, description="the axes held; None: all three")


class Prescribed(Params):
    """A displacement (mm) or a total force (N) on a node set, along one axis."""

    set: str = Field(description="a node set of the mesh")
    axis: Axis = Field(description="x, y or z")
    value: float = Field(description="mm (displace) or the set's total force, N (force)")


class Load(Params):
    """Boundary conditions: node sets of the mesh to fix, displace or load."""

    fix: str | Constraint | list[str | Constraint] = Field(default_factory=list, description="node sets held at zero")
    displace: Prescribed | list[Prescribed] = Field(default_factory=list, description="prescribed displacements")
    force: Prescribed | list[Prescribed] = Field(default_factory=list, description="total forces, shared by face area")

    def fixes(self) -> list[Constraint]:
        items = self.fix if isinstance(self.fix, list) else [self.fix]
        return [Constraint(set=c) if isinstance(c, str) else c for c in items]

    def displacements(self) -> list[Prescribed]:
        return self.displace if isinstance(self.displace, list) else [self.displace]

    def forces(self) -> list[Prescribed]:
        return self.force if isinstance(self.force, list) else [self.force]


def parse_materials(materials: Mapping[str, Any]) -> tuple[dict[str, Material], DensityMapping | None]:
    """Split a materials table into per-set materials and the optional density mapping."""
    per_set: dict[str, Material] = {}
    density = None
    for name, spec in dict(materials).items():
        try:
            if name == "density":
                density = spec if isinstance(spec, DensityMapping) else DensityMapping.model_validate(spec)
            else:
                per_set[name] = spec if isinstance(spec, Material) else Material.model_validate(spec)
        except ValueError as e:
            first = str(e).splitlines()
            raise FEModelError(f"materials.{name}: {' '.join(first[1:3]).strip() or e}") from e
    return per_set, density


# ---------------------------------------------------------------- the model


@dataclass
class FEModel:
    """A hexahedral model ready for either solver.

    Attributes
    ----------
    points : (P, 3) float ndarray, mm
    cells : (C, 8) int ndarray, VTK/Abaqus hexahedron order
    E, nu : (C,) float ndarray, MPa and 1
    rho : (C,) float ndarray, g/cm³
    fixed : (D,) int ndarray, prescribed degrees of freedom ``3 * node + axis``
    fixed_values : (D,) float ndarray, mm
    forces : (3 P,) float ndarray, nodal forces in N (dof ``3 * node + axis``)
    loaded_set, loaded_axis, load_kind : the set, axis (0..2) and ``"displace"`` or
        ``"force"`` that the reaction force and stiffness refer to
    load_value : the prescribed displacement (mm) or total force (N)
    node_sets : name -> (k,) int ndarray of the node sets used
    mesh_cells, mesh_points : (C,) and (P,) indices of this model's elements and nodes
        in the mesh it was built from, when parts that carry no load were dropped
        (None: the model is the whole mesh); ``dropped`` describes those parts
    """

    points: np.ndarray
    cells: np.ndarray
    E: np.ndarray
    nu: np.ndarray
    rho: np.ndarray
    fixed: np.ndarray
    fixed_values: np.ndarray
    forces: np.ndarray
    loaded_set: str | None = None
    loaded_axis: int = 2
    load_kind: str = "displace"
    load_value: float = 0.0
    node_sets: dict[str, np.ndarray] = field(default_factory=dict)
    constraints: list[tuple[str, list[int], float]] = field(default_factory=list)  # (set, axes, value)
    nodal_loads: list[tuple[str, int, float]] = field(default_factory=list)  # (set, axis, total N)
    mesh_cells: np.ndarray | None = None
    mesh_points: np.ndarray | None = None
    mesh_shape: tuple[int, int] = (0, 0)  # (elements, nodes) of the mesh the model came from
    dropped: list[str] = field(default_factory=list)

    @property
    def n_dofs(self) -> int:
        return 3 * len(self.points)

    def on_mesh(self, values: np.ndarray | None, *, per: str = "cell", axis: int = 0) -> np.ndarray | None:
        """Values per model element (``per="cell"``) or node (``"point"``, along ``axis``) on the
        mesh the model came from: NaN at the elements and nodes of dropped parts."""
        index = self.mesh_cells if per == "cell" else self.mesh_points
        if index is None or values is None:
            return values
        values = np.moveaxis(np.asarray(values, float), axis, 0)
        out = np.full((self.mesh_shape[per != "cell"],) + values.shape[1:], np.nan)
        out[index] = values
        return np.moveaxis(out, 0, axis)

    def loaded_dofs(self) -> np.ndarray:
        return 3 * self.node_sets[self.loaded_set] + self.loaded_axis


def _node_set(mesh_sets: Mapping[str, Any], name: str, n_points: int, where: str) -> np.ndarray:
    if name not in mesh_sets:
        known = ", ".join(sorted(mesh_sets)) or "the mesh has none"
        raise FEModelError(f"load.{where}: unknown node set {name!r}; node sets: {known}")
    nodes = np.unique(np.asarray(mesh_sets[name], dtype=np.int64).ravel())
    if nodes.size == 0:
        raise FEModelError(f"load.{where}: node set {name!r} is empty")
    if nodes.min() < 0 or nodes.max() >= n_points:
        raise FEModelError(f"load.{where}: node set {name!r} refers to nodes outside 0..{n_points - 1}")
    return nodes


def face_area_weights(points: np.ndarray, cells: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Consistent nodal weights of a uniform traction on the faces spanned by ``nodes``.

    Parameters
    ----------
    points : (P, 3) ndarray, mm
    cells : (C, 8) int ndarray, VTK hexahedra
    nodes : (k,) int ndarray, a node set

    Returns
    -------
    (k,) ndarray summing to 1: each node's share of the total force. Boundary
    faces whose four nodes are all in the set contribute a quarter of their
    area to each node; a set that spans no face (a line, a point) shares equally.
    """
    w = _face_areas(points, cells, nodes)
    if w.sum() <= 0:
        w = np.ones(len(nodes))
    return w / w.sum()


def _face_areas(points: np.ndarray, cells: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """(k,) mm²: a quarter of the area of each boundary face spanned by ``nodes``, per node."""
    faces = cells[:, [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]]
    faces = faces.reshape(-1, 4)
    inset = np.zeros(len(points), bool)
    inset[nodes] = True
    faces = faces[inset[faces].all(axis=1)]
    if len(faces):  # keep boundary faces only: those that occur once
        key = np.sort(faces, axis=1)
        _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        faces = faces[count[inv.ravel()] == 1]
    weights = np.zeros(len(points))
    if len(faces):
        p = points[faces]
        area = 0.5 * np.linalg.norm(np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1]), axis=1)
        np.add.at(weights, faces.ravel(), np.repeat(area / 4.0, 4))
    return weights[nodes]


def rigid_body_modes(points: np.ndarray) -> np.ndarray:
    """The six rigid-body modes of a node cloud: (3 P, 6), translations x, y, z then rotations.

    Rotations are about the centroid, scaled by the cloud's size so that all six
    columns are of order one (a near-nullspace for the multigrid preconditioner).
    """
    p = np.asarray(points, float)
    c = p - p.mean(axis=0)
    scale = float(np.abs(c).max()) or 1.0
    c = c / scale
    n = len(p)
    B = np.zeros((n, 3, 6))
    B[:, 0, 0] = B[:, 1, 1] = B[:, 2, 2] = 1.0
    x, y, z = c.T
    B[:, 0, 3], B[:, 1, 3] = -y, x  # about z
    B[:, 1, 4], B[:, 2, 4] = -z, y  # about x
    B[:, 0, 5], B[:, 2, 5] = z, -x  # about y
    return B.reshape(3 * n, 6)


_MODE_NAMES = ["translation along x", "translation along y", "translation along z",
               "rotation about z", "rotation about x", "rotation about y"]


def element_components(cells: np.ndarray, n_points: int) -> tuple[int, np.ndarray]:
    """Connected parts of a mesh: (count, (C,) part index of each element); parts share nodes."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    C = len(cells)
    rows = np.repeat(np.arange(C), cells.shape[1])
    inc = sp.csr_matrix((np.ones(rows.size, np.int8), (rows, cells.ravel())), shape=(C, n_points))
    # element -> node -> element: parts are the components of the bipartite graph
    graph = sp.bmat([[None, inc], [inc.T, None]]).tocsr()
    n, labels = connected_components(graph, directed=False)
    part = labels[:C]
    _, part = np.unique(part, return_inverse=True)
    return int(part.max()) + 1 if C else 0, part


def check_constraints(points: np.ndarray, cells: np.ndarray, fixed: np.ndarray, *,
                      cell_sets: Mapping[str, np.ndarray] | None = None,
                      parts: tuple[int, np.ndarray] | None = None) -> None:
    """Raise :class:`FEModelError` when a part of the mesh can move as a rigid body.

    Each connected part (elements sharing nodes) must have its constrained degrees
    of freedom (fixed or displaced) suppress all six rigid-body modes: the
    rigid-body modes restricted to those dofs must have rank 6.

    Parameters
    ----------
    points : (P, 3) ndarray, mm
    cells : (C, 8) int ndarray
    fixed : (D,) int ndarray, constrained dofs ``3 * node + axis``
    cell_sets : name -> (k,) element indices, to name a floating part in the message
    parts : :func:`element_components`'s answer, when it is at hand
    """
    n_parts, part = parts if parts is not None else element_components(cells, len(points))
    fixed_mask = np.zeros(3 * len(points), bool)
    fixed_mask[np.asarray(fixed, dtype=np.int64)] = True
    for k in range(n_parts):
        elems = np.flatnonzero(part == k)
        nodes = np.unique(cells[elems])
        dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
        con = fixed_mask[dofs]
        where = _describe_part(elems, points[nodes], cell_sets, n_parts, len(cells))
        if not con.any():
            raise FEModelError(
                f"{where} is not connected to any constrained node (a floating part): "
                "fix it, attach it, or remove it from the mesh"
            )
        R = rigid_body_modes(points[nodes])[con]
        _, s, vt = np.linalg.svd(R, full_matrices=len(R) < 6)  # vt is 6×6 either way; u never (n, n)
        rank = int((s > 1e-8 * s.max()).sum())
        if rank < 6:
            free = vt[rank:]
            names = [_MODE_NAMES[i] for i in np.flatnonzero((np.abs(free) > 0.3).any(axis=0))]
            raise FEModelError(
                f"{where} is under-constrained: {6 - rank} rigid-body mode(s) left free "
                f"({', '.join(names) or 'a combination'}); fix more axes or node sets"
            )


def _describe_part(elems, pts, cell_sets, n_parts, n_cells) -> str:
    if n_parts == 1:
        return "the model"
    names = []
    for name, idx in (cell_sets or {}).items():
        if np.isin(elems, np.asarray(idx)).all() and len(idx) >= len(elems) * 0.999:
            names.append(name)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    box = f"x {lo[0]:.3g}..{hi[0]:.3g}, y {lo[1]:.3g}..{hi[1]:.3g}, z {lo[2]:.3g}..{hi[2]:.3g} mm"
    label = f"element set {names[0]!r} " if names else ""
    return f"part {label}({len(elems)} of {n_cells} elements, {box})"


# ---------------------------------------------------------------- load paths and the result's floor

#: a part whose prescribed displacements one rigid motion meets to this fraction of the
#: largest prescribed value is moved rigidly: it carries nothing
RIGID_MISFIT = 1e-6
UNLOADED_PARTS = ("error", "drop")
_NAMED = 5  # parts named in a message at most


def _rigid_rows(rel: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(n, 6): the rigid-body modes (as :func:`rigid_body_modes`) at ``rel``, component ``axis``."""
    n = len(rel)
    x, y, z = rel.T
    rows = np.zeros((n, 6))
    rows[np.arange(n), axis] = 1.0
    rot = np.array([[-y, x, 0 * x], [0 * x, -z, y], [z, 0 * x, -x]])  # about z, x, y: (mode, component, n)
    rows[:, 3:] = rot[:, axis, np.arange(n)].T
    return rows


def load_carrying_parts(points: np.ndarray, cells: np.ndarray, fixed: np.ndarray, values: np.ndarray,
                        forces: np.ndarray, *, parts: tuple[int, np.ndarray] | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Which connected parts carry load: (n_parts,) bool ``carries``, and ``moved`` (a value ≠ 0).

    A part carries load when a nodal force acts on it, or when no rigid motion meets
    all its prescribed displacements (``fixed``, ``values``: dofs and mm), so that it
    must strain. A part that touches fixed nodes only, or whose displaced and held
    nodes one rigid motion satisfies (a piece on the top platen alone), is stress-free.
    Every prescribed dof adds a row of the six rigid-body modes (about its part's
    centroid, scaled to its size) to its part's 6×6 normal equations; all parts are
    fitted at once, and a misfit above :data:`RIGID_MISFIT` of the largest value carries.
    """
    n_parts, part = parts if parts is not None else element_components(cells, len(points))
    node_part = np.full(len(points), -1, np.int64)
    node_part[cells.ravel()] = np.repeat(part, cells.shape[1])
    node, axis = np.divmod(np.asarray(fixed, np.int64), 3)
    v = np.asarray(values, float)
    k = node_part[node]
    node, axis, v, k = node[k >= 0], axis[k >= 0], v[k >= 0], k[k >= 0]
    count = np.maximum(np.bincount(k, minlength=n_parts), 1)
    centre = np.stack([np.bincount(k, weights=points[node, a], minlength=n_parts) for a in range(3)], 1)
    rel = points[node] - (centre / count[:, None])[k]
    size = np.zeros(n_parts)
    np.maximum.at(size, k, np.abs(rel).max(axis=1, initial=0.0))
    rel /= np.where(size > 0, size, 1.0)[k][:, None]
    rows = _rigid_rows(rel, axis)
    G = np.empty((n_parts, 6, 6))
    for i in range(6):
        for j in range(i, 6):
            G[:, i, j] = G[:, j, i] = np.bincount(k, weights=rows[:, i] * rows[:, j], minlength=n_parts)
    rhs = np.stack([np.bincount(k, weights=rows[:, i] * v, minlength=n_parts) for i in range(6)], 1)
    coef = np.einsum("kij,kj->ki", np.linalg.pinv(G), rhs)
    misfit = np.zeros(n_parts)
    np.maximum.at(misfit, k, np.abs(v - np.einsum("ni,ni->n", rows, coef[k])))
    scale = float(np.abs(v).max(initial=0.0))
    at = node_part[np.flatnonzero(np.asarray(forces).reshape(-1, 3).any(axis=1))]
    forced = np.isin(np.arange(n_parts), at[at >= 0])
    moved = np.bincount(k, weights=(v != 0).astype(float), minlength=n_parts) > 0
    return forced | (misfit > RIGID_MISFIT * scale), moved


def _load_path(points, cells, fixed, values, forces, *, parts, cell_sets, loaded_set, loaded_nodes,
               unloaded_parts) -> tuple[np.ndarray | None, list[str]]:
    """The elements to solve ((C,) bool, None: all) and the dropped parts' descriptions."""
    if unloaded_parts not in UNLOADED_PARTS:
        raise FEModelError(f"unloaded_parts = {unloaded_parts!r}: pick 'error' or 'drop'", key="unloaded_parts")
    n_parts, part = parts
    carries, moved = load_carrying_parts(points, cells, fixed, values, forces, parts=parts)
    if carries.all():
        return None, []
    idle = np.flatnonzero(~carries)
    named = []
    for k in idle[:_NAMED]:
        elems = np.flatnonzero(part == k)
        where = _describe_part(elems, points[np.unique(cells[elems])], cell_sets, n_parts, len(cells))
        named.append(f"{where} is {'moved rigidly by its displacements' if moved[k] else 'only held fixed'}")
    if len(idle) > _NAMED:
        named.append(f"and {len(idle) - _NAMED} more")
    if not carries[part[np.isin(cells, loaded_nodes).any(axis=1)]].any():
        raise FEModelError(
            f"no part connects the loaded set {loaded_set!r} to the fixed nodes, so the reaction would be "
            f"round-off: {'; '.join(named)}; the objects do not span the load path (join them, or load "
            "node sets that one object spans)", key="load")
    if unloaded_parts == "error":
        raise FEModelError(
            f"{len(idle)} of {n_parts} parts carry no load between the loaded and the fixed nodes: "
            f"{'; '.join(named)}; set unloaded_parts = 'drop' to solve without them, or remove them from the mesh",
            key="unloaded_parts")
    return carries[part], named


def _without_unloaded(model: FEModel, keep: np.ndarray, dropped: list[str]) -> FEModel:
    """``model`` restricted to the elements ``keep`` ((C,) bool), nodes renumbered in order."""
    cells_idx = np.flatnonzero(keep)
    used = np.zeros(len(model.points), bool)
    used[model.cells[cells_idx].ravel()] = True  # a mask, not np.unique: 10x faster at 10^6 elements
    nodes_idx = np.flatnonzero(used)
    new = np.full(len(model.points), -1, np.int64)
    new[nodes_idx] = np.arange(len(nodes_idx))
    node, axis = np.divmod(model.fixed, 3)
    held = new[node] >= 0
    sets = {name: new[nodes][new[nodes] >= 0] for name, nodes in model.node_sets.items()}
    sets = {name: nodes for name, nodes in sets.items() if nodes.size}
    return replace(
        model, points=model.points[nodes_idx], cells=new[model.cells[cells_idx]], E=model.E[cells_idx],
        nu=model.nu[cells_idx], rho=model.rho[cells_idx], fixed=3 * new[node[held]] + axis[held],
        fixed_values=model.fixed_values[held], forces=model.forces.reshape(-1, 3)[nodes_idx].ravel(),
        node_sets=sets, constraints=[c for c in model.constraints if c[0] in sets],
        nodal_loads=[c for c in model.nodal_loads if c[0] in sets], mesh_cells=cells_idx, mesh_points=nodes_idx,
        mesh_shape=(len(model.cells), len(model.points)), dropped=dropped)


def stiffness_scale(model: FEModel) -> tuple[float, float, float]:
    """E_max (MPa), the loaded set's face area A (mm²; one element face per node if it spans
    none) and the bounding box's longest side L (mm): E·A/L, a scale at or above the stiffness."""
    nodes = model.node_sets[model.loaded_set]
    area = float(_face_areas(model.points, model.cells, nodes).sum())
    if area <= 0:
        edge = model.points[model.cells[:, 1]] - model.points[model.cells[:, 0]]
        area = len(nodes) * float(np.mean(np.sum(edge ** 2, axis=1)))
    length = float(np.ptp(model.points, axis=0).max())
    return float(model.E.max()), area, length


def build_model(points: np.ndarray, cells: np.ndarray, *, point_sets: Mapping[str, Any],
                cell_sets: Mapping[str, np.ndarray], materials: Mapping[str, Any], load: Load | Mapping,
                analysis: str = "static", element_modulus: np.ndarray | None = None,
                element_density: np.ndarray | None = None, density_nu: float = 0.3,
                unloaded_parts: Literal["error", "drop"] = "error") -> FEModel:
    """Resolve materials and boundary conditions into an :class:`FEModel`, and check it.

    Parameters
    ----------
    points : (P, 3) ndarray, mm
    cells : (C, 8) int ndarray, VTK hexahedra
    point_sets : name -> node indices
    cell_sets : name -> (k,) element indices
    materials : the materials table (see :func:`parse_materials`)
    load : the load table (:class:`Load` or a mapping of the same shape)
    analysis : ``"static"`` or ``"modal"``; a modal model needs no load, only supports
    element_modulus, element_density : (C,) E (MPa) and ρ (g/cm³) from a density
        mapping, for the elements that no named set claims
    unloaded_parts : a static model's parts that carry no load (:func:`load_carrying_parts`):
        ``"error"`` refuses the model naming them, ``"drop"`` leaves them out (the model's
        ``mesh_cells``/``mesh_points`` map it back; ``dropped`` names them). A model in
        which no part connects the loaded set to the fixed nodes is always refused.
    """
    points = np.ascontiguousarray(points, dtype=float)
    cells = np.ascontiguousarray(cells, dtype=np.int64)
    if points.ndim != 2 or points.shape[1] != 3 or cells.ndim != 2 or cells.shape[1] != 8:
        raise FEModelError(f"need points (P, 3) and hexahedra (C, 8); got {points.shape} and {cells.shape}")
    load = load if isinstance(load, Load) else Load.model_validate(dict(load))
    per_set, density = parse_materials(materials)
    C = len(cells)

    E = np.full(C, np.nan)
    nu = np.full(C, np.nan)
    rho = np.full(C, np.nan)
    if element_modulus is not None:
        E[:] = element_modulus
        nu[:] = density_nu
        rho[:] = element_density if element_density is not None else 1.0
    elif density is not None:
        raise FEModelError("materials.density: a density mapping needs the CT volume; none was given")
    if "default" in per_set:
        m = per_set["default"]
        if element_modulus is None:
            E[:], nu[:], rho[:] = m.E, m.nu, m.rho
    for name, m in per_set.items():
        if name == "default":
            continue
        if name not in cell_sets:
            known = ", ".join(sorted(cell_sets)) or "the mesh has none"
            raise FEModelError(f"materials.{name}: unknown element set; element sets: {known} (or 'default')")
        idx = np.asarray(cell_sets[name], dtype=np.int64)
        E[idx], nu[idx], rho[idx] = m.E, m.nu, m.rho
    if np.isnan(E).any():
        raise FEModelError(f"materials: {int(np.isnan(E).sum())} of {C} elements have no material; "
                           "add default = {{ E = ..., nu = ... }}")

    P = len(points)
    sets: dict[str, np.ndarray] = {}
    prescribed: dict[int, float] = {}
    constraints = []

    def prescribe(nodes, axes, value, where):
        for a in axes:
            for d in 3 * nodes + a:
                old = prescribed.get(int(d))
                if old is not None and old != value:
                    raise FEModelError(f"load.{where}: node {d // 3} axis {'xyz'[d % 3]} is already "
                                       f"prescribed as {old} mm; a node cannot take two values")
                prescribed[int(d)] = value

    for c in load.fixes():
        nodes = sets[c.set] = _node_set(point_sets, c.set, P, "fix")
        axes = [0, 1, 2] if c.axis is None else [AXES[a] for a in ([c.axis] if isinstance(c.axis, str) else c.axis)]
        prescribe(nodes, axes, 0.0, "fix")
        constraints.append((c.set, axes, 0.0))
    displaced = load.displacements()
    for d in displaced:
        nodes = sets[d.set] = _node_set(point_sets, d.set, P, "displace")
        if analysis == "static":
            prescribe(nodes, [AXES[d.axis]], d.value, "displace")
            constraints.append((d.set, [AXES[d.axis]], d.value))
        else:  # modal: a displaced set is held where it is
            prescribe(nodes, [AXES[d.axis]], 0.0, "displace")
            constraints.append((d.set, [AXES[d.axis]], 0.0))
    forces = np.zeros(3 * P)
    nodal_loads = []
    loaded = load.forces()
    for f in loaded:
        nodes = sets[f.set] = _node_set(point_sets, f.set, P, "force")
        if analysis == "static":
            w = face_area_weights(points, cells, nodes)
            forces[3 * nodes + AXES[f.axis]] += f.value * w
            nodal_loads.append((f.set, AXES[f.axis], f.value))
    if analysis == "static" and not displaced and not loaded:
        raise FEModelError("load: nothing loads the model; give displace = {set, axis, value} "
                           "or force = {set, axis, value}")
    fixed = np.array(sorted(prescribed), dtype=np.int64)
    values = np.array([prescribed[d] for d in fixed], dtype=float)
    if fixed.size == 0:
        raise FEModelError("load: nothing is fixed; name a node set in fix = ...")
    parts = element_components(cells, P)
    check_constraints(points, cells, fixed, cell_sets=cell_sets, parts=parts)

    first = displaced[0] if displaced else (loaded[0] if loaded else None)
    model = FEModel(points=points, cells=cells, E=E, nu=nu, rho=rho, fixed=fixed, fixed_values=values,
                    forces=forces, node_sets=sets, constraints=constraints, nodal_loads=nodal_loads)
    if first is not None:
        model.loaded_set, model.loaded_axis = first.set, AXES[first.axis]
        model.load_kind = "displace" if displaced else "force"
        model.load_value = first.value
    if analysis == "static":  # a modal model's supports all hold at zero: every part vibrates
        keep, dropped = _load_path(points, cells, fixed, values, forces, parts=parts, cell_sets=cell_sets,
                                   loaded_set=first.set, loaded_nodes=sets[first.set],
                                   unloaded_parts=unloaded_parts)
        if keep is not None:
            model = _without_unloaded(model, keep, dropped)
    return model


def reaction_and_stiffness(model: FEModel, displacement: np.ndarray,
                           reaction_total: float | None) -> tuple[float, float]:
    """The force on the loaded set along its axis (N) and the apparent stiffness (N/mm).

    Displacement-controlled: ``reaction_total`` (the reaction summed over the set
    along the axis), over the prescribed displacement. Force-controlled: the
    applied force over the set's mean displacement along the axis.
    """
    if model.loaded_set is None:
        return float("nan"), float("nan")
    if model.load_kind == "displace":
        reaction = float(reaction_total)
        return reaction, reaction / model.load_value if model.load_value else float("nan")
    u = float(np.asarray(displacement).reshape(-1)[model.loaded_dofs()].mean())
    return model.load_value, model.load_value / u if u else float("nan")
