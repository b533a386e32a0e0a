"""The fem stage's kernels: assembly against scikit-fem's own, model checks, deck and result files."""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.kernels.fem import calculix, femodel, materials, skfem_solver
from femtasks.meshes import box_mask, floating_mask, voxel_hexmesh


def _box(nx=3, ny=2, nz=4, noise=0.0):
    m = voxel_hexmesh(box_mask(nx, ny, nz), spacing=0.5)
    p = m.points + noise * np.random.default_rng(0).standard_normal(m.points.shape)
    return p, m.cells[0].data, m


def test_assembly_matches_scikit_fem_asm():
    from skfem import Basis, BilinearForm, ElementHex1, ElementVector, MeshHex1, asm
    from skfem.helpers import ddot, dot, sym_grad, trace
    from skfem.io.meshio import INV_HEX_MAPPING

    p, c, _ = _box(noise=0.04)
    E = np.linspace(100, 200, len(c))
    nu = np.full(len(c), 0.3)
    rho = np.linspace(1, 2, len(c))
    K, M = skfem_solver.assemble(skfem_solver.hex_geometry(p, c), len(p), E=E, nu=nu, rho=rho)
    mesh = MeshHex1(np.ascontiguousarray(p.T), np.ascontiguousarray(c.T[INV_HEX_MAPPING[:8]]))
    basis = Basis(mesh, ElementVector(ElementHex1()), intorder=2)
    assert np.array_equal(basis.nodal_dofs, np.arange(3 * len(p)).reshape(-1, 3).T)  # interleaved dofs

    @BilinearForm
    def elasticity(u, v, w):
        return 2 * w["mu"] * ddot(sym_grad(u), sym_grad(v)) + w["lam"] * trace(sym_grad(u)) * trace(sym_grad(v))

    @BilinearForm
    def mass(u, v, w):
        return w["rho"] * dot(u, v)

    q = basis.X.shape[1]
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    K2 = asm(elasticity, basis, lam=np.repeat(lam[:, None], q, 1), mu=np.repeat(mu[:, None], q, 1))
    M2 = asm(mass, basis, rho=np.repeat(rho[:, None] * 1e-9, q, 1))
    assert abs(K - K2).max() <= 1e-12 * abs(K2).max()
    assert abs(M - M2).max() <= 1e-12 * abs(M2).max()
    # rigid-body modes are in K's nullspace
    B = femodel.rigid_body_modes(p)
    assert np.abs(K @ B).max() <= 1e-9 * abs(K).max()


def test_element_fields_of_a_uniform_strain():
    p, c, _ = _box(noise=0.03)
    eps = 1e-3
    u = np.zeros_like(p)
    u[:, 2] = -eps * p[:, 2]
    geo = skfem_solver.hex_geometry(p, c)
    f = skfem_solver.element_fields(geo, u, E=np.full(len(c), 1000.0), nu=np.zeros(len(c)))
    assert np.allclose(f["strain"][:, 2], -eps) and np.allclose(f["strain"][:, [0, 1, 3, 4, 5]], 0, atol=1e-15)
    assert np.allclose(f["stress"][:, 2], -1.0) and np.allclose(f["von_mises"], 1.0)


def test_face_area_weights_are_consistent_nodal_loads():
    p, c, m = _box(4, 4, 2)
    nodes = m.point_sets["zmax"]
    w = femodel.face_area_weights(p, c, nodes)
    assert w.sum() == pytest.approx(1.0)
    # a 4x4 face: corners 1/4, edges 1/2, interior 1 of the unit quarter-area
    assert sorted(set(np.round(w * 64, 9))) == [1.0, 2.0, 4.0]


def test_floating_part_and_rigid_body_modes_are_named():
    mask, labels = floating_mask()
    m = voxel_hexmesh(mask, labels=labels)
    p, c = m.points, m.cells[0].data
    sets = {k: v[0] for k, v in m.cell_sets.items()}
    zmin = m.point_sets["zmin"]
    fixed = (3 * zmin[:, None] + np.arange(3)).ravel()
    with pytest.raises(femodel.FEModelError, match="element set 'label-3'.*floating part"):
        femodel.check_constraints(p, c, fixed, cell_sets=sets)
    # the column alone, fixed in z only: free to slide in x, y and spin about z
    col = voxel_hexmesh(box_mask(3, 3, 6))
    z0 = col.point_sets["zmin"]
    with pytest.raises(femodel.FEModelError, match="3 rigid-body mode.*translation along x"):
        femodel.check_constraints(col.points, col.cells[0].data, 3 * z0 + 2)
    femodel.check_constraints(col.points, col.cells[0].data, (3 * z0[:, None] + np.arange(3)).ravel())


