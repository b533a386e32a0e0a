"""Reconstruction against exact line integrals of analytic phantoms (no inverse crime)."""

import numpy as np
import pytest
from analytic import (
    ELLIPSES,
    cone_sphere_projections,
    ellipse_image,
    fan_sinogram,
    parallel_sinogram,
    scaled,
)
from ctflow.tasks.kernels.recon.backproject import parker_weights
from ctflow.tasks.kernels.recon.fbp import fbp_fan, fdk, find_center
from ctflow.tasks.reconstruct import reconstruct_slice

# RMSE of ASTRA 2.5's CPU FBP (ram-lak, linear projector) on the phantom of
# _phantom(256, 360), measured on this project's machine; ASTRA itself is GPL
# and in the bench extra only (see test_against_astra_live for the live check).
ASTRA_RMSE_256_360 = 0.02176


def _phantom(n, k):
    theta = np.linspace(0, np.pi, k, endpoint=False)
    ell = scaled(ELLIPSES, n / 2 * 0.9)
    c = np.arange(n) - (n - 1) / 2
    mask = (c[None] ** 2 + c[:, None] ** 2) < (n / 2 - 2) ** 2
    return theta, parallel_sinogram(theta, n, ell), ellipse_image(n, ell), mask


def _rmse(a, b, mask):
    return float(np.sqrt(np.mean((a - b)[mask] ** 2)))


@pytest.mark.parametrize("algorithm", ["fbp", "gridrec"])
def test_uniform_disc_reconstructs_its_mu(algorithm):
    theta = np.linspace(0, np.pi, 180, endpoint=False)
    sino = parallel_sinogram(theta, 64, [(0.37, 0.0, 0.0, 25.0, 25.0, 0.0)])
    img = reconstruct_slice(sino, theta, algorithm=algorithm)
    assert img.shape == (64, 64) and img.dtype == np.float32
    assert img[22:42, 22:42].mean() == pytest.approx(0.37, rel=2e-3)


@pytest.mark.parametrize("algorithm", ["fbp", "gridrec"])
def test_accuracy_within_1_1_of_astra(algorithm):
    theta, sino, truth, mask = _phantom(256, 360)
    img = reconstruct_slice(sino, theta, algorithm=algorithm)
    assert _rmse(img, truth, mask) <= 1.1 * ASTRA_RMSE_256_360


@pytest.mark.parametrize("window", ["ramp", "shepp-logan", "hann", "butterworth"])
@pytest.mark.parametrize("cutoff", [1.0, 0.5])
def test_gridrec_within_1_05_of_fbp_for_every_window(window, cutoff):
    theta, sino, truth, mask = _phantom(128, 180)
    fbp = _rmse(reconstruct_slice(sino, theta, filter=window, cutoff=cutoff), truth, mask)
    grid = _rmse(reconstruct_slice(sino, theta, algorithm="gridrec", filter=window, cutoff=cutoff), truth, mask)
    assert grid <= 1.05 * fbp


def test_gridrec_threads_give_the_same_image():
    from ctflow.tasks.kernels.recon.gridrec import gridrec

    theta, sino, _, _ = _phantom(64, 90)
    stack = np.stack([sino, 0.5 * sino, sino[:, ::-1]], axis=1)  # three slices: one batch of the plan
    one, two = gridrec(stack, theta, threads=1), gridrec(stack, theta, threads=2)
    np.testing.assert_allclose(one, two, atol=2e-3)  # float32 at the NUFFT tolerance, 1e-3
    np.testing.assert_allclose(one[1], 0.5 * one[0], atol=2e-3)


def test_against_astra_live(require):
    try:
        import astra
    except ImportError:
        astra = None
    require(astra is not None, "astra-toolbox (the bench extra, which make install installs) is missing")
    from recon_peers import astra_fbp

    theta, sino, truth, mask = _phantom(128, 180)
    ref = astra_fbp(sino, theta)
    for algorithm in ("fbp", "gridrec"):
        assert _rmse(reconstruct_slice(sino, theta, algorithm=algorithm), truth, mask) <= 1.1 * _rmse(ref, truth, mask)


