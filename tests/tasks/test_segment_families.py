"""Sanity of the phantom families (tests/tasks/segment_families.py): seeds, objects, gaps, contacts."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi
from segment_families import industrial_part, sphere_packing, textured_tubes
from skimage.filters import threshold_otsu

N = 64  # small volumes keep these tests fast; the benchmark uses 96^3


def face_pairs(truth: np.ndarray) -> set[tuple[int, int]]:
    """The pairs of object ids (>= 2) that share a voxel face."""
    pairs = set()
    for axis in range(3):
        a = np.moveaxis(truth, axis, 0)
        x, y = a[:-1].ravel(), a[1:].ravel()
        m = (x >= 2) & (y >= 2) & (x != y)
        pairs |= set(zip(np.minimum(x[m], y[m]).tolist(), np.maximum(x[m], y[m]).tolist(), strict=True))
    return pairs


@pytest.mark.parametrize("make", [
    lambda seed: sphere_packing(N, radii=(4, 7), count=20, seed=seed),
    lambda seed: textured_tubes(N, radius=(6, 8), seed=seed),
    lambda seed: industrial_part(N, seed=seed),
], ids=["spheres", "tubes", "industrial"])
def test_deterministic_by_seed(make):
    v0, t0, i0 = make(3)
    v1, t1, i1 = make(3)
    v2, t2, _ = make(4)
    assert v0.dtype == np.float32 and t0.dtype == np.uint32 and v0.shape == t0.shape == (N, N, N)
    assert np.array_equal(v0, v1) and np.array_equal(t0, t1) and i0["blur"] == i1["blur"]
    assert not np.array_equal(v0, v2)
    assert 0.6 <= i0["blur"] <= 1.2


@pytest.mark.parametrize("radii", [(4, 7), (6, 10), (8, 14)])
def test_sphere_packing_grains_touch(radii):
    vol, truth, info = sphere_packing(96, radii=radii, seed=0)
    k = len(info["radii"])
    assert k == 40
    assert sorted(np.unique(truth).tolist()) == [0, *range(2, k + 2)]  # no envelope
    assert np.all((info["radii"] >= radii[0]) & (info["radii"] <= radii[1]))
    # the placed contacts show in the voxels: the grains share faces
    contacts = {tuple(sorted(p)) for p in info["contacts"]}
    assert len(contacts) >= k
    assert len(contacts & face_pairs(truth)) >= 0.9 * len(contacts)
    # overlaps are slight: every grain keeps most of its ball
    balls = 4 / 3 * np.pi * info["radii"] ** 3
    assert np.all(np.bincount(truth.ravel(), minlength=k + 2)[2:] >= 0.85 * balls)
    # and blurred, the thresholded grains fuse into a few clusters
    assert ndi.label(vol > threshold_otsu(vol))[1] <= k // 4


@pytest.mark.parametrize(("count", "tilt", "gap"), [(2, 0, 1.0), (2, 0, 1.5), (2, 30, 2.0), (2, 45, 1.5),
                                                   (3, 0, 1.5), (4, 0, 1.0)])
def test_tubes_narrowest_gap(count, tilt, gap):
    vol, truth, info = textured_tubes(96, count=count, gap=gap, tilt_deg=tilt, seed=1)
    assert sorted(np.unique(truth).tolist()) == [0, 1, *range(2, count + 2)]
    assert truth[0].max() == truth[-1].max() == truth[:, 0].max() == truth[:, :, -1].max() == 0  # air around
    narrowest, at_ends = np.inf, np.inf
    zyx = np.indices(truth.shape).reshape(3, -1).T - info["centre"]
    w = (zyx @ info["axis"]).reshape(truth.shape)
    for a in range(2, count + 2):
        d = ndi.distance_transform_edt(truth != a)  # voxel centres' distance to tube a
        for b in range(a + 1, count + 2):
            narrowest = min(narrowest, d[truth == b].min() - 1)
            at_ends = min(at_ends, d[(truth == b) & (np.abs(w) > 0.4 * info["length"])].min() - 1)
    assert abs(narrowest - gap) <= 0.5 + 1e-9
    assert narrowest == pytest.approx(info["gap_voxels"])
    assert at_ends >= gap + 1  # the gap widens towards the ends


def test_tubes_are_textured_bones_in_tissue():
    vol, truth, info = textured_tubes(N, radius=(6, 8), flare=1.3, seed=2)
    depth = ndi.distance_transform_edt(truth == 2)
    tissue = np.median(vol[ndi.binary_erosion(truth == 1, iterations=2)])
    shell, marrow = vol[(truth == 2) & (depth <= 1)], vol[depth > info["shell"] + 2]
    # a bright shell round a marrow that mostly reads as tissue, with brighter rods in it
    assert np.median(shell) > tissue + 0.4 * info["contrast"]
    assert abs(np.median(marrow) - tissue) < 0.25 * info["contrast"]
    assert np.percentile(marrow, 95) > tissue + 0.2 * info["contrast"]
    # the ends flare: the cross-section near an end is larger than in the middle
    w = ((np.indices(truth.shape).reshape(3, -1).T - info["centre"]) @ info["axis"]).reshape(truth.shape)
    mid = np.count_nonzero((truth == 2) & (np.abs(w) < 1))
    end = np.count_nonzero((truth == 2) & (np.abs(w - 0.45 * info["length"]) < 1))
    assert end > 1.3 * mid


def test_industrial_part_objects():
    vol, truth, info = industrial_part(96, seed=5)
    assert sorted(np.unique(truth).tolist()) == [0, 1, 2]
    # the pin touches the block, and is much denser
    assert face_pairs(np.where(truth == 1, 3, truth)) == {(2, 3)}
    assert np.median(vol[truth == 2]) > 3 * np.median(vol[truth == 1])
    # the bore goes through: air inside the block's hull that is connected to the outside
    hull = ndi.binary_fill_holes(truth > 0)
    assert np.array_equal(hull, truth > 0)
    # the thin wall, in the block's frame: between the pocket and the +x face, 1-2 voxels of metal
    zyx = np.indices(truth.shape).reshape(3, -1).T - (96 - 1) / 2 - info["shift"]
    bx, by, bz = (zyx[:, ::-1] @ info["rotation"]).T  # world (x, y, z) -> block (x, y, z)
    hz, hy, hx = info["half_sizes"]
    wall = (np.abs(by) < 0.5 * hy) & (bz > info["pocket_floor"] + 2) & (bz < hz - 2)
    across = wall & (bx > hx - 6) & (bx <= hx + 1)
    metal = (truth.ravel() == 1) & across
    thickness = ndi.distance_transform_edt(truth == 1).ravel()
    assert metal.sum() > 0.5 * (hy * (hz - info["pocket_floor"]))  # the wall is there, whole
    assert thickness[metal].max() <= 1.5  # and no voxel of it is deeper than the wall is thin
