"""Flat/dark normalisation of bad real data: every kind clipped or replaced, and counted, per detector row."""

import numpy as np
import pytest
from ctflow.tasks.kernels.recon import correct

DARK, OPEN = 100.0, 1000.0


def _scan(n_angles=6, n_rows=3, n_cols=8):
    """A linear ramp of transmissions 0.2-0.9 across the columns, the same in every row and angle."""
    t = np.linspace(0.2, 0.9, n_cols)
    proj = DARK + OPEN * np.broadcast_to(t, (n_angles, n_rows, n_cols)).copy()
    return proj, np.full((n_rows, n_cols), DARK + OPEN), np.full((n_rows, n_cols), DARK), t


def test_clean_data_pass_unchanged():
    proj, flat, dark, t = _scan()
    out, counts = correct.normalize(proj, flat, dark, saturation=4095)
    np.testing.assert_allclose(out, np.broadcast_to(t, out.shape), rtol=1e-6)
    assert all(not c.any() for c in counts.values())


@pytest.mark.parametrize("flat_value", [DARK, DARK - 20, np.nan, 4095.0])
def test_a_pixel_without_gain_is_interpolated_from_its_row(flat_value):
    proj, flat, dark, t = _scan()
    flat[1, 3] = flat_value  # at the dark, below it, unknown, saturated
    out, counts = correct.normalize(proj, flat, dark, saturation=4095)
    np.testing.assert_allclose(out[:, 1, 3], t[3], rtol=1e-5)  # the ramp is linear: interpolation is exact
    assert counts["no_gain"].tolist() == [0, 6, 0]


def test_nan_and_inf_values_are_interpolated_and_counted_per_row():
    proj, flat, dark, t = _scan()
    proj[2, 0, 4] = np.nan
    proj[3, 2, 0] = np.inf  # the first column: the nearest good value
    proj[4, 2, 5] = -np.inf
    out, counts = correct.normalize(proj, flat, dark)
    assert np.isfinite(out).all()
    assert out[2, 0, 4] == pytest.approx(t[4], rel=1e-5)
    assert out[3, 2, 0] == pytest.approx(t[1], rel=1e-5)
    assert counts["non_finite"].tolist() == [1, 0, 2]


def test_saturated_values_are_the_open_beam_and_values_at_the_dark_the_floor():
    proj, flat, dark, _ = _scan()
    proj[0, 0, 2] = 4095
    proj[1, 1, 2] = DARK
    proj[1, 1, 3] = DARK - 7
    out, counts = correct.normalize(proj, flat, dark, saturation=4095)
    assert out[0, 0, 2] == 1.0
    assert out[1, 1, 2] == out[1, 1, 3] == correct.TRANSMISSION_FLOOR
    assert counts["saturated"].tolist() == [1, 0, 0] and counts["at_zero"].tolist() == [0, 2, 0]


def test_transmissions_above_one_are_clipped_only_beyond_the_noise():
    rng = np.random.default_rng(0)
    n_flats, photons = 20, 10000.0
    flats = DARK + rng.poisson(photons, (n_flats, 4, 64)).astype(float)
    darks = np.full((4, 4, 64), DARK)
    ceiling = correct.transmission_ceiling(flats, darks)
    # one frame's noise is 1 % of the open beam: the ceiling sits 4 standard deviations above one
    assert np.median(ceiling) == pytest.approx(1 + 4 * 0.01 * np.sqrt(1 + 1 / n_flats), rel=0.05)
    air = DARK + rng.poisson(photons, (200, 4, 64)).astype(float)
    air[0, 0, :5] = DARK + 1.2 * photons  # a drifting beam, 20 % brighter
    t, _ = correct.normalize(air, flats.mean(axis=0), darks.mean(axis=0))
    noisy_above = int((t > 1).sum())
    out, above = correct.clip_transmission(t.copy(), ceiling)
    assert noisy_above > 0.4 * t.size  # noise puts about half the open beam above one: kept
    assert above.tolist()[0] >= 5 and above.sum() <= 5 + 1e-3 * t.size
    assert (out[0, 0, :5] == 1.0).all()


def test_field_mean_leaves_out_non_finite_frames():
    frames = np.full((4, 2, 3), 10.0)
    frames[0, 0, 0] = np.nan
    frames[1, 0, 0] = 30.0
    frames[:, 1, 2] = np.inf
    mean, left_out = correct.field_mean(frames)
    assert mean[0, 0] == pytest.approx(50 / 3) and np.isnan(mean[1, 2]) and left_out == 5


def test_bad_pixel_map_takes_pixels_without_a_finite_flat():
    flats = np.full((3, 8, 32), 1000.0)
    darks = np.full((3, 8, 32), 50.0)
    flats[:, 2, 5] = np.nan
    darks[0, 4, 4] = np.nan  # one frame: the others give the dark
    bad = correct.bad_pixel_map(flats, darks, size=3)
    assert set(zip(*np.nonzero(bad), strict=True)) == {(2, 5)}


def test_interpolation_reads_no_other_row():
    rng = np.random.default_rng(1)
    data = rng.random((5, 6, 16)).astype(np.float32)
    bad = rng.random(data.shape) < 0.2
    bad[:, 4] = False
    bad[:, 4, 7] = True  # one column at every angle
    bad[:, 5] = True  # a row with nothing good
    whole = correct.interpolate_columns(data.copy(), bad, fill=1.0)
    parts = np.concatenate([correct.interpolate_columns(data[:, r:r + 1].copy(), bad[:, r:r + 1], fill=1.0)
                            for r in range(6)], axis=1)
    np.testing.assert_array_equal(whole, parts)
    assert (whole[:, 5] == 1.0).all() and np.isfinite(whole).all()
    np.testing.assert_allclose(whole[:, 4, 7], 0.5 * (data[:, 4, 6] + data[:, 4, 8]), rtol=1e-6)
    np.testing.assert_array_equal(whole[~bad], data[~bad])


def test_warning_names_every_kind_found():
    line = correct.bad_data_warning({"non_finite": 1, "no_gain": 0, "saturated": 2, "above_one": 3, "at_zero": 4},
                                    saturation=4095, frames={"flats": 5, "darks": 0}, bad_pixels=6)
    assert line == ("bad data: 1 NaN or infinite projection values (interpolated), 5 NaN or infinite values in the "
                    "flats (left out of their mean), 2 saturated values at 4095 counts (set to transmission 1), "
                    "3 transmissions above one beyond the noise (clipped to 1), 4 values at or below the dark "
                    "(clipped to transmission 1e-06), 6 dead or hot pixels in the bad-pixel map (in-painted)")
    assert correct.bad_data_warning(dict.fromkeys(correct.BAD_VALUES, 0)) is None
