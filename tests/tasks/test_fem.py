"""The fem stage, verified on analytic cases with both solvers (scikit-fem and CalculiX).

Boxes, cylinders and cantilevers are voxel hex meshes built here (tests/tasks/femplugin),
shaped like the hexmesh stage's output; one test chains npylabels -> hexmesh -> fem.
"""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest
from ctflow.tasks import fem
from ctflow.tasks.kernels.fem import calculix
from femtasks.meshes import box_mask, cylinder_mask, voxel_hexmesh

from ctflow import Workflow

E = 1000.0  # MPa
COMPRESS = {"fix": "zmin", "displace": {"set": "zmax", "axis": "z", "value": -0.01}}
# a uniaxial stress state: rollers on three faces, so Poisson contraction is free
ROLLERS = {"fix": [{"set": "zmin", "axis": "z"}, {"set": "xmin", "axis": "x"}, {"set": "ymin", "axis": "y"}],
           "displace": {"set": "zmax", "axis": "z", "value": -0.01}}


@pytest.fixture
def ccx(require):
    require(calculix.ccx_path() is not None, calculix.NOT_FOUND)


@pytest.mark.parametrize("nu, load", [(0.3, ROLLERS), (0.0, COMPRESS)])
def test_box_uniaxial_reaction_is_E_A_eps_with_both_solvers(ccx, nu, load):
    nx, ny, nz, h = 3, 4, 6, 0.5
    mesh = voxel_hexmesh(box_mask(nx, ny, nz), spacing=h)
    r = fem.solve(mesh, materials={"default": {"E": E, "nu": nu}}, load=load, solver="both")
    expected = -E * (nx * h) * (ny * h) * 0.01 / (nz * h)
    for res in (r, r.other):
        assert res.reaction_force == pytest.approx(expected, rel=1e-4)
        assert res.stiffness == pytest.approx(-expected / 0.01, rel=1e-4)
    assert r.cell_fields["stress"][:, 2] == pytest.approx(expected / ((nx * h) * (ny * h)), rel=1e-6)
    assert r.residual < 1e-9 and r.iterations >= 1


def test_voxel_cylinder_axial_stiffness_and_solver_agreement(ccx):
    R, L = 4.0, 40
    mesh = voxel_hexmesh(cylinder_mask(R, L))
    area_voxel = len(mesh.cells[0].data) / L
    r = fem.solve(mesh, materials={"default": {"E": E, "nu": 0.3}}, load=COMPRESS, solver="both")
    assert r.stiffness == pytest.approx(E * area_voxel / L, rel=0.01)
    assert r.stiffness / (E * np.pi * R ** 2 / L) == pytest.approx(1.0, abs=0.05)  # the staircase area
    assert r.differences["reaction_force"] < 0.01
    assert r.differences["displacement_L2"] < 0.01


def test_force_control_gives_the_same_stiffness(ccx):
    mesh = voxel_hexmesh(box_mask(3, 3, 6))
    load = {"fix": ROLLERS["fix"], "force": {"set": "zmax", "axis": "z", "value": -15.0}}
    r = fem.solve(mesh, materials={"default": {"E": E, "nu": 0.3}}, load=load, solver="both")
    assert r.reaction_force == -15.0
    assert r.stiffness == pytest.approx(E * 9 / 6, rel=1e-4)
    assert r.other.stiffness == pytest.approx(E * 9 / 6, rel=1e-4)


def test_cantilever_first_bending_frequency_is_euler_bernoulli(ccx):
    n, length, h, rho = 4, 40, 0.5, 1.8  # a 2 mm square, 20 mm long beam
    mesh = voxel_hexmesh(box_mask(n, n, length), spacing=h)
    r = fem.solve(mesh, materials={"default": {"E": E, "nu": 0.3, "rho": rho}}, load={"fix": "zmin"},
                  analysis="modal", modes=3, solver="both")
    b, L = n * h, length * h
    inertia, area = b ** 4 / 12, b * b
    f1 = 1.875104 ** 2 / (2 * np.pi) * np.sqrt(E * inertia / (rho * 1e-9 * area * L ** 4))
    for res in (r, r.other):
        assert res.frequencies[0] == pytest.approx(f1, rel=0.05)
        assert res.frequencies[1] == pytest.approx(res.frequencies[0], rel=1e-6)  # square section: a pair
    assert r.differences["frequencies"] < 0.01
    assert r.modes.shape == (3, len(mesh.points), 3)


