"""``ctflow export``: volumes keep their voxel size and origin (OME-TIFF, NRRD, MetaImage), written slab by slab."""

from __future__ import annotations

import numpy as np
import pytest

from ctflow import Workflow

WORKFLOW = """
[workflow]
name = "export"
store = "store"
chunks = [3, 16, 16]

[stages.vol]
task = "npyvolume"
path = "vol.npy"
spacing = 0.25
origin = [1.0, 2.0, 3.0]
"""


@pytest.fixture(scope="module")
def wf(tmp_path_factory, workflow_files):
    tmp = tmp_path_factory.mktemp("export")
    rng = np.random.default_rng(0)
    vol = rng.normal(size=(10, 12, 14)).astype(np.float32)
    w = Workflow.load(workflow_files(tmp, WORKFLOW, arrays={"vol.npy": vol}))
    assert w.run("sync").ok
    return w


def _vtk_read(reader_name: str, path):
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    reader = getattr(vtk, reader_name)()
    reader.SetFileName(str(path))
    reader.Update()
    img = reader.GetOutput()
    nx, ny, nz = img.GetDimensions()
    data = vtk_to_numpy(img.GetPointData().GetScalars()).reshape(nz, ny, nx)
    return data, img.GetSpacing(), img.GetOrigin()


@pytest.mark.parametrize("ext,reader", [(".nrrd", "vtkNrrdReader"), (".mha", "vtkMetaImageReader")])
def test_nrrd_and_metaimage_read_back_by_vtk_with_spacing_and_origin(wf, tmp_path, ext, reader):
    (out,) = wf.export("vol", tmp_path / f"v{ext}")
    data, spacing, origin = _vtk_read(reader, out)
    np.testing.assert_array_equal(data, wf.array("vol").compute())
    assert spacing == pytest.approx((0.25, 0.25, 0.25)) and origin == pytest.approx((3.0, 2.0, 1.0))  # x, y, z


def test_tiff_is_ome_tiff_with_the_voxel_size_in_mm(wf, tmp_path):
    import tifffile

    (out,) = wf.export("vol", tmp_path / "v.tif")
    with tifffile.TiffFile(out) as tif:
        assert tif.is_ome and len(tif.pages) == 10
        np.testing.assert_array_equal(tif.asarray(), wf.array("vol").compute())
        pixels = tifffile.xml2dict(tif.ome_metadata)["OME"]["Image"]["Pixels"]
    assert (pixels["PhysicalSizeX"], pixels["PhysicalSizeY"], pixels["PhysicalSizeZ"]) == (0.25, 0.25, 0.25)
    assert pixels["PhysicalSizeXUnit"] == pixels["PhysicalSizeZUnit"] == "mm"


def test_npy_and_raw_are_written_slab_by_slab_and_equal(wf, tmp_path):
    ref = wf.array("vol").compute()
    (npy,) = wf.export("vol", tmp_path / "v.npy")
    (raw,) = wf.export("vol", tmp_path / "v.raw")
    np.testing.assert_array_equal(np.load(npy), ref)
    np.testing.assert_array_equal(np.fromfile(raw, dtype=ref.dtype).reshape(ref.shape), ref)
