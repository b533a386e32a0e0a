"""The hexmesh stage: voxel and template meshes of analytic phantoms, quality bars, exports, ccx."""

from __future__ import annotations

import shutil
import subprocess
import textwrap

import numpy as np
import pytest
from ctflow.tasks import hexmesh as hm
from ctflow.tasks.kernels.mesh import hexfit, hexquality, voxelhex
from industrial_faces import flatness
from industrial_faces import labels as industrial_labels

from ctflow import Workflow

R, L = 9, 24  # voxels


def cylinder(radius=R, inner=0, length=L, label=2, pad=3, bend=0.0, n=None):
    n = n or 2 * radius + 2 * pad + int(np.ceil(abs(bend))) * 2
    z, y, x = np.mgrid[: length + 2 * pad, :n, :n].astype(float)
    c = (n - 1) / 2 + bend * np.sin(np.pi * (z - pad) / length)  # a spine bent in x
    r2 = (x - c) ** 2 + (y - (n - 1) / 2) ** 2
    inside = (r2 <= radius ** 2) & (z >= pad) & (z < pad + length)
    if inner:
        inside &= r2 >= inner ** 2
    return np.where(inside, label, 0).astype(np.uint32)


def mc_surface(mask, spacing=1.0):
    from skimage.measure import marching_cubes

    v, f, _, _ = marching_cubes(np.pad(mask.astype(np.float32), 1), 0.5)
    return (v - 1)[:, ::-1] * spacing, f


def volume(mesh):
    return hexquality.hex_volume(mesh.points[mesh.cells_dict["hexahedron"]]).sum()


# ----------------------------------------------------------------- voxel method


def test_voxel_cylinder_quality_bars():
    lab = cylinder()
    m = hm.voxel_mesh(lab, spacing=(1, 1, 1), iterations=20)
    hx = m.cells_dict["hexahedron"]
    assert len(hx) == (lab == 2).sum()
    assert volume(m) == pytest.approx((lab == 2).sum(), rel=0.005)
    sj = m.cell_data["scaled_jacobian"][0]
    assert sj.min() >= 0.3
    # the flat end faces stay flat (within 0.1 voxel)
    for name in ("zmin", "zmax"):
        z = m.points[m.point_sets[name], 2]
        assert np.ptp(z) <= 0.1
    # smoothing did move the curved side
    side = m.points[m.point_sets["surface"]]
    r = np.hypot(side[:, 0] - (lab.shape[2] - 1) / 2, side[:, 1] - (lab.shape[1] - 1) / 2)
    mid = (side[:, 2] > 8) & (side[:, 2] < L - 2)
    assert r[mid].std() < 0.35
    rep = hm.mesh_report(m, floor=0.3)
    assert rep["euler_boundary"] == 2 and rep["scaled_jacobian"]["below_floor"] == 0


def test_voxel_tube_topology_and_two_labels_share_nodes():
    shell = cylinder(radius=8, inner=5, label=3)
    core = cylinder(radius=5, label=2, n=shell.shape[1])
    lab = np.where(core > 0, core, shell).astype(np.uint32)
    lab_tube = cylinder(radius=8, inner=4)
    assert hm.mesh_report(hm.voxel_mesh(lab_tube, spacing=(1, 1, 1)), floor=0.3)["euler_boundary"] == 0
    m = hm.voxel_mesh(lab, spacing=(0.5, 0.5, 0.5), origin=(1.0, 2.0, 3.0), include=[2, 3])
    hx = m.cells_dict["hexahedron"]
    c2 = m.cell_sets["label-2"][0]
    c3 = m.cell_sets["label-3"][0]
    assert len(c2) == (lab == 2).sum() and len(c3) == (lab == 3).sum()
    shared = np.intersect1d(hx[c2].ravel(), hx[c3].ravel())
    assert len(shared) > 100  # the interface is conforming
    assert m.cell_data["scaled_jacobian"][0].min() >= 0.3
    assert volume(m) == pytest.approx(lab.astype(bool).sum() * 0.125, rel=0.005)
    # mm coordinates: x = origin_x + sx * ix (origin is (z, y, x))
    assert m.points[m.point_sets["xmin"], 0].min() == pytest.approx(3.0 + 0.5 * (3 - 0.5), abs=0.3)
    rep = hm.mesh_report(m, floor=0.3)
    assert rep["labels"]["label-2"]["euler_boundary"] == 2


