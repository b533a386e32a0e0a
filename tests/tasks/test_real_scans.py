"""Real scans through the stages as a user runs them: the centre, the slices and their orientation
against algotom on the same files (data/real/; tests/tasks/real_data.py).

Each scan runs ``load -> preprocess -> reconstruct`` with the defaults a new user would leave
(no ``shape``, ``center = "auto"``), as given, with the detector cropped on one side (the axis
far from the detector's middle, left and right) and with every other angle. The bars are
issue 28's: the centre within 1 px of algotom's ``find_center_vo``, the slice correlating at
least 0.98 with algotom's FBP at the same centre, and no flip.
"""

from __future__ import annotations

import numpy as np
import pytest
from real_data import (
    algotom_centre,
    algotom_reference,
    disk_corr,
    load_real_scan,
    minus_log,
    reference,
)

from ctflow import Workflow

WORKFLOW = """
[workflow]
name = "real"
store = ".ctflow"
chunks = [16, 256, 256]

[stages.scan]
task = "load"
format = "npy"
path = "projections.npy"
flats = "flats.npy"
darks = "darks.npy"
angles = "angles.npy"
angles_unit = "rad"
geometry = { type = "parallel", pixel_pitch_mm = [1.0, 1.0] }

[stages.prep]
task = "preprocess"
input = "scan"

[stages.recon]
task = "reconstruct"
input = "prep"
center = "auto"
"""


def _variant(scan: dict, variant: str) -> dict:
    """The scan as given, its detector cropped on one side, or every other angle."""
    p, f, d, t = scan["projections"], scan["flats"], scan["darks"], scan["theta_rad"]
    n = p.shape[-1]
    cols = {"as given": slice(None), "axis near the left edge": slice(int(0.35 * n), None),
            "axis near the right edge": slice(None, int(0.62 * n)), "every other angle": slice(None)}[variant]
    views = slice(None, None, 2) if variant == "every other angle" else slice(None)
    return {"projections": p[views][..., cols], "flats": f[..., cols], "darks": d[..., cols], "theta_rad": t[views],
            "row": scan["row"], "offset": cols.start or 0}


def _write(write_workflow, v: dict):
    """The workflow beside the scan's arrays, as .npy files."""
    return write_workflow(WORKFLOW, arrays={"projections.npy": v["projections"], "flats.npy": v["flats"],
                                            "darks.npy": v["darks"], "angles.npy": v["theta_rad"]})


def _run(tmp_path, write_workflow, v: dict, **overrides):
    wf = Workflow.load(_write(write_workflow, v), overrides=overrides)
    result = wf.run(scheduler="sync")
    assert result.ok, {k: s.error for k, s in result.stages.items()}
    return wf


VARIANTS = ["as given", "axis near the left edge", "axis near the right edge", "every other angle"]


@pytest.mark.parametrize("name", ["i13_24737", "tomopy_tooth"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_default_reconstruction_finds_algotoms_centre_and_slice(tmp_path, write_workflow, name, variant):
    pytest.importorskip("algotom")
    v = _variant(load_real_scan(name), variant)
    wf = _run(tmp_path, write_workflow, v, **{"recon.filter": "ramp"})
    meta = wf.meta("recon")["metrics"]
    sino = minus_log(v["projections"][:, v["row"]], v["flats"][:, v["row"]], v["darks"][:, v["row"]])
    n = sino.shape[1]
    expected = reference()[name]["vo_default"] - v["offset"]  # the whole detector's centre, in these columns
    theirs = algotom_centre(sino, start=expected - 10, stop=expected + 10)  # algotom told where to look
    ours = meta["center_col"]
    assert abs(ours - theirs) <= 1.0, (meta, theirs)
    assert meta["shape"] == [v["projections"].shape[1], n, n]  # the detector's whole width, no shape given
    slice_ = np.asarray(wf.array("recon")[v["row"]])
    ref = algotom_reference(sino, v["theta_rad"], ours)
    radius = meta["fov_radius_mm"] / n - 0.02  # inside the scanned circle (a fraction of the width)
    corr = disk_corr(slice_, ref, radius=radius)
    assert corr >= 0.98, (corr, meta)
    for flip in (slice_[::-1], slice_[:, ::-1]):  # and it is not the mirror image
        assert disk_corr(flip, ref, radius=radius) < corr - 0.2


def test_the_scans_geometry_and_centre_are_in_the_summary(tmp_path, write_workflow, cli):
    v = _variant(load_real_scan("i13_24737"), "as given")
    path = _write(write_workflow, v)
    proc = cli("run", path, "--scheduler", "sync")
    assert proc.returncode == 0, proc.stderr
    line = next(x for x in proc.stdout.splitlines() if x.startswith("  recon:"))
    assert "center_col 85." in line and "center_method vo" in line and "center_confidence" in line


def test_centre_preview_writes_a_strip_about_the_estimate(tmp_path, write_workflow, cli):
    import json

    from PIL import Image

    v = _variant(load_real_scan("i13_24737"), "as given")
    path = _write(write_workflow, v)
    out = tmp_path / "centre.png"
    proc = cli("preview", path, "recon", "-o", out, "--scheduler", "sync")
    assert proc.returncode == 0, proc.stderr
    width, height = Image.open(out).size
    assert width > 4 * height
    info = json.loads(out.with_suffix(".json").read_text())
    est = info["estimate"]["center_col"]
    assert abs(est - 85.5) <= 1.0
    assert [t["offset"] for t in info["trials"]] == [-4.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 4.0]
    assert all(abs(t["center"] - est - t["offset"]) < 1e-9 for t in info["trials"])
    # nothing of the preview is in the store: the stage itself is still to run
    assert Workflow.load(path).status()["recon"]["status"] == "missing"


def test_the_real_head_volume_loads_with_its_spacing_and_round_trips_through_nrrd(write_workflow, tmp_path):
    from real_data import load_real_volume, real_volume_path

    head = load_real_volume()
    path = write_workflow(f"""
        [workflow]
        name = "head"
        store = ".ctflow"
        chunks = [32, 64, 64]

        [stages.head]
        task = "load"
        format = "tiff-volume"
        path = "{real_volume_path()}"
        spacing_mm = [1.5, 3.2, 3.2]
        """)
    wf = Workflow.load(path)
    assert wf.run(scheduler="sync").ok
    vol = np.asarray(wf.array("head"))
    assert vol.shape == (93, 64, 64) and np.array_equal(vol, head["volume"].astype(np.float32))
    out = tmp_path / "head.nrrd"
    wf.export("head", out)
    again = write_workflow(f"""
        [workflow]
        name = "again"
        store = ".ctflow"
        chunks = [32, 64, 64]

        [stages.head]
        task = "load"
        format = "volume"
        path = "{out}"
        """, name="again.toml")
    wf2 = Workflow.load(again)
    assert wf2.run(scheduler="sync").ok
    np.testing.assert_array_equal(np.asarray(wf2.array("head")), vol)
    from ctflow.artifacts import image_geometry

    for w in (wf, wf2):
        assert np.allclose(image_geometry(w.artifact("head"), "volume")["scale"], [1.5, 3.2, 3.2])
