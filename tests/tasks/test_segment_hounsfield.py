"""Segmentation of volumes in Hounsfield units and of a measured CT volume (VTK's head)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from ctflow.tasks.kernels.segment import matching, thresholds
from ctflow.tasks.kernels.segment import watershed as ws
from scipy import ndimage as ndi

from ctflow.workflow import Workflow


def sparse_bone_phantom(n: int = 64, *, noise_hu: float = 40.0, seed: int = 0):
    """A body in air (fat round muscle) holding one small bone rod: bone is 0.1 % of the material, so
    the three classes' upper threshold falls between fat and muscle. (volume HU float32, truth)."""
    z, y, x = np.indices((n, n, n)) - (n - 1) / 2
    r = np.hypot(y, x)
    hu = np.full((n, n, n), -1000.0)
    body = (r < 26) & (np.abs(z) < 28)
    hu[body] = -100.0
    hu[(r < 22) & (np.abs(z) < 28)] = 40.0
    bone = (np.hypot(y - 2, x + 3) < 2.5) & (np.abs(z) < 4)
    hu[bone] = 900.0
    truth = np.where(bone, 2, np.where(body, 1, 0)).astype(np.uint32)
    vol = ndi.gaussian_filter(hu, 0.8) + np.random.default_rng(seed).normal(0, noise_hu, hu.shape)
    return vol.astype(np.float32), truth


def faint_rod_phantom(n: int = 64, *, seed: int = 0):
    """A tissue body holding a dense bone (0.05 /mm, radius 8) and a thin faint one (0.031, radius 2.5): the
    faint one lies under the three classes' upper threshold (about 0.0335). (volume float32, truth)."""
    z, y, x = np.indices((n, n, n)) - (n - 1) / 2
    mu = np.zeros((n, n, n))
    truth = np.zeros((n, n, n), np.uint32)
    body = (np.hypot(y, x) < 26) & (np.abs(z) < 28)
    dense = (np.hypot(y + 8, x) < 8) & (np.abs(z) < 20)
    faint = (np.hypot(y - 12, x - 4) < 2.5) & (np.abs(z) < 20)
    for mask, value, label in ((body, 0.02, 1), (dense, 0.05, 2), (faint, 0.031, 3)):
        mu[mask], truth[mask] = value, label
    vol = ndi.gaussian_filter(mu, 1.0) + np.random.default_rng(seed).normal(0, 0.0008, mu.shape)
    return vol.astype(np.float32), truth


@pytest.mark.parametrize("seed", range(3))
def test_a_faint_bone_beside_a_dense_one_is_peeled_at_its_own_half_height(seed):
    """Peeled at the dense class's threshold the faint rod went to the envelope (matched 0.5); it is faint
    (:func:`.peel.faint_objects`), so its own top sets its level: Dice 0.948-0.954 over these seeds."""
    vol, truth = faint_rod_phantom(seed=seed)
    labels, info = ws.segment_array(vol)
    assert np.mean(vol[truth == 3] > info.t_objects) < 0.25
    s = matching.match_objects(truth, labels, truth_ids=[2, 3], label_ids=2)
    assert s["matched_fraction"] == 1.0 and min(s["dice"].values()) >= 0.93, s


def test_hounsfield_bands_check_and_place():
    assert thresholds.hounsfield("envelope", -480.0) == (-480.0, "histogram")
    assert thresholds.hounsfield("envelope", -37.0) == (-500.0, "HU scale")
    assert thresholds.hounsfield("objects", -37.0) == (300.0, "HU scale")
    assert thresholds.hounsfield("objects", 1500.0) == (300.0, "HU scale")
    assert thresholds.hounsfield("extent", 40.0, at_most=120.0) == (120.0, "HU scale")
    with pytest.raises(ValueError, match="must be one of"):
        thresholds.hounsfield("marrow", 0.0)


def test_a_small_bone_in_hounsfield_units_is_found_on_the_physical_scale():
    vol, truth = sparse_bone_phantom()
    plain, info = ws.segment_array(vol, ws.SegmentOptions())
    assert info.t_objects < 100  # the histogram's upper class boundary lies in the soft tissue
    assert matching.match_objects(truth, plain, truth_ids=2, label_ids=2)["matched_fraction"] == 0
    opts = ws.SegmentOptions(units="HU")
    labels, info = ws.segment_array(vol, opts)
    assert info.t_objects == 300.0
    assert ws.threshold_sources(opts, info)["objects"] == "HU scale"
    s = matching.match_objects(truth, labels, truth_ids=2, label_ids=2)
    assert s["matched_fraction"] == 1.0 and s["dice"][2] >= 0.95, s


