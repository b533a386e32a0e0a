"""Object matching (tasks/kernels/segment/matching.py) on tiny arrays with known answers."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
from ctflow.tasks.kernels.segment import labels as labelling
from ctflow.tasks.kernels.segment import matching
from ctflow.tasks.kernels.segment.matching import match_objects, match_table


def two_boxes(shape=(8, 8, 16)):
    """Truth: 0 air, 1 envelope, objects 2 and 3 (4x4x4 boxes side by side along x)."""
    truth = np.zeros(shape, np.uint32)
    truth[1:7, 1:7, 1:15] = 1
    truth[2:6, 2:6, 2:6] = 2
    truth[2:6, 2:6, 7:11] = 3
    return truth


def test_doctests():
    assert doctest.testmod(matching).failed == 0


@pytest.mark.parametrize("dtype", [np.uint8, np.uint32, np.int64])
def test_perfect_match_with_renumbered_labels(dtype):
    truth = two_boxes()
    labels = np.select([truth == 2, truth == 3, truth == 1], [7, 4, 1]).astype(dtype)
    r = match_objects(truth, labels, truth_ids=2, label_ids=2)
    assert (r["n_truth"], r["n_found"]) == (2, 2)
    assert r["matched"] == [(2, 7), (3, 4)]
    assert r["matched_fraction"] == 1.0
    assert r["dice"] == {2: 1.0, 3: 1.0} and r["min_dice"] == r["median_dice"] == 1.0
    assert (r["merges"], r["splits"], r["unmatched_truth"], r["unmatched_labels"]) == (0, 0, [], 0)


def test_envelope_is_not_an_object_unless_asked():
    truth = two_boxes()
    labels = truth.copy()
    assert match_objects(truth, labels, truth_ids=2, label_ids=2)["n_truth"] == 2
    # default: every id >= 1 is an object, the envelope included
    r = match_objects(truth, labels)
    assert (r["n_truth"], r["n_found"], len(r["matched"])) == (3, 3, 3)
    # explicit sets
    r = match_objects(truth, labels, truth_ids={3}, label_ids=[2, 3])
    assert r["n_truth"] == 1 and r["matched"] == [(3, 3)] and r["unmatched_labels"] == 1


def test_one_merge():
    truth = two_boxes()
    labels = np.where(truth >= 2, 2, truth)
    labels[2:6, 2:6, 6] = 2  # the bridge between them
    r = match_objects(truth, labels, truth_ids=2, label_ids=2)
    assert r["merges"] == 1 and r["merged"] == {2: [2, 3]}
    assert r["splits"] == 0
    # IoU of each truth box with the merged label: 64 / (64 + 144 - 64) < 0.5
    assert r["matched"] == [] and r["unmatched_truth"] == [2, 3]
    assert r["matched_fraction"] == 0.0 and r["min_dice"] is None


def test_one_split():
    truth = two_boxes()
    labels = truth.copy()
    labels[2:6, 2:6, 2:4] = 5  # truth 2 in two halves: labels 2 and 5 hold 50 % each
    r = match_objects(truth, labels, truth_ids=2, label_ids=2)
    assert r["splits"] == 1 and r["split"] == {2: [2, 5]}
    assert r["merges"] == 0
    # at exactly IoU 0.5 both halves tie; the lower label id wins
    assert r["matched"] == [(2, 2), (3, 3)] and r["iou"][2] == 0.5
    # stricter: the halves do not match
    r = match_objects(truth, labels, iou=0.6, truth_ids=2, label_ids=2)
    assert r["matched"] == [(3, 3)] and r["unmatched_truth"] == [2] and r["unmatched_labels"] == 2


def test_small_pieces_are_not_a_split():
    truth = two_boxes()
    labels = truth.copy()
    labels[2:6, 2:6, 2] = 0     # 25 % lost to air
    labels[2:6, 2:4, 3] = 6     # 12.5 %: one piece, the rest (62.5 %) the majority
    r = match_objects(truth, labels, truth_ids=2, label_ids=2)
    assert r["splits"] == 0 and r["merges"] == 0
    # no majority and only one piece of >= 10 %: missed, not split
    labels = truth.copy()
    labels[2:6, 2:6, 2:5] = 0
    labels[2:6, 2, 5] = 9       # 4 voxels of 64 (6 %)
    r = match_objects(truth, labels, truth_ids=2, label_ids=2)
    assert r["splits"] == 0 and 2 in r["unmatched_truth"]
    assert match_objects(truth, labels, piece=0.05, truth_ids=2, label_ids=2)["splits"] == 1


@pytest.mark.parametrize("shift", [1, 2, 3])
def test_shifted_object_has_the_analytic_iou(shift):
    truth = np.zeros((12, 12, 24), np.uint16)
    truth[2:10, 2:10, 4:12] = 2          # an 8^3 cube
    labels = np.roll(truth, shift, axis=2)
    r = match_objects(truth, labels, truth_ids=2, label_ids=2)
    overlap = 8 - shift
    expected_iou = overlap / (8 + shift)
    expected_dice = overlap / 8
    if expected_iou >= 0.5:
        assert r["matched"] == [(2, 2)]
        assert r["iou"][2] == pytest.approx(expected_iou, abs=1e-5)
        assert r["dice"][2] == pytest.approx(expected_dice, abs=1e-5)
    else:
        assert r["matched"] == []


def test_empty_labels():
    truth = two_boxes()
    r = match_objects(truth, np.zeros_like(truth), truth_ids=2, label_ids=2)
    assert (r["n_truth"], r["n_found"], r["matched"], r["matched_fraction"]) == (2, 0, [], 0.0)
    assert (r["merges"], r["splits"], r["min_dice"], r["median_dice"]) == (0, 0, None, None)
    assert r["unmatched_truth"] == [2, 3]
    # and no truth objects at all
    r = match_objects(np.zeros((3, 3, 3), np.uint8), np.ones((3, 3, 3), np.uint8))
    assert (r["n_truth"], r["n_found"], r["matched_fraction"], r["unmatched_labels"]) == (0, 1, 1.0, 1)


def test_summed_block_tables_equal_the_whole_table():
    rng = np.random.default_rng(0)
    truth = two_boxes()
    labels = np.where(rng.random(truth.shape) < 0.1, 0, truth).astype(np.uint32)
    labels[labels == 3] = 8
    whole = match_objects(truth, labels, truth_ids=2, label_ids=2)
    nt, ns = int(truth.max()), int(labels.max())
    table = sum(labelling.contingency_block(truth[:, :, a:b], labels[:, :, a:b], n_truth=nt, n_labels=ns)
                for a, b in ((0, 5), (5, 9), (9, 16)))
    assert match_table(table, truth_ids=2, label_ids=2) == whole
    assert whole["matched"] == [(2, 2), (3, 8)]


def test_bad_input_names_what_is_accepted():
    truth = two_boxes()
    with pytest.raises(ValueError, match=r"truth \(8, 8, 16\) and labels \(8, 8, 15\)"):
        match_objects(truth, truth[:, :, :15])
    with pytest.raises(ValueError, match=r"iou = 0.3: must be in \[0.5, 1\]"):
        match_objects(truth, truth, iou=0.3)
    with pytest.raises(ValueError, match="integer label array"):
        match_objects(truth, truth.astype(float))
    with pytest.raises(ValueError, match="truth_ids"):
        match_objects(truth, truth, truth_ids="two")
