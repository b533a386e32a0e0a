"""Segmentation kernels: exact chunked equivalents, thresholds, tables, scores and corrections."""

from __future__ import annotations

import dask.array as da
import numpy as np
import pytest
from ctflow.tasks import chunked
from ctflow.tasks.kernels.segment import labels as labelling
from ctflow.tasks.kernels.segment import morphology, thresholds
from ctflow.tasks.kernels.segment import peel as pl
from ctflow.tasks.kernels.segment import watershed as ws
from scipy import ndimage as ndi
from segment_phantoms import bone_tube, hand_like, part_like
from skimage.morphology import reconstruction


def same_partition(a, b):
    """Whether two label images are equal up to renumbering (0 stays 0)."""
    if not np.array_equal(a > 0, b > 0):
        return False
    pairs = np.unique(np.stack([a.ravel(), b.ravel()]), axis=1)
    return len(np.unique(pairs[0])) == len(np.unique(pairs[1])) == pairs.shape[1]


def agreement(a, b):
    """Fraction of voxels on which ``a`` agrees with ``b`` after mapping each label of ``a`` to its majority in ``b``."""
    agree = 0
    for lab in np.unique(a):
        _, counts = np.unique(b[a == lab], return_counts=True)
        agree += counts.max()
    return agree / a.size


@pytest.mark.parametrize("mode", ["3d", "2d"])
def test_reconstruction_equals_scikit_image(mode):
    rng = np.random.default_rng(3)
    f = rng.random((12, 20, 17)).astype(np.float32)
    d = morphology.grey_dilation(f, radius=2, mode=mode)
    ours = morphology.reconstruct_by_erosion(d, f, mode=mode)
    if mode == "3d":
        ref = reconstruction(d, f, method="erosion", footprint=np.ones((3, 3, 3)))
    else:
        ref = np.stack([reconstruction(d[z], f[z], method="erosion") for z in range(len(f))])
    np.testing.assert_array_equal(ours, ref.astype(np.float32))


@pytest.mark.parametrize("mode", ["3d", "2d"])
def test_grey_dilation_and_seeded_reconstruction_match_the_references(mode):
    rng = np.random.default_rng(5)
    f = rng.random((11, 19, 23)).astype(np.float32)
    for r in (1, 3):
        ref = ndi.maximum_filter(f, footprint=morphology.footprint(r, mode), mode="nearest")
        np.testing.assert_array_equal(morphology.grey_dilation(f, radius=r, mode=mode), ref)
    d = morphology.grey_dilation(f, radius=3, mode=mode)
    full = morphology.reconstruct_by_erosion(d, f, mode=mode)
    # every voxel a seed: the propagation alone would be a long cascade, so the scans take over midway
    seeded = morphology.reconstruct_by_erosion(d, f, mode=mode, seeds=np.ones(f.shape, bool))
    np.testing.assert_array_equal(seeded, full)
    # an almost finished state (one voxel back at its start) and its neighbours as seeds: the propagation
    # alone finishes it
    part = full.copy()
    part[5, 9, 11] = d[5, 9, 11]
    seeds = np.zeros(f.shape, bool)
    seeds[4:7, 8:11, 10:13] = True
    seeds[5, 9, 11] = False
    np.testing.assert_array_equal(morphology.reconstruct_by_erosion(part, f, mode=mode, seeds=seeds), full)


@pytest.mark.parametrize("mode", ["3d", "2d"])
@pytest.mark.parametrize("blocks", ["chunks", "merged"])
def test_chunked_reconstruction_equals_single_array_exactly(hand, ex, mode, blocks):
    v, _ = hand
    ref = morphology.reconstruct_by_erosion(morphology.grey_dilation(v, radius=3, mode=mode), v, mode=mode)
    dv = da.from_array(v, chunks=(16, 12, 20))
    if blocks == "chunks":  # every chunk its own block, the marker given
        out, rounds = chunked.reconstruct_by_erosion(chunked.grey_dilation(dv, radius=3, mode=mode), dv, ex,
                                                     mode=mode, block_voxels=0)
    else:  # chunks merged in pairs along x (a ragged block at the end), the dilation made in the tasks
        assert chunked.recon_factors(dv.chunks, block_voxels=16 * 12 * 40, min_blocks=2) == (1, 1, 2)
        assert chunked.recon_factors(dv.chunks, block_voxels=10**9, min_blocks=2) == (2, 4, 3)
        out, rounds = chunked.closing_by_reconstruction(dv, ex, radius=3, mode=mode, block_voxels=16 * 12 * 40)
    assert out.chunks == dv.chunks
    np.testing.assert_array_equal(out.compute(), ref)
    assert rounds >= 2  # propagation crossed block borders


