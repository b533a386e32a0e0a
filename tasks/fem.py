"""The ``fem`` stage: solve the hexahedral mesh, with the built-in solver and/or CalculiX.

::

    [stages.fe]
    task = "fem"
    input = "mesh"
    solver = "skfem"            # "skfem" | "calculix" | "both" (solve twice and compare)
    analysis = "static"         # "static" | "modal"
    modes = 6
    element = "C3D8"            # or "C3D8I": incompatible modes, against shear locking in bending
    unloaded_parts = "error"    # or "drop": solve without the parts that carry no load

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
the relative differences between the solvers. Before the solve, every connected
part must carry load between the fixed and the loaded nodes; after it, the
stiffness must be finite, positive and above round-off (docs/design/fem-checks.md).
Parts dropped with ``unloaded_parts = "drop"`` stay in the result mesh, with NaN
results, and are named in the ``warnings`` of the metrics. ``ctflow export <stage> x.inp``
(or ``x.feb``, ``x.k``) writes the CalculiX, FEBio 4.0 or LS-DYNA deck (the last two for
static analyses; docs/design/fem-decks.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from ctflow import Params, StageContext, Task, paths

from ._lazy import lazy_module
from .kernels.fem.femodel import DensityMapping, FEModelError, Load, Material, parse_materials

fesolve = lazy_module("ctflow.tasks.kernels.fem.fesolve")
#: the solver's API, re-exported (``fem.solve``), imported on first use
SOLVER_API = ("CTVolume", "FEResult", "hexahedra", "solve")


def __getattr__(name: str):
    if name in SOLVER_API:
        return getattr(fesolve, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

DECK = "calculix/fem.inp"


# ---------------------------------------------------------------- the stage


class FemParams(Params):
    solver: Literal["skfem", "calculix", "both"] = Field(
        "skfem", description="the built-in solver, CalculiX (ccx), or both (solved twice and compared)")
    analysis: Literal["static", "modal"] = Field("static", description="linear static, or natural frequencies")
    modes: int = Field(6, ge=1, le=100, description="modal: how many eigenfrequencies")
    materials: dict[str, Material | DensityMapping] = Field(
        default_factory=lambda: {"default": Material(E=17000.0, nu=0.3)},
        description="per element set ('default' for the rest), or 'density' from the CT volume")
    load: Load = Field(default_factory=Load, description="boundary conditions: fix, displace, force")
    rtol: float = Field(1e-10, gt=0, lt=1, description="CG's relative residual (built-in solver)")
    timeout: float = Field(600.0, gt=0, description="seconds before ccx is stopped")
    threads: int = Field(1, ge=1, description="ccx's OpenMP threads")
    element: Literal["C3D8", "C3D8I"] = Field(
        "C3D8", description="C3D8: the fully integrated trilinear hexahedron; C3D8I: the same with "
                            "incompatible modes, against shear locking in bending")
    unloaded_parts: Literal["error", "drop"] = Field(
        "error", description="static: connected parts that carry no load between the fixed and the loaded "
                             "nodes (only fixed, or only moved rigidly): 'error' refuses the model naming them, "
                             "'drop' solves without them (NaN results, named in the warnings)")


def _volume_for(ctx: StageContext, density: DensityMapping) -> fesolve.CTVolume:
    art = ctx.input()
    found = None
    for up in art.ancestors():
        if up.kind.startswith("zarr/volume") and (density.volume is None or up.stage == density.volume):
            found = up
            break
    if found is None:
        which = f"stage {density.volume!r}" if density.volume else "a zarr/volume stage"
        raise ctx.fail(f"no upstream {which} to sample densities from", key="materials.density")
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
    return fesolve.CTVolume(data=group[name], spacing=spacing, origin=origin)


def _result_mesh(mesh, result: fesolve.FEResult):
    import meshio

    points, cells, _ = fesolve.hexahedra(mesh)
    point_data: dict[str, np.ndarray] = {}
    cell_data: dict[str, list[np.ndarray]] = {}
    model = result.model
    cell_data["youngs_modulus"] = [model.on_mesh(model.E)]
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
    p: FemParams = ctx.params
    mesh = ctx.input().open()
    if isinstance(mesh, dict):
        if "hex" not in mesh:
            raise ctx.fail(f"the input has meshes {', '.join(mesh)}; the fem stage needs one named 'hex'")
        mesh = mesh["hex"]
    _, density = parse_materials(p.materials)
    volume = _volume_for(ctx, density) if density is not None else None
    # ccx runs in a local directory (the entry's own, or one uploaded to it)
    with paths.local_dir(ctx.path / Path(DECK).parent) as workdir:
        try:
            result = fesolve.solve(mesh, materials=p.materials, load=p.load, solver=p.solver, analysis=p.analysis,
                                   modes=p.modes, volume=volume, rtol=p.rtol, timeout=p.timeout, threads=p.threads,
                                   workdir=workdir, element=p.element, unloaded_parts=p.unloaded_parts)
            # keep the deck (for `ctflow export ... .inp`), not ccx's bulky result files
            deck = workdir / Path(DECK).name
            if not deck.exists():
                fesolve.write_deck(result.model, deck, analysis=p.analysis, modes=p.modes, element=p.element)
            if p.analysis == "static":  # the FEBio and LS-DYNA decks (`ctflow export ... .feb / .k`)
                from .kernels.fem import febio, lsdyna

                for rel, write in ((FEB, febio.write_feb), (KEYFILE, lsdyna.write_k)):
                    with paths.local_dir(ctx.path / Path(rel).parent) as out:
                        write(result.model, out / Path(rel).name)
        except FEModelError as e:
            raise ctx.fail(str(e), key=e.key) from e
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
    metrics["elements"] = int(len(result.model.cells))  # those solved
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


FEB = "febio/fem.feb"
KEYFILE = "lsdyna/fem.k"


def _export_kept(entry: Path, out: Path, rel: str, what: str) -> list[Path]:
    src = entry / rel
    if not src.exists():
        from ctflow.errors import ArtifactError

        raise ArtifactError(f"{entry}: this fem result keeps no {what}; it is written for static analyses")
    Path(out).write_bytes(src.read_bytes())
    return [Path(out)]


def export_feb(entry: Path, out: Path) -> list[Path]:
    """``ctflow export <stage> model.feb``: the model as an FEBio 4.0 file (static analyses)."""
    return _export_kept(entry, out, FEB, "FEBio model")


def export_k(entry: Path, out: Path) -> list[Path]:
    """``ctflow export <stage> model.k``: the model as an LS-DYNA keyword deck (static analyses)."""
    return _export_kept(entry, out, KEYFILE, "LS-DYNA deck")


task = Task(
    name="fem",
    version="2",
    params=FemParams,
    inputs={"input": "mesh/hex"},
    output="mesh/fe",
    run=fem_stage,
    libraries=("numpy", "scipy", "scikit-fem", "pyamg", "meshio"),
    exporters={".inp": export_deck, ".feb": export_feb, ".k": export_k},
    headline=("stiffness_N_per_mm", "reaction_force_N", "max_von_mises_MPa", "max_displacement_mm"),
    opens={"ParaView (displacement, stress, von Mises)": "meshes/result.vtu", "CalculiX deck": DECK,
           "FEBio model": FEB, "LS-DYNA deck": KEYFILE},
    uses_chunks=False,
    quality_fields=("scaled_jacobian",),  # carried over from the hex mesh
    stress_fields=("von_mises",),
    description="solve the hexahedral mesh (scikit-fem and/or CalculiX): displacement, stress, stiffness, modes",
)
