"""The fem stage's checks around a solve: load paths before it, the stiffness's floor after it,
and the element choice reaching the CalculiX deck.

Meshes are voxel bars (tests/tasks/femplugin) under the hand workflow's load: compression
between platens, the bottom fixed, the top pushed down and held sideways.
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from ctflow.tasks import fem
from ctflow.tasks.kernels.fem import calculix, femodel, fesolve
from femtasks.meshes import voxel_hexmesh

from ctflow import Workflow

E, H = 1000.0, 0.5  # MPa, mm per voxel
# workflows/hand.toml's load
PLATENS = {"fix": [{"set": "zmin"}, {"set": "zmax", "axis": "x"}, {"set": "zmax", "axis": "y"}],
           "displace": {"set": "zmax", "axis": "z", "value": -0.01}}


@pytest.fixture
def ccx(require):
    require(calculix.ccx_path() is not None, calculix.NOT_FOUND)


def stacked_with_gap() -> np.ndarray:
    """(Z, Y, X) labels: a 3×3×4 bar (1) under a 3×3×4 bar (2), one voxel of air between them."""
    lab = np.zeros((9, 3, 3), np.int32)
    lab[:4], lab[5:] = 1, 2
    return lab


def spanning_and_idle() -> np.ndarray:
    """A 3×3×8 bar (1) from platen to platen; beside it a 2×2×3 stub on the bottom platen (2)
    and a 2×2×3 stub hanging from the top one (3)."""
    lab = np.zeros((8, 3, 9), np.int32)
    lab[:, :, :3] = 1
    lab[:3, :2, 5:7] = 2
    lab[5:, :2, 7:9] = 3
    return lab


def _mesh(lab):
    return voxel_hexmesh(lab > 0, labels=lab, spacing=H)


def test_stacked_bars_with_a_gap_are_refused_naming_both_parts():
    mesh = _mesh(stacked_with_gap())
    for unloaded in ("error", "drop"):  # no part spans the platens: refused whatever unloaded_parts says
        with pytest.raises(fem.FEModelError) as e:
            fem.solve(mesh, materials={"default": {"E": 17000.0, "nu": 0.3}}, load=PLATENS,
                      unloaded_parts=unloaded)
        msg = str(e.value)
        assert "\n" not in msg and e.value.key == "load"
        assert msg.startswith("no part connects the loaded set 'zmax' to the fixed nodes")
        assert "element set 'label-1' (36 of 72 elements, x 0..1.5, y 0..1.5, z 0..2 mm) is only held fixed" in msg
        assert "element set 'label-2' (36 of 72 elements, x 0..1.5, y 0..1.5, z 2.5..4.5 mm) is moved rigidly" in msg


def test_parts_that_carry_no_load_are_found_per_part():
    mesh = _mesh(spanning_and_idle())
    p, c, sets = fesolve.hexahedra(mesh)
    model = femodel.build_model(p, c, point_sets=mesh.point_sets, cell_sets=sets,
                                materials={"default": {"E": E}}, load=PLATENS, unloaded_parts="drop")
    n, part = femodel.element_components(c, len(p))
    # on the whole mesh: the spanning bar carries, the bottom stub is held, the top stub is moved rigidly
    whole = femodel.build_model(p, c, point_sets=mesh.point_sets, cell_sets=sets, materials={"default": {"E": E}},
                                load=PLATENS, analysis="modal")  # modal: no load-path check, all parts kept
    values = np.zeros(len(whole.fixed))
    node, axis = np.divmod(whole.fixed, 3)
    values[np.isin(node, mesh.point_sets["zmax"]) & (axis == 2)] = -0.01
    carries, moved = femodel.load_carrying_parts(p, c, whole.fixed, values, whole.forces, parts=(n, part))
    label_of_part = [int(mesh.cell_data["label"][0][part == k][0]) for k in range(n)]
    assert dict(zip(label_of_part, carries.tolist(), strict=True)) == {1: True, 2: False, 3: False}
    assert dict(zip(label_of_part, moved.tolist(), strict=True)) == {1: True, 2: False, 3: True}
    # the dropped model keeps only the bar, renumbered, and maps back to the mesh
    assert len(model.cells) == 3 * 3 * 8 and np.array_equal(model.mesh_cells, sets["label-1"])
    assert model.points[model.cells].reshape(-1, 3).max(axis=0) == pytest.approx([1.5, 1.5, 4.0])
    assert set(model.node_sets) == {"zmin", "zmax"} and len(model.node_sets["zmax"]) == 16


def test_idle_parts_are_refused_by_default_and_dropped_on_request(ccx):
    mesh = _mesh(spanning_and_idle())
    materials = {"default": {"E": E, "nu": 0.0}}
    with pytest.raises(fem.FEModelError) as e:
        fem.solve(mesh, materials=materials, load=PLATENS)
    msg = str(e.value)
    assert e.value.key == "unloaded_parts" and "\n" not in msg
    assert msg.startswith("2 of 3 parts carry no load between the loaded and the fixed nodes")
    assert "element set 'label-2' (12 of 96 elements, x 2.5..3.5, y 0..1, z 0..1.5 mm) is only held fixed" in msg
    assert "element set 'label-3' (12 of 96 elements, x 3.5..4.5, y 0..1, z 2.5..4 mm) is moved rigidly" in msg
    assert "unloaded_parts = 'drop'" in msg

    r = fem.solve(mesh, materials=materials, load=PLATENS, solver="both", unloaded_parts="drop")
    expected = E * (3 * H) ** 2 / (8 * H)  # the spanning bar alone: E A / L
    for res in (r, r.other):
        assert res.stiffness == pytest.approx(expected, rel=1e-6)
        assert res.reaction_force == pytest.approx(-expected * 0.01, rel=1e-6)
    alone = fem.solve(_mesh(spanning_and_idle() == 1), materials=materials, load=PLATENS)
    assert r.stiffness == pytest.approx(alone.stiffness, rel=1e-9)
    # results stay on the mesh's numbering: NaN on the dropped parts, finite on the bar
    label = mesh.cell_data["label"][0]
    bar_nodes = np.unique(mesh.cells[0].data[label == 1])
    idle_nodes = np.setdiff1d(np.arange(len(mesh.points)), bar_nodes)
    for res in (r, r.other):
        assert res.displacement.shape == (len(mesh.points), 3)
        assert np.isnan(res.displacement[idle_nodes]).all() and np.isfinite(res.displacement[bar_nodes]).all()
        vm = res.cell_fields["von_mises"]
        assert np.isnan(vm[label != 1]).all() and vm[label == 1] == pytest.approx(E * 0.01 / (8 * H), rel=1e-6)
    assert r.other.point_stress.shape == (len(mesh.points), 6) and np.isnan(r.other.point_stress[idle_nodes]).all()
    s = r.summary()
    assert s["dropped_elements"] == 24 and s["max_von_mises_MPa"] == pytest.approx(E * 0.01 / (8 * H), rel=1e-6)
    (warning,) = s["warnings"]
    assert "24 of 96 elements" in warning and "'label-2'" in warning and "'label-3'" in warning


def test_a_stiffness_at_round_off_is_refused_with_both_solvers(ccx):
    """Two blocks joined by a layer a trillion times softer: the reaction is below the solve's round-off."""
    lab = np.ones((9, 3, 3), np.int32)
    lab[4] = 2
    mesh = _mesh(lab)
    materials = {"default": {"E": 17000.0, "nu": 0.3}, "label-2": {"E": 1e-8, "nu": 0.3}}
    for solver in ("skfem", "calculix", "both"):
        with pytest.raises(fem.FEModelError) as e:
            fem.solve(mesh, materials=materials, load=PLATENS, solver=solver)
        msg = str(e.value)
        name = "CalculiX" if solver == "calculix" else "the built-in solver"
        assert msg.startswith(f"{name}: the stiffness ") and "is round-off, below 1e-09 × E·A/L" in msg
        # E_max 17000 MPa, A 1.5 × 1.5 mm² of zmax, L 4.5 mm: 1e-9 × 8500 N/mm
        assert "= 8.5e-06 N/mm (E 1.7e+04 MPa, A 2.25 mm², L 4.5 mm)" in msg and "\n" not in msg
    # the same layer at 1e-3 of the blocks' modulus is a real, soft structure
    materials["label-2"] = {"E": 17.0, "nu": 0.3}
    assert fem.solve(mesh, materials=materials, load=PLATENS).stiffness > 1e-3 * 8500.0 * 0.5


