"""The segment stage end to end: outputs, corrections as data (cached upstream), bad input."""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.segment import segment_volume
from segment_phantoms import hand_like

from ctflow import Workflow

WORKFLOW = """
[workflow]
name = "seg"
store = "store"
chunks = [24, 24, 24]

[stages.vol]
task = "npyvolume"
path = "vol.npy"
spacing = 0.5
origin = [1.0, 2.0, 3.0]

[stages.seg]
task = "segment"
input = "vol"
"""


@pytest.fixture(scope="module")
def hand():
    return hand_like(48)


@pytest.fixture
def wf_path(tmp_path, hand):
    np.save(tmp_path / "vol.npy", hand[0])
    path = tmp_path / "workflow.toml"
    path.write_text(WORKFLOW)
    return path


def statuses(result):
    return {name: s.status for name, s in result.stages.items()}


def majority_map(labels, truth):
    """For each truth label, the label that covers most of it."""
    out = {}
    for t in np.unique(truth):
        vals, counts = np.unique(labels[truth == t], return_counts=True)
        out[int(t)] = int(vals[np.argmax(counts)])
    return out


def test_stage_writes_labels_table_and_histograms(wf_path, hand):
    vol, truth = hand
    result = Workflow.load(wf_path).run("sync")
    assert result.ok, result.stages["seg"].error
    wf = Workflow.load(wf_path)
    g = wf.artifact("seg")
    labels = g["labels"][...]
    assert labels.dtype == np.uint32 and labels.shape == vol.shape
    # the chunked stage equals the in-memory API up to numbering
    ref = segment_volume(vol)
    m = majority_map(labels, ref)
    assert len(set(m.values())) == len(m)
    assert (np.vectorize(lambda x: m.get(int(x), -1))(ref) == labels).mean() >= 0.999
    # every bone its own label
    bones = majority_map(labels, truth)
    assert len({bones[t] for t in (2, 3, 4)}) == 3 and all(bones[t] >= 2 for t in (2, 3, 4))
    attrs = dict(g.attrs)
    assert attrs["spacing_mm"] == [0.5, 0.5, 0.5] and attrs["origin_mm"] == [1.0, 2.0, 3.0]
    scale = attrs["ome"]["multiscales"][0]["datasets"][0]["coordinateTransformations"][0]["scale"]
    assert scale == [0.5, 0.5, 0.5]
    rows = {r["label"]: r for r in attrs["label_table"]}
    for lab, row in rows.items():
        assert row["voxels"] == int((labels == lab).sum())
        assert row["volume_mm3"] == pytest.approx(row["voxels"] * 0.125)
        assert row["mean_intensity"] == pytest.approx(float(vol[labels == lab].mean()), rel=1e-4)
    before, after = g["histograms/before"][...], g["histograms/after"][...]
    assert before.sum() == after.sum() == vol.size and len(g["histograms/edges"][...]) == len(before) + 1
    metrics = wf.meta("seg")["metrics"]
    assert metrics["objects"] == 3 and metrics["reconstruction_rounds"] >= 2


def test_corrections_rerun_only_the_segmentation(wf_path, hand):
    _, truth = hand
    first = Workflow.load(wf_path).run("sync")
    assert first.ok
    auto = Workflow.load(wf_path).artifact("seg")["labels"][...]
    bones = majority_map(auto, truth)
    a, b = bones[2], bones[3]
    merged = Workflow.load(wf_path, overrides={"seg.corrections.merge": [[a, b]]})
    result = merged.run("sync")
    assert statuses(result) == {"vol": "cached", "seg": "computed"}, result.stages["seg"].error
    out = merged.artifact("seg")["labels"][...]
    assert majority_map(out, truth)[2] == majority_map(out, truth)[3] == min(a, b)
    assert (out[auto == a] == min(a, b)).all() and (out[auto == b] == min(a, b)).all()
    # splits refer to the automatic labels too: one seed near each end of bone a gives two pieces
    pts = np.argwhere(auto == a)
    zs = (pts[:, 0].min() + 3, pts[:, 0].max() - 3)
    seeds = [pts[pts[:, 0] == z].mean(0).round().astype(int).tolist() for z in zs]
    seeds = [min(pts[pts[:, 0] == z].tolist(), key=lambda q: sum((x - y) ** 2 for x, y in zip(q, s, strict=True)))
             for z, s in zip(zs, seeds, strict=True)]
    cut = Workflow.load(wf_path, overrides={"seg.corrections.split": [{"label": a, "seeds": seeds}]})
    result = cut.run("sync")
    assert statuses(result) == {"vol": "cached", "seg": "computed"}, result.stages["seg"].error
    out = cut.artifact("seg")["labels"][...]
    pieces, counts = np.unique(out[auto == a], return_counts=True)
    assert len(pieces) == 2 and a in pieces and counts.min() > 0.2 * counts.sum()
    assert np.array_equal(out[auto != a], auto[auto != a])


def test_corrections_in_memory(hand):
    vol, truth = hand
    auto = segment_volume(vol)
    bones = majority_map(auto, truth)
    dropped = segment_volume(vol, corrections={"drop": [bones[4]]})
    assert (dropped[auto == bones[4]] == 1).all()
    assert np.array_equal(dropped[auto != bones[4]], auto[auto != bones[4]])
    kept = segment_volume(vol, corrections={"keep_largest": 1})
    assert sorted(np.unique(kept).tolist()) == [0, 1, 2]
    seeds = [np.argwhere(truth == 4).min(0).tolist(), np.argwhere(truth == 4).max(0).tolist()]
    seeds = [[s[0] + 2, int(np.argwhere(truth == 4)[:, 1].mean()), int(np.argwhere(truth == 4)[:, 2].mean())]
             for s in ([seeds[0][0]], [seeds[1][0] - 4])]
    split = segment_volume(vol, corrections={"split": [{"label": bones[4], "seeds": seeds}]})
    pieces = np.unique(split[auto == bones[4]])
    assert len(pieces) == 2 and bones[4] in pieces and pieces.max() > auto.max()


@pytest.mark.parametrize("override, message", [
    ({"seg.corrections.split": [{"label": 2, "seeds": [[24, 24, 24], [0, 0, 0]]}]},
     "ValueError: corrections.split[0].seeds"),
    ({"seg.corrections.merge": [[2, 99]]},
     "ValueError: corrections.merge[0] = [2, 99]: label 99 does not exist"),
    ({"seg.threshold": 10.0}, "ValueError: threshold = 10.0"),
])
def test_bad_input_is_one_line_naming_the_key(wf_path, override, message):
    result = Workflow.load(wf_path, overrides=override).run("sync")
    err = result.stages["seg"].error
    assert result.stages["seg"].status == "failed" and message in err, err
    assert "\n" not in err


def test_mode_2d_and_threshold_baseline_run(wf_path):
    for over in ({"seg.mode": "2d"}, {"seg.method": "threshold"}):
        result = Workflow.load(wf_path, overrides=over).run("sync")
        assert result.ok, result.stages["seg"].error
        assert Workflow.load(wf_path, overrides=over).meta("seg")["metrics"]["objects"] >= 2
