"""Solving a hexahedral mesh: the built-in solver (scikit-fem) and/or CalculiX, and comparing the two.

:func:`solve` builds the FE model (:mod:`.femodel`: element sets, materials,
CT-density mapping, loads), solves it statically or for its modes, and gives an
:class:`FEResult` (mm, N, MPa; stiffness in N/mm, frequencies in Hz). With
``solver = "both"`` it solves twice and :func:`compare` gives the relative
differences. The model is checked before the solve (:mod:`.femodel`: constraints and
load paths) and each solver's answer after it (:func:`check_stiffness`): a stiffness
that is not finite, not positive or at round-off is an :class:`FEModelError`, never a result.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from . import calculix, skfem_solver
from . import materials as mat
from .femodel import (
    FEModel,
    FEModelError,
    Load,
    build_model,
    parse_materials,
    reaction_and_stiffness,
    stiffness_scale,
)

__all__ = ["CTVolume", "FEResult", "check_stiffness", "compare", "hexahedra", "solve", "write_deck"]

ELEMENTS = ("C3D8", "C3D8I")
#: a stiffness below this fraction of E_max·A/L (:func:`~.femodel.stiffness_scale`) is round-off
STIFFNESS_FLOOR = 1e-9
SOLVER_NAMES = {"skfem": "the built-in solver", "calculix": "CalculiX"}


@dataclass
class CTVolume:
    """A reconstructed volume for density mapping.

    Attributes
    ----------
    data : (Z, Y, X) array-like of grey values
    spacing : (sz, sy, sx) mm
    origin : (oz, oy, ox) mm, the centre of voxel (0, 0, 0)
    """

    data: Any
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class FEResult:
    """One solve's answers (units: mm, N, MPa, Hz).

    Attributes
    ----------
    reaction_force : N along the loaded axis, on the loaded set
    stiffness : N/mm, reaction over prescribed displacement (or force over mean displacement)
    displacement : (P, 3) mm; None for modal analysis
    frequencies : (k,) Hz, modal analysis
    modes : (k, P, 3), mode shapes scaled to a largest displacement of 1
    cell_fields : ``strain``, ``stress`` (C, 6), ``von_mises`` (C,)
    solver, iterations, residual, seconds
    element : ``"C3D8"`` or ``"C3D8I"``

    Point and cell arrays are on the mesh given to :func:`solve`; where parts that
    carry no load were dropped (``unloaded_parts = "drop"``) they are NaN there.
    """

    solver: str
    analysis: str
    reaction_force: float = float("nan")
    stiffness: float = float("nan")
    displacement: np.ndarray | None = None
    frequencies: np.ndarray | None = None
    modes: np.ndarray | None = None
    cell_fields: dict[str, np.ndarray] = field(default_factory=dict)
    point_stress: np.ndarray | None = None
    iterations: int | None = None
    residual: float | None = None
    seconds: float = 0.0
    other: FEResult | None = None  # with solver="both": CalculiX's result beside the built-in one
    differences: dict[str, float] = field(default_factory=dict)
    model: FEModel | None = None
    element: str = "C3D8"

    @property
    def max_displacement(self) -> float:
        return float(np.nanmax(np.linalg.norm(self.displacement, axis=1))) if self.displacement is not None \
            else float("nan")

    @property
    def max_von_mises(self) -> float:
        vm = self.cell_fields.get("von_mises")
        return float(np.nanmax(vm)) if vm is not None and vm.size else float("nan")

    def summary(self) -> dict[str, Any]:
        """The summary row: plain floats and lists, JSON-ready."""
        out = {"solver": self.solver, "analysis": self.analysis, "element": self.element,
               "seconds": round(self.seconds, 4)}
        if self.analysis == "static":
            out.update(reaction_force_N=self.reaction_force, stiffness_N_per_mm=self.stiffness,
                       max_displacement_mm=self.max_displacement, max_von_mises_MPa=self.max_von_mises)
        else:
            out["frequencies_Hz"] = [float(f) for f in self.frequencies]
        out["iterations"] = self.iterations
        out["residual"] = self.residual
        dropped = self.model.dropped if self.model is not None else []
        if dropped:
            n = self.model.mesh_shape[0] - len(self.model.cells)
            out["dropped_elements"] = n
            out["warnings"] = [f"parts that carry no load were left out of the solve ({n} of "
                               f"{self.model.mesh_shape[0]} elements; their results are NaN): {'; '.join(dropped)}"]
        return out


def hexahedra(mesh) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    blocks = [b for b in mesh.cells if b.type == "hexahedron"]
    if not blocks:
        raise FEModelError(f"the mesh has no hexahedron cells; it has: {', '.join(b.type for b in mesh.cells) or 'none'}")
    if len(blocks) != len(mesh.cells):
        raise FEModelError("the mesh mixes hexahedra with other cells; give hexahedra only")
    cells = np.concatenate([b.data for b in blocks]).astype(np.int64)
    offsets = np.cumsum([0] + [len(b.data) for b in blocks])
    cell_sets = {}
    for name, per_block in (mesh.cell_sets or {}).items():
        idx = [np.asarray(v, dtype=np.int64) + offsets[i] for i, v in enumerate(per_block) if v is not None]
        cell_sets[name] = np.concatenate(idx) if idx else np.zeros(0, np.int64)
    return np.asarray(mesh.points, float)[:, :3], cells, cell_sets


def solve(mesh, *, materials: Mapping[str, Any], load: Mapping[str, Any] | Load,
          solver: Literal["skfem", "calculix", "both"] = "skfem",
          analysis: Literal["static", "modal"] = "static", modes: int = 6, volume: CTVolume | None = None,
          rtol: float = 1e-10, timeout: float = 600.0, threads: int = 1,
          workdir: str | Path | None = None, element: Literal["C3D8", "C3D8I"] = "C3D8",
          unloaded_parts: Literal["error", "drop"] = "error") -> FEResult:
    """Solve a hexahedral mesh: linear static or modal, with either solver or both.

    Parameters
    ----------
    mesh : meshio.Mesh
        ``hexahedron`` cells (VTK order), points (P, 3) in mm, ``point_sets`` naming
        the node sets that ``load`` uses and ``cell_sets`` the element sets of ``materials``.
    materials : mapping
        ``{set name or "default": {E, nu, rho}}`` (MPa, 1, g/cm³), optionally
        ``density = {calibration, a, b, ...}`` (needs ``volume``).
    load : mapping
        ``{fix, displace, force}``: see :class:`~ctflow.tasks.kernels.fem.femodel.Load`.
    solver : ``"skfem"`` (built-in), ``"calculix"`` (ccx) or ``"both"``
    analysis : ``"static"`` or ``"modal"``
    modes : eigenfrequencies to find (modal)
    volume : the CT volume for a density mapping
    rtol : CG's relative residual (built-in solver)
    timeout, threads : for ccx
    workdir : where ccx's files go (a temporary directory if None)
    element : ``"C3D8"`` (fully integrated trilinear hexahedron) or ``"C3D8I"``
        (incompatible modes, against shear locking in bending)
    unloaded_parts : parts that carry no load between the loaded and the fixed nodes:
        ``"error"`` refuses the model, ``"drop"`` solves without them (their results NaN)

    Returns
    -------
    FEResult
        With ``solver="both"`` the built-in result, CalculiX's in ``.other``, and
        ``.differences``: ``reaction_force``, ``displacement_L2`` (relative) or
        ``frequencies`` (largest relative difference).

    Raises
    ------
    FEModelError
        An unknown or empty set, an under-constrained model, a floating part or one
        that carries no load (before any solve); a ccx failure; a stiffness that is
        not finite, not positive or at round-off (after it, :func:`check_stiffness`).

    Examples
    --------
    >>> import meshio, numpy as np
    >>> pts = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
    >>> hexa = meshio.Mesh(pts, [("hexahedron", np.array([[0, 1, 3, 2, 4, 5, 7, 6]]))],
    ...                    point_sets={"zmin": np.arange(4), "zmax": np.arange(4, 8)})
    >>> r = solve(hexa, materials={"default": {"E": 1000.0, "nu": 0.0}},
    ...           load={"fix": "zmin", "displace": {"set": "zmax", "axis": "z", "value": -0.01}})
    >>> round(r.reaction_force, 6), round(r.stiffness, 6)
    (-10.0, 1000.0)
    """
    if solver not in ("skfem", "calculix", "both"):
        raise FEModelError(f"solver = {solver!r}: pick one of 'skfem', 'calculix', 'both'")
    if analysis not in ("static", "modal"):
        raise FEModelError(f"analysis = {analysis!r}: pick 'static' or 'modal'")
    if element not in ELEMENTS:
        raise FEModelError(f"element = {element!r}: pick one of {', '.join(map(repr, ELEMENTS))}", key="element")
    points, cells, cell_sets = hexahedra(mesh)
    per_set, density = parse_materials(materials)
    E_map = rho_map = None
    nu_map = 0.3
    if density is not None:
        if volume is None:
            raise FEModelError("materials.density: a density mapping needs the CT volume; none was given")
        _, rho_map, E_map = mat.map_density(volume.data, points, cells, spacing=volume.spacing,
                                            origin=volume.origin, calibration=density.calibration, a=density.a,
                                            b=density.b, E_min=density.E_min, rho_min=density.rho_min,
                                            bins=density.bins)
        nu_map = density.nu
    model = build_model(points, cells, point_sets=dict(mesh.point_sets or {}), cell_sets=cell_sets,
                        materials=materials, load=load, analysis=analysis, element_modulus=E_map,
                        element_density=rho_map, density_nu=nu_map, unloaded_parts=unloaded_parts)
    if solver == "calculix" and calculix.ccx_path() is None or solver == "both" and calculix.ccx_path() is None:
        raise calculix.CalculixError(calculix.NOT_FOUND)
    geometry = skfem_solver.hex_geometry(model.points, model.cells)
    results = []
    if solver in ("skfem", "both"):
        results.append(_solve_skfem(model, geometry, analysis=analysis, modes=modes, rtol=rtol, element=element))
    if solver in ("calculix", "both"):
        results.append(_solve_ccx(model, geometry, analysis=analysis, modes=modes, timeout=timeout,
                                  threads=threads, workdir=workdir, element=element))
    first = results[0]
    if len(results) == 2:
        first.other = results[1]
        first.solver = "both"
        first.differences = compare(results[0], results[1])
    for r in results:
        _on_mesh(r, model)
    return first


def write_deck(model: FEModel, path: str | Path, *, analysis: str = "static", modes: int = 6,
               element: str = "C3D8") -> Path:
    """The CalculiX deck of ``model`` (:func:`.calculix.write_deck`) with the element asked for."""
    return calculix.write_deck(model, Path(path), analysis=analysis, modes=modes, element=element)


def check_stiffness(model: FEModel, reaction: float, stiffness: float, *, solver: str) -> None:
    """Raise :class:`FEModelError` unless ``stiffness`` is finite, positive and above round-off.

    The floor is :data:`STIFFNESS_FLOOR` × E_max·A/L (:func:`~.femodel.stiffness_scale`).
    A load path that no part spans leaves a stiffness of round-off, some 1e-14 of that
    scale with either solver, and a structure at 1e-9 of the prism E_max·A/L is not one.
    With a prescribed displacement d this is the reaction floor 1e-9 × E·A·|d|/L.
    """
    if model.loaded_set is None:
        return
    name = SOLVER_NAMES.get(solver, solver)
    unit = "mm" if model.load_kind == "displace" else "N"
    what = (f"reaction {reaction:.4g} N for a {model.load_kind} of {model.load_value:g} {unit} "
            f"on {model.loaded_set!r} along {'xyz'[model.loaded_axis]}")
    if not (np.isfinite(stiffness) and np.isfinite(reaction)):
        raise FEModelError(f"{name}: the stiffness is {stiffness} N/mm ({what}), not a number: "
                           "the solve failed or the loaded set did not move", key="load")
    E, area, length = stiffness_scale(model)
    floor = STIFFNESS_FLOOR * E * area / length
    if abs(stiffness) < floor:
        raise FEModelError(
            f"{name}: the stiffness {stiffness:.3g} N/mm ({what}) is round-off, below {STIFFNESS_FLOOR:g} × E·A/L "
            f"= {floor:.3g} N/mm (E {E:.4g} MPa, A {area:.4g} mm², L {length:.4g} mm): nothing carries the load "
            f"from {model.loaded_set!r} to the fixed nodes", key="load")
    if stiffness <= 0:
        raise FEModelError(
            f"{name}: the stiffness {stiffness:.4g} N/mm is not positive ({what}): the loaded set pushes "
            "along its own motion; check the load's sign and the other prescribed displacements", key="load")


def _on_mesh(result: FEResult, model: FEModel) -> None:
    """Map a result's arrays from the model's elements and nodes to the mesh's (NaN where dropped)."""
    if model.mesh_cells is None:
        return
    result.displacement = model.on_mesh(result.displacement, per="point")
    result.point_stress = model.on_mesh(result.point_stress, per="point")
    result.modes = model.on_mesh(result.modes, per="point", axis=1)
    result.cell_fields = {k: model.on_mesh(v) for k, v in result.cell_fields.items()}


