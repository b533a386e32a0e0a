"""The built-in FE solver's elements: patch test, cantilever, scikit-fem's asm and CalculiX as references."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as sla
from ctflow.tasks.kernels.fem import calculix, femodel, skfem_solver


def _grid(shape, size):
    """A structured hexahedral grid: (nx, ny, nz) elements over a box of ``size`` mm; VTK node order."""
    nx, ny, nz = shape
    axes = [np.linspace(0.0, s, n + 1) for s, n in zip(size, shape, strict=True)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    def nid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    i, j, k = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"))
    cells = np.stack([nid(i, j, k), nid(i + 1, j, k), nid(i + 1, j + 1, k), nid(i, j + 1, k),
                      nid(i, j, k + 1), nid(i + 1, j, k + 1), nid(i + 1, j + 1, k + 1), nid(i, j + 1, k + 1)], 1)
    return pts, cells


def _solve_dense(K, fixed, u_fixed, f):
    n = K.shape[0]
    free = np.setdiff1d(np.arange(n), fixed)
    u = np.zeros(n)
    u[fixed] = u_fixed
    Kc = K.tocsr()
    u[free] = sla.spsolve(Kc[free][:, free].tocsc(), f[free] - Kc[free][:, fixed] @ u_fixed)
    return u


@pytest.mark.parametrize("element", ["C3D8", "C3D8I"])
def test_patch_test_on_distorted_hexahedra(element):
    # 27 elements, the 8 interior nodes moved at random: a linear displacement on the boundary
    # must be reproduced exactly inside, with the constant stress it implies
    pts, cells = _grid((3, 3, 3), (1.0, 1.0, 1.0))
    inner = np.flatnonzero(((pts > 1e-9) & (pts < 1 - 1e-9)).all(axis=1))
    assert len(inner) == 8
    pts[inner] += np.random.default_rng(1).uniform(-0.1, 0.1, (8, 3))
    H = np.array([[1e-3, 2e-4, -3e-4], [5e-4, -2e-3, 1e-4], [-2e-4, 3e-4, 1.5e-3]])
    exact = pts @ H.T
    E, nu = np.full(len(cells), 1000.0), np.full(len(cells), 0.3)
    geo = skfem_solver.hex_geometry(pts, cells)
    K, _ = skfem_solver.assemble(geo, len(pts), E=E, nu=nu, element=element)
    boundary = np.setdiff1d(np.arange(len(pts)), inner)
    fixed = (3 * boundary[:, None] + np.arange(3)).ravel()
    u = _solve_dense(K, fixed, exact.ravel()[fixed], np.zeros(3 * len(pts)))
    assert np.abs(u - exact.ravel()).max() <= 1e-10 * np.abs(exact).max()
    stress = skfem_solver.element_fields(geo, u.reshape(-1, 3), E=E, nu=nu)["stress"]
    eps = 0.5 * (H + H.T)
    sigma = 2 * 500.0 / 1.3 * eps + 1000.0 * 0.3 / (1.3 * 0.4) * np.trace(eps) * np.eye(3)
    want = sigma[[0, 1, 2, 0, 1, 0], [0, 1, 2, 1, 2, 2]]
    assert np.abs(stress - want).max() <= 1e-8 * np.abs(want).max()


def _cantilever(nx):
    """A 10 × 1 × 1 mm beam of nx × 3 × 3 elements, clamped at x = 0, 1 N along z on the tip face."""
    pts, cells = _grid((nx, 3, 3), (10.0, 1.0, 1.0))
    root, tip = np.flatnonzero(pts[:, 0] < 1e-9), np.flatnonzero(pts[:, 0] > 10 - 1e-9)
    model = femodel.build_model(pts, cells, point_sets={"root": root, "tip": tip}, cell_sets={},
                                materials={"default": {"E": 1000.0, "nu": 0.0}},
                                load={"fix": "root", "force": {"set": "tip", "axis": "z", "value": 1.0}},
                                analysis="static")
    return model, tip


def test_cantilever_c3d8_locks_and_c3d8i_meets_beam_theory():
    model, tip = _cantilever(20)
    L, E, G, A, second_moment, P = 10.0, 1000.0, 500.0, 1.0, 1.0 / 12, 1.0
    euler = P * L**3 / (3 * E * second_moment)
    timoshenko = euler + P * L / (5 / 6 * G * A)  # 4.024 mm
    tips = {}
    for element in ("C3D8", "C3D8I"):
        sol = skfem_solver.solve_static(model, element=element)
        tips[element] = sol.displacement[tip, 2].mean()
        assert abs(sol.reaction[model.fixed].reshape(-1, 3)[:, 2].sum() + P) < 1e-8  # equilibrium
    assert -0.13 < tips["C3D8"] / timoshenko - 1 < -0.09  # shear locking: about 11% stiff
    assert abs(tips["C3D8I"] / timoshenko - 1) < 0.005
    assert abs(tips["C3D8I"] / euler - 1) < 0.01


def test_cantilever_first_frequency_with_incompatible_modes():
    model, _ = _cantilever(20)
    E, second_moment, A, L, rho = 1000.0, 1.0 / 12, 1.0, 10.0, model.rho[0] * 1e-9  # t/mm³
    euler = 1.875104**2 / (2 * np.pi) * np.sqrt(E * second_moment / (rho * A * L**4))
    f = {e: skfem_solver.solve_modal(model, modes=2, element=e).frequencies for e in ("C3D8", "C3D8I")}
    assert f["C3D8"][0] / euler - 1 > 0.04  # locked: too stiff, too high
    assert -0.015 < f["C3D8I"][0] / euler - 1 < 0  # shear and rotary inertia lower it a little
    assert f["C3D8I"][1] == pytest.approx(f["C3D8I"][0], rel=1e-6)  # the square section's two bending modes


def test_cantilever_matches_calculix_for_both_elements(tmp_path, require):
    require(calculix.ccx_path() is not None, calculix.NOT_FOUND)
    model, tip = _cantilever(20)
    for element in ("C3D8", "C3D8I"):
        sol = skfem_solver.solve_static(model, element=element)
        out = calculix.run_ccx(calculix.write_deck(model, tmp_path / f"{element}.inp", element=element))
        diff = np.linalg.norm(out.displacement - sol.displacement) / np.linalg.norm(sol.displacement)
        assert diff < 1e-5, element  # ccx prints 6 significant digits


def test_c3d8_assembly_equals_scikit_fem_asm():
    from skfem import Basis, BilinearForm, ElementHex1, ElementVector, MeshHex1, asm
    from skfem.helpers import ddot, sym_grad, trace
    from skfem.io.meshio import INV_HEX_MAPPING

    pts, cells = _grid((2, 3, 2), (1.0, 1.5, 0.8))
    pts = pts + 0.03 * np.random.default_rng(2).standard_normal(pts.shape)
    E, nu = np.linspace(100, 300, len(cells)), np.linspace(0.2, 0.4, len(cells))
    K, _ = skfem_solver.assemble(skfem_solver.hex_geometry(pts, cells), len(pts), E=E, nu=nu)
    basis = Basis(MeshHex1(np.ascontiguousarray(pts.T), np.ascontiguousarray(cells.T[INV_HEX_MAPPING[:8]])),
                  ElementVector(ElementHex1()), intorder=2)

    @BilinearForm
    def elasticity(u, v, w):
        return 2 * w["mu"] * ddot(sym_grad(u), sym_grad(v)) + w["lam"] * trace(sym_grad(u)) * trace(sym_grad(v))

    q = basis.X.shape[1]
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    K2 = asm(elasticity, basis, lam=np.repeat(lam[:, None], q, 1), mu=np.repeat(mu[:, None], q, 1))
    assert abs(K - K2).max() <= 1e-12 * abs(K2).max()


def test_unknown_element_and_inverted_hexahedron_are_named():
    pts, cells = _grid((1, 1, 1), (1.0, 1.0, 1.0))
    geo = skfem_solver.hex_geometry(pts, cells)
    with pytest.raises(femodel.FEModelError, match=r"element = 'C3D8R'.*'C3D8', 'C3D8I'"):
        skfem_solver.assemble(geo, len(pts), E=np.ones(1), nu=np.zeros(1), element="C3D8R")
    bent = pts.copy()
    bent[7] = [0.2, 0.2, 0.2]  # the top face folded through the element: det J changes sign inside
    with pytest.raises(femodel.FEModelError, match="inverted or degenerate"):
        skfem_solver.hex_geometry(bent, cells)


def test_amg_solve_of_a_box_matches_calculix(tmp_path, require):
    # 12×12×24 voxels (1.3·10⁴ dofs) in compression: the AMG-CG solve against ccx's direct solve
    # (SPOOLES takes ~40 s at 10⁵ dofs, so that size and beyond are in benchmarks/fem.py)
    require(calculix.ccx_path() is not None, calculix.NOT_FOUND)
    pts, cells = _grid((12, 12, 24), (1.2, 1.2, 2.4))
    z = pts[:, 2]
    model = femodel.build_model(pts, cells, point_sets={"zmin": np.flatnonzero(z < 1e-9),
                                                        "zmax": np.flatnonzero(z > 2.4 - 1e-9)}, cell_sets={},
                                materials={"default": {"E": 17000.0, "nu": 0.3}},
                                load={"fix": "zmin", "displace": {"set": "zmax", "axis": "z", "value": -0.01}},
                                analysis="static")
    sol = skfem_solver.solve_static(model, rtol=1e-8)
    out = calculix.run_ccx(calculix.write_deck(model, tmp_path / f"{calculix.JOB}.inp"), threads=2)
    reaction = sol.reaction[model.loaded_dofs()].sum()
    assert abs(reaction - out.reaction[2]) <= 1e-6 * abs(out.reaction[2])
    assert np.linalg.norm(out.displacement - sol.displacement) <= 1e-5 * np.linalg.norm(out.displacement)
    assert sol.iterations < 40
