"""Thin objects kept whole (:mod:`ctflow.tasks.kernels.segment.thin`): known answers on small masks."""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.kernels.segment import distance, thin
from scipy import ndimage as ndi


def _ball(shape, centre, radius):
    z, y, x = np.indices(shape)
    return (z - centre[0]) ** 2 + (y - centre[1]) ** 2 + (x - centre[2]) ** 2 <= radius ** 2


def _arch(n=48, thickness=2.0):
    """A thin half-cylinder shell (a jaw's arch, a vault's curve), ``thickness`` voxels thick."""
    z, y, x = np.indices((12, n, n)).astype(float)
    r = np.hypot(y - n / 2, x - n / 2)
    return (r <= n / 3) & (r > n / 3 - thickness) & (y >= n / 2) & (z >= 2) & (z < 10)


def _cut(mask, parts=4):
    """``mask``'s voxels in ``parts`` regions by x (as distance markers leave a thin arch)."""
    x = np.indices(mask.shape)[2]
    return np.where(mask, 1 + (x * parts) // mask.shape[2], 0).astype(np.int64)


def test_a_thin_arch_cut_in_four_is_one_object():
    arch = _arch()
    regions = _cut(arch)
    assert len(np.unique(regions[arch])) == 4
    out = thin.join_thin(regions, arch, ridge_tolerance=1.0)
    assert len(np.unique(out[arch])) == 1 and (out[~arch] == 0).all()


def test_the_rule_is_off_with_no_ripple_tolerance():
    arch = _arch()
    regions = _cut(arch)
    assert (thin.join_thin(regions, arch, ridge_tolerance=0.0) == regions).all()


def test_two_touching_balls_keep_their_cut():
    shape = (32, 32, 48)
    a, b = _ball(shape, (16, 16, 14), 8), _ball(shape, (16, 16, 29), 8)
    regions = np.where(a, 1, np.where(b, 2, 0)).astype(np.int64)
    assert (thin.join_thin(regions, a | b, ridge_tolerance=1.0) == regions).all()


def test_a_thin_plate_against_a_thick_ball_is_left_to_the_markers():
    """One component whose distance tops out in the ball: thick, so the plate keeps its own region."""
    shape = (40, 40, 40)
    ball = _ball(shape, (20, 20, 19), 8)
    plate = np.zeros(shape, dtype=bool)
    plate[5:35, 5:35, 10:12] = True
    plate &= ~ball
    regions = np.where(ball, 2, np.where(plate, 1, 0)).astype(np.int64)
    dense = ball | plate
    assert ndi.label(dense, structure=np.ones((3, 3, 3)))[1] == 1
    assert (thin.join_thin(regions, dense, ridge_tolerance=1.0) == regions).all()


def test_two_thin_arches_apart_stay_two_objects():
    arch = np.concatenate([_arch(), _arch()])  # one above the other, four voxels apart
    regions = np.where(arch, _cut(arch) + np.where(np.indices(arch.shape)[0] < 12, 0, 10), 0)
    out = thin.join_thin(regions, arch, ridge_tolerance=1.0)
    low, high = arch.copy(), arch.copy()
    low[12:], high[:12] = False, False
    assert len(np.unique(out[low])) == 1 and len(np.unique(out[high])) == 1
    assert np.unique(out[low])[0] != np.unique(out[high])[0]


@pytest.mark.parametrize("spacing", [None, (1.5, 3.2, 3.2)])
def test_tables_of_blocks_combine_to_the_whole_arrays(spacing):
    arch = _arch()
    regions = _cut(arch)
    parts, k = ndi.label(arch, structure=np.ones((3, 3, 3)))
    limit = thin.thin_limit(1.0, spacing)
    dist = distance.distance_map(arch, cap=limit + 1, spacing=spacing)
    whole = thin.part_table(regions, parts, dist, k=k)
    halves = [thin.part_table(regions[:, :, s], parts[:, :, s], dist[:, :, s], k=k)
              for s in (slice(0, 20), slice(20, None))]
    tops, pairs = thin.combine_part_tables(halves)
    assert np.array_equal(tops, whole[0])
    assert np.array_equal(pairs[np.lexsort(pairs.T[::-1])], whole[1][np.lexsort(whole[1].T[::-1])])
    assert np.array_equal(thin.thin_lut(tops, pairs, n=4, limit=limit), thin.thin_lut(*whole, n=4, limit=limit))


def test_the_limit_is_two_voxels_of_the_coarsest_axis():
    assert thin.thin_limit(1.0) == 2.0
    assert thin.thin_limit(1.0, (1.5, 3.2, 3.2)) == pytest.approx(2 * 3.2 / 1.5)
    assert thin.thin_limit(0.5, (2.0, 1.0, 1.0)) == pytest.approx(2.0)


def test_the_examples_in_the_thin_kernel_hold():
    import doctest

    assert doctest.testmod(thin).failed == 0