def test_chunked_components_and_holes_equal_single_array(ex):
    rng = np.random.default_rng(0)
    mask = ndi.gaussian_filter(rng.random((30, 33, 28)), 1.5) > 0.5
    dm = da.from_array(mask, chunks=(8, 11, 9))
    for structure in (ws.FULL_3D, chunked.CROSS_3D):
        parts, lut, n = chunked.components(dm, ex, structure=structure)
        ref, n_ref = ndi.label(mask, structure=structure)
        assert n == n_ref
        assert same_partition(parts.lookup(lut).compute(), ref)
        # the sizes come with the labelling, no pass over the labels
        sizes = np.bincount(lut, weights=parts.sizes, minlength=n + 1)
        np.testing.assert_array_equal(np.sort(sizes[1:]), np.sort(np.bincount(ref.ravel())[1:]))
    filled = chunked.fill_holes(dm, ex, mode="3d").compute()
    np.testing.assert_array_equal(filled, ndi.binary_fill_holes(mask))


def test_chunked_watershed_agrees_with_single_array(hand, ex):
    """The watershed with global markers and overlap: measured against one array."""
    v, _ = hand
    grey = morphology.reconstruct_by_erosion(morphology.grey_dilation(v, radius=3), v)
    obj = grey > 0.03
    markers, _ = ws.markers_from_mask(obj, mode="3d", erosion=1, min_size=8)
    grad = morphology.morphological_gradient(grey)
    ref = ws.watershed(grad, markers, obj)
    grey_c, markers_c, obj_c = (ex.persist(name, da.from_array(a, chunks=16))
                                for name, a in (("grey", grey), ("markers", markers), ("objects", obj)))
    out = chunked.watershed(grey_c, markers_c, obj_c, ex, mode="3d", halo=8).compute()
    frac = float((out == ref).mean())
    assert frac >= 0.999, f"chunked watershed agrees on {100 * frac:.4f} % of voxels"


@pytest.mark.parametrize("name", ["hand", "part"])
@pytest.mark.parametrize("mode", ["3d", "2d"])
def test_chunked_pipeline_matches_one_chunk(ex, name, mode):
    v, _ = hand_like(48) if name == "hand" else part_like(48)
    opts = ws.SegmentOptions(mode=mode)
    ref, info = ws.segment_array(v, opts)
    lab, cinfo = chunked.segment(da.from_array(v, chunks=24), ex, opts)
    lab = lab.compute()
    assert cinfo.t_objects == info.t_objects and cinfo.t_envelope == info.t_envelope
    np.testing.assert_array_equal(cinfo.before, info.before)
    np.testing.assert_array_equal(cinfo.after, info.after)
    assert agreement(lab, ref) >= 0.999 and agreement(ref, lab) >= 0.999


#: part_like's insert is a ring round the bore, whose distance ridge has a lattice bump between each pair of
#: its six peaks (5.0 and 4.47 voxels): the distance markers keep it whole since they take such a ripple for
#: none of a neck (``ridge_tolerance``; below); these tests hold the study's markers to the same bars
RING_MARKERS = "study"


@pytest.mark.parametrize("peel_level", ["local", "auto"])
def test_chunked_local_peel_levels_match_one_chunk(ex, peel_level):
    v, truth = part_like(48)
    opts = ws.SegmentOptions(peel_level=peel_level, markers=RING_MARKERS)
    ref, info = ws.segment_array(v, opts)
    lab, cinfo = chunked.segment(da.from_array(v, chunks=24), ex, opts)
    assert cinfo.extra["peel_levels"] == info.extra["peel_levels"]
    assert agreement(lab.compute(), ref) >= 0.999
    s = _scores(ref, truth)
    assert s["dice"]["1"] >= 0.98 and s["dice"]["2"] >= 0.98, s


