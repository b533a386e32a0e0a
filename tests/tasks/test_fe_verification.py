"""FE verification against published and analytic answers, both solvers, both hexahedra.

* MacNeal & Harder's 3D patch test (Finite Elem. Anal. Des. 1, 1985): seven distorted
  hexahedra filling the unit cube, linear displacements on its eight corners, constant
  stress at every Gauss point.
* A cantilever L × h × h under a tip load against Euler–Bernoulli plus Timoshenko's shear
  term, δ = P L³ / 3EI + P L / κGA (κ = 5/6): the fully integrated C3D8 locks, C3D8I does not.
* The CT-density mapping (grey value -> ρ -> E = a ρ^b) against the peer ``py_bonemat_abaqus``
  on the same mesh, volume, calibration and power law.

The bar in tension (k = E A / L) is verified in ``test_fem.py``. The figures these tests
measure are tabled in ``docs/design/fem-verification.md``.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from ctflow.tasks.kernels.fem import calculix, femodel, fesolve, hex8i, materials, skfem_solver
from femtasks.meshes import box_mask, voxel_hexmesh

ELEMENTS = ("C3D8", "C3D8I")
#: py_bonemat_abaqus's Python 2 regular expressions (non-raw strings), compiled as it is loaded
pytestmark = pytest.mark.filterwarnings("ignore:invalid escape sequence:DeprecationWarning")


@pytest.fixture
def ccx(require):
    require(calculix.ccx_path() is not None, calculix.NOT_FOUND)


def _run_ccx(model, workdir: Path, element: str, *, el_print: bool = False) -> tuple[calculix.CalculixResult, str]:
    """Write ``model``'s deck (optionally asking for integration-point stresses), run ccx: (result, .dat text)."""
    deck = calculix.write_deck(model, workdir / f"{calculix.JOB}.inp", element=element)
    if el_print:  # *EL PRINT puts the stresses at the integration points into the .dat file
        deck.write_text(deck.read_text().replace("*END STEP", "*EL PRINT, ELSET=EALL\nS\n*END STEP"))
    result = calculix.run_ccx(deck)
    return result, deck.with_suffix(".dat").read_text()


def _dat_stresses(dat_text: str) -> np.ndarray:
    """(C, Q, 6) integration-point stresses of a ``*EL PRINT`` block, reordered to XX YY ZZ XY YZ XZ.

    ccx prints ``elem, integ.pnt., sxx, syy, szz, sxy, sxz, syz``, 7 significant digits.
    """
    block = dat_text.split("stresses (elem, integ.pnt.")[-1].splitlines()[2:]
    rows = []
    for line in block:
        parts = line.split()
        if len(parts) != 8:
            break
        rows.append([float(v) for v in parts])
    rows = np.array(rows)
    n_elem, n_ip = int(rows[:, 0].max()), int(rows[:, 1].max())
    return rows[:, 2:].reshape(n_elem, n_ip, 6)[:, :, [0, 1, 2, 3, 5, 4]]


# ---------------------------------------------------------------- MacNeal–Harder patch test

#: the cube's corners (VTK order) and the eight interior nodes, MacNeal & Harder (1985), table 1
CUBE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
INTERIOR = np.array([(0.249, 0.342, 0.192), (0.826, 0.288, 0.288), (0.850, 0.649, 0.263),
                     (0.273, 0.750, 0.230), (0.320, 0.186, 0.643), (0.677, 0.305, 0.683),
                     (0.788, 0.693, 0.644), (0.165, 0.745, 0.702)])
PATCH_E, PATCH_NU = 1e6, 0.25
#: σxx = σyy = σzz = 2000, τxy = τyz = τxz = 400 (XX YY ZZ XY YZ XZ)
PATCH_STRESS = np.array([2000.0, 2000.0, 2000.0, 400.0, 400.0, 400.0])


def patch_displacement(p: np.ndarray) -> np.ndarray:
    """u = 1e-3 (2x + y + z)/2, v = 1e-3 (x + 2y + z)/2, w = 1e-3 (x + y + 2z)/2: (P, 3)."""
    x, y, z = np.asarray(p, float).T
    return 1e-3 * np.stack([2 * x + y + z, x + 2 * y + z, x + y + 2 * z], axis=1) / 2