def test_a_stiffness_that_is_not_positive_is_refused():
    """Fixed bottom, mid-plane pushed down 0.02 mm, top only 0.01 mm: the top pulls back (tension)."""
    mesh = _mesh(np.ones((6, 2, 2), np.int32))
    mesh.point_sets["zmid"] = np.flatnonzero(np.isclose(mesh.points[:, 2], 1.5))
    load = {"fix": "zmin", "displace": [{"set": "zmax", "axis": "z", "value": -0.01},
                                        {"set": "zmid", "axis": "z", "value": -0.02}]}
    with pytest.raises(fem.FEModelError, match=r"^the built-in solver: the stiffness -\d.* N/mm is not positive "
                                               r"\(reaction \d.* N for a displace of -0.01 mm on 'zmax' along z\)"):
        fem.solve(mesh, materials={"default": {"E": E, "nu": 0.0}}, load=load)


def test_check_stiffness_refuses_what_is_not_a_number():
    mesh = _mesh(np.ones((4, 2, 2), np.int32))
    p, c, sets = fesolve.hexahedra(mesh)
    model = femodel.build_model(p, c, point_sets=mesh.point_sets, cell_sets=sets, materials={"default": {"E": E}},
                                load=PLATENS)
    with pytest.raises(fem.FEModelError, match="CalculiX: the stiffness is nan N/mm .* not a number"):
        fesolve.check_stiffness(model, float("nan"), float("nan"), solver="calculix")
    fesolve.check_stiffness(model, -0.5, 50.0, solver="skfem")  # E A / L = 1000 · 1 / 2 = 500 N/mm: fine