def test_chunked_auto_peel_levels_equal_the_single_array_on_a_solid_pin(ex):
    from segment_families import industrial_part

    v, truth, _ = industrial_part(96, seed=0)
    ref, info = ws.segment_array(v, ws.SegmentOptions())
    lab, cinfo = chunked.segment(da.from_array(v, chunks=48), ex, ws.SegmentOptions())
    np.testing.assert_array_equal(lab.compute(), ref)
    assert cinfo.extra["peel_levels"] == info.extra["peel_levels"]
    assert info.extra["peel_levels"][0] < 0.9 * info.t_objects  # the pin is solid: its own half height


def test_a_last_chunk_thinner_than_the_peel_equals_the_single_array(ex):
    """x in chunks of 21 over 64 voxels: the last is 1 voxel thick. The labels' zarr chunks follow the blocks'
    boundaries (they were the gcd, 1 voxel, before), and the peel's overlap, which merges a block thinner than
    its depth, is brought back to the regions' chunks."""
    from segment_families import industrial_part

    v, truth, _ = industrial_part(64, seed=0)
    ref, _ = ws.segment_array(v, ws.SegmentOptions())
    lab, _ = chunked.segment(da.from_array(v, chunks=(32, 32, 21)), ex, ws.SegmentOptions())
    np.testing.assert_array_equal(lab.compute(), ref)
    labelled = chunked.label_chunks(da.from_array(v > 0.1, chunks=(32, 32, 21)), ex, label=lambda b: b.astype(int),
                                    name="ragged")
    import zarr

    assert zarr.open_array(ex.path_of(labelled.local), mode="r").chunks == (32, 32, 21)


def test_local_levels_are_half_way_to_each_plateau():
    edges = np.linspace(0.0, 1.0, 101)
    regions = np.zeros((4, 10, 10), np.int64)
    volume = np.full(regions.shape, 0.1)  # the envelope's material
    regions[:, :3] = 1
    volume[:, :3] = 0.5
    regions[:, 6:] = 2
    volume[:, 6:] = 0.9
    volume[:, 6, :2] = 0.3  # a few blurred surface voxels do not move the upper quartile
    hist = pl.label_histograms(regions, volume, edges, n=2)
    outside = thresholds.histogram(volume, edges, where=regions == 0)
    levels = pl.local_levels(hist, outside, edges)
    np.testing.assert_allclose(levels[1:], [0.305, 0.505], atol=1e-9)
    assert levels[0] == -np.inf
    out = pl.peel(regions, volume, np.ones(regions.shape, bool), level=levels)
    assert (out[:, 6, :2] == 0).all() and (out[:, 6, 2:] == 2).all() and (out[:, :3] == 1).all()


def test_auto_peel_levels_are_local_for_solid_objects_only():
    """A solid block gets its own half height; a shell round a darker core and an object no thicker than its
    rim keep the objects' threshold."""
    edges = np.linspace(0.0, 1.0, 101)
    regions = np.zeros((24, 24, 40), np.int64)
    volume = np.full(regions.shape, 0.1)  # the envelope's material
    regions[4:20, 4:20, 2:18] = 1  # solid: its plateau 0.9 inside
    volume[4:20, 4:20, 2:18] = 0.9
    regions[4:20, 4:20, 20:36] = 2  # a shell (0.9) round a core as dark as the envelope
    volume[4:20, 4:20, 20:36] = 0.9
    volume[7:17, 7:17, 23:33] = 0.15
    regions[10:13, 10:13, 37:40] = 3  # 3 voxels thick: nothing lies beyond the peel's reach
    volume[10:13, 10:13, 37:40] = 0.9
    env = np.ones(regions.shape, bool)
    env[:, :, :2] = False  # air beside the solid block: no envelope there, so no peel's reach from it
    hist = pl.label_histograms(regions, volume, edges, n=3)
    inside = pl.label_histograms(pl.interior(regions, env), volume, edges, n=3)
    outside = thresholds.histogram(volume, edges, where=regions == 0)
    assert pl.solid_objects(hist, inside, outside, edges).tolist() == [False, True, False, False]
    levels = pl.peel_levels("auto", hist, inside, outside, edges, 0.7)
    np.testing.assert_allclose(levels[1:], [0.505, 0.7, 0.7], atol=1e-9)
    assert levels[0] == -np.inf
    inner = pl.interior(regions, env)
    assert (inner[4:6, 4:20, 2:18] == 0).all()  # the peel's two voxels
    assert (inner[6:18, 6:18, 2] == 1).all()  # towards air the surface is no rim
    half = regions.copy()  # a third of the block beyond the reach: solid; less: not
    assert pl.solid_objects(hist, inside, outside, edges)[1]
    half[6:18, 6:18, 4:16] = 0  # the block hollowed to a 2-voxel shell of 0.9 round the envelope's 0.1
    hist_h = pl.label_histograms(half, volume, edges, n=3)
    inside_h = pl.label_histograms(pl.interior(half, env), volume, edges, n=3)
    assert not pl.solid_objects(hist_h, inside_h, outside, edges)[1]


