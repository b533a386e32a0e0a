"""Meshes as ParaView reads them: VTK's own reader on the FE result in the store and on the exported
``.vtu`` of the hex mesh and of the FE result: readable array names, no duplicated arrays, hexahedra, and a
scaled Jacobian equal to ctflow's."""

from __future__ import annotations

import numpy as np
import pytest

from ctflow import Workflow

WORKFLOW = """
[workflow]
name = "paraview"
store = ".ctflow"

[stages.seg]
task = "npylabels"
path = "labels.npy"
spacing = 0.5

[stages.mesh]
task = "hexmesh"
inputs = { labels = "seg" }
method = "voxel"

[stages.fe]
task = "fem"
input = "mesh"
solver = "skfem"
materials = { default = { E = 1000.0, nu = 0.3 } }
load = { fix = "zmin", displace = { set = "zmax", axis = "z", value = -0.01 } }
"""


@pytest.fixture(scope="module")
def wf(tmp_path_factory, workflow_files):
    tmp = tmp_path_factory.mktemp("paraview")
    z, y, x = np.mgrid[:16, :14, :14].astype(float)
    lab = np.where(((x - 6.5) ** 2 + (y - 6.5) ** 2 <= 25) & (z >= 2) & (z < 14), 2, 0).astype(np.uint32)
    w = Workflow.load(workflow_files(tmp, WORKFLOW, arrays={"labels.npy": lab}))
    r = w.run("sync")
    assert r.ok, {n: s.error for n, s in r.stages.items()}
    return w


def _read(path):
    import vtk

    reader = vtk.vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(path))
    reader.Update()
    return reader.GetOutput()


def _arrays(data):
    return {data.GetArrayName(i): data.GetArray(i) for i in range(data.GetNumberOfArrays())}


def _vtk_scaled_jacobian(grid):
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    quality = vtk.vtkMeshQuality()
    quality.SetInputData(grid)
    quality.SetHexQualityMeasureToScaledJacobian()
    quality.Update()
    return vtk_to_numpy(quality.GetOutput().GetCellData().GetArray("Quality"))


@pytest.mark.parametrize("stage", ["mesh", "fe"])
def test_vtk_reads_clean_arrays_hexahedra_and_ctflows_scaled_jacobian(wf, tmp_path, stage):
    from vtk.util.numpy_support import vtk_to_numpy

    (out,) = wf.export(stage, tmp_path / f"{stage}.vtu")
    files = [out] + ([wf.artifact_path("fe") / "meshes" / "result.vtu"] if stage == "fe" else [])
    for path in files:
        grid = _read(path)
        assert grid.GetNumberOfCells() > 0
        assert set(vtk_to_numpy(grid.GetCellTypes()).tolist()) == {12}  # VTK_HEXAHEDRON
        for data in (grid.GetPointData(), grid.GetCellData()):
            names = [data.GetArrayName(i) for i in range(data.GetNumberOfArrays())]
            assert len(names) == len(set(names)) and all(n and len(n) <= 64 for n in names), names
        cells = _arrays(grid.GetCellData())
        assert not any(n.startswith("set_label") for n in cells), list(cells)  # said by `label`
        ours = vtk_to_numpy(cells["scaled_jacobian"])
        np.testing.assert_allclose(_vtk_scaled_jacobian(grid), ours, atol=1e-6)
    # the exported file keeps the node sets, one 0/1 array each, that the loads name
    points = _arrays(_read(out).GetPointData())
    flags = vtk_to_numpy(points["set_zmin"])
    assert set(np.unique(flags).tolist()) == {0, 1} and flags.sum() == len(wf.artifact(stage).point_sets["zmin"])


def test_run_ends_by_saying_what_it_made(wf, cli):
    r = cli("run", wf.config.path, "--scheduler", "sync")
    assert r.returncode == 0, r.stderr
    text = r.stdout
    assert "results:" in text and "fe: stiffness_N_per_mm" in text and "mesh: elements" in text
    assert str(wf.artifact_path("fe") / "meshes" / "result.vtu") in text
    assert str(wf.artifact_path("fe") / "calculix" / "fem.inp") in text
    assert f"ctflow dashboard {wf.config.path}" in text and "ctflow report" in text
    r = cli("run", wf.config.path, "--scheduler", "sync", "--json")
    assert r.returncode == 0 and "results:" not in r.stdout
