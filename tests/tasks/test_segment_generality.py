"""Segmentation on volumes that ctflow's simulator did not make: seeded phantom families, porespy's SNOW as the yardstick.

The families (:mod:`segment_families`) are built independently of the
simulator; each seed draws its own blur (sigma 0.6-1.2 voxels), noise and
contrast. Scores come from one metric module (:mod:`ctflow.tasks.kernels.segment.matching`).
"""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.kernels.segment import matching, morphology, thresholds
from ctflow.tasks.segment import segment_volume


def _snow(volume):
    import porespy
    from skimage.filters import threshold_otsu

    return porespy.filters.snow_partitioning(volume > threshold_otsu(volume), r_max=4, sigma=0.4).regions


def _score(truth, labels, first=2):
    return matching.match_objects(truth, labels, truth_ids=2, label_ids=first)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sphere_packings_auto_matches_95_percent_and_no_fewer_than_snow(seed):
    from segment_families import sphere_packing

    volume, truth, info = sphere_packing(80, radii=(6, 10), count=30, seed=seed)
    ours = _score(truth, segment_volume(volume))  # the default parameters (markers = "auto")
    snow = _score(truth, _snow(volume), first=1)
    assert ours["matched_fraction"] >= 0.95, (info, ours)
    assert ours["matched_fraction"] >= snow["matched_fraction"], (ours, snow)


@pytest.mark.parametrize("seed", range(5))
def test_small_grains_beside_larger_ones_keep_their_own_labels(seed):
    """Radii 4-7: the blur fills the necks, and a grain of radius 4.2-4.7 had no distance peak of its own on
    the thresholded mask (7 of 200 merged). On the grains' core such a peak can stand as little as 0.49 voxel
    above its saddle (seed 4; about 0.2 at seed 14 of 30): the merge tells it from a bump by its height
    relative to the peak (``relative_h``), not by an absolute ``marker_h``."""
    from segment_families import sphere_packing

    volume, truth, info = sphere_packing(96, radii=(4, 7), seed=seed)
    ours = _score(truth, segment_volume(volume))
    snow = _score(truth, _snow(volume), first=1)
    assert ours["matched_fraction"] == 1.0 and ours["splits"] == 0, (info, ours)
    assert ours["matched_fraction"] >= snow["matched_fraction"], (ours, snow)


@pytest.mark.parametrize("seed", [0, 1])
def test_study_markers_merge_grains_stacked_along_z(seed):
    """Why the distance markers exist: the study's slice-linked markers merge blobs that touch along z."""
    from segment_families import sphere_packing

    volume, truth, _ = sphere_packing(80, radii=(6, 10), count=30, seed=seed)
    s = _score(truth, segment_volume(volume, markers="study"))
    assert s["merges"] >= 3 and s["matched_fraction"] < 0.5, s


@pytest.mark.parametrize(("seed", "tilt"), [(0, 0), (1, 0), (3, 0), (0, 40), (1, 40)])
def test_tube_pairs_with_a_1_5_voxel_gap_are_separated(seed, tilt):
    """Along z and tilted, with the default parameters. Seeds 0, 1 and 3 along z are the ones whose faint
    or noisy tubes put the lower Otsu boundary inside the tissue's peak (the extent then took the sleeve)."""
    from segment_families import textured_tubes

    volume, truth, info = textured_tubes(96, count=2, gap=1.5, tilt_deg=tilt, seed=seed)
    s = _score(truth, segment_volume(volume))
    assert s["matched_fraction"] == 1.0 and s["merges"] == 0, (info, s)
    assert min(s["dice"].values()) >= 0.95, s


@pytest.mark.parametrize(("seed", "tilt"), [(8, 0), (5, 40)])
def test_tube_pairs_whose_middle_otsu_class_shows_no_mode_read_as_three_phases(seed, tilt):
    """The upper three-class Otsu threshold falls on the tissue's peak, or on the bones' rising flank above
    it, and the middle class has no mode standing above both its ends; the tissue's peak still holds its
    voxels (11 % and 7.5 % of those above the air, where a packing's second peak holds under 1 %). Read as
    two phases, the tissue joined the tubes (no tube matched)."""
    from segment_families import textured_tubes

    volume, truth, info = textured_tubes(96, count=2, gap=1.5, tilt_deg=tilt, seed=seed)
    closed = morphology.reconstruct_by_erosion(morphology.grey_dilation(volume, radius=3), volume)
    edges = thresholds.histogram_edges(float(volume.min()), float(volume.max()))
    assert thresholds.phases(thresholds.histogram(closed, edges), edges) == 3
    s = _score(truth, segment_volume(volume))
    assert s["matched_fraction"] == 1.0 and s["merges"] == 0, (info, s)


@pytest.mark.parametrize("seed", [0, 1, 2, 4, pytest.param(3, marks=pytest.mark.xfail(
    strict=True, reason="the tissue lifted between the three tubes joins one tube, and its necks towards the other "
    "two (0.71-0.74 of their peaks) then read as a shaft joining them"))])
def test_a_bundle_of_three_tubes_is_three_objects(seed):
    """The closing lifts the tissue between three tubes; its distance peak joins one tube, not all three."""
    from segment_families import textured_tubes

    volume, truth, info = textured_tubes(96, count=3, gap=1.5, seed=seed)
    s = _score(truth, segment_volume(volume))
    assert s["matched_fraction"] == 1.0 and s["merges"] == 0, (info, s)


