"""The load stage: every format reads its sample, every bad input fails in one line naming the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from ctflow.errors import WorkflowError

DATA = Path(__file__).resolve().parents[2] / "data" / "sample"
GEOM = {"type": "parallel", "pixel_pitch_mm": [0.15, 0.15]}


def _sample_arrays():
    import tifffile

    return (tifffile.imread(DATA / "tiff" / "projections.tif"), tifffile.imread(DATA / "tiff" / "flats.tif"),
            tifffile.imread(DATA / "tiff" / "darks.tif"), np.loadtxt(DATA / "tiff" / "angles.txt"))


def _check_scan(group, proj):
    assert dict(group.attrs)["ctflow"]["main"] == "projections"
    np.testing.assert_array_equal(group["projections"][...], proj)
    geom = dict(group.attrs)["geometry"]
    assert geom["n_angles"] == proj.shape[0] and geom["n_cols"] == proj.shape[2]
    assert geom["center_col"] == (proj.shape[2] - 1) / 2
    theta = group["angles"][...]
    assert theta.dtype == np.float64 and np.all(np.diff(theta) > 0)
    assert group["projections"].chunks[0] == proj.shape[0]


def test_bundled_tiff_sample(run_stage):
    proj, flats, _, deg = _sample_arrays()
    params = {"format": "tiff", "path": str(DATA / "tiff" / "projections.tif"), "flats": str(DATA / "tiff" / "flats.tif"),
              "darks": str(DATA / "tiff" / "darks.tif"), "angles": str(DATA / "tiff" / "angles.txt"), "geometry": GEOM}
    wf, g = run_stage("load", params, chunks=(8, 64, 64))
    _check_scan(g, proj)
    assert g["projections"].dtype == np.uint16 and g["projections"].chunks == (180, 8, 64)
    np.testing.assert_allclose(g["angles"][...], np.deg2rad(deg))
    np.testing.assert_array_equal(g["flats"][...], flats)
    assert dict(g.attrs)["geometry"]["arc_deg"] == 180.0
    assert wf.config.stages["scan"].kind == "zarr/scan"


def test_tiff_folder_glob_and_start_stop(run_stage, tmp_path):
    import tifffile

    proj, flats, darks, _ = _sample_arrays()
    folder = tmp_path / "proj"
    folder.mkdir()
    for i in range(20):  # natural order: p_2 before p_10
        tifffile.imwrite(folder / f"p_{i}.tif", proj[i])
    for i in range(3):
        tifffile.imwrite(tmp_path / f"flat_{i}.tiff", flats[i])
    tifffile.imwrite(tmp_path / "dark.tif", darks[0])
    params = {"format": "tiff", "path": str(folder), "flats": str(tmp_path / "flat_*.tiff"),
              "darks": str(tmp_path / "dark.tif"), "angles": [0.0, 180.0], "geometry": GEOM}
    _, g = run_stage("load", params)
    _check_scan(g, proj[:20])
    np.testing.assert_allclose(g["angles"][...], np.deg2rad(np.arange(20) * 9.0))
    assert g["flats"].shape == (3, 32, 64) and g["darks"].shape == (1, 32, 64)


def test_dxchange_hdf5(run_stage, tmp_path):
    import h5py

    proj, flats, darks, deg = _sample_arrays()
    path = tmp_path / "scan.h5"
    with h5py.File(path, "w") as f:
        f["/exchange/data"] = proj
        f["/exchange/data_white"] = flats
        f["/exchange/data_dark"] = darks
        f["/exchange/theta"] = deg
    _, g = run_stage("load", {"format": "dxchange", "path": str(path), "geometry": GEOM})
    _check_scan(g, proj)
    np.testing.assert_allclose(g["angles"][...], np.deg2rad(deg))


def test_npy_and_zarr(run_stage, tmp_path):
    import zarr

    proj, flats, darks, deg = _sample_arrays()
    for name, arr in (("p", proj), ("f", flats), ("d", darks)):
        np.save(tmp_path / f"{name}.npy", arr)
    np.save(tmp_path / "theta.npy", np.deg2rad(deg))
    _, g = run_stage("load", {"format": "npy", "path": str(tmp_path / "p.npy"), "flats": str(tmp_path / "f.npy"),
                              "darks": str(tmp_path / "d.npy"), "angles": str(tmp_path / "theta.npy"),
                              "angles_unit": "rad", "geometry": GEOM}, subdir="npy")
    _check_scan(g, proj)
    root = zarr.open_group(str(tmp_path / "scan.zarr"), mode="w")
    for name, arr in (("projections", proj), ("flats", flats), ("darks", darks), ("angles", np.deg2rad(deg))):
        root.create_array(name, data=arr)
    _, g = run_stage("load", {"format": "zarr", "path": str(tmp_path / "scan.zarr"), "geometry": GEOM}, subdir="zarr")
    _check_scan(g, proj)


def test_bundled_dicom_series(run_stage):
    wf, g = run_stage("load", {"format": "dicom", "path": str(DATA / "dicom")}, chunks=(4, 64, 64))
    assert wf.config.stages["scan"].kind == "zarr/volume"
    vol = g["volume"][...]
    assert vol.shape == (16, 64, 64) and vol.dtype == np.float32
    assert dict(g["volume"].attrs)["units"] == "HU"
    assert vol.min() >= -1001 and vol.max() > 300  # air and bone in HU
    ms = dict(g.attrs)["ome"]["multiscales"][0]
    assert ms["datasets"][0]["coordinateTransformations"][0]["scale"] == pytest.approx([0.15, 0.15, 0.15])


def test_pydicom_ct_small(run_stage, tmp_path):
    import pydicom
    from pydicom.data import get_testdata_file

    src = Path(get_testdata_file("CT_small.dcm"))
    shutil.copy(src, tmp_path / "ct.dcm")
    _, g = run_stage("load", {"format": "dicom", "path": str(tmp_path / "*.dcm")})
    ds = pydicom.dcmread(src)
    expected = ds.pixel_array * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    np.testing.assert_allclose(g["volume"][0], expected)
    scale = dict(g.attrs)["ome"]["multiscales"][0]["datasets"][0]["coordinateTransformations"][0]["scale"]
    assert scale[1:] == pytest.approx([float(v) for v in ds.PixelSpacing])


def test_tiff_volume(run_stage, tmp_path):
    import tifffile

    vol = np.random.default_rng(0).random((6, 10, 12)).astype(np.float32)
    tifffile.imwrite(tmp_path / "vol.tif", vol)
    _, g = run_stage("load", {"format": "tiff-volume", "path": str(tmp_path / "vol.tif"),
                              "spacing_mm": [0.5, 0.2, 0.2], "units": "1/mm"})
    np.testing.assert_array_equal(g["volume"][...], vol)
    assert dict(g.attrs)["units"] == "1/mm"


# ---------------------------------------------------------------- bad input


def _fails(run_stage, params, *, needle: str, names: str):
    wf, result = run_stage("load", params, expect_ok=False)
    err = result.stages["scan"].error
    assert err is not None and "\n" not in err, err
    assert names in err and needle in err, err
    return err


def _tiff_params(tmp_path, **over):
    p = {"format": "tiff", "path": str(DATA / "tiff" / "projections.tif"), "flats": str(DATA / "tiff" / "flats.tif"),
         "darks": str(DATA / "tiff" / "darks.tif"), "angles": str(DATA / "tiff" / "angles.txt"), "geometry": GEOM}
    p.update(over)
    return p


def test_missing_file_fails_at_load_when_absolute(workflow, tmp_path):
    text = f"""
    [workflow]
    name = "bad"
    [stages.scan]
    task = "load"
    format = "tiff"
    path = "{tmp_path / 'nope.tif'}"
    flats = "{DATA / 'tiff' / 'flats.tif'}"
    darks = "{DATA / 'tiff' / 'darks.tif'}"
    angles = [0.0, 180.0]
    """
    with pytest.raises(WorkflowError, match=r"stages\.scan\.path.*nope\.tif: no such file or folder"):
        workflow(text)


def test_missing_relative_file_fails_when_run(run_stage, tmp_path):
    _fails(run_stage, _tiff_params(tmp_path, path="missing/projections.tif"), needle="no such file",
           names="missing/projections.tif")


def test_flats_shape_mismatch(run_stage, tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "flats.tif", np.ones((3, 30, 64), np.uint16), photometric="minisblack")
    _fails(run_stage, _tiff_params(tmp_path, flats=str(tmp_path / "flats.tif")), needle="30x64",
           names=str(tmp_path / "flats.tif"))


def test_angle_count_mismatch(run_stage, tmp_path):
    (tmp_path / "angles.txt").write_text("\n".join(str(i) for i in range(179)))
    _fails(run_stage, _tiff_params(tmp_path, angles=str(tmp_path / "angles.txt")), needle="179 angles for the 180",
           names=str(tmp_path / "angles.txt"))


def test_angles_must_increase(run_stage, tmp_path):
    values = np.arange(180.0)
    values[50] = values[49]
    (tmp_path / "angles.txt").write_text("\n".join(map(str, values)))
    _fails(run_stage, _tiff_params(tmp_path, angles=str(tmp_path / "angles.txt")), needle="must increase",
           names=str(tmp_path / "angles.txt"))


def test_unsupported_dtype(run_stage, tmp_path):
    np.save(tmp_path / "p.npy", np.zeros((4, 8, 8), np.complex64))
    np.save(tmp_path / "f.npy", np.zeros((2, 8, 8), np.uint16))
    _fails(run_stage, {"format": "npy", "path": str(tmp_path / "p.npy"), "flats": str(tmp_path / "f.npy"),
                       "darks": str(tmp_path / "f.npy"), "angles": [0.0, 180.0], "geometry": GEOM},
           needle="complex64, which is not supported; accepted: uint8", names=str(tmp_path / "p.npy"))


def _series(tmp_path: Path) -> Path:
    out = tmp_path / "series"
    shutil.copytree(DATA / "dicom", out)
    return out


def test_dicom_gap(run_stage, tmp_path):
    series = _series(tmp_path)
    (series / "slice_007.dcm").unlink()
    _fails(run_stage, {"format": "dicom", "path": str(series)}, needle="a gap in the series",
           names=str(series / "slice_008.dcm"))


def test_dicom_mixed_series(run_stage, tmp_path):
    import pydicom

    series = _series(tmp_path)
    ds = pydicom.dcmread(series / "slice_003.dcm")
    ds.SeriesInstanceUID = "1.2.3.4.5"
    ds.save_as(series / "slice_003.dcm")
    _fails(run_stage, {"format": "dicom", "path": str(series)}, needle="series", names="slice_003.dcm")


def test_unreadable_file(run_stage, tmp_path):
    (tmp_path / "junk.tif").write_bytes(b"not a tiff at all")
    _fails(run_stage, _tiff_params(tmp_path, path=str(tmp_path / "junk.tif")), needle="not a readable TIFF",
           names=str(tmp_path / "junk.tif"))


def test_fingerprint_follows_the_files(workflow, tmp_path):
    import tifffile

    proj, *_ = _sample_arrays()
    tifffile.imwrite(tmp_path / "p.tif", proj)
    text = f"""
    [workflow]
    name = "fp"
    [stages.scan]
    task = "load"
    format = "tiff"
    path = "p.tif"
    flats = "{DATA / 'tiff' / 'flats.tif'}"
    darks = "{DATA / 'tiff' / 'darks.tif'}"
    angles = [0.0, 180.0]
    """
    key = workflow(text).key("scan")
    assert workflow(text).key("scan") == key
    tifffile.imwrite(tmp_path / "p.tif", proj[:, :, ::-1].copy())
    assert workflow(text).key("scan") != key


# ---------------------------------------------------------------- conventions


def _write_npy_scan(folder: Path, proj, flats, darks, deg) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    for name, arr in (("p", proj), ("f", flats), ("d", darks)):
        np.save(folder / f"{name}.npy", arr)
    return {"format": "npy", "path": str(folder / "p.npy"), "flats": str(folder / "f.npy"),
            "darks": str(folder / "d.npy"), "angles": [float(a) for a in deg]}


def test_a_clockwise_mirrored_scan_is_stored_as_the_counter_clockwise_one(run_stage, tmp_path):
    # The same acquisition twice: once as ctflow sees it (ccw, detector as is), once as a scanner
    # that turns clockwise and stores the detector mirrored in both axes would write it.
    rng = np.random.default_rng(3)
    n, rows, cols = 9, 6, 10
    proj = rng.integers(0, 4000, (n, rows, cols)).astype(np.uint16)
    flats = rng.integers(4000, 5000, (2, rows, cols)).astype(np.uint16)
    darks = rng.integers(0, 50, (1, rows, cols)).astype(np.uint16)
    ccw_deg = np.arange(n) * 20.0                      # 0 .. 160, counter-clockwise
    cw_deg = -ccw_deg[::-1]                            # a ccw angle a is the cw angle -a: -160 .. 0, increasing
    cw_proj = proj[::-1, ::-1, ::-1]                   # in the cw scan's order, both axes mirrored
    ccw = _write_npy_scan(tmp_path / "ccw", proj, flats, darks, ccw_deg)
    ccw["geometry"] = {"center_col": 4.0, "center_row": 2.0}
    cw = _write_npy_scan(tmp_path / "cw", cw_proj, flats[:, ::-1, ::-1], darks[:, ::-1, ::-1], cw_deg)
    cw["geometry"] = {"center_col": cols - 1 - 4.0, "center_row": rows - 1 - 2.0,  # in the file's pixel order
                      "rotation": "cw", "flip_cols": True, "flip_rows": True}
    _, a = run_stage("load", ccw, subdir="a", chunks=(4, 8, 8))
    _, b = run_stage("load", cw, subdir="b", chunks=(4, 8, 8))
    for name in ("projections", "flats", "darks"):
        np.testing.assert_array_equal(b[name][...], a[name][...])
    np.testing.assert_array_equal(a["projections"][...], proj)
    np.testing.assert_allclose(b["angles"][...], a["angles"][...], atol=1e-12)
    np.testing.assert_allclose(a["angles"][...], np.deg2rad(ccw_deg))
    ga, gb = dict(a.attrs)["geometry"], dict(b.attrs)["geometry"]
    assert (gb["center_col"], gb["center_row"]) == (ga["center_col"], ga["center_row"]) == (4.0, 2.0)
    assert gb["as_loaded"] == {"rotation": "cw", "flip_cols": True, "flip_rows": True, "center_col": 5.0,
                               "center_row": 3.0}
    assert ga["as_loaded"]["rotation"] == "ccw" and not ga["as_loaded"]["flip_cols"]
    assert {k: v for k, v in ga.items() if k != "as_loaded"} == {k: v for k, v in gb.items() if k != "as_loaded"}


@pytest.mark.parametrize("flip", ["flip_cols", "flip_rows"])
def test_one_flip_reverses_one_axis_and_maps_its_centre(run_stage, tmp_path, flip):
    proj, flats, darks, deg = _sample_arrays()
    params = _write_npy_scan(tmp_path, proj[:12], flats, darks, deg[:12])
    params["geometry"] = {flip: True, "center_col": 30.0, "center_row": 10.0}
    _, g = run_stage("load", params)
    axis = 2 if flip == "flip_cols" else 1
    np.testing.assert_array_equal(g["projections"][...], np.flip(proj[:12], axis))
    np.testing.assert_array_equal(g["flats"][...], np.flip(flats, axis))
    geom = dict(g.attrs)["geometry"]
    assert (geom["center_col"], geom["center_row"]) == ((63 - 30.0, 10.0) if axis == 2 else (30.0, 31 - 10.0))