def test_thin_slabs_give_the_same_markers(ex, monkeypatch):
    """Large slices make thinner slabs (SLAB_BYTES): 2 slices a slab, thinner than the links' reach."""
    v, _ = hand_like(48)
    opts = ws.SegmentOptions(mode="3d")
    ref, _ = ws.segment_array(v, opts)
    monkeypatch.setattr(chunked.executor, "SLAB_BYTES", 2 * 8 * 48 * 48)
    lab, _ = chunked.segment(da.from_array(v, chunks=24), ex, opts)
    lab = lab.compute()
    assert agreement(lab, ref) >= 0.999 and agreement(ref, lab) >= 0.999


def _scores(labels, truth):
    n_t, n_s = int(truth.max()), int(labels.max())
    return labelling.score(labelling.contingency_block(truth, labels, n_truth=n_t, n_labels=n_s))


def test_hand_3d_separates_every_bone_2d_reported(hand):
    v, truth = hand
    # this toy phantom (blur 0.6 voxel, marrow filled almost to the cortex) has a two-class histogram:
    # Otsu's threshold fits it; the default, the upper of three classes, is chosen for the simulator's
    # reconstructions (see test_segment.py's real-chain tests), where it cuts the small bone's shell here
    s3 = _scores(ws.segment_array(v, ws.SegmentOptions(mode="3d", threshold="otsu"))[0], truth)
    assert s3["merged"] == 0 and s3["split"] == 0
    assert s3["min_object_dice"] >= 0.95, s3
    assert len(set(s3["best_match"][str(t)] for t in (2, 3, 4))) == 3
    # the study's slice-by-slice pipeline on bones that touch (no gap): its figures, whatever they are
    v0, truth0 = hand_like(48, gap=0.0)
    s2 = _scores(ws.segment_array(v0, ws.SegmentOptions(mode="2d"))[0], truth0)
    s3_0 = _scores(ws.segment_array(v0, ws.SegmentOptions(mode="3d"))[0], truth0)
    print(f"\nhand gap=1: 3d dice {s3['dice']}\nhand gap=0: 2d {s2}\nhand gap=0: 3d {s3_0}")
    assert s2["truth_objects"] == 3


def test_reconstruction_removes_texture(hand):
    """Closing by reconstruction smooths the trabecular interior and lifts it towards the cortex."""
    v, truth = hand
    grey = morphology.reconstruct_by_erosion(morphology.grey_dilation(v, radius=3), v)
    interior = ndi.binary_erosion(truth >= 2, iterations=2)
    assert grey[interior].std() < 0.8 * v[interior].std()
    assert grey[interior].mean() > v[interior].mean() + 0.002  # 1/mm
    assert np.all(grey >= v)


def test_part_dice_and_thin_wall_connected():
    v, truth = part_like(48)
    labels, _ = ws.segment_array(v, ws.SegmentOptions(mode="3d", markers=RING_MARKERS))
    s = _scores(labels, truth)
    assert s["dice"]["1"] >= 0.98 and s["dice"]["2"] >= 0.98, s
    _, n = ndi.label(labels == 1, structure=ws.FULL_3D)
    assert n == 1


@pytest.mark.parametrize("n", [48, 96])
def test_distance_markers_keep_a_ring_insert_whole(n):
    v, truth = part_like(n)
    s = _scores(ws.segment_array(v, ws.SegmentOptions(markers="auto", peel_level="local"))[0], truth)
    assert s["split"] == 0 and s["dice"]["2"] >= 0.98, s


@pytest.mark.parametrize("n", [48, 96])
def test_without_the_ridge_tolerance_the_lattice_ripple_cuts_the_ring(n):
    """What the tolerance is for: merged only by their height relative to the lower peak (10 %), the ring's
    equal peaks stay apart across saddles 0.53 voxel (96^3) or one voxel (48^3) below them."""
    v, truth = part_like(n)
    s = _scores(ws.segment_array(v, ws.SegmentOptions(markers="auto", peel_level="local", ridge_tolerance=0))[0],
                truth)
    assert s["split"] == 1, s