def test_the_stage_reads_hounsfield_units_from_its_input_and_says_so(write_workflow, tmp_path):
    import tifffile

    vol, _ = sparse_bone_phantom()
    tifffile.imwrite(tmp_path / "body.tif", vol)
    path = write_workflow(f"""
        [workflow]
        name = "hu"
        store = ".ctflow"
        chunks = [64, 64, 64]

        [stages.body]
        task = "load"
        format = "tiff-volume"
        path = "{tmp_path / 'body.tif'}"
        spacing_mm = [1.0, 1.0, 1.0]
        units = "HU"

        [stages.seg]
        task = "segment"
        input = "body"
        min_size = 20
        """)
    wf = Workflow.load(path)
    assert wf.run(scheduler="sync").ok
    m = wf.meta("seg")["metrics"]
    assert m["thresholds_from"]["objects"] == "HU scale" and m["threshold_objects"] == 300.0
    assert any("objects threshold" in w and "300 HU" in w for w in m["warnings"]), m
    assert m["objects"] == 1


# ------------------------------------------------------------------ a measured CT volume


def _bone_pieces(volume: np.ndarray, level: float, *, min_voxels: int = 200):
    """The connected components (26) of ``volume > level`` with at least ``min_voxels`` voxels."""
    lab, _ = ndi.label(volume > level, structure=np.ones((3, 3, 3), dtype=bool))
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab, [int(i) for i in np.argsort(-sizes) if sizes[i] >= min_voxels]


@functools.cache
def _segmented_head():
    """VTK's head and its segmentation with the defaults: (volume, labels, info), made once for the tests."""
    from real_data import load_real_volume

    head = load_real_volume()
    vol = head["volume"].astype(np.float32)
    labels, info = ws.segment_array(vol, ws.SegmentOptions(spacing=head["spacing_mm"]))
    return vol, labels, info


def _head_pieces():
    vol, labels, info = _segmented_head()
    lab, ids = _bone_pieces(vol, info.t_objects)  # the stage's own bone threshold, then components
    out = []
    for i in ids:
        counts = np.bincount(labels[lab == i].astype(np.int64), minlength=2)
        counts[:2] = 0
        out.append((i, int(counts.argmax()), counts.max() / (lab == i).sum()))
    return out


def test_each_bone_of_the_real_head_that_a_threshold_separates_has_an_object_of_its_own():
    """VTK's head (3.2 mm voxels across): the cranium and the lower jaw, each one piece above the stage's
    bone threshold. Each piece's largest object is its own (no two pieces share it) and holds at least
    half of it."""
    pieces = _head_pieces()
    assert len(pieces) >= 2
    best = [b for _, b, _ in pieces]
    assert len(set(best)) == len(best), pieces
    assert all(f >= 0.5 for _, _, f in pieces), pieces


def test_each_bone_of_the_real_head_is_one_object_covering_80_percent():
    """The issue's bar. The cranium and the jaw are 1-3 voxels thick at 3.2 mm, so their distance ridges are
    the lattice's: the thin components' rule (:mod:`.kernels.segment.thin`) keeps each one object (0.974 and
    0.967 of them; 0.59 and 0.57 without the rule)."""
    pieces = _head_pieces()
    assert all(f >= 0.8 for _, _, f in pieces), pieces


def test_the_chunked_stage_segments_the_real_head_as_one_array_does(ex):
    """VTK's head in 32-voxel chunks: the thin components' tables, the distance markers and the peel equal the
    single array's."""
    import dask.array as da
    from ctflow.tasks import chunked

    vol, ref, _ = _segmented_head()
    from real_data import load_real_volume

    opts = ws.SegmentOptions(spacing=load_real_volume()["spacing_mm"])
    lab, _ = chunked.segment(da.from_array(vol, chunks=32), ex, opts)
    got = np.asarray(lab.compute())
    assert matching.match_objects(ref, got)["matched_fraction"] == 1.0
    assert (got == ref).mean() >= 0.999


def test_the_real_heads_cervical_spine_is_an_object_of_its_own():
    """The spine lies mostly under the bones' threshold (1901, the dense class's half height: 0.09 of its
    voxels reach it) and, 1-3 voxels thick, within the peel's reach: peeled at 1901 it was lost to the
    envelope (0.06 of its voxels above 1500 found). A faint object is peeled at the half height of its own
    top (:func:`.peel.faint_objects`): 0.93 of them now, in an object that is neither the skull's nor the jaw's."""
    vol, labels, _ = _segmented_head()
    spine = (slice(45, 93), slice(38, 60), slice(20, 42))  # behind the airway, below the skull base
    found = labels[spine][vol[spine] > 1500]
    assert (found >= 2).mean() >= 0.8
    own = int(np.bincount(found[found >= 2]).argmax())
    assert own not in {b for _, b, _ in _head_pieces()}  # the cranium's and the jaw's objects
    assert (labels == own).sum() >= 1000