def _letter_f(n: int) -> np.ndarray:
    """An image with no symmetry: a capital F in the upper left, so that any flip or turn shows."""
    img = np.zeros((n, n), np.float32)
    a, b = n // 4, n // 16
    img[a:3 * a, a:a + b] = 1.0          # the stem
    img[a:a + b, a:2 * a + b] = 1.0      # the top bar
    img[2 * a - b:2 * a, a:2 * a] = 1.0  # the middle bar
    return img


@pytest.mark.parametrize("beam", ["parallel", "fan"])
def test_orientation_equals_astras(require, beam):
    """ASTRA's forward projection of an image reconstructs to that image as it is: no flip, no turn."""
    try:
        import astra
    except ImportError:
        astra = None
    require(astra is not None, "astra-toolbox (the bench extra, which make install installs) is missing")
    n, r_src, r_det = 96, 400.0, 200.0
    img = _letter_f(n)
    vg = astra.create_vol_geom(n, n)
    if beam == "parallel":
        theta = np.linspace(0, np.pi, 180, endpoint=False)
        pg = astra.create_proj_geom("parallel", 1.0, n, theta)
        proj = astra.create_projector("linear", pg, vg)
    else:  # ASTRA's distances are in its volume's pixels; ctflow's fan kernels take detector pixels
        theta = np.linspace(0, 2 * np.pi, 360, endpoint=False)
        mag = (r_src + r_det) / r_src
        pg = astra.create_proj_geom("fanflat", mag, n, theta, r_src, r_det)
        proj = astra.create_projector("line_fanflat", pg, vg)
    sid, sino = astra.create_sino(img, proj)
    astra.data2d.delete(sid)
    astra.projector.delete(proj)
    if beam == "parallel":
        rec = reconstruct_slice(sino, theta)
    else:
        rec = fbp_fan(sino[:, None], theta, r_src=r_src * mag, r_det=r_det * mag, pixel=1 / mag)[0]
    inner = (np.hypot(*np.meshgrid(np.arange(n) - 47.5, np.arange(n) - 47.5)) < 40)

    def corr(a):
        return float(np.corrcoef(a[inner], img[inner])[0, 1])

    assert corr(rec) > 0.9
    assert corr(rec) > corr(rec[::-1]) + 0.3 and corr(rec) > corr(rec[:, ::-1]) + 0.3


@pytest.mark.parametrize("algorithm", ["fbp", "gridrec"])
def test_cutoff_removes_power_above_it(algorithm):
    theta, sino, _, _ = _phantom(128, 180)

    def high_power(img):
        spec = np.abs(np.fft.fftshift(np.fft.fft2(img))) ** 2
        f = np.fft.fftshift(np.fft.fftfreq(img.shape[0]))
        rho = np.hypot(f[:, None], f[None, :]) / 0.5  # fraction of Nyquist
        return spec[rho > 0.35].sum()

    full = high_power(reconstruct_slice(sino, theta, algorithm=algorithm, filter="shepp-logan", cutoff=1.0))
    low = high_power(reconstruct_slice(sino, theta, algorithm=algorithm, filter="shepp-logan", cutoff=0.3))
    assert low < 0.02 * full


def test_centre_auto_finds_an_offset_axis():
    theta = np.linspace(0, np.pi, 180, endpoint=False)
    sino = parallel_sinogram(theta, 128, scaled(ELLIPSES, 50), center=63.5 + 3.3)
    assert find_center(sino, theta) == pytest.approx(66.8, abs=0.1)
    img = reconstruct_slice(sino, theta, center=find_center(sino, theta))
    truth = ellipse_image(128, scaled(ELLIPSES, 50))
    assert np.abs(img - truth)[40:88, 40:88].mean() < 0.05