def test_thresholds_on_known_histograms():
    edges = np.arange(7.0)
    assert thresholds.otsu(np.array([5, 5, 0, 0, 5, 5]), edges) == 3.0  # the middle of the gap
    h = np.array([9, 9, 0, 0, 4, 4, 0, 0, 2, 2], dtype=float)
    lo, hi = thresholds.multi_otsu(h, np.arange(11.0))
    assert 2 <= lo <= 4 and 6 <= hi <= 8
    x = np.linspace(0, 1, 101)
    bimodal = np.exp(-((x - 0.2) / 0.05) ** 2) + 0.5 * np.exp(-((x - 0.7) / 0.05) ** 2)
    assert 0.35 < thresholds.valley(bimodal * 1000, np.linspace(0, 1, 102)) < 0.55
    with pytest.raises(ValueError, match="single mode"):
        thresholds.valley(np.exp(-((x - 0.5) / 0.1) ** 2), np.linspace(0, 1, 102))


def test_table_from_blocks_equals_whole():
    rng = np.random.default_rng(1)
    lab = rng.integers(0, 4, (10, 12, 14))
    vol = rng.random(lab.shape)
    whole = labelling.block_stats(lab, vol, n=3)
    parts = [labelling.block_stats(lab[:4], vol[:4], n=3),
             labelling.block_stats(lab[4:], vol[4:], n=3, origin=(4, 0, 0))]
    combined = labelling.combine_stats(parts)
    for k in whole:
        np.testing.assert_allclose(combined[k], whole[k])
    rows = labelling.label_table(whole, spacing=(0.5, 0.5, 0.5), origin_mm=(1, 2, 3))
    r2 = next(r for r in rows if r["label"] == 2)
    assert r2["voxels"] == (lab == 2).sum() and r2["volume_mm3"] == pytest.approx(0.125 * r2["voxels"])
    np.testing.assert_allclose(r2["centroid_voxels"], np.argwhere(lab == 2).mean(0), atol=1e-3)
    assert r2["mean_intensity"] == pytest.approx(vol[lab == 2].mean())


@pytest.mark.parametrize("n", [5, 3000])  # a table smaller than the block, and one far larger
def test_block_stats_match_each_voxel_counted_by_hand(n):
    rng = np.random.default_rng(2)
    lab = rng.integers(0, 6, (9, 7, 11))
    lab[lab == 4] = 0  # an absent label
    vol = rng.random(lab.shape)
    got = labelling.block_stats(lab, vol, n=n, origin=(3, 0, 5))
    coords = np.argwhere(np.ones(lab.shape, dtype=bool)) + (3, 0, 5)
    for k in range(n + 1):
        at = coords[(lab == k).ravel()]
        assert got["count"][k] == len(at)
        if len(at):
            np.testing.assert_array_equal(got["sum"][k], at.sum(0))
            np.testing.assert_array_equal(got["lo"][k], at.min(0))
            np.testing.assert_array_equal(got["hi"][k], at.max(0))
            assert got["intensity"][k] == pytest.approx(vol[lab == k].sum())
        else:
            assert (got["hi"][k] == -1).all() and (got["lo"][k] == np.iinfo(np.int64).max).all()
    empty = labelling.block_stats(np.zeros((0, 3, 3), dtype=int), np.zeros((0, 3, 3)), n=2)
    assert empty["count"].tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="labels 0..5"):
        labelling.block_stats(lab, vol, n=2)


def test_scores_count_merges_and_splits():
    truth = np.zeros((1, 4, 12), dtype=int)
    truth[0, :, 0:4], truth[0, :, 4:8], truth[0, :, 8:12] = 2, 3, 4
    seg = np.zeros_like(truth)
    seg[0, :, 0:8] = 2  # truth 2 and 3 merged
    seg[0, :2, 8:12], seg[0, 2:, 8:12] = 3, 4  # truth 4 split
    s = labelling.score(labelling.contingency_block(truth, seg, n_truth=4, n_labels=4))
    assert s["merged"] == 2 and s["split"] == 1
    assert s["dice"]["2"] == pytest.approx(2 * 16 / (16 + 32), abs=1e-4)


