"""``format = "nxtomo"``: a NeXus NXtomo file written with h5py, every field checked against its value by hand."""

from __future__ import annotations

import numpy as np
import pytest

ROWS, COLS = 6, 10
#: the acquisition's frame order: darks, flats, projections, flats again, then alignment frames
KEYS = [2, 2, 1, 1, 1] + [0] * 8 + [1, 1, 1] + [-1, -1]


def _frames():
    rng = np.random.default_rng(7)
    data = np.empty((len(KEYS), ROWS, COLS), np.uint16)
    for i, key in enumerate(KEYS):  # each kind in its own range, so that a mixed-up frame shows
        lo = {2: 0, 1: 50000, 0: 10000, -1: 30000}[key]
        data[i] = rng.integers(lo, lo + 1000, (ROWS, COLS))
    angles = np.concatenate([[0.0] * 5, np.linspace(0, 180, 8, endpoint=False), [180.0] * 3, [90.0, 0.0]])
    return data, angles


def write_nxtomo(path, *, source_m=-0.25, detector_m=0.35, omit=(), entry="entry0000"):
    """An NXtomo file as nxtomo/tomoscan write it (lengths in metres, angles in degrees)."""
    import h5py

    data, angles = _frames()
    keys = np.array(KEYS)
    with h5py.File(path, "w") as f:
        e = f.create_group(entry)
        e.attrs["NX_class"] = "NXentry"
        e["definition"] = "NXtomo"
        det = e.create_group("instrument/detector")
        det.attrs["NX_class"] = "NXdetector"
        det["data"] = data
        det["image_key_control"] = keys
        det["image_key"] = np.where(keys == -1, 0, keys)  # alignment frames file as projections here
        for name, value, unit in (("x_pixel_size", 20e-6, "m"), ("y_pixel_size", 0.025, "mm"),
                                  ("distance", detector_m, "m")):
            if name not in omit:
                det[name] = value
                det[name].attrs["units"] = unit
        det["x_rotation_axis_pixel_position"] = 1.25
        det["field_of_view"] = "Half"
        src = e.create_group("instrument/source")
        src["distance"] = source_m
        src["distance"].attrs["units"] = "m"
        if "rotation_angle" not in omit:
            e["sample/rotation_angle"] = angles
            e["sample/rotation_angle"].attrs["units"] = "degree"
    return data, angles


def test_frames_are_picked_by_image_key_and_the_geometry_comes_from_the_file(run_stage, tmp_path):
    data, angles = write_nxtomo(tmp_path / "scan.nx")
    _, g = run_stage("load", {"format": "nxtomo", "path": str(tmp_path / "scan.nx")}, chunks=(4, 8, 8))
    keys = np.array(KEYS)
    np.testing.assert_array_equal(g["projections"][...], data[keys == 0])   # not the alignment frames
    np.testing.assert_array_equal(g["flats"][...], data[keys == 1])         # both groups, start and end
    np.testing.assert_array_equal(g["darks"][...], data[keys == 2])
    np.testing.assert_allclose(g["angles"][...], np.deg2rad(np.arange(8) * 22.5))
    geom = dict(g.attrs)["geometry"]
    assert geom["type"] == "cone"
    assert geom["source_origin_mm"] == pytest.approx(250.0)    # |-0.25 m|: NXtomo's source lies upstream
    assert geom["origin_detector_mm"] == pytest.approx(350.0)
    assert geom["pixel_pitch_mm"] == pytest.approx([0.025, 0.02])  # [row (y), col (x)], metres and mm
    assert geom["magnification"] == pytest.approx(600 / 250)
    assert geom["center_col"] == pytest.approx((COLS - 1) / 2 + 1.25)  # offset from the detector's centre
    assert geom["center_row"] == (ROWS - 1) / 2
    assert geom["half_acquisition"] is True
    assert geom["n_angles"] == 8 and geom["arc_deg"] == 180.0
    scanner = dict(g.attrs)["scanner"]
    assert scanner["source_format"] == "nxtomo" and scanner["nxtomo_entry"] == "entry0000"
    assert scanner["frames"] == {"projections": 8, "flats": 6, "darks": 2, "alignment": 2, "invalid": 0}


