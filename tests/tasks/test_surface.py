"""The surface stage: quality bars on analytic phantoms, checks, and the stage end to end."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from ctflow.tasks.kernels.surface import smoothing as meshlab
from ctflow.tasks.kernels.surface import topology
from test_kernels_surface import sphere, torus

from ctflow import Workflow

if meshlab.missing_filters() and os.environ.get("CI") != "true":
    pytest.skip(f"pymeshlab lacks {', '.join(meshlab.missing_filters())}: {meshlab.INSTALL_HINT}",
                allow_module_level=True)

from ctflow.tasks.surface import SurfaceCheckError, extract_surfaces  # noqa: E402

C = (44.33, 43.91, 44.05)  # (z, y, x) voxels: off-grid, so the voxelisation is generic
SPHERE = {"shape": "sphere", "center": list(C[::-1]), "radius": 40.0}


@pytest.fixture(scope="module")
def sphere_report():
    rep = {}
    meshes = extract_surfaces(sphere(c=C), truth={2: SPHERE}, report=rep)
    return meshes[2], rep[2]


def test_sphere_after_default_smoothing_and_decimation(sphere_report):
    mesh, r = sphere_report
    assert abs(r["volume_error"]) <= 0.005  # measured -0.02%
    assert abs(r["area_error"]) <= 0.02  # measured +0.44% (raw: +8.7%)
    assert r["raw_area_error"] > 0.05
    assert r["truth_distance_max_mm"] <= 0.6  # measured 0.56 voxel
    assert r["genus"] == [0] and r["watertight"] and r["manifold"] and r["oriented"]
    assert mesh.points.dtype == np.float64 and list(mesh.cells_dict) == ["triangle"]


def test_decimation_removes_seventy_percent(sphere_report):
    _, r = sphere_report
    assert 1 - r["vertices"] / r["vertices_raw"] == pytest.approx(0.7, abs=0.02)
    assert r["euler"] == [2]
    assert r["hausdorff_max_mm"] < 1.0


@pytest.mark.parametrize("method", ["taubin", "laplacian", "feature-preserving", "none"])
def test_torus_keeps_genus_one_after_every_step(method):
    rep = {}
    # every step is checked inside (raw genus, then unchanged), and genus=1 is asserted per step
    extract_surfaces(torus(), smoothing=method, decimate=0.7, genus={3: 1}, report=rep)
    assert rep[3]["genus"] == [1] and rep[3]["voxel_euler"] == 0


def test_laplacian_shrinks_and_taubin_does_not():
    rep_t, rep_l = {}, {}
    truth = {2: SPHERE}
    extract_surfaces(sphere(c=C), smoothing={"method": "laplacian", "iterations": 20}, decimate=0,
                     truth=truth, report=rep_l)
    extract_surfaces(sphere(c=C), smoothing={"method": "taubin", "iterations": 20}, decimate=0,
                     truth=truth, report=rep_t)
    assert rep_l[2]["volume_error"] < -0.01
    assert abs(rep_t[2]["volume_error"]) < 0.002


LO, HI = 7.5, 47.5  # the cube's faces (voxels 8..47 are inside)


def cube():
    labels = np.zeros((56, 56, 56), np.uint32)
    labels[8:48, 8:48, 8:48] = 2
    return labels


def flatness(points):
    worst = 0.0
    for a in range(3):
        others = [b for b in range(3) if b != a]
        inner = np.all([(points[:, b] > LO + 2) & (points[:, b] < HI - 2) for b in others], axis=0)
        for s in (LO, HI):
            sel = (np.abs(points[:, a] - s) < 0.75) & inner
            worst = max(worst, float(np.abs(points[sel, a] - points[sel, a].mean()).max()))
    return worst


def dihedral_angles(mesh):
    """Angle between the mean normals of the faces 0.75-3 voxels either side of each of the 12 edges."""
    p, f = mesh.points, mesh.cells_dict["triangle"]
    tri = p[f]
    c = tri.mean(axis=1)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1)[:, None]
    angles = []
    for ax in range(3):
        o = [b for b in range(3) if b != ax]
        along = (c[:, ax] > LO + 4) & (c[:, ax] < HI - 4)
        for s1 in (LO, HI):
            for s2 in (LO, HI):
                d1, d2 = np.abs(c[:, o[0]] - s1), np.abs(c[:, o[1]] - s2)
                a = along & (d1 < 0.3) & (d2 > 0.75) & (d2 < 3)
                b = along & (d2 < 0.3) & (d1 > 0.75) & (d1 < 3)
                if not a.any() or not b.any():
                    angles.append(0.0)  # the face moved off its plane: no sharp edge left
                    continue
                na, nb = n[a].mean(axis=0), n[b].mean(axis=0)
                cos = na @ nb / np.linalg.norm(na) / np.linalg.norm(nb)
                angles.append(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
    return np.array(angles)


@pytest.mark.parametrize("decimate", [0.0, 0.7])
def test_feature_preserving_keeps_a_cube_flat_and_sharp(decimate):
    mesh = extract_surfaces(cube(), smoothing="feature-preserving", decimate=decimate)[2]
    assert flatness(mesh.points) <= 0.05
    assert np.all(np.abs(dihedral_angles(mesh) - 90) <= 5)


def test_taubin_rounds_the_cube_edges():
    """The contrast that feature-preserving mode exists for."""
    mesh = extract_surfaces(cube(), smoothing="taubin", decimate=0)[2]
    assert np.any(np.abs(dihedral_angles(mesh) - 90) > 5)


def test_a_failed_check_names_the_label():
    with pytest.raises(SurfaceCheckError, match="label 3.*genus 1.*expected 0"):
        extract_surfaces(torus(), genus={3: 0}, decimate=0)


def test_chunked_api_equals_single_chunk():
    labels = torus()
    one = extract_surfaces(labels, smoothing="none", decimate=0)[3]
    many = extract_surfaces(labels, smoothing="none", decimate=0, chunks=(16, 16, 16))[3]
    np.testing.assert_array_equal(one.points, many.points)


# ---------------------------------------------------------------- the stage


WORKFLOW = """
[workflow]
name = "surf"
store = "store"
chunks = [32, 32, 32]