def _disc_extent(img, level):
    inside = img > level
    rows, cols = np.nonzero(inside)
    return rows.max() - rows.min() + 1, cols.max() - cols.min() + 1, inside


@pytest.mark.parametrize("arc", ["full", "short"])
def test_fan_beam_disc_is_round_with_the_right_diameter(arc):
    n, r_src, r_det = 96, 300.0, 150.0
    pixel = r_src / (r_src + r_det)  # slice pixel at the axis, in detector pitches
    radius = 20.0 * pixel  # 20 slice pixels
    if arc == "full":
        theta = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    else:
        half_fan = np.arctan((n / 2) / (r_src + r_det))
        theta = np.linspace(0, np.pi + 2 * half_fan + 0.02, 240, endpoint=False)
    sino = fan_sinogram(theta, n, [(1.0, 3.0 * pixel, -5.0 * pixel, radius, radius, 0.0)], r_src=r_src, r_det=r_det)
    img = fbp_fan(sino[:, None], theta, r_src=r_src, r_det=r_det, pixel=pixel)[0]
    h, w, inside = _disc_extent(img, 0.5)
    assert abs(h - 40) <= 1 and abs(w - 40) <= 1
    rows, cols = np.nonzero(inside)
    assert rows.mean() == pytest.approx((n - 1) / 2 + 5, abs=0.5)  # y = -5: below the middle row (row 0 at the largest y)
    assert cols.mean() == pytest.approx((n - 1) / 2 + 3, abs=0.5)
    assert np.median(img[inside]) == pytest.approx(1.0, abs=0.02)


def _fan_stack(n, n_slices, r_src, r_det, theta):
    """Fan sinograms of ``n_slices`` different ellipse phantoms (each slice its own scale and offset)."""
    pixel = r_src / (r_src + r_det)
    slices = []
    for s in range(n_slices):
        ell = [(mu, x0 + 2.0 * s * pixel, y0 - s * pixel, a, b, phi)
               for mu, x0, y0, a, b, phi in scaled(ELLIPSES, (0.6 + 0.04 * s) * n / 2 * pixel)]
        slices.append(fan_sinogram(theta, n, ell, r_src=r_src, r_det=r_det))
    return np.stack(slices, axis=1).astype(np.float32), pixel


@pytest.mark.parametrize("arc", ["full", "short"])
def test_fan_row_path_equals_the_block_path(arc):
    from ctflow.tasks.kernels.recon.backproject import FAN_FUSED_BELOW

    n, r_src, r_det = 80, 220.0, 180.0
    half_fan = np.arctan((n / 2) / (r_src + r_det))
    theta = (np.linspace(0, 2 * np.pi, 200, endpoint=False) if arc == "full"
             else np.linspace(0, np.pi + 2 * half_fan, 150, endpoint=False))
    stack, pixel = _fan_stack(n, FAN_FUSED_BELOW, r_src, r_det, theta)
    kw = dict(r_src=r_src, r_det=r_det, pixel=pixel, shape=(n, n + 6))  # not square: rows and columns apart
    block = fbp_fan(stack, theta, **kw)  # the block kernel, geometry shared by the slices
    alone = np.concatenate([fbp_fan(stack[:, s:s + 1], theta, **kw) for s in range(stack.shape[1])])
    few = fbp_fan(stack[:, :3], theta, **kw)  # the row kernel on a few slices at once
    assert block.shape == alone.shape == (FAN_FUSED_BELOW, n, n + 6)
    assert float(np.abs(block).max()) > 0.5
    # the same operations in the same order: the same bits, so that a volume
    # does not depend on how its slices are blocked
    assert float(np.abs(alone - block).max()) == 0.0
    assert float(np.abs(few - block[:3]).max()) == 0.0
    assert float(np.abs(block[1] - block[0]).max()) > 0.1  # the slices differ: none was swapped