def macneal_harder_patch() -> tuple[np.ndarray, np.ndarray]:
    """The seven-element patch: points (16, 3) (the cube's corners first), cells (7, 8), VTK order.

    One element is the interior hexahedron; each of the six others joins a face of it to the
    cube's face beyond (the interior face as the base, so that every Jacobian is positive).
    """
    points = np.vstack([CUBE, INTERIOR])
    outward = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    cells = [list(range(8, 16))] + [[*(np.array(f) + 8), *f] for f in outward]
    return points, np.array(cells, dtype=np.int64)


def patch_model() -> femodel.FEModel:
    """The patch as a real :class:`FEModel`: one node set per corner, each displaced along x, y and z.

    ``build_model`` prescribes one value per (node set, axis), so node-wise linear
    displacements take a set per node; the model class needs nothing else.
    """
    points, cells = macneal_harder_patch()
    u = patch_displacement(CUBE)
    sets = {f"corner{i}": [i] for i in range(8)}
    displace = [femodel.Prescribed(set=f"corner{i}", axis="xyz"[a], value=float(u[i, a]))
                for i in range(8) for a in range(3)]
    return femodel.build_model(points, cells, point_sets=sets, cell_sets={},
                               materials={"default": {"E": PATCH_E, "nu": PATCH_NU}},
                               load=femodel.Load(displace=displace))


def gauss_point_stress(model: femodel.FEModel, displacement: np.ndarray, element: str) -> np.ndarray:
    """(C, 8, 6) stress at every Gauss point, XX YY ZZ XY YZ XZ, from the nodal displacements.

    For C3D8I the incompatible modes' amplitudes are recovered element by element,
    α = −K_αα⁻¹ K_αu u_e, and their strains added: the stress the element itself carries.
    """
    geo = skfem_solver.hex_geometry(model.points, model.cells)
    lam = model.E * model.nu / ((1 + model.nu) * (1 - 2 * model.nu))
    mu = model.E / (2 * (1 + model.nu))
    ue = displacement[geo.cells]  # (C, 8, 3)
    grad = np.einsum("cqai,caj->cqji", geo.grad, ue)  # du_j/dx_i as (C, Q, j, i)
    if element == "C3D8I":
        Gi = hex8i.incompatible_gradients(model.points[geo.cells], geo.det)  # (C, Q, 3 modes, 3)
        K = hex8i.isotropic_stiffness(np.concatenate([geo.grad, Gi], axis=2), geo.dx, lam, mu)
        rhs = np.einsum("cij,cj->ci", K[:, 24:, :24], ue.reshape(len(ue), 24))[..., None]
        alpha = -np.linalg.solve(K[:, 24:, 24:], rhs).reshape(-1, 3, 3)  # (C, mode, axis)
        grad = grad + np.einsum("cqki,ckj->cqji", Gi, alpha)
    eps = 0.5 * (grad + np.swapaxes(grad, 2, 3))
    sig = 2 * mu[:, None, None, None] * eps + (lam[:, None] * np.trace(eps, axis1=2, axis2=3))[..., None, None] \
        * np.eye(3)
    return np.stack([sig[..., 0, 0], sig[..., 1, 1], sig[..., 2, 2], sig[..., 0, 1], sig[..., 1, 2],
                     sig[..., 0, 2]], axis=-1)


def _patch_error(stress: np.ndarray) -> float:
    return float(np.abs(stress - PATCH_STRESS).max() / PATCH_STRESS.max())


def test_patch_mesh_is_the_published_one():
    points, cells = macneal_harder_patch()
    geo = skfem_solver.hex_geometry(points, cells)
    assert (geo.det > 0).all()
    assert geo.dx.sum() == pytest.approx(1.0, rel=1e-12)  # the seven elements fill the unit cube
    assert np.array_equal(np.unique(cells), np.arange(16))


