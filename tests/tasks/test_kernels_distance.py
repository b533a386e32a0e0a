"""Distance-transform markers: the kernels on analytic shapes, chunked against single arrays, the phases."""

from __future__ import annotations

import dask.array as da
import numpy as np
import pytest
from ctflow.tasks import chunked
from ctflow.tasks.kernels.segment import distance as kd
from ctflow.tasks.kernels.segment import matching, thresholds
from ctflow.tasks.kernels.segment import watershed as ws
from ctflow.tasks.segment import segment_volume
from scipy import ndimage as ndi


def _balls(shape, centres, radii):
    z, y, x = np.indices(shape, dtype=np.float32)
    out = np.zeros(shape, dtype=bool)
    for c, r in zip(centres, radii, strict=True):
        out |= (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= r * r
    return out


def _capsule(shape, a, b, radius_at):
    """A tube from ``a`` to ``b`` whose radius at parameter t in [0, 1] is ``radius_at(t)``."""
    p = np.stack(np.indices(shape, dtype=np.float32), -1)
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
    d = np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1)
    return d <= radius_at(t)


@pytest.mark.parametrize("spacing", [None, (2.0, 1.0, 1.0)])
def test_chunked_distance_map_equals_the_single_array_exactly(spacing):
    rng = np.random.default_rng(0)
    mask = ndi.gaussian_filter(rng.standard_normal((40, 48, 44)), 3) > 0
    ref = kd.distance_map(mask, cap=6, spacing=spacing)
    chunked_map = da.map_overlap(kd.distance_map, da.from_array(mask, chunks=(13, 16, 15)),
                                 depth=kd.halo(6, spacing), boundary="none", dtype=np.float32, cap=6,
                                 spacing=spacing).compute()
    np.testing.assert_array_equal(chunked_map, ref)
    assert ref.max() == 6  # the cap is reached: the test covers the plateau
    full = ndi.distance_transform_edt(mask, sampling=kd.sampling(spacing))
    np.testing.assert_allclose(ref, np.minimum(full, 6), rtol=1e-6)


@pytest.mark.parametrize("shape, spacing", [((1, 9, 40), None), ((25, 1, 30), (1.5, 1.0, 0.5)),
                                            ((12, 30, 7), (1.0, 3.0, 1.0))])
def test_distance_map_equals_scipys_on_thin_boxes_and_lines_without_background(shape, spacing):
    """The lower envelope's passes against scipy's feature transform: boxes one voxel thick, and lines along
    every axis that hold no background voxel (their distance comes from the other axes' passes)."""
    rng = np.random.default_rng(1)
    field = ndi.gaussian_filter(rng.standard_normal(shape), 2)
    mask = field > np.quantile(field, 0.1)
    assert (mask.all(axis=0)).any() and not mask.all()
    ref = ndi.distance_transform_edt(mask, sampling=kd.sampling(spacing))
    np.testing.assert_allclose(kd.distance_map(mask, cap=64, spacing=spacing), ref, rtol=1e-6)


def test_two_touching_balls_give_two_markers_and_a_cut_at_the_neck():
    shape = (40, 40, 60)
    mask = _balls(shape, [(20, 20, 20), (20, 20, 35)], [9, 8])
    regions, n, k = kd.distance_regions(mask, h=1.0, cap=16, merge=True, neck_ratio=0.7, separation=2.0)
    assert n == 2 and k == 2
    # the cut sits at the neck, between the centres (x = 20 and 35), nearer the smaller ball
    first = regions[20, 20, 15:40]
    cut = 15 + int(np.flatnonzero(first != first[0])[0])
    assert 27 <= cut <= 30, first


def test_auto_joins_the_flared_ends_of_one_tube_and_distance_does_not():
    shape = (96, 40, 40)
    tube = _capsule(shape, (10, 20, 20), (86, 20, 20), lambda t: 6 + 2.5 * (2 * np.abs(t - 0.5)) ** 2)
    split, n, k_distance = kd.distance_regions(tube, h=1.0, cap=16, merge=False, neck_ratio=0.7, separation=2.0)
    joined, _, k_auto = kd.distance_regions(tube, h=1.0, cap=16, merge=True, neck_ratio=0.7, separation=2.0)
    assert n >= 2 and k_distance >= 2  # a peak in each flared end
    assert k_auto == 1 and (joined[tube] == 1).all()