def test_density_mapping_kernel():
    vol = np.broadcast_to(np.arange(8, dtype=float)[:, None, None], (8, 4, 4))  # grey = z index
    m = voxel_hexmesh(box_mask(4, 4, 8))
    grey = materials.element_grey_values(vol, m.points, m.cells[0].data, spacing=(1, 1, 1), origin=(0.5, 0.5, 0.5))
    zc = m.points[m.cells[0].data][:, :, 2].mean(axis=1)
    inner = (zc > 1) & (zc < 7)  # trilinear is exact inside; the end layers clamp at the edge voxels
    assert np.allclose(grey[inner], zc[inner] - 0.5) and grey.min() >= 0 and grey.max() <= 7
    rho = materials.density_from_grey(np.array([-1.0, 0.0, 5.0, 20.0]), [[0, 0.5], [10, 1.5]])
    assert np.allclose(rho, [0.4, 0.5, 1.0, 2.5])
    E = materials.power_law_modulus(np.array([1.0, 2.0]), a=100.0, b=2.0)
    assert np.allclose(E, [100.0, 400.0])
    binned = materials.bin_moduli(np.linspace(1, 100, 1000), bins=10)
    assert len(np.unique(binned)) == 10


def test_deck_runs_in_ccx_and_results_parse(tmp_path, require):
    require(calculix.ccx_path() is not None, calculix.NOT_FOUND)
    _, _, m = _box(2, 2, 3)
    model = femodel.build_model(m.points, m.cells[0].data, point_sets=m.point_sets, cell_sets={},
                                materials={"default": {"E": 1000.0, "nu": 0.0}},
                                load={"fix": "zmin", "displace": {"set": "zmax", "axis": "z", "value": -0.015}})
    deck = calculix.write_deck(model, tmp_path / "fem.inp")
    text = deck.read_text()
    assert "TYPE=C3D8," in text and "*NODE PRINT, NSET=NZMAX, TOTALS=ONLY" in text
    out = calculix.run_ccx(deck)
    # E A eps = 1000 * 1 * (0.015 / 1.5)
    assert out.reaction[2] == pytest.approx(-10.0, rel=1e-6)
    assert out.displacement.shape == (len(m.points), 3) and out.stress.shape == (len(m.points), 6)
    assert np.allclose(out.displacement[m.point_sets["zmax"], 2], -0.015)


def test_ccx_errors_are_its_own_lines(tmp_path, require, monkeypatch):
    require(calculix.ccx_path() is not None, calculix.NOT_FOUND)
    bad = tmp_path / "fem.inp"
    bad.write_text("*NODE\n1, 0, 0, 0\n*ELEMENT, TYPE=C3D8\n1, 1, 2, 3, 4, 5, 6, 7, 8\n*STEP\n*STATIC\n*END STEP\n")
    with pytest.raises(calculix.CalculixError, match=r"ccx failed on fem.inp.*\*ERROR"):
        calculix.run_ccx(bad)
    monkeypatch.setenv("CTFLOW_CCX", str(tmp_path / "no-such-ccx"))
    with pytest.raises(calculix.CalculixError, match="ccx not found: install Debian's calculix-ccx"):
        calculix.run_ccx(bad)


def test_frd_and_dat_readers(tmp_path):
    frd = tmp_path / "x.frd"
    frd.write_text(
        "    1C\n  100CL  101 1.000000000           2                     0    1           1\n"
        " -4  DISP        4    1\n -5  D1          1    2    1    0\n"
        " -1         1 1.00000E-01 2.00000E-01-3.00000E-01\n"
        " -1         2 4.00000E-01 5.00000E-01 6.00000E-01\n -3\n9999\n")
    (name, arr), = calculix.read_frd(frd)
    assert name == "DISP" and np.allclose(arr, [[0.1, 0.2, -0.3], [0.4, 0.5, 0.6]])
    dat = ("\n total force (fx,fy,fz) for set NZMAX and time  0.1000000E+01\n\n"
           "        1.0E+00 -2.5E+00  3.0E+00\n")
    assert np.allclose(calculix.read_total_force(dat), [1.0, -2.5, 3.0])
    eig = ("     E I G E N V A L U E   O U T P U T\n\n MODE NO    EIGENVALUE    FREQUENCY\n"
           "                    REAL PART   IMAGINARY PART\n   (RAD/TIME)  (CYCLES/TIME)  (RAD/TIME)\n\n"
           "      1   0.3948E+05   0.1987E+03   0.3162E+02   0.0000E+00\n"
           "      2   0.1579E+06   0.3974E+03   0.6325E+02   0.0000E+00\n\n")
    assert np.allclose(calculix.read_frequencies(eig), [31.62, 63.25])