@pytest.mark.parametrize("element", ELEMENTS)
def test_macneal_harder_patch_builtin(element):
    model = patch_model()
    sol = skfem_solver.solve_static(model, rtol=1e-14, element=element)
    err_u = np.abs(sol.displacement - patch_displacement(model.points)).max() / 1e-3
    err = _patch_error(gauss_point_stress(model, sol.displacement, element))
    print(f"patch built-in {element}: max |Δσ|/σ = {err:.1e} at 56 Gauss points, interior nodes |Δu|/u = {err_u:.1e}")
    assert err_u < 1e-10
    assert err < 1e-8


def test_macneal_harder_patch_ccx_c3d8(ccx, tmp_path):
    model = patch_model()
    out, dat = _run_ccx(model, tmp_path, "C3D8", el_print=True)
    stress = _dat_stresses(dat)
    assert stress.shape == (7, 8, 6)
    err = _patch_error(stress)
    err_u = np.abs(out.displacement - patch_displacement(model.points)).max() / 1e-3
    print(f"patch ccx C3D8: max |Δσ|/σ = {err:.1e} (.dat, 7 digits), |Δu|/u = {err_u:.1e}")
    assert err < 1e-6  # all that the .dat's 7 significant digits can show
    assert err_u < 1e-8
    # the .frd's nodal stresses, extrapolated from the integration points, come out uniformly 4e-5 low
    assert _patch_error(out.stress) < 1e-4


@pytest.mark.xfail(strict=True, reason="ccx 2.20's C3D8I does not pass the patch test on distorted hexahedra: "
                                       "interior displacements 12% off, Gauss-point stresses up to 78% off (exact on cubes)")
def test_macneal_harder_patch_ccx_c3d8i(ccx, tmp_path):
    model = patch_model()
    out, dat = _run_ccx(model, tmp_path, "C3D8I", el_print=True)
    err = _patch_error(_dat_stresses(dat))
    err_u = np.abs(out.displacement - patch_displacement(model.points)).max() / 1e-3
    print(f"patch ccx C3D8I: max |Δσ|/σ = {err:.2f}, |Δu|/u = {err_u:.3f}")
    assert err < 1e-6


def test_ccx_c3d8i_passes_the_patch_test_on_cubes(ccx, tmp_path):
    """The same linear field on a 2 × 2 × 2 patch of cubes, the centre node free: ccx's C3D8I is exact."""
    mesh = voxel_hexmesh(box_mask(2, 2, 2), spacing=0.5)
    points, cells = mesh.points, mesh.cells[0].data
    centre = int(np.flatnonzero(np.isclose(points, 0.5).all(axis=1))[0])
    outer = [i for i in range(len(points)) if i != centre]
    u = patch_displacement(points)
    displace = [femodel.Prescribed(set=f"n{i}", axis="xyz"[a], value=float(u[i, a])) for i in outer for a in range(3)]
    model = femodel.build_model(points, cells, point_sets={f"n{i}": [i] for i in outer}, cell_sets={},
                                materials={"default": {"E": PATCH_E, "nu": PATCH_NU}},
                                load=femodel.Load(displace=displace))
    _, dat = _run_ccx(model, tmp_path, "C3D8I", el_print=True)
    assert _patch_error(_dat_stresses(dat)) < 1e-6


# ---------------------------------------------------------------- cantilever against beam theory

BEAM_L, BEAM_H, BEAM_E, BEAM_NU, BEAM_P = 10.0, 1.0, 1e4, 0.3, 1.0  # mm, mm, MPa, 1, N
#: elements along x, y, z: coarse, middle, fine
BEAM_MESHES = [(10, 1, 1), (20, 3, 3), (40, 3, 3)]


def beam_deflection(*, shear: bool = True) -> float:
    """Tip deflection of a clamped square cantilever: P L³ / 3EI (+ P L / κGA, κ = 5/6), mm."""
    inertia = BEAM_H ** 4 / 12
    shear_modulus = BEAM_E / (2 * (1 + BEAM_NU))
    bending = BEAM_P * BEAM_L ** 3 / (3 * BEAM_E * inertia)
    return bending + (BEAM_P * BEAM_L / (5 / 6 * shear_modulus * BEAM_H ** 2) if shear else 0.0)


