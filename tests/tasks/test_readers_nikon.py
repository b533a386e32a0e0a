"""``format = "nikon"``: an ``.xtekct`` INI file and its TIFF folder, every field checked by hand.

The expected values follow CIL's NikonDataReader: the axis projects to ``u = -ObjectOffsetX * M`` on a
detector centred at ``u = -DetectorOffsetX``, columns counted against ``u`` and rows downwards; ctflow
stores both axes reversed (a half turn of the image) and keeps Nikon's angles (they turn as ctflow's).
"""

from __future__ import annotations

import numpy as np
import pytest

N, ROWS, COLS = 6, 8, 12
XTEKCT = """[XTekCT]
Name=part
VoxelsX=12
VoxelSizeX=0.05
Projections={n}
InitialAngle=5
AngularStep=60
DetectorPixelsX=12
DetectorPixelsY=8
DetectorPixelSizeX=0.2
DetectorPixelSizeY=0.2
SrcToObject=100
SrcToDetector=400
DetectorOffsetX=0.4
DetectorOffsetY=-0.2
{axis}
WhiteLevel=60000
InputFolderName=proj
XraykV=160
"""


def write_nikon(folder, *, axis="ObjectOffsetX=0.05", n=N, drop=None):
    import tifffile

    text = XTEKCT.format(n=N, axis=axis)
    if drop:
        text = "\n".join(line for line in text.splitlines() if not line.startswith(drop + "="))
    (folder / "proj").mkdir(parents=True)
    proj = np.random.default_rng(1).integers(1000, 59000, (N, ROWS, COLS)).astype(np.uint16)
    for i in range(n):
        tifffile.imwrite(folder / "proj" / f"part_{i + 1:04d}.tif", proj[i])
    (folder / "part.xtekct").write_text(text)
    return folder / "part.xtekct", proj


@pytest.mark.parametrize("axis", ["ObjectOffsetX=0.05", "CentreOfRotationTop=0.3\nCentreOfRotationBottom=0.1"],
                         ids=["object-offset", "centre-of-rotation"])
def test_xtekct_geometry_angles_and_white_level(run_stage, tmp_path, axis):
    path, proj = write_nikon(tmp_path, axis=axis)
    _, g = run_stage("load", {"format": "nikon", "path": str(path)}, chunks=(4, 8, 8))
    np.testing.assert_array_equal(g["projections"][...], proj[:, ::-1, ::-1])
    assert g["flats"].shape == (1, ROWS, COLS) and np.all(g["flats"][...] == 60000)  # WhiteLevel
    assert g["flats"].dtype == np.uint16
    assert g["darks"].shape == (1, ROWS, COLS) and np.all(g["darks"][...] == 0)
    np.testing.assert_allclose(g["angles"][...], np.deg2rad(5 + 60 * np.arange(N)))
    geom = dict(g.attrs)["geometry"]
    assert geom["type"] == "cone" and geom["source_origin_mm"] == 100 and geom["origin_detector_mm"] == 300
    assert geom["pixel_pitch_mm"] == [0.2, 0.2] and geom["magnification"] == 4.0
    assert geom["voxel_size_mm"] == pytest.approx(0.05)
    # the file's columns: 5.5 + (0.05 * 4 - 0.4) / 0.2 = 4.5 (the older CoR (0.3 + 0.1) / 2 mm at the
    # detector is the same axis); stored reversed: 11 - 4.5
    assert geom["center_col"] == pytest.approx(11 - 4.5)
    # the file's rows: 3.5 + (-0.2) / 0.2 = 2.5; stored reversed: 7 - 2.5
    assert geom["center_row"] == pytest.approx(7 - 2.5)
    assert geom["as_loaded"] == {"rotation": "ccw", "flip_cols": True, "flip_rows": True,
                                 "center_col": pytest.approx(4.5), "center_row": pytest.approx(2.5)}
    scanner = dict(g.attrs)["scanner"]
    assert "WhiteLevel" in scanner["flats"] and "synthesised" in scanner["darks"]
    assert scanner["maker"] == "Nikon" and scanner["white_level"] == 60000


def test_the_workflow_overrides_the_file(run_stage, tmp_path):
    path, _ = write_nikon(tmp_path)
    _, g = run_stage("load", {"format": "nikon", "path": str(path),
                              "geometry": {"center_col": 5.0, "flip_rows": False}})
    geom = dict(g.attrs)["geometry"]
    assert geom["center_col"] == 11 - 5.0 and geom["center_row"] == pytest.approx(2.5)
    assert geom["as_loaded"]["flip_rows"] is False and geom["as_loaded"]["flip_cols"] is True


@pytest.mark.parametrize("drop,needle", [("AngularStep", "no AngularStep"), ("SrcToObject", "no SrcToObject"),
                                         ("WhiteLevel", "no WhiteLevel")])
def test_a_missing_field_is_one_line_naming_file_and_field(run_stage, tmp_path, drop, needle):
    path, _ = write_nikon(tmp_path, drop=drop)
    _, result = run_stage("load", {"format": "nikon", "path": str(path)}, expect_ok=False)
    err = result.stages["scan"].error
    assert err and "\n" not in err and str(path) in err and needle in err, err


def test_a_missing_projection_is_named(run_stage, tmp_path):
    path, _ = write_nikon(tmp_path, n=N - 1)
    _, result = run_stage("load", {"format": "nikon", "path": str(path)}, expect_ok=False)
    err = result.stages["scan"].error
    assert "5 TIFF projections" in err and "Projections = 6" in err and str(tmp_path / "proj") in err, err


def test_the_key_follows_the_projections_beside_the_file(workflow, tmp_path):
    import tifffile

    path, proj = write_nikon(tmp_path)
    text = f"""
    [workflow]
    name = "fp"
    [stages.scan]
    task = "load"
    format = "nikon"
    path = "{path}"
    """
    key = workflow(text).key("scan")
    assert workflow(text).key("scan") == key
    tifffile.imwrite(tmp_path / "proj" / "part_0003.tif", proj[2, ::-1].copy())
    assert workflow(text).key("scan") != key