def test_a_synchrotron_source_is_a_parallel_beam_and_the_workflow_overrides_the_file(run_stage, tmp_path):
    write_nxtomo(tmp_path / "scan.h5", source_m=-145.0)
    _, g = run_stage("load", {"format": "nxtomo", "path": str(tmp_path / "scan.h5"),
                              "geometry": {"center_col": 3.5, "pixel_pitch_mm": [0.01, 0.01]}})
    geom = dict(g.attrs)["geometry"]
    assert geom["type"] == "parallel" and geom["magnification"] == 1.0
    assert geom["center_col"] == 3.5 and geom["pixel_pitch_mm"] == [0.01, 0.01]


def test_projections_are_read_lazily_a_block_at_a_time(tmp_path):
    from ctflow.tasks.kernels.io import readers_nxtomo

    data, _ = write_nxtomo(tmp_path / "scan.nx")
    scan = readers_nxtomo.open_scan(tmp_path / "scan.nx")
    stack = scan.projections.dask(3)
    assert stack.numblocks[0] == 3  # 8 projections in blocks of 3, 3, 2
    np.testing.assert_array_equal(stack.compute(), data[np.array(KEYS) == 0])
    # an interleaved pick (flats at both ends) reads the frames it names, in order
    np.testing.assert_array_equal(scan.flats.read(), data[np.array(KEYS) == 1])


@pytest.mark.parametrize("omit,needle", [("rotation_angle", "sample/rotation_angle"),
                                         ("y_pixel_size", "x_pixel_size and y_pixel_size")])
def test_a_missing_field_is_one_line_naming_file_and_field(run_stage, tmp_path, omit, needle):
    write_nxtomo(tmp_path / "bad.nx", omit=(omit,))
    _, result = run_stage("load", {"format": "nxtomo", "path": str(tmp_path / "bad.nx")}, expect_ok=False)
    err = result.stages["scan"].error
    assert err and "\n" not in err and str(tmp_path / "bad.nx") in err and needle in err, err


def test_a_dxchange_file_is_not_nxtomo(run_stage, tmp_path):
    import h5py

    with h5py.File(tmp_path / "dx.h5", "w") as f:
        f["/exchange/data"] = np.zeros((2, 4, 4), np.uint16)
    _, result = run_stage("load", {"format": "nxtomo", "path": str(tmp_path / "dx.h5")}, expect_ok=False)
    err = result.stages["scan"].error
    assert "no NXtomo entry" in err and "instrument/detector/data" in err, err


def test_the_bundled_real_nxtomo_scan_loads_as_its_dxchange_copy(run_stage):
    # Diamond I13-2 scan 24737 (data/real/): the same counts in both layouts
    from real_data import load_real_nxtomo, real_scan_path

    plain = load_real_nxtomo()
    _, nx = run_stage("load", {"format": "nxtomo", "path": str(real_scan_path("i13_24737", "nxtomo"))},
                      subdir="nx")
    _, dx = run_stage("load", {"format": "dxchange", "path": str(real_scan_path("i13_24737", "dxchange"))},
                      subdir="dx")
    np.testing.assert_array_equal(nx["projections"][...], plain["projections"])
    np.testing.assert_array_equal(nx["flats"][...], plain["flats"].astype(nx["flats"].dtype))
    np.testing.assert_allclose(nx["angles"][...], plain["theta_rad"])
    for name in ("projections", "flats", "darks", "angles"):
        np.testing.assert_array_equal(nx[name][...], dx[name][...])
    assert dict(nx.attrs)["geometry"]["type"] == "parallel"  # the file states no distances