def test_voxel_industrial_block_faces_stay_flat_and_coarsen():
    lab = np.zeros((22, 26, 30), np.uint32)
    lab[2:20, 2:24, 2:28] = 2
    z, y, x = np.mgrid[:22, :26, :30]
    lab[((x - 15) ** 2 + (y - 13) ** 2 <= 16)] = 0  # a bore through z
    m = hm.voxel_mesh(lab, spacing=(1, 1, 1))
    for name, axis in (("xmin", 0), ("xmax", 0), ("ymin", 1), ("ymax", 1), ("zmin", 2), ("zmax", 2)):
        assert np.ptp(m.points[m.point_sets[name], axis]) <= 0.1, name
    assert hm.mesh_report(m, floor=0.3)["euler_boundary"] == 0
    assert m.cell_data["scaled_jacobian"][0].min() >= 0.3
    c = hm.voxel_mesh(lab, spacing=(1, 1, 1), coarsen=2, smoothing="none")
    assert len(c.cells_dict["hexahedron"]) * 8 == pytest.approx((lab == 2).sum(), rel=0.1)


@pytest.mark.parametrize("seed", [0, 1])  # the block turned by 10.0 and 23.7 degrees about z
def test_voxel_industrial_part_turned_faces_stay_flat(seed):
    ph, lab = industrial_labels(64, seed=seed)
    m = hm.voxel_mesh(lab, spacing=(1, 1, 1), include=[2, 3])
    faces = flatness(ph, m.points, m.point_sets["surface"], margin=1.0)
    for name, f in faces.items():
        assert f["nodes"] > 100, (name, f)
        assert f["flatness"] <= 0.1, (name, f)  # the bar; a voxel staircase is 0.5-0.6
        assert abs(f["offset"]) <= 0.5, (name, f)
    sj = m.cell_data["scaled_jacobian"][0]
    assert sj.min() >= 0.3
    assert volume(m) == pytest.approx(np.isin(lab, [2, 3]).sum(), rel=0.005)
    raw = hm.voxel_mesh(lab, spacing=(1, 1, 1), include=[2, 3], smoothing="none")
    assert max(f["flatness"] for f in flatness(ph, raw.points, raw.point_sets["surface"], margin=1.0).values()) > 0.4


def test_planar_regions_find_turned_faces_and_leave_cylinders_curved():
    ph, lab = industrial_labels(64, seed=0)
    el = voxelhex.block_labels(lab, include=[2, 3])
    pts, hexes, _, idx = voxelhex.hex_grid(el)
    q = voxelhex.boundary_quads(el, hexes, idx)
    outer = q["kind"] == 0
    planes, owner = voxelhex.planar_regions(pts, q["quads"][outer], q["axis"][outer], q["side"][outer], flat_width=8)
    turn = ph.arrays["part"][3]
    want = [(np.cos(turn), np.sin(turn), 0), (-np.sin(turn), np.cos(turn), 0), (0, 0, 1)]
    for w in want:  # both sides of the block along each of its axes (the pocket adds parallel faces)
        for sign in (1, -1):
            assert max(np.asarray(w) * sign @ n for n, _ in planes) > np.cos(np.radians(1.0)), (w, sign)
    # a voxel cylinder: only its two end caps are planes
    lab = cylinder(radius=9, length=24)
    el = voxelhex.block_labels(lab, include=[2])
    pts, hexes, _, idx = voxelhex.hex_grid(el)
    q = voxelhex.boundary_quads(el, hexes, idx)
    planes, _ = voxelhex.planar_regions(pts, q["quads"], q["axis"], q["side"], flat_width=8)
    assert sorted(round(abs(n[2]), 6) for n, _ in planes) == [1.0, 1.0]


# ----------------------------------------------------------------- template method


