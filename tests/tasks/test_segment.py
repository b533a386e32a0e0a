"""The segment stage end to end: outputs, corrections as data (cached upstream), bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from ctflow.tasks.segment import segment_volume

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
in_memory_mib = 0            # the chunked pipeline, whatever the volume's size
"""


@pytest.fixture
def wf_path(tmp_path, hand, workflow_files):
    return workflow_files(tmp_path, WORKFLOW, arrays={"vol.npy": hand[0]})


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
    assert metrics["objects"] == 3 and metrics["reconstruction_rounds"] >= 2 and metrics["pipeline"] == "chunked"


def test_a_small_volume_is_segmented_in_one_task_as_the_chunked_stage_does(wf_path, hand):
    chunked_labels = None
    for mib in (0, 32):
        wf_path.write_text(WORKFLOW.replace("in_memory_mib = 0", f"in_memory_mib = {mib}"))
        wf = Workflow.load(wf_path)
        assert wf.run("sync").ok
        labels = wf.artifact("seg")["labels"][...]
        metrics = wf.meta("seg")["metrics"]
        assert metrics["pipeline"] == ("chunked" if mib == 0 else "one task")
        if chunked_labels is None:
            chunked_labels = labels
    assert (labels == chunked_labels).mean() >= 0.999
    assert metrics["objects"] == 3 and metrics["score"]["scored"] is False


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


# ------------------------------------------------------------------ the real chain on the simulator's phantoms
#
# simulate -> preprocess -> reconstruct (fbp, shepp-logan, cutoff 0.3) -> segment with the shipped
# defaults, scored by the stage against the scan's truth/labels. Measured with the figures below:
# hand 64^3 3d: Dice 0.77 / 0.42 / 0.52 / 0.76 / 0.89, two bones merged; 2d: all five merged;
# industrial 64^3: insert 0.993, part 0.938. At 64^3 the reconstruction (about 3 voxels FWHM) does
# not resolve the 1.5-voxel gap, nor the 5-voxel bones' shells, so issue 5's bars are not reached
# there (the xfail tests); at 128^3 every bone gets its own label (Dice 0.89-0.91, none merged), and
# at hand.toml's 256^3 the bar is met (0.97-0.98; test_hand_256_3d_meets_issue_5_bar).

QUICK = Path(__file__).parents[2] / "workflows" / "quick.toml"
HAND = Path(__file__).parents[2] / "workflows" / "hand.toml"
INDUSTRIAL_TOML = Path(__file__).parents[2] / "workflows" / "industrial.toml"

INDUSTRIAL = """
[workflow]
name = "industrial-small"
store = "store"
chunks = [16, 64, 64]

[stages.scan]
task = "simulate"
phantom = "industrial"
shape = [64, 64, 64]
voxel_size = 0.1
seed = 0
wall_voxels = 1.5
geometry = "parallel"
angles = 180
spectrum = "kramers"
kvp = 150.0
filter_al_mm = 1.0
filter_cu_mm = 0.5
photons_per_pixel = 12000.0

[stages.prep]
task = "preprocess"
input = "scan"
normalize = true
bad_pixels = { size = 3 }
zingers = { threshold = 0.1, size = 3 }
rings = { method = "sorting", small_size = 21 }
beam_hardening = { method = "polynomial", order = 3, source = "spectrum", material = "aluminium" }

[stages.recon]
task = "reconstruct"
input = "prep"
algorithm = "fbp"
filter = "shepp-logan"
cutoff = 0.3

[stages.seg]
task = "segment"
input = "recon"
"""


def _run_seg(path, overrides=None):
    wf = Workflow.load(path, overrides)
    result = wf.run("threads", only=["seg"])
    assert result.ok, {n: s.error for n, s in result.stages.items()}
    return wf


@pytest.fixture(scope="module")
def hand_chain(tmp_path_factory):
    """quick.toml as shipped (its store moved to a pytest tmp dir): the hand phantom at 64^3."""
    tmp = tmp_path_factory.mktemp("hand-chain")
    path = tmp / "quick.toml"
    path.write_text(QUICK.read_text().replace('store = ".ctflow"', f'store = "{tmp / "store"}"'))
    return path