def test_auto_keeps_two_flared_tubes_side_by_side_apart():
    shape = (96, 48, 64)
    r = lambda t: 7 + 2 * (2 * np.abs(t - 0.5)) ** 2  # noqa: E731
    a = _capsule(shape, (10, 24, 22), (86, 24, 22), r)
    b = _capsule(shape, (10, 24, 40), (86, 24, 40), r)
    bridge = np.zeros(shape, dtype=bool)
    bridge[30:66, 22:27, 28:35] = True  # the gap between them filled over the middle: a neck, not a contact
    regions, _, k = kd.distance_regions(a | b | bridge, h=1.0, cap=16, merge=True, neck_ratio=0.7,
                                        separation=2.0)
    assert k == 2
    assert len(np.unique(regions[a & ~b & ~bridge])) == 1 and len(np.unique(regions[b & ~a & ~bridge])) == 1
    assert regions[48, 24, 22] != regions[48, 24, 40]


def test_peak_markers_ignore_bumps_lower_than_h():
    mask = _balls((30, 30, 30), [(15, 15, 15)], [10])
    mask[15, 15, 25:27] = True  # a bump on the surface
    markers, n = kd.peak_markers(kd.distance_map(mask, cap=16), h=1.0)
    assert n == 1 and markers[15, 15, 15] == 1


def _table(*peaks):
    """A combined peak table from (peak, (z, y, x) of the marker) per region 1..n (markers of one voxel)."""
    out = np.zeros((len(peaks) + 1, 5))
    for i, (p, c) in enumerate(peaks, start=1):
        out[i] = (p, 1, *c)
    return out


def test_a_shaft_of_three_summits_is_one_object_whichever_summit_is_lowest():
    """Three summits along one shaft, the middle one lowest: the two ends are not neighbours, and their peaks
    are too close to be bulges. From the highest saddle down, the middle joins an end, and the other end
    stands less than ``relative_h`` of its height above the group it meets: one object."""
    peaks = _table((12.5, (20, 60, 47)), (12.0, (55, 60, 47)), (12.5, (71, 60, 47)))
    saddles = np.array([[1, 2, 11.7], [2, 3, 11.7]])
    for merge in (False, True):
        lut = kd.merge_lut(peaks, saddles, neck_ratio=0.7, separation=2.0, merge_bulges=merge)
        assert lut[1:].tolist() == [1, 1, 1], (merge, lut)


def test_a_tube_does_not_join_the_tissue_between_tubes_for_lying_within_its_ball():
    """The tissue that the closing lifts between tubes has a peak of its own, lower than the tubes'. It
    joins the tube across its highest saddle. The next tube's peak lies within the tissue's inscribed ball,
    but a ball counts only where it is at least as high as the peak it takes in: that tube stays apart."""
    a, tissue, b = (11.4, (20, 46, 34)), (9.9, (34, 47, 48)), (11.2, (34, 40, 54))
    assert np.linalg.norm(np.subtract(b[1], tissue[1])) < tissue[0]
    lut = kd.merge_lut(_table(a, tissue, b), np.array([[1, 2, 9.5], [2, 3, 8.0]]), neck_ratio=0.7,
                       separation=2.0)
    assert lut[1] == lut[2] != lut[3], lut


def test_saddle_and_peak_tables_combine_over_chunks():
    mask = _balls((32, 32, 48), [(16, 16, 14), (16, 16, 30)], [8, 8])
    dist = kd.distance_map(mask, cap=16)
    markers, n = kd.peak_markers(dist, h=1.0)
    regions = kd.flood(dist, markers, mask)
    whole = kd.saddle_table(regions, dist)
    parts, peaks = [], []
    for x0 in range(0, 48, 10):
        x1 = min(48, x0 + 10)
        box = np.s_[:, :, x0:min(48, x1 + 1)]
        parts.append(kd.saddle_table(regions[box], dist[box], within=(32, 32, x1 - x0)))
        peaks.append(kd.peak_table(regions[:, :, x0:x1], dist[:, :, x0:x1], markers[:, :, x0:x1], n=n,
                                   origin=(0, 0, x0)))
    np.testing.assert_array_equal(kd.combine_saddles(parts), whole)
    np.testing.assert_allclose(kd.combine_peaks(peaks), kd.peak_table(regions, dist, markers, n=n))


def test_phases_tell_grains_in_air_from_bones_in_tissue(hand):
    from segment_families import sphere_packing

    vol, _ = hand
    grains, _, _ = sphere_packing(64, radii=(5, 8), seed=0)
    for v, n in ((vol, 3), (grains, 2)):
        edges = thresholds.histogram_edges(float(v.min()), float(v.max()))
        assert thresholds.phases(thresholds.histogram(v, edges), edges) == n