def test_fan_row_path_threads_give_the_same_image():
    n, r_src, r_det = 64, 200.0, 150.0
    theta = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    stack, pixel = _fan_stack(n, 2, r_src, r_det, theta)
    kw = dict(r_src=r_src, r_det=r_det, pixel=pixel)
    one = fbp_fan(stack, theta, **kw)
    for threads in (2, 3):  # bands of rows; 3 does not divide the 64 rows
        np.testing.assert_array_equal(fbp_fan(stack, theta, threads=threads, **kw), one)
    with pytest.raises(ValueError, match="threads = 0"):
        fbp_fan(stack, theta, threads=0, **kw)


@pytest.mark.parametrize("arc", ["full", "short"])
def test_fan_gridrec_within_1_1_of_the_direct_fan_fbp(arc):
    from ctflow.tasks.kernels.recon.filters import FilterSpec
    from ctflow.tasks.kernels.recon.gridrec import gridrec_fan

    n, r_src, r_det = 128, 185.0, 185.0  # a 9.8 degree half fan, as in hand.toml
    pixel = r_src / (r_src + r_det)
    half_fan = np.arctan((n / 2) / (r_src + r_det))
    theta = (np.linspace(0, 2 * np.pi, 360, endpoint=False) if arc == "full"
             else np.linspace(0, np.pi + 2 * half_fan, 220, endpoint=False))
    sino = fan_sinogram(theta, n, scaled(ELLIPSES, n / 2 * 0.9 * pixel), r_src=r_src, r_det=r_det)
    truth = ellipse_image(n, scaled(ELLIPSES, n / 2 * 0.9))
    c = np.arange(n) - (n - 1) / 2
    mask = (c[None] ** 2 + c[:, None] ** 2) < (n / 2 - 2) ** 2
    for spec in (FilterSpec("ramp"), FilterSpec("shepp-logan", 0.3)):
        direct = fbp_fan(sino[:, None], theta, r_src=r_src, r_det=r_det, pixel=pixel, filter=spec)[0]
        fourier = gridrec_fan(sino[:, None], theta, r_src=r_src, r_det=r_det, pixel=pixel, filter=spec)[0]
        assert _rmse(fourier, truth, mask) <= 1.1 * _rmse(direct, truth, mask), spec


def test_rebinning_is_exact_on_a_centred_disc():
    from ctflow.tasks.kernels.recon.rebin import fan_to_parallel

    # a centred disc's parallel projection is the same at every angle: the
    # rebinned sinogram must be that chord, whatever the fan angle of the ray
    n, r_src, r_det, radius = 96, 150.0, 100.0, 20.0
    theta = np.linspace(0, 2 * np.pi, 240, endpoint=False)
    sino = fan_sinogram(theta, n, [(1.0, 0.0, 0.0, radius, radius, 0.0)], r_src=r_src, r_det=r_det)
    par, theta_par, weights, pitch = fan_to_parallel(sino[:, None], theta, r_src=r_src, r_det=r_det)
    assert weights.sum() == pytest.approx(np.pi) and np.all(np.diff(theta_par) > 0)
    t = (np.arange(par.shape[-1]) - (par.shape[-1] - 1) / 2) * pitch
    chord = 2 * np.sqrt(np.clip(radius**2 - t**2, 0, None))
    inner = np.abs(t) < radius - 2 * pitch  # away from the chord's infinite slope at the rim
    assert np.abs(par[:, 0, inner] - chord[inner]).max() < 0.02 * chord.max()


def test_rebinning_refuses_uneven_angles():
    from ctflow.tasks.kernels.recon.rebin import fan_to_parallel

    theta = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    theta[7] += 0.01
    with pytest.raises(ValueError, match="uniformly spaced angles.*use algorithm 'fbp'"):
        fan_to_parallel(np.zeros((60, 1, 16)), theta, r_src=50.0, r_det=50.0)