def beam_mesh(nx: int, ny: int, nz: int):
    """A voxel mesh of nx × ny × nz elements scaled to L × h × h, point sets xmin .. zmax."""
    mesh = voxel_hexmesh(box_mask(nx, ny, nz))
    mesh.points = mesh.points * np.array([BEAM_L / nx, BEAM_H / ny, BEAM_H / nz])
    return mesh


BEAM_LOAD = {"fix": "xmin", "force": {"set": "xmax", "axis": "z", "value": BEAM_P}}


def beam_model(nx: int, ny: int, nz: int) -> femodel.FEModel:
    mesh = beam_mesh(nx, ny, nz)
    return femodel.build_model(mesh.points, mesh.cells[0].data, point_sets=mesh.point_sets, cell_sets={},
                               materials={"default": {"E": BEAM_E, "nu": BEAM_NU}}, load=BEAM_LOAD)


def _tip(model: femodel.FEModel, displacement: np.ndarray) -> float:
    """The end face's mean deflection along the load, mm."""
    return float(displacement[model.node_sets["xmax"], 2].mean())


def _cantilever_errors(solve, solver: str) -> dict[tuple[str, tuple[int, int, int]], float]:
    ref = beam_deflection()
    errors = {}
    for element in ELEMENTS:
        for n in BEAM_MESHES:
            model = beam_model(*n)
            errors[element, n] = _tip(model, solve(model, element)) / ref - 1.0
    lines = [f"{e} {'x'.join(map(str, n))}: {v:+.2%}" for (e, n), v in errors.items()]
    print(f"cantilever {solver}: δ/δ_ref − 1 (δ_ref = {ref:.5f} mm, of which shear {ref - beam_deflection(shear=False):.5f}): "
          + ", ".join(lines))
    return errors


def _assert_locking_and_bar(errors):
    coarse, middle, fine = BEAM_MESHES
    assert errors["C3D8", coarse] < -0.30  # C3D8 locks: over 30% stiff at 10×1×1
    assert -0.14 < errors["C3D8", middle] < -0.09  # about 11% at 20×3×3
    assert errors["C3D8", fine] < -0.04  # still 5% at 40×3×3
    assert abs(errors["C3D8I", fine]) < 0.02  # the bar: C3D8I within 2% on the finest mesh
    assert all(abs(errors["C3D8I", n]) < 0.02 for n in BEAM_MESHES)  # ... and on all three


def test_cantilever_builtin_c3d8_locks_c3d8i_meets_beam_theory():
    errors = _cantilever_errors(lambda model, element: skfem_solver.solve_static(model, element=element).displacement,
                                 "built-in")
    _assert_locking_and_bar(errors)


def test_cantilever_ccx_c3d8_locks_c3d8i_meets_beam_theory(ccx, tmp_path):
    runs = iter(range(100))

    def solve(model, element):
        work = tmp_path / str(next(runs))
        work.mkdir()
        return _run_ccx(model, work, element)[0].displacement

    _assert_locking_and_bar(_cantilever_errors(solve, "ccx"))


@pytest.mark.parametrize("element", ELEMENTS)
def test_cantilever_through_fesolve_both_solvers_agree(ccx, element):
    """The stage's path: ``fesolve.solve(..., element=...)`` with both solvers, the fine mesh."""
    mesh = beam_mesh(*BEAM_MESHES[-1])
    r = fesolve.solve(mesh, materials={"default": {"E": BEAM_E, "nu": BEAM_NU}}, load=BEAM_LOAD, solver="both",
                      element=element)
    print(f"fesolve.solve(solver='both', element={element!r}) 40x3x3: built-in vs ccx displacement_L2 "
          f"{r.differences['displacement_L2']:.1e}, tip {BEAM_P / r.stiffness:.5f} mm")
    assert r.differences["displacement_L2"] < 1e-4
    tip = BEAM_P / r.stiffness  # force control: the stiffness is P over the end face's mean deflection
    assert tip == pytest.approx(_tip(r.model, r.displacement), rel=1e-12)
    bar = 0.02 if element == "C3D8I" else 0.06
    assert abs(tip / beam_deflection() - 1) < bar