def test_correction_lut():
    sizes = np.array([10, 50, 9, 8, 7, 6])
    lut = labelling.correction_lut(sizes, merge=[[3, 4]], drop=[5])
    assert lut.tolist() == [0, 1, 2, 3, 3, 1]
    lut = labelling.correction_lut(sizes, keep_largest=2)
    assert lut.tolist() == [0, 1, 2, 3, 1, 1]
    with pytest.raises(ValueError, match=r"corrections.merge\[0\] = \[3, 9\]: label 9 does not exist"):
        labelling.correction_lut(sizes, merge=[[3, 9]])
    with pytest.raises(ValueError, match=r"corrections.drop\[0\] = 7"):
        labelling.correction_lut(sizes, drop=[7])


def test_extent_takes_in_the_marrow_behind_thin_end_caps():
    """The lower threshold closes a cortex whose blurred end caps miss the objects' threshold; the peel
    then puts the surface back at the half height: the whole bone, where the objects' threshold alone
    gives its open tube."""
    v, truth = bone_tube(48)
    new = _scores(ws.segment_array(v, ws.SegmentOptions(min_size=50))[0], truth)
    old = _scores(ws.segment_array(v, ws.SegmentOptions(min_size=50, extent_threshold=None))[0], truth)
    assert new["dice"]["2"] >= 0.97 and new["split"] == 0, new
    assert old["dice"]["2"] < 0.7, old  # the open tube: the shell without its marrow


def test_peel_keeps_faces_towards_air_and_between_objects():
    regions = np.zeros((1, 1, 8), dtype=np.int64)
    regions[0, 0, 1:7] = [2, 2, 2, 3, 3, 3]
    volume = np.full(regions.shape, 0.05, dtype=np.float32)
    envelope = np.zeros(regions.shape, dtype=bool)
    envelope[0, 0, 7] = True  # tissue on the right only; air on the left
    out = pl.peel(regions, volume, envelope, level=0.1, depth=2)
    # two voxels go on the tissue side, none on the air side, none between the objects
    np.testing.assert_array_equal(out[0, 0], [0, 2, 2, 2, 3, 0, 0, 0])


def test_distinct_pairs_matches_numpy():
    rng = np.random.default_rng(3)
    a, b = rng.integers(0, 6, 500), rng.integers(0, 6, 500)
    np.testing.assert_array_equal(chunked.distinct_pairs(a, b), np.unique(np.stack([a, b], 1), axis=0))
    big = np.array([2**40, 5, 2**40]), np.array([1, 2**33, 1])
    np.testing.assert_array_equal(chunked.distinct_pairs(*big), [[5, 2**33], [2**40, 1]])


def test_persist_in_other_chunks_goes_through_the_disk(ex):
    import zarr

    x = da.from_array(np.arange(12 * 20 * 20).reshape(12, 20, 20), chunks=(4, 20, 20))
    y = ex.persist("slabs", x, chunks=(6, 10, 10))
    assert y.chunks == ((6, 6), (10, 10), (10, 10))
    assert zarr.open_array(ex.path_of(y), mode="r").chunks == (2, 10, 10)
    np.testing.assert_array_equal(y.compute(), x.compute())


def test_drop_fragments_per_label_face_connected_and_chunked(ex):
    regions = np.zeros((6, 12, 12), dtype=np.int64)
    regions[1:5, 1:6, 1:6] = 2          # a bone
    regions[1:5, 6:11, 1:6] = 3         # its neighbour, face to face
    regions[2, 7, 7] = 2                # a voxel of 2 inside 3: no face with the rest of 2
    regions[0, 0, 0] = 2                # one hanging by a corner only
    out = pl.drop_fragments(regions, min_size=8)
    assert out[2, 7, 7] == 0 and out[0, 0, 0] == 0
    assert (out[1:5, 1:6, 1:6] == 2).all() and (out == 3).sum() == (regions == 3).sum() - 0
    rng = np.random.default_rng(5)
    noisy = np.where(rng.random((20, 24, 22)) < 0.7, rng.integers(1, 4, (20, 24, 22)), 0)
    ref = pl.drop_fragments(noisy, min_size=5)
    got, sizes = chunked.drop_fragments(da.from_array(noisy, chunks=(7, 8, 9)), ex, min_size=5)
    np.testing.assert_array_equal(got.compute(), ref)
    np.testing.assert_array_equal(sizes, np.bincount(ref.ravel(), minlength=len(sizes)))