def test_parker_weights_sum_to_one_over_conjugate_rays():
    gamma = np.linspace(-0.18, 0.18, 19)  # inside the fan (|gamma| < half_fan)
    beta = np.linspace(0, np.pi + 0.4, 200)
    w = parker_weights(beta, gamma, half_fan=0.2)
    for j, g in enumerate(gamma):
        b2 = beta + np.pi - 2 * g
        ok = b2 <= np.pi + 0.4
        w2 = parker_weights(b2[ok], np.array([-g]), half_fan=0.2)[:, 0]
        assert np.allclose(w[ok, j] + w2, 1.0, atol=1e-9)


def test_fdk_sphere_is_round_with_the_right_diameter():
    n, r_src, r_det = 48, 120.0, 80.0
    pixel = r_src / (r_src + r_det)
    radius = 12.0 * pixel  # 12 voxels
    theta = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    proj = cone_sphere_projections(theta, n, n, [(1.0, 0.0, 0.0, 2.0 * pixel, radius)], r_src=r_src, r_det=r_det)
    vol = fdk(proj, theta, r_src=r_src, r_det=r_det, pixel=pixel, shape=(n, n, n))
    inside = vol > 0.5
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        assert abs(int(inside.any(axis=other).sum()) - 24) <= 1
    z = np.nonzero(inside.any(axis=(1, 2)))[0]
    assert z.mean() == pytest.approx((n - 1) / 2 + 2, abs=0.6)
    assert np.median(vol[inside]) == pytest.approx(1.0, abs=0.03)


# ---------------------------------------------------------------- the stage

WORKFLOW = """
[workflow]
name = "recon-test"
chunks = [2, 64, 64]
[stages.scan]
task = "testscan"
n_rows = 4
phantom = "ellipses"
[stages.prep]
task = "preprocess"
input = "scan"
[stages.recon]
task = "reconstruct"
input = "prep"
algorithm = "{algorithm}"
filter = "shepp-logan"
cutoff = 0.5
"""


@pytest.mark.parametrize("algorithm", ["fbp", "gridrec"])
def test_stage_chunked_equals_single_chunk(workflow, algorithm):
    wf = workflow(WORKFLOW.format(algorithm=algorithm))
    assert wf.run(scheduler="sync").ok
    chunked = np.asarray(wf.array("recon"))
    wf1 = workflow(WORKFLOW.format(algorithm=algorithm), name="one.toml", overrides={"recon.slices_per_chunk": 4})
    assert wf1.run(scheduler="sync").ok
    single = np.asarray(wf1.array("recon"))
    assert chunked.shape == (4, 64, 64) and chunked.dtype == np.float32
    np.testing.assert_array_equal(chunked, single)
    group = wf.artifact("recon")
    assert group["volume"].chunks[0] == 2
    ms = group.attrs["ome"]["multiscales"][0]
    assert ms["datasets"][0]["coordinateTransformations"][0]["scale"] == [1.0, 1.0, 1.0]
    meta = wf.meta("recon")
    assert meta["metrics"]["cutoff"] == 0.5


def test_stage_butterworth_order_changes_the_volume(workflow):
    text = WORKFLOW.format(algorithm="fbp").replace('"shepp-logan"', '"butterworth"')
    wf4 = workflow(text, name="order4.toml")
    assert wf4.run(scheduler="sync").ok
    wf8 = workflow(text, name="order8.toml", overrides={"recon.order": 8})
    assert wf8.run(scheduler="sync").ok
    v4, v8 = np.asarray(wf4.array("recon")), np.asarray(wf8.array("recon"))
    assert np.abs(v8 - v4).max() > 1e-3 * np.abs(v4).max()
    assert wf8.meta("recon")["metrics"]["order"] == 8