@pytest.mark.parametrize("inner, euler", [(0, 2), (4, 0)])
def test_template_cylinder_and_tube_quality_bars(inner, euler):
    lab = cylinder(inner=inner)
    v, f = mc_surface(lab == 2)
    m = hm.template_mesh(lab, (v, f), spacing=(1, 1, 1), label=2, element_size=1.2)
    assert set(m.cells_dict) == {"hexahedron"}
    analytic = np.pi * (R ** 2 - inner ** 2) * L
    assert volume(m) == pytest.approx(analytic, rel=0.01)
    sj = m.cell_data["scaled_jacobian"][0]
    assert sj.min() >= 0.5 and (sj < 0.3).sum() == 0
    side = np.setdiff1d(m.point_sets["surface"], np.r_[m.point_sets["end0"], m.point_sets["end1"]])
    _, d = hexfit.TriangleSurface(v, f).closest_points(m.points[side])
    assert d.max() <= 0.25
    assert hm.mesh_report(m, floor=0.3)["euler_boundary"] == euler
    for end in ("end0", "end1"):
        assert np.ptp(m.points[m.point_sets[end], 2]) <= 0.01  # flat caps stay flat


def test_template_bent_tube_like_a_finger_bone():
    lab = cylinder(radius=7, inner=3, length=30, bend=4.0)
    v, f = mc_surface(lab == 2, spacing=0.5)
    m = hm.template_mesh(lab, (v, f), spacing=(0.5, 0.5, 0.5), label=2, element_size=0.6)
    sj = m.cell_data["scaled_jacobian"][0]
    assert sj.min() >= 0.3
    assert volume(m) == pytest.approx((lab == 2).sum() * 0.125, rel=0.02)
    side = np.setdiff1d(m.point_sets["surface"], np.r_[m.point_sets["end0"], m.point_sets["end1"]])
    _, d = hexfit.TriangleSurface(v, f).closest_points(m.points[side])
    assert d.max() <= 0.25 * 0.5


def test_template_refuses_a_branching_object():
    lab = cylinder(radius=5, length=24, n=30)
    lab[14:, :, :] = 0
    a = cylinder(radius=3, length=24, n=30)
    shift = np.roll(a, 6, axis=2) | np.roll(a, -6, axis=2)
    lab = np.where((lab > 0) | ((shift > 0) & (np.arange(lab.shape[0])[:, None, None] >= 14)), 2, 0).astype(np.uint32)
    v, f = mc_surface(lab == 2)
    with pytest.raises(hm.HexmeshError) as e:
        hm.template_mesh(lab, (v, f), spacing=(1, 1, 1), label=2, element_size=1.5)
    msg = str(e.value)
    assert "\n" not in msg and 'method = "voxel"' in msg and ("branch" in msg or "star" in msg)


def test_template_refuses_a_c_shaped_section():
    z, y, x = np.mgrid[:40, :26, :26]
    r = np.hypot(x - 12.5, y - 12.5)
    ang = np.arctan2(y - 12.5, x - 12.5)
    lab = np.where((r <= 10) & (r >= 5) & (np.abs(ang) > 0.6) & (z >= 3) & (z < 37), 2, 0).astype(np.uint32)
    v, f = mc_surface(lab == 2)
    with pytest.raises(hm.HexmeshError, match="star-shaped|branches"):
        hm.template_mesh(lab, (v, f), spacing=(1, 1, 1), label=2, element_size=1.5)


# ----------------------------------------------------------------- the stage, exports, ccx


def _write_npy(tmp_path, lab):
    np.save(tmp_path / "labels.npy", lab)
    return tmp_path / "labels.npy"