@pytest.mark.parametrize("load, match", [
    ({"fix": "bottom", "displace": COMPRESS["displace"]}, "load.fix: unknown node set 'bottom'; node sets: empty, surface, xmax"),
    ({"fix": "zmin", "displace": {"set": "empty", "axis": "z", "value": 1.0}}, "node set 'empty' is empty"),
    ({"fix": {"set": "zmin", "axis": "z"}, "displace": COMPRESS["displace"]}, "under-constrained: 3 rigid-body"),
    ({"fix": "zmin"}, "nothing loads the model"),
])
def test_bad_boundary_conditions_are_one_clear_error(load, match):
    mesh = voxel_hexmesh(box_mask(2, 2, 3))
    mesh.point_sets["empty"] = np.zeros(0, int)
    with pytest.raises(fem.FEModelError, match=match):
        fem.solve(mesh, materials={"default": {"E": E}}, load=load)


def test_missing_ccx_has_the_install_hint(monkeypatch, tmp_path):
    monkeypatch.setenv("CTFLOW_CCX", str(tmp_path / "no-ccx"))
    mesh = voxel_hexmesh(box_mask(2, 2, 2))
    with pytest.raises(fem.FEModelError, match="ccx not found: install Debian's calculix-ccx"):
        fem.solve(mesh, materials={"default": {"E": E}}, load=COMPRESS, solver="calculix")


# ---------------------------------------------------------------- the stage in workflows

HEAD = '[workflow]\nname = "fe"\nstore = ".ctflow"\n'


def _run(tmp_path, text, *, run=True):
    (tmp_path / "workflow.toml").write_text(HEAD + textwrap.dedent(text))
    wf = Workflow.load(tmp_path / "workflow.toml")
    return wf, (wf.run(scheduler="sync") if run else None)


def test_stage_writes_a_paraview_result_summary_and_deck(tmp_path, ccx):
    wf, res = _run(tmp_path, """
        [stages.mesh]
        task = "femmesh"
        shape = "box"
        size = [3, 3, 6]
        spacing = 0.5

        [stages.fe]
        task = "fem"
        input = "mesh"
        solver = "both"

        [stages.fe.materials]
        default = { E = 1000.0, nu = 0.3 }

        [stages.fe.load]
        fix = [{ set = "zmin", axis = "z" }, { set = "xmin", axis = "x" }, { set = "ymin", axis = "y" }]
        displace = { set = "zmax", axis = "z", value = -0.01 }
        """)
    assert res.ok, res.stages["fe"].error
    m = wf.artifact("fe")
    assert m.point_data["displacement"].shape == (len(m.points), 3)
    for k in ("stress", "strain"):
        assert m.cell_data[k][0].shape == (len(m.cells[0].data), 6)
    assert {"von_mises", "youngs_modulus", "label"} <= set(m.cell_data)
    assert {"displacement_calculix", "stress_calculix"} <= set(m.point_data)
    assert "zmin" in m.point_sets
    assert (wf.artifact_path("fe") / "meshes" / "result.vtu").exists()
    metrics = wf.meta("fe")["metrics"]
    expected = 1000.0 * 1.5 * 1.5 * 0.01 / 3.0
    assert metrics["reaction_force_N"] == pytest.approx(-expected, rel=1e-4)
    assert metrics["stiffness_N_per_mm"] == pytest.approx(expected / 0.01, rel=1e-4)
    assert metrics["max_von_mises_MPa"] == pytest.approx(1000.0 * 0.01 / 3.0, rel=1e-4)
    assert metrics["solver"] == "both" and metrics["relative_difference_reaction_force"] < 0.01
    for k in ("max_displacement_mm", "iterations", "residual", "seconds", "relative_difference_displacement_L2"):
        assert k in metrics
    side = json.loads((wf.artifact_path("fe") / "meshes.json").read_text())
    assert [r["solver"] for r in side["rows"]] == ["skfem", "calculix"]
    out = wf.export("fe", tmp_path / "model.inp")
    assert "*ELEMENT, TYPE=C3D8" in out[0].read_text()