@pytest.mark.parametrize("markers", ["auto", "distance"])
def test_chunked_distance_pipeline_equals_the_single_array(ex, markers):
    from segment_families import sphere_packing

    vol, truth, _ = sphere_packing(64, radii=(5, 8), seed=1)
    opts = ws.SegmentOptions(markers=markers, min_size=20, phases="auto")
    ref, _ = ws.segment_array(vol, opts)
    labels, info = chunked.segment(da.from_array(vol, chunks=(32, 32, 32)), ex, opts)
    labels = labels.compute()
    assert info.extra["phases"] == 2 and info.n_markers >= 10
    assert info.extra["t_core"] > info.t_objects  # the distance map is the grains' core's
    np.testing.assert_array_equal(labels, ref)
    m = matching.match_objects(truth, labels, truth_ids=2, label_ids=2)
    assert m["matched_fraction"] >= 0.95, m


@pytest.mark.parametrize("volume, message", [
    (np.full((16, 16, 16), 0.02, np.float32), "constant"),
    (np.where(np.indices((16, 16, 16))[0] > 8, np.nan, 0.02).astype(np.float32), "NaN voxels"),
])
def test_bad_volumes_are_one_line(volume, message):
    with pytest.raises(ValueError, match=message) as e:
        segment_volume(volume)
    assert "\n" not in str(e.value)


def test_chunked_distance_flood_reaches_chunks_without_a_marker(ex):
    """Tubes along z have their distance peaks in their flared ends: the middle chunks hold no marker, halo
    and all, and the chunked stage still equals the single array (the flood runs per connected component)."""
    from segment_families import textured_tubes

    vol, truth, _ = textured_tubes(64, count=2, gap=1.5, radius=(6, 8), seed=2)
    opts = ws.SegmentOptions(markers="auto")
    ref, _ = ws.segment_array(vol, opts)
    labels, info = chunked.segment(da.from_array(vol, chunks=(16, 32, 32)), ex, opts)
    labels = labels.compute()
    assert info.n_markers <= 8  # a few peaks, in the ends (a flood per chunk and 8-voxel halo differs here)
    np.testing.assert_array_equal(labels, ref)
    m = matching.match_objects(truth, labels, truth_ids=2, label_ids=2)
    assert m["matched_fraction"] == 1.0 and m["merges"] == 0, m


def test_core_level_is_80_percent_of_the_way_to_the_grains_plateau():
    edges = np.linspace(0.0, 1.0, 101)
    hist = np.zeros(100, np.int64)
    hist[10], hist[60] = 500, 100  # air at 0.105, grains at 0.605
    hist[30:40] = 5  # the blurred rims between
    assert ws.core_level(hist, edges, 0.35) == pytest.approx(0.105 + ws.CORE_FRACTION * 0.5)
    assert ws.core_level(np.where(np.arange(100) < 35, hist, 0), edges, 0.35) == 0.35  # nothing above: t


@pytest.mark.parametrize("chunks", [None, 32])
def test_a_grain_too_dim_for_the_core_is_its_own_core(ex, chunks):
    """Two phases forced on grains of two densities: an isolated dim grain never reaches the core level, and
    still gets its own label (a dim grain touching a bright one joins it; the README says so)."""
    from scipy import ndimage as ndi

    z, y, x = np.mgrid[:64, :64, :64]
    truth = np.zeros((64,) * 3, np.uint32)
    dens = np.zeros((64,) * 3, np.float32)
    for i, (c, r, d) in enumerate([((32, 32, 18), 10, 0.05), ((32, 32, 36), 8, 0.05), ((12, 12, 50), 7, 0.03)]):
        m = (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= r * r
        truth[m], dens[m] = i + 2, d
    v = ndi.gaussian_filter(dens, 1.0) + np.random.default_rng(1).normal(0, 0.001, dens.shape).astype(np.float32)
    opts = ws.SegmentOptions(phases=2)
    ref, info = ws.segment_array(v, opts)
    assert info.extra["t_core"] > 0.035  # above the dim grain's plateau
    if chunks:
        labels, _ = chunked.segment(da.from_array(v, chunks=chunks), ex, opts)
        np.testing.assert_array_equal(labels.compute(), ref)
    m = matching.match_objects(truth, ref, truth_ids=2, label_ids=2)
    assert m["matched_fraction"] == 1.0 and m["merges"] == 0 and m["splits"] == 0, m


def test_the_examples_in_the_distance_and_threshold_kernels_hold():
    import doctest

    for module in (kd, thresholds):
        assert doctest.testmod(module).failed == 0, module.__name__