def test_stage_voxel_workflow_sets_and_exports(tmp_path, require):
    lab = cylinder(radius=6, length=14)
    _write_npy(tmp_path, lab)
    (tmp_path / "workflow.toml").write_text(textwrap.dedent("""\
        [workflow]
        name = "hex"
        store = ".ctflow"

        [stages.seg]
        task = "npylabels"
        path = "labels.npy"
        spacing = 0.5

        [stages.mesh]
        task = "hexmesh"
        inputs = { labels = "seg" }
        method = "voxel"
        smoothing = { method = "taubin", iterations = 10 }
        min_scaled_jacobian = 0.3
        """))
    wf = Workflow.load(tmp_path / "workflow.toml")
    res = wf.run(scheduler="sync")
    assert res.ok, res.stages["mesh"].error
    m = wf.artifact("mesh")
    assert set(m.cells_dict) == {"hexahedron"}
    for name in ("end0", "end1", "surface", "xmin", "xmax", "ymin", "ymax", "zmin", "zmax"):
        assert len(m.point_sets[name]) > 0, name
    assert "label-2" in m.cell_sets
    for k in ("label", "scaled_jacobian", "edge_ratio", "skew"):
        assert k in m.cell_data
    import json

    entry = next((tmp_path / ".ctflow").glob("hexmesh/*/meshes.json"))
    side = json.loads(entry.read_text())
    assert side["scaled_jacobian"]["below_floor"] == 0 and side["elements"] == (lab == 2).sum()
    assert side["euler_boundary"] == 2 and side["labels"]["label-2"]["volume_mm3"] > 0
    # exports
    (xdmf,) = wf.export("mesh", tmp_path / "hex.xdmf")
    import meshio

    assert len(meshio.read(xdmf).cells_dict["hexahedron"]) == side["elements"]
    (inp,) = wf.export("mesh", tmp_path / "hex.inp")
    text = inp.read_text()
    assert "TYPE=C3D8," in text and "*NSET, NSET=end1" in text and "*ELSET, ELSET=label-2" in text
    # a real ccx run: a tiny static step, end0 fixed, end1 pulled along the axis
    require(shutil.which("ccx") is not None, "CalculiX ccx is not installed (Debian package calculix-ccx)")
    deck = tmp_path / "job.inp"
    deck.write_text(textwrap.dedent(f"""\
        *INCLUDE, INPUT={inp.name}
        *MATERIAL, NAME=BONE
        *ELASTIC
        10000.0, 0.3
        *SOLID SECTION, ELSET=label-2, MATERIAL=BONE
        *BOUNDARY
        end0, 1, 3, 0.0
        end1, 3, 3, 0.01
        *STEP
        *STATIC
        *NODE PRINT, NSET=end1, TOTALS=ONLY
        RF
        *END STEP
        """))
    out = subprocess.run(["ccx", "job"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ERROR" not in out.stdout.upper(), out.stdout[-2000:]
    dat = (tmp_path / "job.dat").read_text()
    assert "total force" in dat.lower()


def test_stage_template_needs_a_surface(tmp_path):
    lab = cylinder(radius=5, length=10)
    _write_npy(tmp_path, lab)
    (tmp_path / "workflow.toml").write_text(textwrap.dedent("""\
        [workflow]
        name = "hex"
        store = ".ctflow"

        [stages.seg]
        task = "npylabels"
        path = "labels.npy"

        [stages.mesh]
        task = "hexmesh"
        inputs = { labels = "seg" }
        method = "template"
        """))
    res = Workflow.load(tmp_path / "workflow.toml").run(scheduler="sync")
    assert not res.ok
    assert "surface" in str(res.stages["mesh"].error) and "voxel" in str(res.stages["mesh"].error)


def test_stage_template_after_the_surface_stage(tmp_path):
    from ctflow.registry import known_tasks

    if "surface" not in known_tasks():
        pytest.skip("the surface stage is not installed yet")
    lab = cylinder(radius=7, inner=3, length=16)
    _write_npy(tmp_path, lab)
    (tmp_path / "workflow.toml").write_text(textwrap.dedent("""\
        [workflow]
        name = "hex"
        store = ".ctflow"

        [stages.seg]
        task = "npylabels"
        path = "labels.npy"
        spacing = 0.5

        [stages.surf]
        task = "surface"
        input = "seg"
        labels = [2]
        smoothing = "none"
        decimate = 0.0

        [stages.mesh]
        task = "hexmesh"
        inputs = { labels = "seg", surface = "surf" }
        method = "template"
        include = [2]
        element_size = 0.6
        """))
    # in a child process: the surface stage's pymeshlab aborts at interpreter exit
    # (malloc_consolidate) on this machine, which would take pytest down with it
    import json
    import sys

    code = textwrap.dedent(f"""
        import json, os, sys
        import numpy as np
        from ctflow import Workflow
        from ctflow.tasks.kernels.mesh import hexquality
        wf = Workflow.load({str(tmp_path / "workflow.toml")!r})
        res = wf.run(scheduler="sync")
        out = {{"ok": res.ok, "error": str(res.stages["surf"].error) + str(res.stages["mesh"].error)}}
        if res.ok:
            m = wf.artifact("mesh")
            out.update(sj=float(m.cell_data["scaled_jacobian"][0].min()),
                       volume=float(hexquality.hex_volume(m.points[m.cells_dict["hexahedron"]]).sum()),
                       point_sets=sorted(m.point_sets), cell_sets=sorted(m.cell_sets))
        print("RESULT " + json.dumps(out)); sys.stdout.flush(); os._exit(0)
        """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, proc.stderr[-2000:]
    out = json.loads(line[0][7:])
    assert out["ok"], out["error"]
    assert out["sj"] >= 0.5
    # the finger-bone bar: within 2% of the labelled volume
    assert out["volume"] == pytest.approx((lab == 2).sum() * 0.125, rel=0.02)
    assert {"end0", "end1", "surface"} <= set(out["point_sets"]) and "label-2" in out["cell_sets"]


def test_template_finger_bone_of_the_hand_phantom(tmp_path):
    """The issue's finger-bone bar on the real chain: simulate -> truth labels -> surface -> template."""
    from ctflow.registry import known_tasks

    if "surface" not in known_tasks():
        pytest.skip("the surface stage is not installed yet")
    (tmp_path / "scan.toml").write_text(textwrap.dedent("""\
        [workflow]
        name = "bone"
        store = ".ctflow"
        chunks = [32, 96, 96]

        [stages.scan]
        task = "simulate"
        phantom = "hand"
        shape = [96, 96, 96]
        angles = 4
        noise = false
        """))
    (tmp_path / "mesh.toml").write_text(textwrap.dedent("""\
        [workflow]
        name = "bonemesh"
        store = ".ctflow"
        chunks = [32, 96, 96]

        [stages.seg]
        task = "npylabels"
        path = "bone.npy"
        spacing = 0.15

        [stages.surf]
        task = "surface"
        input = "seg"
        labels = [3]

        [stages.mesh]
        task = "hexmesh"
        inputs = { labels = "seg", surface = "surf" }
        method = "template"
        include = [3]
        """))
    import json
    import sys

    # in a child process: pymeshlab aborts at interpreter exit on this machine (see above)
    code = textwrap.dedent(f"""
        import json, os, sys
        import numpy as np
        from ctflow import Workflow
        from ctflow.tasks.kernels.mesh import hexfit, hexquality
        scan = Workflow.load({str(tmp_path / "scan.toml")!r})
        assert scan.run(scheduler="sync").ok
        lab = scan.artifact("scan")["truth/labels"][...]
        np.save({str(tmp_path / "bone.npy")!r}, np.where(lab == 3, 3, 0).astype(np.uint32))
        wf = Workflow.load({str(tmp_path / "mesh.toml")!r})
        res = wf.run(scheduler="sync")
        out = {{"ok": res.ok, "error": str(res.stages["mesh"].error)}}
        if res.ok:
            m = wf.artifact("mesh")
            s = wf.artifact("surf")
            s = s["label-3"] if isinstance(s, dict) else s
            _, d = hexfit.TriangleSurface(s.points, s.cells_dict["triangle"]).closest_points(
                m.points[m.point_sets["surface"]], k=len(s.cells_dict["triangle"]))
            out.update(sj=float(m.cell_data["scaled_jacobian"][0].min()),
                       volume=float(hexquality.hex_volume(m.points[m.cells_dict["hexahedron"]]).sum()),
                       label_volume=float((lab == 3).sum() * 0.15 ** 3), dmax=float(d.max()),
                       end=[len(m.point_sets["end0"]), len(m.point_sets["end1"])])
        print("RESULT " + json.dumps(out)); sys.stdout.flush(); os._exit(0)
        """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240,
                          cwd=tmp_path)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, proc.stderr[-2000:]
    out = json.loads(line[0][7:])
    assert out["ok"], out["error"]
    assert out["sj"] >= 0.3
    # honest: against the label's own voxel volume (voxels x voxel volume), not the surface's
    assert out["volume"] == pytest.approx(out["label_volume"], rel=0.02)
    assert out["dmax"] <= 0.25 * 0.15
    assert min(out["end"]) > 0
