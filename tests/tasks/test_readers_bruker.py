"""``format = "bruker"``: a SkyScan ``.log`` (INI) and its TIFF projections, every field checked by hand."""

from __future__ import annotations

import numpy as np
import pytest

N, ROWS, COLS = 7, 8, 10
LOG = """[System]
Scanner=SkyScan1272
Instrument S/N=172
Software=Version 1. 1. 19
[Acquisition]
Data directory=D:\\Results\\bone
Filename Prefix=bone_
Number of Files= {n}
Source Voltage (kV)= 70
Number of Rows= {rows}
Number of Columns= {cols}
Camera binning=2x2
Image Rotation=0.1800
Optical Axis (line)= 3
Object to Source (mm)=80.000
Camera to Source (mm)=240.000
Camera Pixel Size (um)= 4.950
Image Pixel Size (um)=10.000000
Image Format=TIFF
Depth (bits)=16
Exposure (ms)=1150
Rotation Step (deg)=30.000
Use 360 Rotation=NO
Flat Field Correction={ffc}
[Reconstruction]
Postalignment=0
"""


def write_bruker(folder, *, drop=None, ffc="ON", n_files=N):
    import tifffile

    text = LOG.format(n=N, rows=ROWS, cols=COLS, ffc=ffc)
    if drop:
        text = "\n".join(line for line in text.splitlines() if not line.startswith(drop + "="))
    proj = np.random.default_rng(2).integers(2000, 65000, (N, ROWS, COLS)).astype(np.uint16)
    for i in range(n_files):
        tifffile.imwrite(folder / f"bone_{i:08d}.tif", proj[i])
    tifffile.imwrite(folder / "bone_spr.tif", proj[0])  # a reconstruction preview beside them: not a projection
    (folder / "bone_.log").write_text(text)
    return folder / "bone_.log", proj


def test_log_geometry_angles_and_implied_flat(run_stage, tmp_path):
    path, proj = write_bruker(tmp_path)
    _, g = run_stage("load", {"format": "bruker", "path": str(path)}, chunks=(4, 8, 8))
    np.testing.assert_array_equal(g["projections"][...], proj)
    np.testing.assert_allclose(g["angles"][...], np.deg2rad(30.0 * np.arange(N)))
    assert np.all(g["flats"][...] == 65535) and g["flats"].shape == (1, ROWS, COLS)  # flat-corrected: uint16's top
    assert np.all(g["darks"][...] == 0)
    geom = dict(g.attrs)["geometry"]
    assert geom["type"] == "cone" and geom["source_origin_mm"] == 80.0 and geom["origin_detector_mm"] == 160.0
    assert geom["magnification"] == 3.0
    assert geom["pixel_pitch_mm"] == pytest.approx([0.03, 0.03])  # 10 um at the object, times M (binned pixels)
    assert geom["voxel_size_mm"] == pytest.approx(0.01)
    assert geom["center_row"] == 3.0 and geom["center_col"] == (COLS - 1) / 2  # the centre is not in the log
    assert geom["arc_deg"] == 210.0 and geom["as_loaded"]["rotation"] == "ccw"
    scanner = dict(g.attrs)["scanner"]
    assert scanner["flat_field_corrected"] is True and "synthesised" in scanner["flats"]
    assert scanner["use_360_rotation"] is False and scanner["depth_bits"] == 16


def test_uncorrected_projections_need_flats(run_stage, tmp_path):
    import tifffile

    path, _ = write_bruker(tmp_path, ffc="OFF")
    _, result = run_stage("load", {"format": "bruker", "path": str(path)}, expect_ok=False)
    err = result.stages["scan"].error
    assert str(path) in err and "no flats" in err and "give flats" in err, err
    tifffile.imwrite(tmp_path / "flat.tif", np.full((ROWS, COLS), 60000, np.uint16))
    tifffile.imwrite(tmp_path / "dark.tif", np.full((ROWS, COLS), 100, np.uint16))
    _, g = run_stage("load", {"format": "bruker", "path": str(path), "flats": str(tmp_path / "flat.tif"),
                              "darks": str(tmp_path / "dark.tif")}, subdir="given")
    assert np.all(g["flats"][...] == 60000) and np.all(g["darks"][...] == 100)


@pytest.mark.parametrize("drop,needle", [("Rotation Step (deg)", "no Rotation Step (deg)"),
                                         ("Image Pixel Size (um)", "no Image Pixel Size (um)"),
                                         ("Filename Prefix", "no Filename Prefix")])
def test_a_missing_field_is_one_line_naming_file_and_field(run_stage, tmp_path, drop, needle):
    path, _ = write_bruker(tmp_path, drop=drop)
    _, result = run_stage("load", {"format": "bruker", "path": str(path)}, expect_ok=False)
    err = result.stages["scan"].error
    assert err and "\n" not in err and str(path) in err and needle in err, err


def test_a_missing_projection_is_named(run_stage, tmp_path):
    path, _ = write_bruker(tmp_path, n_files=N - 2)
    _, result = run_stage("load", {"format": "bruker", "path": str(path)}, expect_ok=False)
    err = result.stages["scan"].error
    assert "5 TIFF files named bone_<digits>.tif" in err and "Number of Files = 7" in err, err


def test_the_key_follows_the_projections_beside_the_log(workflow, tmp_path):
    import tifffile

    path, proj = write_bruker(tmp_path)
    text = f"""
    [workflow]
    name = "fp"
    [stages.scan]
    task = "load"
    format = "bruker"
    path = "{path}"
    """
    key = workflow(text).key("scan")
    tifffile.imwrite(tmp_path / "bone_00000004.tif", proj[4, ::-1].copy())
    assert workflow(text).key("scan") != key