def test_element_choice_reaches_both_solvers(ccx):
    """A 2×2×20 cantilever under a tip force: C3D8 locks in shear (12% stiff), C3D8I does not."""
    mesh = voxel_hexmesh(np.ones((20, 2, 2), bool))
    load = {"fix": "zmin", "force": {"set": "zmax", "axis": "x", "value": 1.0}}
    beam = 3 * E * (2.0 ** 4 / 12) / 20.0 ** 3  # 3 E I / L^3, N/mm
    for element, lo, hi in (("C3D8", 1.10, 1.13), ("C3D8I", 0.99, 1.0)):
        r = fem.solve(mesh, materials={"default": {"E": E, "nu": 0.0}}, load=load, solver="both", element=element)
        for res in (r, r.other):
            assert lo < res.stiffness / beam < hi and res.summary()["element"] == element
        assert r.differences["displacement_L2"] < 1e-5  # ccx writes 6 significant digits


def test_an_unknown_element_is_refused_before_any_solve_naming_its_key():
    """Both solvers and the deck writer take C3D8 and C3D8I; anything else is one line on ``element``."""
    mesh = _mesh(np.ones((4, 2, 2), np.int32))
    load = {"fix": "zmin", "displace": {"set": "zmax", "axis": "z", "value": -0.01}}
    for solver in ("skfem", "calculix"):
        with pytest.raises(fem.FEModelError, match="^element = 'C3D8R': pick one of 'C3D8', 'C3D8I'") as e:
            fem.solve(mesh, materials={"default": {"E": 1000.0, "nu": 0.3}}, load=load, solver=solver,
                      element="C3D8R")
        assert e.value.key == "element"


# ---------------------------------------------------------------- the stage in workflows

HEAD = '[workflow]\nname = "fe"\nstore = ".ctflow"\n'
STAGES = """
    [stages.seg]
    task = "npylabels"
    path = "labels.npy"
    spacing = 0.5

    [stages.mesh]
    task = "hexmesh"
    inputs = {{ labels = "seg" }}
    method = "voxel"
    smoothing = {{ method = "none" }}

    [stages.fe]
    task = "fem"
    input = "mesh"
    {extra}
    materials = {{ default = {{ E = 1000.0, nu = 0.0 }} }}
    load = {{ fix = [{{ set = "zmin" }}, {{ set = "zmax", axis = "x" }}, {{ set = "zmax", axis = "y" }}], displace = {{ set = "zmax", axis = "z", value = -0.01 }} }}
    """


def _workflow(tmp_path, lab, extra=""):
    np.save(tmp_path / "labels.npy", np.pad(lab, 1).astype(np.uint32) * 2)  # labels 2, 4, 6 in air
    (tmp_path / "workflow.toml").write_text(HEAD + textwrap.dedent(STAGES.format(extra=extra)))
    wf = Workflow.load(tmp_path / "workflow.toml")
    return wf, wf.run(scheduler="sync")


def test_stage_refuses_the_gap_in_one_line_naming_the_parts(tmp_path):
    wf, res = _workflow(tmp_path, stacked_with_gap())
    assert not res.ok
    err = res.stages["fe"].error
    assert "stage 'fe' (fem): stages.fe.load = " in err and "no part connects the loaded set 'zmax'" in err
    assert "element set 'label-2'" in err and "element set 'label-4'" in err and "\n" not in err


def test_stage_drops_idle_parts_and_keeps_the_c3d8i_deck(tmp_path, ccx):
    wf, res = _workflow(tmp_path, spanning_and_idle(),
                        'solver = "calculix"\n    element = "C3D8I"\n    unloaded_parts = "drop"')
    assert res.ok, res.stages["fe"].error
    metrics = wf.meta("fe")["metrics"]
    assert metrics["stiffness_N_per_mm"] == pytest.approx(E * (3 * H) ** 2 / (8 * H), rel=1e-6)
    assert metrics["element"] == "C3D8I" and metrics["elements"] == 72 and metrics["dropped_elements"] == 24
    (warning,) = metrics["warnings"]
    assert "element set 'label-4'" in warning and "element set 'label-6'" in warning
    deck = (wf.artifact_path("fe") / fem.DECK).read_text()
    assert "TYPE=C3D8I" in deck and "TYPE=C3D8," not in deck
    m = wf.artifact("fe")
    vm = m.cell_data["von_mises"][0]
    label = m.cell_data["label"][0]
    assert len(vm) == 96 and np.isnan(vm[label != 2]).all() and np.isfinite(vm[label == 2]).all()
    assert np.isnan(m.cell_data["youngs_modulus"][0][label != 2]).all()
