"""``format = "volume"``: NRRD, MetaImage and NIfTI written with SimpleITK, read a slab at a time; and
``ctflow export`` to .nrrd / .mha read back by ``load`` with the same array, spacing and origin."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import workflow_text

SPACING_XYZ, ORIGIN_XYZ = (0.5, 0.25, 2.0), (1.0, -2.0, 3.5)


def _volume():
    return np.random.default_rng(4).normal(size=(7, 9, 11)).astype(np.float32)


def _write(path, vol, *, direction=None):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(vol)
    img.SetSpacing(SPACING_XYZ)
    img.SetOrigin(ORIGIN_XYZ)
    if direction is not None:
        img.SetDirection(direction)
    sitk.WriteImage(img, str(path))


def _scale_translation(group):
    ms = dict(group.attrs)["ome"]["multiscales"][0]
    t = {x["type"]: x[x["type"]] for x in ms["datasets"][0]["coordinateTransformations"]}
    return t["scale"], t["translation"], [a.get("unit") for a in ms["axes"]]


@pytest.mark.parametrize("suffix", [".nrrd", ".nhdr", ".mha", ".mhd", ".nii", ".nii.gz"])
def test_each_suffix_gives_the_array_spacing_and_origin(run_stage, tmp_path, suffix):
    vol = _volume()
    _write(tmp_path / f"v{suffix}", vol)
    wf, g = run_stage("load", {"format": "volume", "path": str(tmp_path / f"v{suffix}"), "units": "1/mm"},
                      chunks=(3, 16, 16))
    assert wf.config.stages["scan"].kind == "zarr/volume"
    np.testing.assert_array_equal(g["volume"][...], vol)
    scale, translation, units = _scale_translation(g)
    assert scale == pytest.approx([2.0, 0.25, 0.5]) and translation == pytest.approx([3.5, -2.0, 1.0])  # z, y, x
    assert units == ["millimeter"] * 3
    assert dict(g.attrs)["units"] == "1/mm" and dict(g["volume"].attrs)["units"] == "1/mm"
    assert dict(g["volume"].attrs)["direction"] == pytest.approx(list(np.eye(3).ravel()))


def test_slabs_are_read_one_at_a_time(tmp_path):
    from ctflow.tasks.kernels.io import readers_volume

    vol = _volume()
    _write(tmp_path / "v.mha", vol)
    src, geo = readers_volume.open_volume(tmp_path / "v.mha")
    assert src.shape == vol.shape and src.dtype == np.float32 and geo["identity"]
    np.testing.assert_array_equal(readers_volume.read_slabs(str(tmp_path / "v.mha"), vol.shape, 2, 5), vol[2:5])
    assert src.dask(3).numblocks[0] == 3


def test_a_turned_volume_keeps_its_direction_recorded(run_stage, tmp_path):
    vol = _volume()
    turned = (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    _write(tmp_path / "v.nrrd", vol, direction=turned)
    wf, g = run_stage("load", {"format": "volume", "path": str(tmp_path / "v.nrrd")})
    np.testing.assert_array_equal(g["volume"][...], vol)  # index order, as in the file
    assert dict(g["volume"].attrs)["direction"] == pytest.approx(list(turned))
    assert dict(g.attrs)["source"]["direction_applied"] is False
    assert "not the identity" in wf.meta("scan")["metrics"]["direction"]


def test_export_then_load_gives_back_array_spacing_and_origin(cli, tmp_path):
    vol = _volume()
    _write(tmp_path / "v.mha", vol)
    flow = tmp_path / "workflow.toml"
    flow.write_text(workflow_text("scan", "load", {"format": "volume", "path": "v.mha"}, chunks=(3, 16, 16)))
    assert cli("run", flow).returncode == 0
    for ext in (".nrrd", ".mha"):
        r = cli("export", flow, "scan", "-o", tmp_path / f"out{ext}")
        assert r.returncode == 0, r.stderr
        again = tmp_path / ext[1:]
        again.mkdir()
        (again / "workflow.toml").write_text(workflow_text("scan", "load", {"format": "volume",
                                                                             "path": str(tmp_path / f"out{ext}")}))
        from ctflow import Workflow

        wf = Workflow.load(again / "workflow.toml")
        assert wf.run(scheduler="sync").ok
        g = wf.artifact("scan")
        np.testing.assert_array_equal(g["volume"][...], vol)
        scale, translation, _ = _scale_translation(g)
        assert scale == pytest.approx([2.0, 0.25, 0.5]) and translation == pytest.approx([3.5, -2.0, 1.0])


@pytest.mark.parametrize("name,text,needle", [
    ("nodim.mha", b"ObjectType = Image\nNDims = 3\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n", "no DimSize"),
    ("nosizes.nrrd", b"NRRD0004\ntype: float\ndimension: 3\nencoding: raw\n\n", "no sizes"),
    ("junk.nii", b"not a nifti file at all", "not a readable .nii volume"),
    ("vol.raw", b"\0" * 64, "format 'volume' reads .nrrd, .nhdr, .mha"),
])
def test_a_bad_header_is_one_line_naming_file_and_field(run_stage, tmp_path, name, text, needle):
    (tmp_path / name).write_bytes(text + b"\0" * 64)
    _, result = run_stage("load", {"format": "volume", "path": str(tmp_path / name)}, expect_ok=False)
    err = result.stages["scan"].error
    assert err and "\n" not in err and str(tmp_path / name) in err and needle in err, err