def _solve_skfem(model, geometry, *, analysis, modes, rtol, element="C3D8") -> FEResult:
    t0 = time.perf_counter()
    if analysis == "modal":
        sol = skfem_solver.solve_modal(model, modes=modes, geometry=geometry, rtol=rtol, element=element)
        return FEResult(solver="skfem", analysis=analysis, frequencies=sol.frequencies, modes=sol.modes,
                        seconds=time.perf_counter() - t0, model=model, element=element)
    sol = skfem_solver.solve_static(model, rtol=rtol, geometry=geometry, element=element)
    total = float(sol.reaction[model.loaded_dofs()].sum()) if model.loaded_set else None
    reaction, stiffness = reaction_and_stiffness(model, sol.displacement, total)
    check_stiffness(model, reaction, stiffness, solver="skfem")
    fields = skfem_solver.element_fields(geometry, sol.displacement, E=model.E, nu=model.nu)
    return FEResult(solver="skfem", analysis=analysis, reaction_force=reaction, stiffness=stiffness,
                    displacement=sol.displacement, cell_fields=fields, iterations=sol.iterations,
                    residual=sol.residual, seconds=time.perf_counter() - t0, model=model, element=element)


def _solve_ccx(model, geometry, *, analysis, modes, timeout, threads, workdir, element="C3D8") -> FEResult:
    t0 = time.perf_counter()
    tmp = None
    if workdir is None:
        tmp = tempfile.mkdtemp(prefix="ctflow-ccx-")
        workdir = tmp
    try:
        deck = write_deck(model, Path(workdir) / f"{calculix.JOB}.inp", analysis=analysis, modes=modes,
                          element=element)
        out = calculix.run_ccx(deck, timeout=timeout, threads=threads)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    if analysis == "modal":
        shapes = np.stack(out.modes) if out.modes else None
        if shapes is not None:
            peak = np.abs(shapes).reshape(len(shapes), -1).max(axis=1)
            shapes = shapes / np.where(peak > 0, peak, 1.0)[:, None, None]
        return FEResult(solver="calculix", analysis=analysis, frequencies=out.frequencies, modes=shapes,
                        seconds=time.perf_counter() - t0, model=model, element=element)
    if out.displacement is None:
        raise calculix.CalculixError("ccx wrote no displacements (DISP) into its .frd file")
    total = float(out.reaction[model.loaded_axis]) if out.reaction is not None else None
    if model.load_kind == "displace" and total is None:
        raise calculix.CalculixError("ccx wrote no reaction totals into its .dat file")
    reaction, stiffness = reaction_and_stiffness(model, out.displacement, total)
    check_stiffness(model, reaction, stiffness, solver="calculix")
    fields = skfem_solver.element_fields(geometry, out.displacement, E=model.E, nu=model.nu)
    return FEResult(solver="calculix", analysis=analysis, reaction_force=reaction, stiffness=stiffness,
                    displacement=out.displacement, cell_fields=fields, point_stress=out.stress,
                    seconds=time.perf_counter() - t0, model=model, element=element)


def compare(a: FEResult, b: FEResult) -> dict[str, float]:
    """Relative differences of ``b`` from ``a``: reaction force, displacement (L2), frequencies (max)."""
    if a.analysis == "modal":
        k = min(len(a.frequencies), len(b.frequencies))
        rel = np.abs(b.frequencies[:k] - a.frequencies[:k]) / np.abs(a.frequencies[:k])
        return {"frequencies": float(rel.max()) if k else float("nan")}
    du = np.linalg.norm(b.displacement - a.displacement) / max(np.linalg.norm(a.displacement), 1e-300)
    dr = abs(b.reaction_force - a.reaction_force) / max(abs(a.reaction_force), 1e-300)
    return {"reaction_force": float(dr), "displacement_L2": float(du)}