[stages.seg]
task = "npylabels"
path = "labels.npy"
spacing = 0.5
origin = [1.0, 2.0, 3.0]

[stages.surf]
task = "surface"
input = "seg"
labels = "all"
smoothing = {{ method = "{method}", iterations = 20 }}
decimate = {decimate}
genus = {{ 3 = 1 }}

[stages.surf.truth.2]
shape = "sphere"
center = {center}
radius = 20.0
"""


def phantom():
    """A sphere (label 2, r = 40 voxels) and a torus (label 3) side by side, 0.5 mm voxels."""
    labels = np.zeros((88, 88, 160), np.uint32)
    labels[:, :, :88] = sphere(c=C)
    t = torus()
    labels[12:76, 12:76, 94:158][t > 0] = 3
    return labels


@pytest.fixture(scope="module")
def stage_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("surf")
    np.save(d / "labels.npy", phantom())
    # voxel (iz, iy, ix) is at (x, y, z) = (3 + 0.5 ix, 2 + 0.5 iy, 1 + 0.5 iz) mm
    center = [3 + 0.5 * C[2], 2 + 0.5 * C[1], 1 + 0.5 * C[0]]
    path = d / "workflow.toml"
    path.write_text(WORKFLOW.format(method="taubin", decimate=0.7, center=center))
    wf = Workflow.load(path)
    res = wf.run(scheduler="sync")
    return d, wf, res


def test_stage_end_to_end(stage_run):
    d, wf, res = stage_run
    assert res.ok, res.to_json()
    entry = next((d / "store" / "surface").iterdir())
    side = json.loads((entry / "meshes.json").read_text())
    assert set(side["files"]) == {"label-2", "label-3"}
    s2, s3 = side["labels"]["2"], side["labels"]["3"]
    assert s3["genus"] == [1] and s2["genus"] == [0]
    # 0.5 mm voxels: the same bars, in mm
    assert abs(s2["volume_error"]) <= 0.005 and abs(s2["area_error"]) <= 0.02
    assert s2["truth_distance_max_mm"] <= 0.6 * 0.5
    for s in (s2, s3):
        assert s["watertight"] and s["manifold"] and s["oriented"]
        assert 1 - s["vertices"] / s["vertices_raw"] == pytest.approx(0.7, abs=0.02)
        assert s["hausdorff_max_mm"] > 0
    import meshio

    m = meshio.read(entry / "meshes" / "label-2.ply")
    t = topology.check_topology(m.points, m.cells_dict["triangle"])
    assert t.ok and topology.signed_volume(m.points, m.cells_dict["triangle"]) > 0  # outward, mm
    lo = m.points.min(axis=0)  # x = 3 + 0.5 ix: the sphere's leftmost x is about 3 + 0.5 (44.05 - 40)
    assert lo[0] == pytest.approx(3 + 0.5 * (C[2] - 40), abs=0.3)
    assert lo[2] == pytest.approx(1 + 0.5 * (C[0] - 40), abs=0.3)


def test_stage_export(stage_run, tmp_path):
    from ctflow.artifacts import export_artifact

    d, _, _ = stage_run
    entry = next((d / "store" / "surface").iterdir())
    for ext in (".stl", ".obj", ".vtk"):
        written = export_artifact(entry, "mesh", tmp_path / f"surf{ext}")
        assert len(written) == 2 and all(p.stat().st_size > 0 for p in written)


def test_stage_chunked_equals_single_volume_extraction(stage_run, tmp_path):
    """The stage's chunks (32³) against extract_surfaces on the whole array, raw surfaces."""
    d, _, _ = stage_run
    (tmp_path / "labels.npy").write_bytes((d / "labels.npy").read_bytes())
    path = tmp_path / "workflow.toml"
    path.write_text(WORKFLOW.format(method="none", decimate=0, center=[0, 0, 0]).split("[stages.surf.truth.2]")[0])
    res = Workflow.load(path).run(scheduler="threads")
    assert res.ok, res.to_json()
    import meshio

    entry = next((tmp_path / "store" / "surface").iterdir())
    staged = meshio.read(entry / "meshes" / "label-3.ply").points
    single = extract_surfaces(np.load(d / "labels.npy"), spacing=(0.5,) * 3, origin=(1.0, 2.0, 3.0),
                              smoothing="none", decimate=0, ids=[3])[3].points
    order = lambda p: p[np.lexsort(p.T[::-1])]  # noqa: E731
    np.testing.assert_allclose(order(staged), order(single), atol=1e-9)


def test_stage_reports_a_failed_check_naming_the_label(tmp_path):
    np.save(tmp_path / "labels.npy", torus())
    path = tmp_path / "workflow.toml"
    path.write_text(WORKFLOW.format(method="none", decimate=0, center=[0, 0, 0])
                    .split("[stages.surf.truth.2]")[0].replace("3 = 1", "3 = 2"))
    res = Workflow.load(path).run(scheduler="sync")
    assert not res.ok
    err = res.stages["surf"].error
    assert "label 3" in err and "expected 2" in err


def test_bad_smoothing_method_is_a_config_error(tmp_path):
    from ctflow.errors import CtflowError

    np.save(tmp_path / "labels.npy", torus())
    path = tmp_path / "workflow.toml"
    path.write_text(WORKFLOW.format(method="gaussian", decimate=0, center=[0, 0, 0]))
    with pytest.raises(CtflowError, match="smoothing"):
        Workflow.load(path).run(scheduler="sync")