# ---------------------------------------------------------------- density mapping against py_bonemat_abaqus

#: ρ = a + b·HU (g/cm³) and E = c·ρ^d (MPa), the same for both
RHO_A, RHO_B, E_C, E_D = 0.1, 0.0007, 6850.0, 1.49
CT_SHAPE, CT_SPACING, CT_ORIGIN = (26, 24, 22), 0.6, (-1.0, 2.0, 0.5)  # (Z, Y, X); mm; the (z, y, x) of voxel 0


def py_bonemat():
    """The ``py_bonemat_abaqus`` modules, importable on Python 3.

    Its 1.0.9 release (2016, the last on PyPI) is Python 2 code. Three lines stop it on
    Python 3, and are neutralised as it is loaded, nothing else changed:
    ``classes.py``'s ``__slots__`` (ignored by Python 2's old-style classes; on Python 3 the
    hexahedron's slots name its own method, an error), ``data_import``'s ``import dicom``
    (pydicom's name before 1.0; only DICOM input uses it) and ``_create_part``'s
    ``exec('ele = ...')``, which cannot bind a local name on Python 3.
    """
    spec = importlib.util.find_spec("py_bonemat_abaqus")
    if spec is None:
        pytest.skip("py_bonemat_abaqus is not installed (pip install -e .[bench])")
    folder = Path(spec.origin).parent
    fixes = {
        "classes": [(r"^(\s*)__slots__ = .*$", r"\1pass")],
        "data_import": [(r"^import dicom$", "import pydicom as dicom"),
                        (r"exec\('ele = ' \+ eletype \+ '\(int\(e\[0\]\), pts, e\[1:\]\)'\)",
                         "ele = globals()[eletype](int(e[0]), pts, e[1:])")],
    }
    saved = {k: v for k, v in sys.modules.items() if k.startswith("py_bonemat_abaqus")}
    modules = {}
    try:
        sys.modules["py_bonemat_abaqus"] = importlib.import_module("py_bonemat_abaqus")
        for name in ("version", "general", "classes", "calc", "data_import"):
            source = (folder / f"{name}.py").read_text()
            for pattern, replacement in fixes.get(name, []):
                source, n = re.subn(pattern, replacement, source, flags=re.M)
                if n == 0:
                    pytest.skip(f"py_bonemat_abaqus/{name}.py is not the 1.0.9 this test knows ({pattern!r})")
            module = types.ModuleType(f"py_bonemat_abaqus.{name}")
            module.__file__ = str(folder / f"{name}.py")
            sys.modules[module.__name__] = module
            exec(compile(source, module.__file__, "exec"), module.__dict__)
            modules[name] = module
    finally:
        for k in [k for k in sys.modules if k.startswith("py_bonemat_abaqus")]:
            del sys.modules[k]
        sys.modules.update(saved)
    return types.SimpleNamespace(**modules)


def ct_volume(*, features: bool = True) -> np.ndarray:
    """(Z, Y, X) int16 HU-like volume: a smooth density field and, with ``features``, a dense
    inclusion (r = 2 mm) and a low-density channel (r = 1 mm), both sharper than an element."""
    z, y, x = np.meshgrid(*[np.arange(n) * CT_SPACING + o for n, o in zip(CT_SHAPE, CT_ORIGIN, strict=True)],
                          indexing="ij")
    hu = 500 + 350 * np.sin(0.35 * x + 0.2 * z) * np.cos(0.25 * y) + 20 * z
    if features:
        hu[(x - 6.0) ** 2 + (y - 9.0) ** 2 + (z - 6.0) ** 2 < 2.0 ** 2] = 1700
        hu[((x - 8.0) ** 2 + (z - 9.0) ** 2 < 1.0) & (y > 5)] = 80
    return np.round(hu).astype(np.int16)