def test_stage_floating_part_is_a_clear_error(tmp_path):
    wf, res = _run(tmp_path, """
        [stages.mesh]
        task = "femmesh"
        shape = "floating"

        [stages.fe]
        task = "fem"
        input = "mesh"
        load = { fix = "zmin", displace = { set = "zmax", axis = "z", value = -0.01 } }
        """)
    assert not res.ok
    err = res.stages["fe"].error
    assert "stage 'fe' (fem)" in err and "element set 'label-3'" in err and "floating part" in err


def test_stage_modal_writes_frequencies_and_mode_shapes(tmp_path):
    wf, res = _run(tmp_path, """
        [stages.mesh]
        task = "femmesh"
        shape = "box"
        size = [2, 2, 12]

        [stages.fe]
        task = "fem"
        input = "mesh"
        analysis = "modal"
        modes = 4
        materials = { default = { E = 1000.0, nu = 0.3, rho = 1.0 } }
        load = { fix = "zmin" }
        """)
    assert res.ok, res.stages["fe"].error
    m = wf.artifact("fe")
    assert {f"mode_{k}" for k in range(1, 5)} <= set(m.point_data)
    f = wf.meta("fe")["metrics"]["frequencies_Hz"]
    assert len(f) == 4 and f == sorted(f) and f[0] > 0


def test_stage_ct_density_materials_layers_in_series(tmp_path):
    """E from a grey-value gradient along z: layers in series, stiffness A / Σ(h/E_i)."""
    a, b = 100.0, 2.0
    wf, res = _run(tmp_path, """
        [stages.ct]
        task = "femvolume"
        shape = [8, 3, 3]
        low = 0.0
        high = 7.0

        [stages.mesh]
        task = "femmesh"
        inputs = { volume = "ct" }
        shape = "box"
        size = [3, 3, 8]

        [stages.fe]
        task = "fem"
        input = "mesh"

        [stages.fe.materials.density]
        volume = "ct"
        a = 100.0
        b = 2.0
        calibration = [[0.0, 1.0], [7.0, 2.4]]
        nu = 0.0
        bins = 1000

        [stages.fe.load]
        fix = "zmin"
        displace = { set = "zmax", axis = "z", value = -0.01 }
        """)
    assert res.ok, res.stages["fe"].error
    m = wf.artifact("fe")
    E_cell = m.cell_data["youngs_modulus"][0]
    zc = m.points[m.cells[0].data][:, :, 2].mean(axis=1)
    grey = np.clip(zc - 0.5, 0.0, 7.0)  # the voxel at z index k has grey value k
    inner = (zc > 1) & (zc < 7)
    assert E_cell[inner] == pytest.approx(a * (1.0 + 0.2 * grey[inner]) ** b, rel=1e-6)
    layers = np.array([E_cell[np.isclose(zc, z)].mean() for z in np.unique(zc)])
    expected = 9.0 / np.sum(1.0 / layers)
    assert wf.meta("fe")["metrics"]["stiffness_N_per_mm"] == pytest.approx(expected, rel=1e-6)


def _labels_npy(tmp_path, radius, length, pad=2):
    n = 2 * radius + 2 * pad
    z, y, x = np.mgrid[: length + 2 * pad, :n, :n].astype(float)
    c = (n - 1) / 2
    inside = ((x - c) ** 2 + (y - c) ** 2 <= radius ** 2) & (z >= pad) & (z < pad + length)
    lab = np.where(inside, 2, 0).astype(np.uint32)
    np.save(tmp_path / "labels.npy", lab)
    return lab