@pytest.fixture(scope="module")
def industrial_chain(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("industrial-chain")
    path = tmp / "industrial.toml"
    path.write_text(INDUSTRIAL.replace('store = "store"', f'store = "{tmp / "store"}"'))
    return path


def _score(wf):
    return wf.meta("seg")["metrics"]["score"]


def test_hand_64_3d_real_chain_separates_the_resolved_bones(hand_chain):
    """The study's in-plane markers at 64^3, where the bones are 2.5 voxels thick: the distance transform
    has no resolution left there (the default markers fuse them; see the xfail below)."""
    s = _score(_run_seg(hand_chain, {"seg.markers": "study"}))
    assert s["scored"] and s["truth_objects"] == 5 and s["split"] == 0
    # bones 4 and 5 (truth 5, 6) lie more than 3 voxels from their neighbours: their own labels
    assert s["best_match"]["5"] != s["best_match"]["6"] and min(s["best_match"][k] for k in ("5", "6")) >= 2
    # bone 4 (truth 5) is 2.5 voxels thick at 64^3: its Dice follows negligible changes of the slice (0.644
    # with the views padded by their end values, above 0.65 zero-padded, the RMSE the same to 0.01 %)
    assert s["dice"]["6"] >= 0.85 and s["dice"]["5"] >= 0.6, s
    assert s["merged"] <= 3, s
    assert s["dice"]["1"] >= 0.95  # the soft tissue


def test_hand_64_2d_real_chain_reports_the_studys_merge(hand_chain):
    s3 = _score(_run_seg(hand_chain, {"seg.markers": "study"}))
    s2 = _score(_run_seg(hand_chain, {"seg.mode": "2d"}))
    print(f"\nhand 64^3: 3d {s3['dice']} merged {s3['merged']}; 2d {s2['dice']} merged {s2['merged']}")
    assert s2["scored"] and s2["merged"] >= s3["merged"] and s2["merged"] >= 2


@pytest.mark.xfail(strict=True, reason="64^3 at cutoff 0.3: the 1.5-voxel gap and the 2.5-voxel-radius bones are "
                   "below the reconstruction's resolution (with the truth's own separation, the best threshold "
                   "per bone gives Dice 0.83-0.92)")
def test_hand_64_3d_meets_issue_5_bar(hand_chain):
    s = _score(_run_seg(hand_chain))
    assert s["merged"] == 0 and s["split"] == 0 and s["min_object_dice"] >= 0.95, s


def test_hand_256_3d_meets_issue_5_bar(tmp_path):
    """hand.toml's 256^3 hand from the scan on, parallel beam with 360 angles to keep the test short
    (the shipped fan beam with 720 gives the same figures to 0.01): every bone its own label, Dice >= 0.95."""
    path = tmp_path / "hand.toml"
    path.write_text(HAND.read_text().replace('store = ".ctflow"', f'store = "{tmp_path / "store"}"'))
    s = _score(_run_seg(path, {"scan.geometry": "parallel", "scan.angles": 360}))
    assert s["scored"] and s["truth_objects"] == 5 and s["merged"] == 0 and s["split"] == 0, s
    assert len({s["best_match"][str(t)] for t in range(2, 7)}) == 5
    assert s["min_object_dice"] >= 0.95, s
    assert s["dice"]["1"] >= 0.98  # the soft tissue


def test_industrial_192_meets_issue_5_bar(tmp_path):
    """industrial.toml's 192^3 part from the scan on (parallel beam, 360 angles, to keep the test short; the
    shipped fan beam with 720 gives 0.990 and 0.992): the part and the insert at Dice >= 0.98, the wall whole."""
    from scipy import ndimage as ndi

    path = tmp_path / "industrial.toml"
    path.write_text(INDUSTRIAL_TOML.read_text().replace('store = ".ctflow"', f'store = "{tmp_path / "store"}"'))
    wf = Workflow.load(path, {"scan.geometry": "parallel", "scan.angles": 360})
    result = wf.run("threads")
    assert result.ok, {n: s.error for n, s in result.stages.items()}
    s = _score(wf)
    assert s["scored"] and s["truth_objects"] == 1 and s["merged"] == 0 and s["split"] == 0, s
    assert s["dice"]["1"] >= 0.98 and s["dice"]["2"] >= 0.98, s
    labels = wf.artifact("seg")["labels"][...]
    assert ndi.label(labels == 1)[1] == 1 and ndi.label(labels >= 1)[1] == 1  # the thin wall connected
    # the insert's own surface level sits well under the three classes' split (the beam-hardened plateau)
    m = wf.meta("seg")["metrics"]
    assert m["peel_levels"][0] < 0.8 * m["threshold_objects"]


def test_industrial_small_real_chain(industrial_chain):
    from scipy import ndimage as ndi

    wf = _run_seg(industrial_chain)
    s = _score(wf)
    assert s["scored"] and s["truth_objects"] == 1 and s["merged"] == 0 and s["split"] == 0
    # the steel insert: at 64^3 the pin is a few voxels across and its Dice follows the noise's draw
    # (seeds 0-3: 0.974, 0.923, 0.849, 0.900; 0.98 holds at industrial.toml's 192^3)
    assert s["dice"]["2"] >= 0.95, s
    assert s["dice"]["1"] >= 0.93, s  # the aluminium part (0.98 needs finer voxels: the xfail below)
    labels = wf.artifact("seg")["labels"][...]
    # the part with its thin wall is one piece (6-connected)
    assert ndi.label(labels >= 1)[1] == 1


@pytest.mark.xfail(strict=True, reason="64^3 at cutoff 0.3: the part's edges and bores are blurred over about "
                   "3 voxels; a plain threshold of the reconstruction gives Dice 0.939 at best")
def test_industrial_small_part_meets_issue_5_bar(industrial_chain):
    assert _score(_run_seg(industrial_chain))["dice"]["1"] >= 0.98
