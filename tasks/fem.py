"""The ``fem`` stage: solve the hexahedral mesh, with the built-in solver and/or CalculiX.

::

    [stages.fe]
    task = "fem"
    input = "mesh"
    solver = "skfem"            # "skfem" | "calculix" | "both" (solve twice and compare)
    analysis = "static"         # "static" | "modal"
    modes = 6

    [stages.fe.materials]       # per element set (E, nu in MPa; rho in g/cm³), or from CT density
    default = { E = 17000.0, nu = 0.3 }
    # density = { volume = "recon", a = 6850.0, b = 1.49, calibration = [[mu1, rho1], [mu2, rho2]] }

    [stages.fe.load]
    fix = "zmin"                                            # or {set, axis} or a list of either
    displace = { set = "zmax", axis = "z", value = -0.01 }  # mm; or force = {set, axis, value} in N

Units are mm, N, MPa (and t for mass): stiffness in N/mm, frequencies in Hz.
The artifact is a ``result`` mesh (``.vtu``, for ParaView) with point data
``displacement`` (mm) and cell data ``stress``, ``strain`` (XX, YY, ZZ, XY, YZ, XZ),
``von_mises`` (MPa) and ``youngs_modulus``; modal analysis adds ``mode_<k>``
point data. The sidecar holds the summary; with ``solver = "both"`` it records
the relative differences between the solvers. ``ctflow export <stage> x.inp``
writes the CalculiX deck.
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
from pydantic import Field

from ctflow import Params, StageContext, Task, paths
from ctflow.errors import StageError

from .kernels import materials as mat
from .kernels.femodel import (
    DensityMapping,
    FEModel,
    FEModelError,
    Load,
    Material,
    build_model,
    parse_materials,
    reaction_and_stiffness,
)

DECK = "calculix/fem.inp"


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

    @property
    def max_displacement(self) -> float:
        return float(np.linalg.norm(self.displacement, axis=1).max()) if self.displacement is not None else float("nan")

    @property
    def max_von_mises(self) -> float:
        vm = self.cell_fields.get("von_mises")
        return float(vm.max()) if vm is not None and vm.size else float("nan")

    def summary(self) -> dict[str, Any]:
        """The summary row: plain floats and lists, JSON-ready."""
        out = {"solver": self.solver, "analysis": self.analysis, "seconds": round(self.seconds, 4)}
        if self.analysis == "static":
            out.update(reaction_force_N=self.reaction_force, stiffness_N_per_mm=self.stiffness,
                       max_displacement_mm=self.max_displacement, max_von_mises_MPa=self.max_von_mises)
        else:
            out["frequencies_Hz"] = [float(f) for f in self.frequencies]
        out["iterations"] = self.iterations
        out["residual"] = self.residual
        return out


# ---------------------------------------------------------------- the Python API


def _hexahedra(mesh) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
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
          workdir: str | Path | None = None) -> FEResult:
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
        ``{fix, displace, force}``: see :class:`~ctflow.tasks.kernels.femodel.Load`.
    solver : ``"skfem"`` (built-in), ``"calculix"`` (ccx) or ``"both"``
    analysis : ``"static"`` or ``"modal"``
    modes : eigenfrequencies to find (modal)
    volume : the CT volume for a density mapping
    rtol : CG's relative residual (built-in solver)
    timeout, threads : for ccx
    workdir : where ccx's files go (a temporary directory if None)

    Returns
    -------
    FEResult
        With ``solver="both"`` the built-in result, CalculiX's in ``.other``, and
        ``.differences``: ``reaction_force``, ``displacement_L2`` (relative) or
        ``frequencies`` (largest relative difference).

    Raises
    ------
    FEModelError
        An unknown or empty set, an under-constrained model or a floating part
        (before any solve), or a ccx failure.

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
    from .kernels import calculix, skfem_solver

    if solver not in ("skfem", "calculix", "both"):
        raise FEModelError(f"solver = {solver!r}: pick one of 'skfem', 'calculix', 'both'")
    if analysis not in ("static", "modal"):
        raise FEModelError(f"analysis = {analysis!r}: pick 'static' or 'modal'")
    points, cells, cell_sets = _hexahedra(mesh)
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
                        element_density=rho_map, density_nu=nu_map)
    if solver == "calculix" and calculix.ccx_path() is None or solver == "both" and calculix.ccx_path() is None:
        raise calculix.CalculixError(calculix.NOT_FOUND)
    geometry = skfem_solver.hex_geometry(points, cells)
    results = []
    if solver in ("skfem", "both"):
        results.append(_solve_skfem(model, geometry, analysis=analysis, modes=modes, rtol=rtol))
    if solver in ("calculix", "both"):
        results.append(_solve_ccx(model, geometry, analysis=analysis, modes=modes, timeout=timeout,
                                  threads=threads, workdir=workdir))
    first = results[0]
    if len(results) == 2:
        first.other = results[1]
        first.solver = "both"
        first.differences = compare(results[0], results[1])
    return first


def _solve_skfem(model, geometry, *, analysis, modes, rtol) -> FEResult:
    from .kernels import skfem_solver

    t0 = time.perf_counter()
    if analysis == "modal":
        sol = skfem_solver.solve_modal(model, modes=modes, geometry=geometry, rtol=rtol)
        return FEResult(solver="skfem", analysis=analysis, frequencies=sol.frequencies, modes=sol.modes,
                        seconds=time.perf_counter() - t0, model=model)
    sol = skfem_solver.solve_static(model, rtol=rtol, geometry=geometry)
    total = float(sol.reaction[model.loaded_dofs()].sum()) if model.loaded_set else None
    reaction, stiffness = reaction_and_stiffness(model, sol.displacement, total)
    fields = skfem_solver.element_fields(geometry, sol.displacement, E=model.E, nu=model.nu)
    return FEResult(solver="skfem", analysis=analysis, reaction_force=reaction, stiffness=stiffness,
                    displacement=sol.displacement, cell_fields=fields, iterations=sol.iterations,
                    residual=sol.residual, seconds=time.perf_counter() - t0, model=model)


def _solve_ccx(model, geometry, *, analysis, modes, timeout, threads, workdir) -> FEResult:
    from .kernels import calculix, skfem_solver

    t0 = time.perf_counter()
    tmp = None
    if workdir is None:
        tmp = tempfile.mkdtemp(prefix="ctflow-ccx-")
        workdir = tmp
    try:
        deck = calculix.write_deck(model, Path(workdir) / f"{calculix.JOB}.inp", analysis=analysis, modes=modes)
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
                        seconds=time.perf_counter() - t0, model=model)
    if out.displacement is None:
        raise calculix.CalculixError("ccx wrote no displacements (DISP) into its .frd file")
    total = float(out.reaction[model.loaded_axis]) if out.reaction is not None else None
    if model.load_kind == "displace" and total is None:
        raise calculix.CalculixError("ccx wrote no reaction totals into its .dat file")
    reaction, stiffness = reaction_and_stiffness(model, out.displacement, total)
    fields = skfem_solver.element_fields(geometry, out.displacement, E=model.E, nu=model.nu)
    return FEResult(solver="calculix", analysis=analysis, reaction_force=reaction, stiffness=stiffness,
                    displacement=out.displacement, cell_fields=fields, point_stress=out.stress,
                    seconds=time.perf_counter() - t0, model=model)


def compare(a: FEResult, b: FEResult) -> dict[str, float]:
    """Relative differences of ``b`` from ``a``: reaction force, displacement (L2), frequencies (max)."""
    if a.analysis == "modal":
        k = min(len(a.frequencies), len(b.frequencies))
        rel = np.abs(b.frequencies[:k] - a.frequencies[:k]) / np.abs(a.frequencies[:k])
        return {"frequencies": float(rel.max()) if k else float("nan")}
    du = np.linalg.norm(b.displacement - a.displacement) / max(np.linalg.norm(a.displacement), 1e-300)
    dr = abs(b.reaction_force - a.reaction_force) / max(abs(a.reaction_force), 1e-300)
    return {"reaction_force": float(dr), "displacement_L2": float(du)}


# ---------------------------------------------------------------- the stage


class FemParams(Params):
    solver: Literal["skfem", "calculix", "both"] = "skfem"
    analysis: Literal["static", "modal"] = "static"
    modes: int = Field(6, ge=1, le=100, description="modal: how many eigenfrequencies")
    materials: dict[str, Material | DensityMapping] = Field(
        default_factory=lambda: {"default": Material(E=17000.0, nu=0.3)},
        description="per element set ('default' for the rest), or 'density' from the CT volume")
    load: Load = Field(default_factory=Load)
    rtol: float = Field(1e-10, gt=0, lt=1, description="CG's relative residual (built-in solver)")
    timeout: float = Field(600.0, gt=0, description="seconds before ccx is stopped")
    threads: int = Field(1, ge=1, description="ccx's OpenMP threads")


def _fail(ctx: StageContext, message: str) -> StageError:
    return StageError(f"stage {ctx.stage!r} (fem): {message}")


def _volume_for(ctx: StageContext, density: DensityMapping) -> CTVolume:
    art = ctx.input()
    found = None
    for up in art.ancestors():
        if up.kind.startswith("zarr/volume") and (density.volume is None or up.stage == density.volume):
            found = up
            break
    if found is None:
        which = f"stage {density.volume!r}" if density.volume else "a zarr/volume stage"
        raise _fail(ctx, f"materials.density: no upstream {which} to sample densities from")
    group = found.group()
    from ctflow import artifacts

    name = artifacts.main_array_name(group)
    spacing, origin = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)
    parent = group
    if "/" in name:
        parent = group[name.rpartition("/")[0]]
    for ms in dict(parent.attrs).get("ome", {}).get("multiscales", []):
        ds = ms["datasets"][0]
        if ds["path"] == name.rpartition("/")[2]:
            for t in ds.get("coordinateTransformations", []):
                if t["type"] == "scale":
                    spacing = tuple(t["scale"][-3:])
                elif t["type"] == "translation":
                    origin = tuple(t["translation"][-3:])
    return CTVolume(data=group[name], spacing=spacing, origin=origin)


def _result_mesh(mesh, result: FEResult):
    import meshio

    points, cells, _ = _hexahedra(mesh)
    point_data: dict[str, np.ndarray] = {}
    cell_data: dict[str, list[np.ndarray]] = {}
    model = result.model
    cell_data["youngs_modulus"] = [model.E]
    for k, v in mesh.cell_data.items():
        if len(v) == 1 and len(v[0]) == len(cells):
            cell_data[k] = [np.asarray(v[0])]
    if result.analysis == "static":
        point_data["displacement"] = result.displacement
        for k, v in result.cell_fields.items():
            cell_data[k] = [v]
        other = result.other
        if other is not None:
            point_data["displacement_calculix"] = other.displacement
            point_data["displacement_difference"] = other.displacement - result.displacement
            cell_data["von_mises_calculix"] = [other.cell_fields["von_mises"]]
        ccx = other if other is not None else (result if result.solver == "calculix" else None)
        if ccx is not None and ccx.point_stress is not None:
            point_data["stress_calculix"] = ccx.point_stress
    else:
        for i, shape in enumerate(result.modes if result.modes is not None else []):
            point_data[f"mode_{i + 1}"] = shape
        if result.other is not None and result.other.modes is not None:
            for i, shape in enumerate(result.other.modes):
                point_data[f"mode_{i + 1}_calculix"] = shape
    return meshio.Mesh(points, [("hexahedron", cells)], point_data=point_data, cell_data=cell_data,
                       point_sets=dict(mesh.point_sets or {}), cell_sets=dict(mesh.cell_sets or {}))


def fem_stage(ctx: StageContext):
    from .kernels import calculix

    p: FemParams = ctx.params
    mesh = ctx.input().open()
    if isinstance(mesh, dict):
        if "hex" not in mesh:
            raise _fail(ctx, f"the input has meshes {', '.join(mesh)}; the fem stage needs one named 'hex'")
        mesh = mesh["hex"]
    _, density = parse_materials(p.materials)
    volume = _volume_for(ctx, density) if density is not None else None
    # ccx runs in a local directory (the entry's own, or one uploaded to it)
    with paths.local_dir(ctx.path / Path(DECK).parent) as workdir:
        try:
            result = solve(mesh, materials=p.materials, load=p.load, solver=p.solver, analysis=p.analysis,
                           modes=p.modes, volume=volume, rtol=p.rtol, timeout=p.timeout, threads=p.threads,
                           workdir=workdir)
        except FEModelError as e:
            raise _fail(ctx, str(e)) from e
        # keep the deck (for `ctflow export ... .inp`), not ccx's bulky result files
        deck = workdir / Path(DECK).name
        if not deck.exists():
            calculix.write_deck(result.model, deck, analysis=p.analysis, modes=p.modes)
        for f in workdir.iterdir():
            if f.name != deck.name:
                f.unlink()
    summary = result.summary()
    rows = [{**summary, "solver": "skfem"} if result.other is not None else summary]
    if result.other is not None:
        rows.append(result.other.summary())
        summary = {**summary, "calculix": result.other.summary(),
                   **{f"relative_difference_{k}": v for k, v in result.differences.items()}}
    ctx.write_meshes({"result": _result_mesh(mesh, result)}, {"summary": summary, "rows": rows, "deck": DECK},
                     ext=".vtu")
    metrics = {k: v for k, v in summary.items() if not isinstance(v, dict)}
    metrics["elements"] = int(len(result.model.cells))
    metrics["nodes"] = int(len(result.model.points))
    return metrics


def export_deck(entry: Path, out: Path) -> list[Path]:
    """``ctflow export <stage> model.inp``: the CalculiX deck the stage solved (or would solve)."""
    src = entry / DECK
    if not src.exists():
        from ctflow.errors import ArtifactError

        raise ArtifactError(f"{entry}: this fem result keeps no CalculiX deck")
    Path(out).write_bytes(src.read_bytes())
    return [Path(out)]


task = Task(
    name="fem",
    version="1",
    params=FemParams,
    inputs={"input": "mesh/hex"},
    output="mesh/fe",
    run=fem_stage,
    libraries=("numpy", "scipy", "scikit-fem", "pyamg", "meshio"),
    exporters={".inp": export_deck},
    uses_chunks=False,
    description="solve the hexahedral mesh (scikit-fem and/or CalculiX): displacement, stress, stiffness, modes",
)
