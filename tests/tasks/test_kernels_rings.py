"""Stripe removal kernels on sinograms with known answers."""

import numpy as np
import pytest
from analytic import ELLIPSES, parallel_sinogram, scaled
from ctflow.tasks.kernels.recon import rings

THETA = np.linspace(0, np.pi, 360, endpoint=False)


def _textured(n: int, seed: int) -> np.ndarray:
    """(360, n) line integrals of the ellipse phantom with 40 small inclusions, peak 2.5, and 1 % noise."""
    rng = np.random.default_rng(seed)
    half = 0.45 * n
    shapes = scaled(ELLIPSES, half)
    for _ in range(40):
        r, phi = half * 0.55 * np.sqrt(rng.random()), 2 * np.pi * rng.random()
        a, b = half * rng.uniform(0.01, 0.06, 2)
        shapes.append((rng.choice([-1, 1]) * 0.1, r * np.cos(phi), r * np.sin(phi), a, b, 30.0))
    sino = parallel_sinogram(THETA, n, shapes)
    sino *= 2.5 / sino.max()
    return sino + 0.01 * rng.standard_normal(sino.shape)


def _smooth(n: int, seed: int) -> np.ndarray:
    """(360, n) line integrals of an off-axis disc, peak about 1, with 1 % noise."""
    rng = np.random.default_rng(seed)
    sino = parallel_sinogram(THETA, n, [(1.0 / (0.7 * n), 0.05 * n, -0.03 * n, 0.35 * n, 0.35 * n, 0.0)])
    return sino + 0.01 * rng.standard_normal(sino.shape)


@pytest.mark.parametrize("noise", [0.0, 0.001])
def test_robust_trend_follows_a_parabola_and_drops_a_stripe_on_its_slope(noise):
    x = np.arange(200, dtype=float)
    parabola = 1e-4 * (x - 80) ** 2 + noise * np.random.default_rng(0).standard_normal(200)
    bumped = parabola.copy()
    bumped[120:135] += 0.05  # 15 columns on the rising flank, about as much as it rises there
    trend = rings._robust_trend(bumped, 25)
    np.testing.assert_allclose(trend, 1e-4 * (x - 80) ** 2, atol=1e-9 + 3 * noise)


@pytest.mark.parametrize("width", [1, 4, 15])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_pure_stripe_on_a_smooth_sinogram_is_removed(width, seed):
    sino = _smooth(256, seed)
    striped = sino.copy()
    striped[:, 150:150 + width] += 0.05
    out = rings.remove_all_stripes(striped)
    residue = np.abs((out - sino).mean(axis=0))
    assert residue[150:150 + width].max() < 0.1 * 0.05
    # columns far from the stripe keep their means to the noise of a column mean (1 % / sqrt(360)),
    # but for the edge of the disc's shadow: a kink in the column means, which no quadratic follows
    far = np.r_[residue[:120], residue[190:]]
    assert np.median(far) < 0.0005
    assert far.max() < 0.03


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_large_step_leaves_a_stripe_free_textured_sinogram(seed):
    """The object's own ridges and valleys in the column means are not stripes: no column moves."""
    sino = _textured(256, seed)
    out = rings.remove_large_stripes(sino)
    change = np.abs((out - sino).mean(axis=0))
    assert change.max() < 0.003  # about five times the noise of a column mean


def test_large_stripe_found_by_every_run_of_angles_only():
    sino = _smooth(256, 0)
    full, half = sino.copy(), sino.copy()
    full[:, 100:112] += 0.1
    half[:180, 100:112] += 0.1  # a gain change halfway through the scan: not one offset at all angles
    assert np.abs(rings.remove_large_stripes(full)[:, 100:112].mean(0) - sino[:, 100:112].mean(0)).max() < 0.005
    moved = rings.remove_large_stripes(half) - half
    assert np.abs(moved[:, 100:112]).max() < 0.01


def test_large_stripe_as_a_gain_on_intensities():
    rng = np.random.default_rng(3)
    intensity = np.exp(-_smooth(256, 3))
    gain = np.ones(256)
    gain[120:135] = 1.08
    out = rings.remove_large_stripes(intensity * gain * (1 + 0.002 * rng.standard_normal(intensity.shape)),
                                     additive=False)
    ratio = out.mean(axis=0) / intensity.mean(axis=0)
    assert np.abs(ratio[120:135] - 1).max() < 0.01