def test_grains_in_air_are_two_phases_and_keep_their_surfaces():
    """No envelope in a powder: the grains' Otsu threshold, no peel, and the Dice of every grain stays high."""
    from segment_families import sphere_packing

    volume, truth, _ = sphere_packing(64, radii=(6, 9), count=16, seed=3)
    labels = segment_volume(volume)
    assert (labels == 1).mean() < 0.01  # no envelope material: at most stray voxels between the grains
    s = _score(truth, labels)
    assert s["matched_fraction"] == 1.0 and min(s["dice"].values()) >= 0.9, s


@pytest.mark.parametrize("seed", range(5))
def test_industrial_parts_keep_their_pins_with_the_defaults(seed):
    """The pins are solid (their inside is their plateau), so peel_level = "auto" sets each one's surface at half
    its own height: Dice 0.977-0.991 over these seeds, where the objects' threshold gave 0.87."""
    from segment_families import industrial_part

    volume, truth, info = industrial_part(96, seed=seed)
    s = _score(truth, segment_volume(volume))
    assert s["matched_fraction"] == 1.0 and s["merges"] == 0 and s["splits"] == 0, (info, s)
    assert min(s["dice"].values()) >= 0.97, (info, s)


# ------------------------------------------------------------------ thin, curved and branching objects


def _thin(name: str, seed: int, n: int = 64):
    from segment_families import THIN_FAMILIES

    volume, truth, info = THIN_FAMILIES[name](n, seed)
    return _score(truth, segment_volume(volume)), info


@pytest.mark.parametrize("name", ["u", "y"])
def test_arches_and_branching_tubes_stay_one_object(name):
    """A U-shaped tube (a jaw, a rib) and a Y (a branching vessel, a bone's fork), five seeds each with
    the defaults: each one object (their distance ridges ripple on the lattice, no neck)."""
    for seed in range(5):
        s, info = _thin(name, seed)
        assert s["matched_fraction"] == 1.0 and s["splits"] == 0, (info, s)


@pytest.mark.parametrize("name", ["rings", "helix"])
def test_rings_and_helices_are_one_object_each(name):
    """Thin rings (two or three per volume) and helices, in air or in tissue, five seeds each: every one is
    one object. In air their blurred partial volume gave some histograms a second heavy peak (three
    phases by the histogram alone: the objects were then taken for an envelope); two voxels beyond it lies
    air, which the phase test now reads."""
    for seed in range(5):
        s, info = _thin(name, seed)
        assert s["matched_fraction"] == 1.0 and s["splits"] == 0, (info, s)


@pytest.mark.parametrize(("name", "seed", "phases"), [("rings", 0, 2), ("rings", 4, 2), ("helix", 0, 2),
                                                      ("rings", 2, 3), ("u", 3, 3), ("y", 3, 3)])
def test_what_surrounds_the_dense_class_decides_three_phases(name, seed, phases):
    """Rings 0 and 4 and helix 0 lie in air (the histogram alone says 3); the others lie in tissue, y 3 in
    a sleeve so thin that only 0.31 of the shell two to three voxels out is tissue."""
    from ctflow.tasks.kernels.segment import watershed as ws
    from segment_families import THIN_FAMILIES

    volume = THIN_FAMILIES[name](64, seed)[0]
    assert ws.segment_array(volume)[1].extra["phases"] == phases


def test_the_chunked_phase_test_equals_the_single_array(ex):
    import dask.array as da
    from ctflow.tasks import chunked
    from ctflow.tasks.kernels.segment import watershed as ws
    from segment_families import THIN_FAMILIES

    volume = THIN_FAMILIES["rings"](64, 0)[0]
    ref, info = ws.segment_array(volume)
    lab, cinfo = chunked.segment(da.from_array(volume, chunks=32), ex, ws.SegmentOptions())
    assert cinfo.extra["phases"] == info.extra["phases"] == 2
    assert (np.asarray(lab.compute()) == ref).mean() >= 0.999


@pytest.mark.parametrize("seed", range(5))
def test_a_holed_shell_is_one_object_without_its_inside(seed):
    """A skull's cavity holds plain tissue (a brain), which the closing by reconstruction does not lift: the
    fills that close it are undone (:func:`.morphology.lifted_holes`); a tube's marrow, which holds the
    trabeculae that the closing bridged, was lifted for 0.75-0.98 of its voxels and stays filled."""
    s, info = _thin("shell", seed)
    assert s["matched_fraction"] == 1.0 and s["splits"] == 0, (info, s)


def test_fill_holes_all_fills_every_cavity_as_before():
    """``fill_holes = "all"``: every enclosed cavity, lifted or not (the skull's brain comes back as object)."""
    from ctflow.tasks.kernels.segment import watershed as ws
    from segment_families import THIN_FAMILIES

    volume, truth, _ = THIN_FAMILIES["shell"](64, 0)
    for fill, matched in ((True, 1.0), ("all", 0.0)):
        labels, _ = ws.segment_array(volume, ws.SegmentOptions(fill_holes=fill))
        assert matching.match_objects(truth, labels, truth_ids=2, label_ids=2)["matched_fraction"] == matched, fill


def test_the_chunked_fills_keep_the_same_holes_as_the_single_array(ex):
    """The lifted holes are counted per chunk label in the labelling pass and joined over the chunks: a holed
    shell (its cavity undone) and a pair of tubes (their marrow kept) in 32-voxel chunks give the single
    array's labels."""
    import dask.array as da
    from ctflow.tasks import chunked
    from ctflow.tasks.kernels.segment import watershed as ws
    from segment_families import THIN_FAMILIES, textured_tubes

    for volume in (THIN_FAMILIES["shell"](64, 0)[0], textured_tubes(64, count=2, gap=1.5, seed=0)[0]):
        ref, _ = ws.segment_array(volume)
        lab, _ = chunked.segment(da.from_array(volume, chunks=32), ex, ws.SegmentOptions())
        assert (np.asarray(lab.compute()) == ref).mean() >= 0.999