def test_stage_disc_in_per_mm(workflow):
    wf = workflow("""
    [workflow]
    name = "disc"
    [stages.scan]
    task = "testscan"
    n_rows = 2
    pixel_mm = 0.5
    mu_per_mm = 0.04
    [stages.prep]
    task = "preprocess"
    input = "scan"
    [stages.recon]
    task = "reconstruct"
    input = "prep"
    center = "auto"
    """)
    assert wf.run(scheduler="sync").ok
    vol = np.asarray(wf.array("recon"))
    assert vol[:, 24:40, 24:40].mean() == pytest.approx(0.04, rel=5e-3)
    assert wf.meta("recon")["metrics"]["center_col"] == pytest.approx(31.5, abs=0.05)


def test_cutoff_out_of_range_names_file_stage_and_key(workflow):
    import ctflow

    with pytest.raises(ctflow.CtflowError, match=r"stages\.recon\.cutoff = 1\.7.*\(0, 1\].*Nyquist"):
        workflow(WORKFLOW.format(algorithm="fbp"), overrides={"recon.cutoff": 1.7})


def test_gridrec_on_fan_data_is_refused():
    from ctflow.tasks.reconstruct import reconstruct_slice as rs

    with pytest.raises(ValueError, match="pick 'fbp' or 'gridrec'"):
        rs(np.zeros((4, 8)), np.arange(4.0), algorithm="fdk")


# ---------------------------------------------------------------- bad input: one line each

BAD_SCAN = """
[workflow]
name = "bad"
chunks = [2, 32, 32]
[stages.scan]
task = "testscan"
n_cols = 32
n_rows = 2
n_angles = 24
{scan}
[stages.prep]
task = "preprocess"
input = "scan"
[stages.recon]
task = "reconstruct"
input = "prep"
{recon}
"""

_STEP = 180.0 / 24
BAD_INPUTS = {
    "angles-not-increasing": ("angles_deg = " + str([i * _STEP for i in range(12)][::-1]
                                                     + [i * _STEP for i in range(12, 24)]), "",
                              r"angles: angle 1 \(75\.000 deg\) is below angle 0 .* strictly increasing"),
    "angles-duplicated": ("angles_deg = " + str([0.0] + [i * _STEP for i in range(23)]), "",
                          r"angles: angle 1 \(0\.000 deg\) repeats angle 0; .*without duplicates"),
    "angles-short": ("angles_deg = " + str([i * 6.0 for i in range(24)]), "",
                     r"angles: the angles cover 144\.00 deg; 'fbp' on a parallel-beam scan needs at least 180 deg"),
    "centre-off-detector": ("", "center = 40.0",
                            r"stages\.recon\.center = 40(\.0)?: 40 is outside the detector: a column in \[0, 31\]"),
    "shape-wider-than-detector": ("", "shape = [2, 48, 48]",
                                  r"stages\.recon\.shape = \[2, 48, 48\]: .*wider than the field of view .*"
                                  r"at most 32 voxels across"),
    "shape-taller-than-detector": ("", "shape = [6, 32, 32]",
                                   r"stages\.recon\.shape = \[6, 32, 32\]: .*outside the detector's 0\.\.1; give at most 2 slices"),
}


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_fails_the_stage_with_one_line_naming_the_key(workflow, case):
    scan, recon, pattern = BAD_INPUTS[case]
    wf = workflow(BAD_SCAN.format(scan=scan, recon=recon))
    result = wf.run(scheduler="sync")
    assert result.failed == ["recon"]
    error = result.stages["recon"].error
    assert error.startswith("StageError: workflow.toml: stage 'recon' (reconstruct): ") and "\n" not in error
    import re

    assert re.search(pattern, error), error


def test_bad_input_from_the_cli_is_one_line_and_no_traceback(write_workflow, cli):
    scan, recon, pattern = BAD_INPUTS["centre-off-detector"]
    path = write_workflow(BAD_SCAN.format(scan=scan, recon=recon))
    proc = cli("run", path, "--scheduler", "sync", cwd=path.parent)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("ctflow: ")]
    assert len(lines) == 1 and "outside the detector" in lines[0], proc.stderr
