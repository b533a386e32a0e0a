"""``ctflow init DIR``: the example workflows and samples from the package data, with paths that work there."""

from __future__ import annotations

import tomllib
from pathlib import Path

from ctflow import Workflow
from ctflow.examples import plan

REPO = Path(__file__).parents[2]
NAMES = {"quick.toml", "hand.toml", "industrial.toml", "from-tiff.toml", "sweep-cutoff.toml", "large.toml", "real-i13.toml"}


def test_init_writes_the_workflows_and_samples_and_says_what_next(cli, tmp_path):
    r = cli("init", tmp_path / "ex")
    assert r.returncode == 0, r.stderr
    ex = tmp_path / "ex"
    assert {p.name for p in ex.glob("*.toml")} == NAMES
    assert f"ctflow run {ex / 'quick.toml'}" in r.stdout
    for name in NAMES:
        Workflow.load(ex / name).plans()  # every one resolves there, keys and all
    scan = tomllib.loads((ex / "from-tiff.toml").read_text())["stages"]["scan"]
    for key in ("path", "flats", "darks", "angles"):
        target = ex / scan[key]
        assert target.is_file() and target.read_bytes() == (REPO / "data" / "sample" / "tiff" / target.name).read_bytes()
    # the other workflows are copied as they are
    assert (ex / "hand.toml").read_text() == (REPO / "workflows" / "hand.toml").read_text()


def test_init_refuses_to_overwrite_without_force(cli, tmp_path):
    assert cli("init", tmp_path).returncode == 0
    (tmp_path / "quick.toml").write_text("# mine\n")
    r = cli("init", tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "--force" in r.stderr and "exists" in r.stderr
    assert (tmp_path / "quick.toml").read_text() == "# mine\n"
    assert cli("init", tmp_path, "--force").returncode == 0
    assert (tmp_path / "quick.toml").read_text() == (REPO / "workflows" / "quick.toml").read_text()


def test_the_package_data_is_the_repositorys(tmp_path):
    from ctflow.tasks.kernels.acquire import spectrum

    assert spectrum.TABLE.is_file() and spectrum.TABLE.read_bytes() == (
        REPO / "data" / "attenuation" / "nist_xray_mass_attenuation.csv").read_bytes()
    names = {name for name, _ in plan()}
    assert NAMES <= names and "data/sample/tiff/projections.tif" in names


# ---------------------------------------------------------------- ctflow init --from FILE DIR


def _nxtomo(path, *, source_m):
    import h5py
    import numpy as np

    keys = np.array([2, 1, 0, 0, 0, 0, 1])
    with h5py.File(path, "w") as f:
        f["entry/definition"] = "NXtomo"
        det = f.create_group("entry/instrument/detector")
        det["data"] = np.ones((keys.size, 4, 6), np.uint16)
        det["image_key"] = keys
        for name, value in (("x_pixel_size", 1e-5), ("y_pixel_size", 1e-5), ("distance", 0.3)):
            det[name] = value
            det[name].attrs["units"] = "m"
        det["x_rotation_axis_pixel_position"] = -0.5
        f["entry/instrument/source/distance"] = source_m
        f["entry/sample/rotation_angle"] = np.array([0, 0, 0, 45, 90, 135, 180.0])


def test_init_from_an_nxtomo_scan_writes_its_geometry_and_the_stages(cli, tmp_path):
    import tomllib

    _nxtomo(tmp_path / "tomo.nxs", source_m=-145.0)
    r = cli("init", "--from", tmp_path / "tomo.nxs", tmp_path / "wf")
    assert r.returncode == 0, r.stderr
    target = tmp_path / "wf" / "tomo.toml"
    assert f"ctflow run {target}" in r.stdout
    doc = tomllib.loads(target.read_text())
    assert doc["workflow"]["name"] == "tomo"
    scan = doc["stages"]["scan"]
    assert scan["task"] == "load" and scan["format"] == "nxtomo" and scan["path"] == "../tomo.nxs"
    assert scan["geometry"] == {"pixel_pitch_mm": [0.01, 0.01], "center_col": 2.0}  # 145 m: a parallel beam
    assert doc["stages"]["prep"] == {"task": "preprocess", "input": "scan"}
    assert doc["stages"]["recon"] == {"task": "reconstruct", "input": "prep", "algorithm": "fbp", "center": "auto"}
    wf = Workflow.load(target)
    wf.plans()  # every stage resolves, keys and all
    assert wf.run(scheduler="sync", only=["scan"]).ok


def test_init_from_a_cone_beam_scan_and_a_dxchange_file(cli, tmp_path):
    import tomllib

    import h5py
    import numpy as np

    _nxtomo(tmp_path / "cone.h5", source_m=-0.1)
    assert cli("init", "--from", tmp_path / "cone.h5", tmp_path).returncode == 0
    doc = tomllib.loads((tmp_path / "cone.toml").read_text())
    assert doc["stages"]["scan"]["geometry"]["type"] == "cone"
    assert doc["stages"]["scan"]["geometry"]["source_origin_mm"] == 100.0
    assert doc["stages"]["recon"]["algorithm"] == "fdk" and doc["stages"]["recon"]["center"] == "auto"
    with h5py.File(tmp_path / "dx.h5", "w") as f:  # .h5 by content: DXchange, not NXtomo
        f["/exchange/data"] = np.ones((3, 4, 6), np.uint16)
    assert cli("init", "--from", tmp_path / "dx.h5", tmp_path).returncode == 0
    assert tomllib.loads((tmp_path / "dx.toml").read_text())["stages"]["scan"]["format"] == "dxchange"


def test_init_from_a_volume_writes_the_load_alone(cli, tmp_path):
    import tomllib

    import numpy as np
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(np.zeros((3, 4, 5), np.float32))
    img.SetSpacing((0.2, 0.2, 0.4))
    sitk.WriteImage(img, str(tmp_path / "bone.nii.gz"))
    assert cli("init", "--from", tmp_path / "bone.nii.gz", tmp_path / "wf").returncode == 0
    doc = tomllib.loads((tmp_path / "wf" / "bone.toml").read_text())
    assert doc["stages"] == {"volume": {"task": "load", "format": "volume", "path": "../bone.nii.gz"}}
    wf = Workflow.load(tmp_path / "wf" / "bone.toml")
    assert wf.run(scheduler="sync").ok
    assert wf.array("volume").shape == (3, 4, 5)


def test_init_from_refuses_unknown_files_and_overwriting(cli, tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    r = cli("init", "--from", tmp_path / "notes.txt", tmp_path / "wf")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "no task reads this file" in r.stderr
    (tmp_path / "bad.xtekct").write_text("[XTekCT]\nProjections=3\n")
    r = cli("init", "--from", tmp_path / "bad.xtekct", tmp_path / "wf")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "bad.xtekct" in r.stderr and "no DetectorPixelsX" in r.stderr
    _nxtomo(tmp_path / "tomo.nxs", source_m=-145.0)
    assert cli("init", "--from", tmp_path / "tomo.nxs", tmp_path / "wf").returncode == 0
    r = cli("init", "--from", tmp_path / "tomo.nxs", tmp_path / "wf")
    assert r.returncode == 2 and "exists" in r.stderr and "--force" in r.stderr
    assert cli("init", "--from", tmp_path / "tomo.nxs", tmp_path / "wf", "--force").returncode == 0