def test_chain_npylabels_hexmesh_voxel_fem(tmp_path, ccx):
    R, L = 5, 14
    lab = _labels_npy(tmp_path, R, L)
    wf, res = _run(tmp_path, """
        [stages.seg]
        task = "npylabels"
        path = "labels.npy"
        spacing = 0.5

        [stages.mesh]
        task = "hexmesh"
        inputs = { labels = "seg" }
        method = "voxel"
        smoothing = { method = "none" }

        [stages.fe]
        task = "fem"
        input = "mesh"
        solver = "both"
        materials = { default = { E = 1000.0, nu = 0.0 } }
        load = { fix = "zmin", displace = { set = "zmax", axis = "z", value = -0.007 } }
        """)
    assert res.ok, (res.stages["mesh"].error, res.stages["fe"].error)
    metrics = wf.meta("fe")["metrics"]
    area_voxel = (lab == 2).sum() / L * 0.25
    assert metrics["stiffness_N_per_mm"] == pytest.approx(1000.0 * area_voxel / (L * 0.5), rel=0.01)
    assert metrics["relative_difference_reaction_force"] < 0.01
    assert metrics["relative_difference_displacement_L2"] < 0.01


def test_chain_template_mesh_cylinder_stiffness(tmp_path, cli):
    from ctflow.registry import known_tasks

    if "surface" not in known_tasks():
        pytest.skip("the surface stage is not installed yet")
    # R = 10 voxels, as for the voxel prism: at R = 6 the voxelised section itself is 3% short of pi R^2
    R, L, s = 10, 30, 0.5
    _labels_npy(tmp_path, R, L)
    wf, res = _run(tmp_path, f"""
        [stages.seg]
        task = "npylabels"
        path = "labels.npy"
        spacing = {s}

        [stages.surf]
        task = "surface"
        input = "seg"
        labels = [2]

        [stages.mesh]
        task = "hexmesh"
        inputs = {{ labels = "seg", surface = "surf" }}
        method = "template"
        include = [2]

        [stages.fe]
        task = "fem"
        input = "mesh"
        materials = {{ default = {{ E = 1000.0, nu = 0.0 }} }}
        load = {{ fix = "end0", displace = {{ set = "end1", axis = "z", value = -0.006 }} }}
        """, run=False)
    # in a subprocess: the surface/template stages' native code (pymeshlab) sometimes corrupts the
    # heap at interpreter exit ("malloc_consolidate(): unaligned fastbin chunk"), after the results
    # are committed; judge the run by its stored results, and report that exit code upstream
    proc = cli("run", tmp_path / "workflow.toml", "--scheduler", "sync", cwd=tmp_path, timeout=240)
    assert "fe" in proc.stdout + proc.stderr or proc.returncode in (0, -6, 134), proc.stderr[-2000:]
    assert wf.meta("fe")["metrics"]["elements"] > 0, proc.stderr[-2000:]
    m = wf.artifact("mesh")
    ends = m.points[m.point_sets["end1"], 2].mean() - m.points[m.point_sets["end0"], 2].mean()
    k = wf.meta("fe")["metrics"]["stiffness_N_per_mm"]
    from ctflow.tasks.kernels.mesh import hexquality

    area_mesh = hexquality.hex_volume(m.points[m.cells_dict["hexahedron"]]).sum() / abs(ends)
    ratio_mesh = abs(k) / (1000.0 * area_mesh / abs(ends))
    ratio_round = abs(k) / (1000.0 * np.pi * (R * s) ** 2 / abs(ends))
    print(f"template cylinder: k / (E A_mesh / L) = {ratio_mesh:.4f}, k / (E pi R^2 / L) = {ratio_round:.4f}")
    assert ratio_mesh == pytest.approx(1.0, abs=0.01)  # the solver is exact on the mesh's own section
    assert ratio_round == pytest.approx(1.0, abs=0.02)  # the bar: 2% of E pi R^2 / L
