"""Preprocessing: zingers, bad pixels, rings, beam hardening, deconvolution; the stage end to end."""

import numpy as np
import pytest
from analytic import parallel_sinogram
from ctflow.tasks.kernels import correct, rings
from ctflow.tasks.reconstruct import reconstruct_slice

THETA = np.linspace(0, np.pi, 180, endpoint=False)


def _disc_sino(n=64, radius=25.0, mu=0.02, x0=0.0, y0=0.0):
    return parallel_sinogram(THETA, n, [(mu, x0, y0, radius, radius, 0.0)])


def test_zingers_removed_and_clean_pixels_kept():
    rng = np.random.default_rng(1)
    trans = np.exp(-_disc_sino() * 1.5)  # (K, n) transmission of a disc
    proj = np.repeat(trans[:, None, :], 16, axis=1)  # (K, 16, 64)
    proj = rng.poisson(proj * 1e4) / 1e4
    zing = rng.random(proj.shape) < 0.002
    dirty = proj.copy()
    dirty[zing] *= 1.5 + rng.random(zing.sum())
    out, replaced = correct.remove_zingers(dirty, threshold=0.1, size=3)
    removed = out[zing] != dirty[zing]
    assert removed.mean() >= 0.99
    assert np.abs(out[zing] - proj[zing]).mean() < 0.05
    changed_clean = (out != dirty.astype(np.float32)) & ~zing
    assert changed_clean.sum() <= 0.001 * (~zing).sum()
    assert replaced == int((out != dirty.astype(np.float32)).sum())


def test_bad_pixel_map_and_inpainting():
    flats = np.full((3, 8, 32), 1000.0)
    darks = np.full((3, 8, 32), 50.0)
    flats[:, 3, 10] = 60  # dead
    darks[:, 5, 20] = 900  # hot
    bad = correct.bad_pixel_map(flats, darks, size=3)
    assert set(zip(*np.nonzero(bad), strict=True)) == {(3, 10), (5, 20)}
    proj = np.tile(np.linspace(0, 1, 32), (4, 8, 1)).astype(np.float32)
    proj[:, 3, 10] = 99
    out = correct.inpaint_bad_pixels(proj, bad, size=3)
    assert np.allclose(out[:, 3, 10], np.linspace(0, 1, 32)[10], atol=0.04)


def _radial_profile(img, radius=20):
    n = img.shape[0]
    c = np.arange(n) - (n - 1) / 2
    r = np.hypot(c[None], c[:, None])
    inside = r < radius
    bins = np.round(r[inside]).astype(int)
    return np.bincount(bins, img[inside]) / np.maximum(np.bincount(bins), 1)


# an off-axis disc: a centred one has a sinogram of pure stripes
def _object():
    return _disc_sino(n=96, radius=36.0, mu=0.02, x0=7.0, y0=-5.0)


RING_THETA = np.linspace(0, np.pi, 360, endpoint=False)


def _ring_case(seed: int, n: int = 256):
    """An off-axis disc on an n-column detector with 6 stripes of +-0.05 and noise.

    The standard windows (large 51, small 21 columns) are sized for detectors
    of hundreds to thousands of columns; on a 96-column detector the large
    window spans half the detector and mistakes the object for a stripe, so
    the bar is measured at a realistic width.
    """
    s = n / 96
    sino = parallel_sinogram(RING_THETA, n, [(0.02 / s, 7 * s, -5 * s, 36 * s, 36 * s, 0.0)])
    rng = np.random.default_rng(seed)
    stripes = np.zeros(n)
    stripes[rng.choice(np.arange(int(30 * s), int(66 * s)), 6, replace=False)] = rng.choice([-1, 1], 6) * 0.05
    noisy = sino + stripes[None, :] + 0.002 * rng.standard_normal(sino.shape)
    return sino, noisy, 20 * s


@pytest.mark.parametrize("seed", [2, 3])
@pytest.mark.parametrize("method", ["vo-all", "sorting", "wavelet-fft"])
def test_rings_fall_by_70_percent(method, seed):
    sino, noisy, radius = _ring_case(seed)
    clean = reconstruct_slice(sino, RING_THETA)

    def amplitude(img):
        return float(np.sqrt(np.mean((_radial_profile(img, radius) - _radial_profile(clean, radius))[1:] ** 2)))

    before = amplitude(reconstruct_slice(noisy, RING_THETA))
    fix = {"vo-all": rings.remove_all_stripes, "sorting": rings.remove_stripes_sorting,
           "wavelet-fft": rings.remove_stripes_wavelet_fft}[method]
    after = amplitude(reconstruct_slice(fix(noisy), RING_THETA))
    assert after <= 0.3 * before


def test_dead_stripe_is_interpolated():
    sino = _object()
    dead = sino.copy()
    dead[:, 40] = 0.0
    fixed = rings.remove_dead_stripes(dead, snr=3.0, size=51)
    assert np.abs(fixed[:, 40] - sino[:, 40]).max() < 0.1 * sino[:, 40].max()