def block_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A 5 × 4 × 3 block of 1.7 × 1.9 × 2.3 mm hexahedra, rotated and shifted off the CT grid."""
    mesh = voxel_hexmesh(box_mask(5, 4, 3))
    p = mesh.points * np.array([1.7, 1.9, 2.3])
    a, b = np.radians(17.0), np.radians(9.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    p = (p - p.mean(axis=0)) @ (rz @ rx).T + np.array([7.3, 9.1, 6.4])
    return p, mesh.cells[0].data


def write_bonemat_inputs(folder: Path, volume, points, cells, *, integration: str, steps: int):
    """The CT as a legacy-VTK rectilinear grid, the parameters file and the Abaqus mesh that py_bonemat reads."""
    z0, y0, x0 = CT_ORIGIN
    axes = [np.arange(n) * CT_SPACING + o for n, o in zip(volume.shape[::-1], (x0, y0, z0), strict=True)]
    dims = " ".join(str(n) for n in volume.shape[::-1])
    coords = "".join(f"{name}_COORDINATES {len(v)} double\n" + " ".join(f"{c:.6f}" for c in v) + "\n"
                     for name, v in zip("XYZ", axes, strict=True))
    values = "\n".join(" ".join(map(str, row)) for row in volume.reshape(-1, volume.shape[-1]))  # x fastest
    (folder / "ct.vtk").write_text(
        f"# vtk DataFile Version 3.0\nctflow\nASCII\nDATASET RECTILINEAR_GRID\nDIMENSIONS {dims}\n{coords}"
        f"CELL_DATA {np.prod([n - 1 for n in volume.shape])}\nPOINT_DATA {volume.size}\n"
        f"SCALARS scalars short\nLOOKUP_TABLE default\n{values}\n")
    (folder / "parameters.txt").write_text(
        f"integration = {integration}\ngapValue = 0\ngroupingDensity = mean\nintSteps = {steps}\n"
        f"rhoQCTa = {RHO_A}\nrhoQCTb = {RHO_B}\ncalibrationCorrect = False\nnumEparam = single\n"
        f"Ea1 = 0\nEb1 = {E_C}\nEc1 = {E_D}\nminVal = 0.000001\npoisson = 0.3\n")
    nodes = "".join(f"{i + 1}, {x:.9f}, {y:.9f}, {z:.9f}\n" for i, (x, y, z) in enumerate(points))
    elements = "".join(f"{e + 1}, " + ", ".join(str(n + 1) for n in c) + "\n" for e, c in enumerate(cells))
    (folder / "block.inp").write_text(f"*Heading\nctflow density-mapping check\n*Part, name=BLOCK\n*Node\n{nodes}"
                                      f"*Element, type=C3D8\n{elements}*End Part\n")


def bonemat_moduli(pbm, folder: Path) -> np.ndarray:
    """py_bonemat's per-element moduli (MPa), through its own readers and calculation."""
    param = pbm.data_import.import_parameters(str(folder / "parameters.txt"))
    parts = pbm.data_import.import_mesh(str(folder / "block.inp"), param)
    vtk = pbm.data_import.import_ct_data(str(folder / "ct.vtk"))
    parts = pbm.calc.calc_mat_props(parts, param, vtk)
    order = np.argsort([e.indx for e in parts[0].elements])
    return np.asarray(parts[0].moduli, float)[order]


#: py_bonemat runs per volume: (integration, n) with n³ points per element
PEER_RUNS = {"smooth": [("HU", 6)], "features": [("HU", 2), ("HU", 4), ("HU", 6), ("E", 4)]}


