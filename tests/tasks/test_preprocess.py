"""Preprocessing: zingers, bad pixels, rings, beam hardening, deconvolution; the stage end to end."""

import numpy as np
import pytest
from analytic import parallel_sinogram
from ctflow.tasks.kernels.recon import correct, rings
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


# ---------------------------------------------------------------- bad real data

BAD_THETA = np.linspace(0, np.pi, 90, endpoint=False)
DARK, OPEN = 100.0, 10000.0  # counts: the dark level and the open beam above it


def _clean_counts(n_rows=4, n_cols=64):
    """Projections, flats and darks (float32 counts) of a disc over 90 angles, noise-free."""
    paths = parallel_sinogram(BAD_THETA, n_cols, [(0.02, 0.0, 0.0, 24.0, 24.0, 0.0)])
    proj = DARK + OPEN * np.repeat(np.exp(-paths)[:, None, :], n_rows, axis=1)
    flats = np.full((4, n_rows, n_cols), DARK + OPEN)
    darks = np.full((4, n_rows, n_cols), DARK)
    return proj.astype(np.float32), flats.astype(np.float32), darks.astype(np.float32)


BAD_STAGES = """
[workflow]
name = "bad-data"
[stages.clean]
task = "load"
format = "npy"
path = "clean_p.npy"
flats = "clean_f.npy"
darks = "clean_d.npy"
angles = [0.0, 180.0]
[stages.scan]
task = "load"
format = "npy"
path = "bad_p.npy"
flats = "bad_f.npy"
darks = "bad_d.npy"
angles = [0.0, 180.0]
[stages.prep_clean]
task = "preprocess"
input = "clean"
[stages.prep]
task = "preprocess"
input = "scan"
{prep}
"""


def _run_bad(workflow, tmp_path, bad, prep="", name="workflow.toml"):
    """Run the clean and the ``bad`` (projections, flats, darks) scans through load and preprocess.

    ``bad`` None: the files written before (writing them again would change
    their mtime and so the load stages' keys).
    """
    for tag, arrays in (("clean", _clean_counts()), ("bad", bad)) if bad is not None else ():
        for part, arr in zip("pfd", arrays, strict=True):
            np.save(tmp_path / f"{tag}_{part}.npy", arr)
    wf = workflow(BAD_STAGES.format(prep=prep), name=name)
    result = wf.run(scheduler="sync")
    assert result.ok, {k: s.error for k, s in result.stages.items() if s.error}
    return wf, result


def _flat_at_dark(p, f, d):
    f[:, 1, 20] = DARK  # a dead pixel: no gain
    return {"no_gain": 90}, "whose flat is at or below the dark", [(1, 20)]


def _flat_below_dark(p, f, d):
    f[:, 2, 30] = DARK - 10
    return {"no_gain": 90}, "whose flat is at or below the dark", [(2, 30)]


def _above_one(p, f, d):
    p[:10, 0, 3] = DARK + 1.3 * OPEN  # the open beam, 30 % brighter than its flat
    return {"above_one": 10}, "transmissions above one", [(0, 3)]


def _at_zero(p, f, d):
    p[:5, 3, 32] = DARK - 3
    p[5:7, 3, 32] = DARK
    return {"at_zero": 7}, "at or below the dark", []


def _saturated(p, f, d):
    p[:7, 0, 61] = 60000.0  # the open beam at the detector's full scale (saturation below)
    return {"saturated": 7}, "saturated values at 60000 counts", [(0, 61)]


def _nan_projections(p, f, d):
    p[5, 1, 10] = np.nan
    p[6, 2, 11] = np.inf
    p[7, 2, 12] = -np.inf
    return {"non_finite": 3}, "NaN or infinite projection values", [(1, 10), (2, 11), (2, 12)]


def _nan_flats(p, f, d):
    f[0, 0, 50] = np.nan  # one frame of four: the others give the mean
    f[:, 3, 51] = np.nan  # every frame: the pixel has no gain
    return {"non_finite_flat_values": 5, "no_gain": 90}, "in the flats", [(0, 50), (3, 51)]


def _nan_darks(p, f, d):
    d[1, 2, 5] = np.nan
    return {"non_finite_dark_values": 1}, "in the darks", [(2, 5)]


@pytest.mark.parametrize("case", [_flat_at_dark, _flat_below_dark, _above_one, _at_zero, _saturated,
                                  _nan_projections, _nan_flats, _nan_darks], ids=lambda c: c.__name__[1:])
def test_bad_data_is_clipped_counted_and_warned(workflow, tmp_path, case):
    proj, flats, darks = _clean_counts()
    expected, phrase, repaired = case(proj, flats, darks)
    wf, result = _run_bad(workflow, tmp_path, (proj, flats, darks), prep="saturation = 60000")
    m = wf.meta("prep")["metrics"]
    found = {k: v for k, v in m["bad_data"].items() if v}
    assert found == expected
    (line,) = m["warnings"]
    assert phrase in line and line.startswith("bad data: ")
    assert "warnings" not in wf.meta("prep_clean")["metrics"]
    sino = np.asarray(wf.array("prep"))
    clean = np.asarray(wf.array("prep_clean"))
    assert np.isfinite(sino).all()
    for r, c in repaired:  # interpolated from the row's neighbours, or the open beam's zero
        assert np.abs(sino[:, r, c] - clean[:, r, c]).max() < 0.02
    # the run's summary shows the warning line
    from ctflow.summary import lines

    said = lines(wf, result)
    assert said[0] == "warnings:" and any(line.startswith("  WARNING prep: bad data: ") for line in said)


def test_bad_data_counts_are_chunk_invariant(workflow, tmp_path):
    proj, flats, darks = _clean_counts()
    for case in (_flat_at_dark, _above_one, _at_zero, _nan_projections, _nan_flats):
        case(proj, flats, darks)
    prep = 'bad_pixels = { size = 3 }\nzingers = { threshold = 0.1, size = 3 }\nrings = { method = "vo-all", large_size = 31, small_size = 11 }'
    wf, _ = _run_bad(workflow, tmp_path, (proj, flats, darks), prep=prep + "\nrows_per_chunk = 1")
    one, _ = _run_bad(workflow, tmp_path, None, prep=prep + "\nrows_per_chunk = 4", name="one.toml")
    a, b = np.asarray(wf.array("prep")), np.asarray(one.array("prep"))
    assert np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    assert wf.meta("prep")["metrics"]["bad_data"] == one.meta("prep")["metrics"]["bad_data"]
    assert wf.meta("prep")["metrics"]["bad_pixels_in_map"] >= 2  # the dead and the flat-less pixels


def test_saturation_defaults_to_the_integer_type(workflow, tmp_path):
    proj, flats, darks = _clean_counts()
    proj[:4, 0, 2] = 65535
    wf, _ = _run_bad(workflow, tmp_path, tuple(a.astype(np.uint16) for a in (proj, flats, darks)))
    m = wf.meta("prep")["metrics"]
    assert m["saturation_counts"] == 65535 and m["bad_data"]["saturated"] == 4
    assert np.abs(np.asarray(wf.array("prep"))[:4, 0, 2]).max() == 0.0


def test_sinograms_given_as_attenuation_lose_their_nans(workflow, tmp_path):
    proj, flats, darks = _clean_counts()
    proj[3, 1, 7] = np.nan
    wf, _ = _run_bad(workflow, tmp_path, (proj, flats, darks), prep="normalize = false")
    m = wf.meta("prep")["metrics"]
    assert m["bad_data"]["non_finite"] == 1 and "NaN" in m["warnings"][0]
    assert np.isfinite(np.asarray(wf.array("prep"))).all()