def _cupping(img, radius):
    n = img.shape[0]
    c = np.arange(n) - (n - 1) / 2
    r = np.hypot(c[None], c[:, None])
    centre = img[r < 0.2 * radius].mean()
    edge = img[(r > 0.8 * radius) & (r < 0.9 * radius)].mean()
    return (edge - centre) / edge


SPECTRUM = [(30.0, 0.3, 0.060), (50.0, 0.45, 0.028), (80.0, 0.25, 0.018)]  # keV, weight, mu (1/mm)


def _poly_sino(radius=25.0, n=64, pixel_mm=2.0):
    paths = _disc_sino(n=n, radius=radius, mu=1.0) * pixel_mm
    spec = np.asarray(SPECTRUM)
    w = spec[:, 1] / spec[:, 1].sum()
    return -np.log(np.exp(-np.multiply.outer(paths, spec[:, 2])) @ w)


def test_beam_hardening_spectrum_fit_flattens_the_cylinder():
    spec = np.asarray(SPECTRUM)
    measured = _poly_sino()
    mu_ref = 0.028
    m, ideal = correct.spectrum_curve(spec[:, 0], spec[:, 1], spec[:, 2], mu_reference=mu_ref, max_path_mm=130)
    coef = correct.fit_polynomial(m, ideal, order=3)
    before = _cupping(reconstruct_slice(measured, THETA), 25)
    after = _cupping(reconstruct_slice(correct.apply_polynomial(measured, coef), THETA), 25)
    assert before > 0.05
    assert abs(after) <= 0.2 * before


def test_wiener_deconvolution_restores_a_blurred_edge():
    from scipy import ndimage

    img = np.zeros((1, 32, 64), np.float32)
    img[0, 16, 32] = 1.0
    img = ndimage.gaussian_filter(img, (0, 2.5, 2.5))  # a smooth blob the PSF blurs
    blurred = ndimage.gaussian_filter(img, (0, 1.5, 1.5), mode="nearest")
    restored = correct.wiener_deconvolve(blurred, sigma=1.5, noise=1e-3)
    assert np.abs(restored - img)[0, 8:24, 8:56].mean() < 0.3 * np.abs(blurred - img)[0, 8:24, 8:56].mean()


# ---------------------------------------------------------------- the stage

STAGES = """
[workflow]
name = "prep-test"
[stages.scan]
task = "testscan"
n_rows = 6
photons = 20000
zinger_fraction = 0.001
dead_pixels = [[2, 17]]
{scan}
[stages.prep]
task = "preprocess"
input = "scan"
bad_pixels = {{ size = 3 }}
zingers = {{ threshold = 0.1, size = 3 }}
{prep}
[stages.recon]
task = "reconstruct"
input = "prep"
"""


def test_stage_records_steps_and_is_chunk_invariant(workflow):
    text = STAGES.format(scan="", prep='rings = { method = "vo-all", snr = 3.0, large_size = 31, small_size = 11 }')
    wf = workflow(text)
    assert wf.run(scheduler="sync").ok
    m = wf.meta("prep")["metrics"]
    assert m["steps"] == ["normalize", "bad_pixels", "zingers", "rings"]
    assert m["bad_pixels_in_map"] == 1 and m["bad_pixel_values_replaced"] == 90
    truth = np.asarray(wf.artifact("scan")["truth/zingers"][...])
    assert m["zingers_replaced"] >= 0.99 * truth.sum()
    sino = wf.artifact("prep")["sinograms"]
    assert sino.dtype == np.float32 and sino.chunks[1] == 1
    one = workflow(text, name="one.toml", overrides={"prep.rows_per_chunk": 6})
    assert one.run(scheduler="sync").ok
    np.testing.assert_array_equal(np.asarray(wf.array("prep")), np.asarray(one.array("prep")))


def test_stage_beam_hardening_auto_removes_cupping(workflow):
    spectrum = "spectrum = [[30.0, 0.3, 0.060], [50.0, 0.45, 0.028], [80.0, 0.25, 0.018]]\npixel_mm = 2.0\nphotons = 0\nzinger_fraction = 0\nn_rows = 4"
    base = STAGES.replace("photons = 20000\nzinger_fraction = 0.001\ndead_pixels = [[2, 17]]\n", "").replace("n_rows = 6\n", "")
    plain = workflow(base.format(scan=spectrum, prep=""))
    assert plain.run(scheduler="sync").ok
    fixed = workflow(base.format(scan=spectrum, prep='beam_hardening = { method = "polynomial", order = 3 }'),
                     name="bh.toml")
    assert fixed.run(scheduler="sync").ok
    rec = fixed.meta("prep")["metrics"]["beam_hardening"]
    assert rec["source"] == "auto" and len(rec["coefficients"]) == 2
    before = _cupping(np.asarray(plain.array("recon"))[1], 25.6)
    after = _cupping(np.asarray(fixed.array("recon"))[1], 25.6)
    assert before > 0.05
    assert abs(after) <= 0.2 * before
