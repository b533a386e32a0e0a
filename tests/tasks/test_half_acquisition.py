"""360 deg half acquisition through the stages: a simulated hand scanned with the axis near one edge
of a detector narrower than the hand, against a full-detector 180 deg scan of the same hand."""

from __future__ import annotations

import numpy as np
import pytest

from ctflow import Workflow

BASE = """
[workflow]
name = "half"
store = "store"
chunks = [4, 128, 128]

[stages.scan]
task = "simulate"
phantom = "hand"
shape = [4, 128, 128]
voxel_size = 0.15
spectrum = "mono"
energy_kev = 40.0
photons_per_pixel = 10000.0
ring_fraction = 0.0
dead_fraction = 0.0
hot_fraction = 0.0
zinger_fraction = 0.0
seed = 1
{scan}

[stages.prep]
task = "preprocess"
input = "scan"

[stages.recon]
task = "reconstruct"
input = "prep"
{recon}
"""


def _run(tmp_path, name, scan, recon):
    folder = tmp_path / name
    folder.mkdir()
    path = folder / "w.toml"
    path.write_text(BASE.format(scan=scan, recon=recon))
    wf = Workflow.load(path)
    result = wf.run(scheduler="sync")
    assert result.ok, {k: s.error for k, s in result.stages.items()}
    return wf


@pytest.mark.parametrize("offset", [32.0, -32.0], ids=["axis-right", "axis-left"])
def test_half_acquisition_found_and_as_good_as_a_full_detector(tmp_path, offset):
    # 80 columns for a hand 128 voxels wide: the axis 8 columns from one edge, an overlap of 16
    half = _run(tmp_path, "half", f"angles = 360\narc_deg = 360\nn_cols = 80\ncenter_offset_px = {offset}",
                'center = "auto"')
    full = _run(tmp_path, "full", "angles = 180", "")
    m = half.meta("recon")["metrics"]
    assert m["center_method"] == "overlap-360" and m["half_acquisition"] == ("right" if offset > 0 else "left")
    assert abs(m["center_col"] - (39.5 + offset)) <= 0.1
    # no shape given: the slices are as wide as the two half turns together
    assert m["shape"][1] == m["shape"][2] >= 128 + 15
    n = m["shape"][-1]
    assert half.array("recon").shape == (4, n, n)
    truth = np.asarray(full.artifact("scan")["truth/mu"][...])
    c = np.arange(128) - 63.5
    inside = (c[None] ** 2 + c[:, None] ** 2) < 60 ** 2

    def rmse(v):
        return float(np.sqrt(np.mean((v - truth)[:, inside] ** 2)))

    # compare on the same grid: reconstruct the half acquisition on the truth's 128^2 as well
    same = _run(tmp_path, "same", f"angles = 360\narc_deg = 360\nn_cols = 80\ncenter_offset_px = {offset}",
                'center = "auto"\nshape = [4, 128, 128]')
    ratio = rmse(np.asarray(same.array("recon"))) / rmse(np.asarray(full.array("recon")))
    assert ratio <= 1.1, ratio


def test_cone_beam_displaced_detector_found_and_weighted(tmp_path):
    """A cone-beam 360 deg scan on a detector displaced to one side: the sharpness search finds the
    central ray's column and the stage weights the views across the overlap (RTK's displaced-detector
    weighting; benchmarks/halfacq.py compares it with RTK's own)."""
    cone = ('geometry = "cone"\nangles = 360\n', 'algorithm = "fdk"\nshape = [4, 120, 120]\n')
    full = _run(tmp_path, "full", cone[0], cone[1])
    half = _run(tmp_path, "half", cone[0] + "n_cols = 88\ncenter_offset_px = 34.0", cone[1] + 'center = "auto"')
    m = half.meta("recon")["metrics"]
    assert m["half_acquisition"] == "right" and m["center_method"] == "sharpness"
    assert abs(m["center_col"] - 77.5) <= 0.1
    truth = np.asarray(full.artifact("scan")["truth/mu"][...])[:, 4:124, 4:124]
    c = np.arange(120) - 59.5
    inside = (c[None] ** 2 + c[:, None] ** 2) < 56 ** 2

    def rmse(wf):
        return float(np.sqrt(np.mean((np.asarray(wf.array("recon")) - truth)[:, inside] ** 2)))

    # measured 1.064 here (1.175 at 8 slices of 128^2): the displaced detector's views of the overlap are
    # not interleaved as a centred detector's are (benchmarks/halfacq.py: RTK's weighting pays the same)
    assert rmse(half) <= 1.25 * rmse(full)