@pytest.fixture(scope="module")
def density_case(tmp_path_factory):
    """Per volume ("smooth", "features"): ctflow's moduli and py_bonemat's, {(integration, n): (C,) MPa}."""
    pbm = py_bonemat()
    points, cells = block_mesh()
    case = {}
    for name, runs in PEER_RUNS.items():
        volume = ct_volume(features=name == "features")
        _, _, E = materials.map_density(volume, points, cells, spacing=(CT_SPACING,) * 3, origin=CT_ORIGIN,
                                        calibration=[[0.0, RHO_A], [1000.0, RHO_A + 1000.0 * RHO_B]],
                                        a=E_C, b=E_D, E_min=1e-6, rho_min=1e-6, bins=0)
        peer = {}
        for integration, steps in runs:
            folder = tmp_path_factory.mktemp(f"bonemat-{name}-{integration}-{steps}")
            write_bonemat_inputs(folder, volume, points, cells, integration=integration, steps=steps)
            peer[integration, steps] = bonemat_moduli(pbm, folder)
        case[name] = E, peer
    return case


def _spread(E, ref) -> tuple[float, float, float]:
    rel = (E - ref) / ref
    return float(np.abs(rel).mean()), float(rel.std()), float(np.abs(rel).max())


def test_density_mapping_matches_py_bonemat_on_a_smooth_volume(density_case):
    """ctflow averages HU at the 2×2×2 Gauss points, then maps; py_bonemat's ``integration = HU``
    averages HU over n³ points (n = 6 here), then maps: the same quantity, two quadratures of the
    same trilinear field. On a smooth field they agree to the quadratures' error."""
    E, peer = density_case["smooth"]
    mean, std, worst = _spread(E, peer["HU", 6])
    print(f"smooth CT: ctflow vs py_bonemat HU 6³: |ΔE|/E mean {mean:.3%}, std {std:.3%}, max {worst:.3%}, "
          f"E {E.min():.0f}..{E.max():.0f} MPa, {len(E)} elements")
    assert mean < 1e-3 and worst < 5e-3


def test_density_mapping_against_py_bonemat_with_sharp_features(density_case):
    """An inclusion and a channel sharper than an element: ctflow's 8 Gauss samples per element
    differ from the 6³-point average by as much as py_bonemat's own 2³ rule does; py_bonemat's
    4³ rule is closer. The difference is the sampling, not the mapping."""
    E, peer = density_case["features"]
    ref = peer["HU", 6]
    ours, own2, own4 = _spread(E, ref), _spread(peer["HU", 2], ref), _spread(peer["HU", 4], ref)
    print(f"CT with features, |ΔE|/E against py_bonemat HU 6³ (mean, std, max): ctflow 2³ Gauss "
          f"{ours[0]:.2%}, {ours[1]:.2%}, {ours[2]:.2%}; py_bonemat 2³ {own2[0]:.2%}, {own2[1]:.2%}, {own2[2]:.2%}; "
          f"py_bonemat 4³ {own4[0]:.2%}, {own4[1]:.2%}, {own4[2]:.2%}")
    assert ours[0] < 0.03 and ours[2] < 0.25
    assert ours[0] < 1.2 * own2[0] and ours[2] < 1.2 * own2[2]  # no worse than the peer's own 8-point rule


def test_density_mapping_against_py_bonemat_default_e_integration(density_case):
    """py_bonemat's default (``integration = E``, Bonemat V3) maps every sample to E and averages E;
    ctflow maps the average HU. E = c ρ^d is convex (d > 1), so the mean of E is the larger
    (Jensen): ctflow's moduli sit below V3's, by an amount that grows with the HU spread inside
    an element (largest at the inclusion's and the channel's edges)."""
    E, peer = density_case["features"]
    mean, std, worst = _spread(E, peer["E", 4])
    signed = float(((E - peer["E", 4]) / peer["E", 4]).mean())
    v2_v3 = float(((peer["HU", 4] - peer["E", 4]) / peer["E", 4]).mean())
    print(f"CT with features, ctflow vs py_bonemat E 4³ (V3): |ΔE|/E mean {mean:.2%} (signed {signed:+.2%}), "
          f"std {std:.2%}, max {worst:.2%}; py_bonemat's own HU 4³ vs E 4³: {v2_v3:+.2%}")
    assert (peer["HU", 4] <= peer["E", 4] * (1 + 1e-12)).all()  # Jensen, on the peer's own rule
    assert signed < 0 and mean < 0.05
