"""Half acquisition (360 deg, offset axis) against exact line integrals of analytic phantoms.

Every reconstruction here is compared with one of the same object from a
full-detector scan through the same ctflow back-projector, so the figures do
not depend on the back-projector's image orientation: the phantom is
rasterised in whichever row order that reference matches (:func:`_truth_for`).
"""

import doctest

import numpy as np
import pytest
from analytic import ELLIPSES, ellipse_image, ellipse_projection, scaled
from ctflow.tasks.kernels.recon import halfacq
from ctflow.tasks.kernels.recon.fbp import fbp_parallel, fdk
from ctflow.tasks.kernels.recon.halfacq import (
    axis_side,
    blend_weights,
    displaced_detector_weights,
    find_overlap,
    stitch_half_acquisition,
    weight_displaced_detector,
)

N_DET = 96
N_VIEWS = 360  # over 2 pi: 180 views of each half turn, as the 180 deg reference scan has

# RTK 2.7's DisplacedDetectorImageFilter (itk-rtk) on a 64-column detector, SID 300, SDD 450,
# ProjectionOffsetsX = +20 (the central ray at column 11.5) and +7.3 (at 24.2): the first columns
# of the weights it applies to a projection of ones (its weights are in [0, 2]); recorded on this
# project's machine, rerun live by benchmarks/halfacq.py
RTK_WEIGHTS_OFFSET_20 = [0.0, 0.009307, 0.0370585, 0.082743, 0.145514, 0.2242057, 0.3173547, 0.4232271,
                         0.5398511, 0.6650537, 0.796501, 0.9317428, 1.0682572, 1.203499, 1.3349463, 1.4601488,
                         1.5767729, 1.6826453, 1.7757943, 1.854486, 1.917257, 1.9629415, 1.990693, 2.0, 2.0]
RTK_WEIGHTS_OFFSET_7_3 = [0.0, 0.0020982, 0.0083861, 0.0188399, 0.0334183, 0.0520624, 0.074696, 0.1012258,
                          0.131542, 0.1655186, 0.2030139, 0.2438711, 0.287919, 0.3349728, 0.3848348, 0.4372951,
                          0.4921328, 0.5491167, 0.6080064, 0.6685533, 0.7305015, 0.7935894, 0.8575501, 0.9221134,
                          0.9870061, 1.0519537, 1.1166816, 1.1809161, 1.2443852, 1.3068211, 1.3679595, 1.4275423,
                          1.4853178, 1.5410423, 1.5944808, 1.6454079, 1.6936094, 1.7388825, 1.7810374, 1.8198971,
                          1.855299, 1.8870953, 1.9151539, 1.9393581, 1.9596081, 1.9758208, 1.9879304, 1.9958885,
                          1.9996642, 2.0, 2.0]


def _ellipses(center, n_det=N_DET):
    """The phantom, 0.9 of the radius that the detector's far side reaches."""
    return scaled(ELLIPSES, 0.9 * max(center, n_det - 1 - center))


def _sinogram(theta, n_det, center, ellipses):
    """(n_angles, n_det) exact parallel line integrals, the axis at column ``center``."""
    return ellipse_projection(np.asarray(theta)[:, None], (np.arange(n_det) - center)[None, :], ellipses)


def _truth_for(reference, ellipses):
    """The pixel-averaged phantom in the row order ``reference`` (a ctflow reconstruction) has, and a mask."""
    n = reference.shape[-1]
    img = ellipse_image(n, ellipses)
    c = np.arange(n) - (n - 1) / 2
    mask = c[None] ** 2 + c[:, None] ** 2 < (n / 2 - 2) ** 2
    if _rmse(reference, img[::-1], mask) < _rmse(reference, img, mask):
        img = img[::-1]
    return img, mask


def _rmse(a, b, mask):
    return float(np.sqrt(np.mean((a - b)[mask] ** 2)))


def _full_detector(theta180, n_wide, center180, ellipses, shape):
    """The 180 deg scan of the same object on a detector as wide as the stitched one, reconstructed."""
    sino = _sinogram(theta180, n_wide, center180, ellipses)
    return fbp_parallel(sino[:, None], theta180, center=center180, shape=shape)[0]


@pytest.mark.parametrize("center", [84.3, 90.0, 80.77, 10.7, 5.5, 15.23])
def test_find_overlap_either_side(center):
    theta = np.linspace(0, 2 * np.pi, N_VIEWS, endpoint=False)
    found = find_overlap(_sinogram(theta, N_DET, center, _ellipses(center)), theta)
    assert found.side == ("right" if center > (N_DET - 1) / 2 else "left")
    assert abs(found.center - center) < 0.1
    # the half-pixel convention: the overlap is the width of the shared interval, 2 h
    expected = 2 * (N_DET - 1 - center) if found.side == "right" else 2 * center
    assert found.overlap == pytest.approx(expected, abs=0.2)
    assert found.center == pytest.approx(N_DET - 1 - found.overlap / 2 if found.side == "right"
                                         else found.overlap / 2)
    assert found.confidence > 0.9


def test_find_overlap_with_noise_and_uneven_angles():
    rng = np.random.default_rng(3)
    theta = np.sort(rng.uniform(0, 2 * np.pi, 400))
    theta[0] = 0.0
    sino = _sinogram(theta, N_DET, 83.6, _ellipses(83.6))
    sino += 0.02 * sino.max() * rng.standard_normal(sino.shape)  # the centre's error: sd 0.12 px over seeds
    found = find_overlap(sino, theta)
    assert found.side == "right" and abs(found.center - 83.6) < 0.5 and found.confidence > 0.9


def test_find_overlap_on_a_centred_scan_has_no_confidence():
    theta = np.linspace(0, 2 * np.pi, N_VIEWS, endpoint=False)
    found = find_overlap(_sinogram(theta, N_DET, 47.5, _ellipses(47.5)), theta)
    assert found.confidence < 0.5


def test_centre_convention_is_algotoms(require):
    """algotom counts the shared columns (overlap + 1) and gives the same centre.

    Its rows run from 0 to 360 deg inclusive, so the 360 deg view is appended;
    and it needs noise: its correlation of two strips of air is undefined.
    """
    try:
        from algotom.prep.calculation import find_center_360
    except ImportError:
        find_center_360 = None
    require(find_center_360 is not None, "algotom (the bench extra, which make install installs) is missing")
    rng = np.random.default_rng(7)
    theta = np.linspace(0, 2 * np.pi, N_VIEWS, endpoint=False)
    for center in (84.3, 10.7):
        sino = _sinogram(theta, N_DET, center, _ellipses(center))
        sino += 0.01 * sino.max() * rng.standard_normal(sino.shape)
        ours = find_overlap(sino, theta)
        cor, overlap, side, _ = find_center_360(np.concatenate([sino, sino[:1]]), 10, ncore=1)
        assert side == (1 if ours.side == "right" else 0)
        assert abs(cor - ours.center) < 0.5 and abs(cor - center) < 0.5
        assert overlap == pytest.approx(ours.overlap + 1, abs=1.0)


@pytest.mark.parametrize("center", [84.3, 10.7])
@pytest.mark.parametrize("blend", ["cosine", "linear"])
def test_stitched_rmse_within_1_1_of_a_full_detector_scan(center, blend):
    theta = np.linspace(0, 2 * np.pi, N_VIEWS, endpoint=False)
    ellipses = _ellipses(center)
    sino = _sinogram(theta, N_DET, center, ellipses)
    found = find_overlap(sino, theta)
    s180, theta180, c180 = stitch_half_acquisition(sino[:, None], theta, center=found.center, blend=blend)
    assert s180.shape[0] == theta180.size == N_VIEWS // 2
    n = int(2 * max(center, N_DET - 1 - center))
    ref = _full_detector(theta180, s180.shape[-1], c180, ellipses, (n, n))
    truth, mask = _truth_for(ref, ellipses)
    img = fbp_parallel(s180, theta180, center=c180, shape=(n, n))[0]
    assert _rmse(img, truth, mask) <= 1.1 * _rmse(ref, truth, mask)


@pytest.mark.parametrize("center", [84.0, 84.5, 11.0, 11.5])
def test_stitch_on_the_grid_is_the_full_detector_sinogram(center):
    """With 2 center a whole number the mirrored columns fall on the grid: nothing is resampled."""
    theta = np.linspace(0, 2 * np.pi, N_VIEWS, endpoint=False)
    ellipses = _ellipses(center)
    s180, theta180, c180 = stitch_half_acquisition(_sinogram(theta, N_DET, center, ellipses)[:, None], theta,
                                                   center=center)
    n_wide = N_DET + int(abs(2 * center - (N_DET - 1)))
    assert s180.shape == (N_VIEWS // 2, 1, n_wide)
    assert c180 == (center if center > 47.5 else center + n_wide - N_DET)
    np.testing.assert_allclose(s180[:, 0], _sinogram(theta180, n_wide, c180, ellipses), atol=1e-4 * s180.max())


def test_stitch_uneven_angles_and_a_repeated_end_view():
    rng = np.random.default_rng(5)
    ellipses = _ellipses(84.3)
    uneven = np.linspace(0, 2 * np.pi, N_VIEWS, endpoint=False) + rng.uniform(-0.3, 0.3, N_VIEWS) * 2 * np.pi / N_VIEWS
    uneven[0] = 0.0
    with_end = np.linspace(0, 2 * np.pi, N_VIEWS + 1)  # 0 and 2 pi both (algotom's convention)
    n = 168
    for theta in (uneven, with_end):
        s180, theta180, c180 = stitch_half_acquisition(_sinogram(theta, N_DET, 84.3, ellipses)[:, None], theta,
                                                       center=84.3)
        assert theta180.max() < np.pi
        ref = _full_detector(theta180, s180.shape[-1], c180, ellipses, (n, n))
        truth, mask = _truth_for(ref, ellipses)
        assert _rmse(fbp_parallel(s180, theta180, center=c180, shape=(n, n))[0], truth, mask) \
            <= 1.1 * _rmse(ref, truth, mask)


@pytest.mark.parametrize("center", [84.3, 10.7])
def test_weighted_360_fbp_within_1_1_of_a_full_detector_scan(center):
    theta = np.linspace(0, 2 * np.pi, N_VIEWS, endpoint=False)
    ellipses = _ellipses(center)
    sino = _sinogram(theta, N_DET, center, ellipses)
    q, c_wide = weight_displaced_detector(sino[:, None], theta, center=center)
    assert q.shape[-1] == N_DET + int(abs(2 * center - (N_DET - 1)))
    n = int(2 * max(center, N_DET - 1 - center))
    ref = _full_detector(theta[theta < np.pi], q.shape[-1], c_wide, ellipses, (n, n))
    truth, mask = _truth_for(ref, ellipses)
    img = fbp_parallel(q, theta, center=c_wide, shape=(n, n))[0]
    assert _rmse(img, truth, mask) <= 1.1 * _rmse(ref, truth, mask)


@pytest.mark.parametrize("r_src, r_det", [(0.0, 0.0), (300.0, 150.0), (120.0, 400.0)])
@pytest.mark.parametrize("center", [55.4, 7.0])
def test_weights_share_each_line_between_its_two_rays(center, r_src, r_det):
    """w(u) + w(-u) = 1: in parallel beam u = -u mirrors the line, in fan beam (flat detector) gamma -> -gamma."""
    n_det = 64
    w = displaced_detector_weights(n_det, center, r_src=r_src, r_det=r_det)
    u = np.arange(n_det) - center
    mirrored = np.interp(-u, u, w, left=np.nan, right=np.nan)
    seen = np.isfinite(mirrored)
    np.testing.assert_allclose((w + mirrored)[seen], 1.0, atol=0.02)  # the mirror falls between columns
    np.testing.assert_allclose(w[~seen], 1.0)
    near = 0 if center < n_det / 2 else n_det - 1
    assert w[near] == 0.0 and np.all((w >= 0) & (w <= 1))


def test_weights_match_rtk():
    w = 2 * displaced_detector_weights(64, 31.5 - 20.0, r_src=300.0, r_det=150.0)
    np.testing.assert_allclose(w[:len(RTK_WEIGHTS_OFFSET_20)], RTK_WEIGHTS_OFFSET_20, atol=2e-6)
    np.testing.assert_allclose(w[len(RTK_WEIGHTS_OFFSET_20):], 2.0)
    w = 2 * displaced_detector_weights(64, 31.5 - 7.3, r_src=300.0, r_det=150.0, max_overlap=0.9)
    np.testing.assert_allclose(w[:len(RTK_WEIGHTS_OFFSET_7_3)], RTK_WEIGHTS_OFFSET_7_3, atol=2e-6)
    # the mirrored detector (ProjectionOffsetsX = -20) is the same weights reversed
    np.testing.assert_allclose(2 * displaced_detector_weights(64, 31.5 + 20.0, r_src=300.0, r_det=150.0),
                               np.asarray(2 * displaced_detector_weights(64, 11.5, r_src=300.0, r_det=150.0))[::-1])


def _cone_spheres(theta, n_rows, n_det, spheres, *, r_src, r_det, center):
    """(n_angles, n_rows, n_det) exact cone-beam line integrals through spheres (mu, x, y, z, r)."""
    u = np.arange(n_det) - center
    v = np.arange(n_rows) - (n_rows - 1) / 2
    out = np.zeros((np.size(theta), n_rows, n_det))
    for k, th in enumerate(theta):
        axis_u = np.array([np.cos(th), np.sin(th), 0.0])
        axis_d = np.array([-np.sin(th), np.cos(th), 0.0])
        src = -r_src * axis_d
        pts = r_det * axis_d + u[None, :, None] * axis_u + v[:, None, None] * np.array([0.0, 0.0, 1.0])
        e = pts - src
        e /= np.linalg.norm(e, axis=-1, keepdims=True)
        for mu, x0, y0, z0, r in spheres:
            w = np.array([x0, y0, z0]) - src
            d2 = w @ w - (e @ w) ** 2
            out[k] += np.where(d2 < r * r, 2 * mu * np.sqrt(np.clip(r * r - d2, 0, None)), 0.0)
    return out


def _sphere_image(spheres, shape, pixel, *, flip):
    nz, ny, nx = shape
    s = (np.arange(3) + 0.5) / 3 - 0.5
    img = np.zeros(shape)
    for dz in s:
        for dy in s:
            for dx in s:
                z = ((np.arange(nz) - (nz - 1) / 2 + dz) * pixel)[:, None, None]
                y = ((np.arange(ny) - (ny - 1) / 2 + dy) * pixel)[None, :, None] * (-1 if flip else 1)
                x = ((np.arange(nx) - (nx - 1) / 2 + dx) * pixel)[None, None, :]
                for mu, x0, y0, z0, r in spheres:
                    img += mu * ((x - x0) ** 2 + (y - y0) ** 2 + (z - z0) ** 2 < r * r)
    return img / s.size**3


@pytest.mark.parametrize("center", [55.5, 8.0])
def test_cone_fdk_with_a_displaced_detector_close_to_a_centred_one(center):
    """Against a centred detector as wide as the padded one, reconstructed by the same FDK.

    With ``2 center`` a whole number, as here, a line's two rays fall on
    mirrored columns; otherwise the centred detector's two half turns
    interleave and sample each line twice as finely, which the displaced
    detector cannot, outside its overlap (measured: 1.12x the centred RMSE at
    center 55.4, within radius 40).
    """
    r_src, r_det, n_det, n_rows = 300.0, 150.0, 64, 16
    theta = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    spheres = [(1.0, 0.0, 0.0, 0.0, 28.0), (0.5, 10.0, -8.0, 0.5, 7.0), (-0.4, -12.0, 9.0, -0.5, 5.0)]
    pixel = r_src / (r_src + r_det)  # a voxel one detector pixel wide at the axis
    shape = (4, 110, 110)
    proj = _cone_spheres(theta, n_rows, n_det, spheres, r_src=r_src, r_det=r_det, center=center)
    q, c_wide = weight_displaced_detector(proj, theta, center=center, r_src=r_src, r_det=r_det)
    img = fdk(q, theta, r_src=r_src, r_det=r_det, center=c_wide, shape=shape, pixel=pixel)
    wide = _cone_spheres(theta, n_rows, q.shape[-1], spheres, r_src=r_src, r_det=r_det, center=c_wide)
    ref = fdk(wide, theta, r_src=r_src, r_det=r_det, center=c_wide, shape=shape, pixel=pixel)
    c = np.arange(shape[-1]) - (shape[-1] - 1) / 2
    mask = np.broadcast_to(c[None, :, None] ** 2 + c[None, None, :] ** 2 < 50.0**2, shape)
    truth = min((_sphere_image(spheres, shape, pixel, flip=f) for f in (False, True)),
                key=lambda t: _rmse(ref, t, mask))
    assert _rmse(img, truth, mask) <= 1.1 * _rmse(ref, truth, mask)
    assert _rmse(img, ref, mask) <= 0.5 * _rmse(ref, truth, mask)


def test_bad_input_says_what_is_accepted():
    theta180 = np.linspace(0, np.pi, 180, endpoint=False)
    theta = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    sino = np.ones((360, 1, 64))
    with pytest.raises(ValueError, match=r"cover 180.00 deg; half acquisition needs a 360 deg scan"):
        find_overlap(np.ones((180, 64)), theta180)
    with pytest.raises(ValueError, match=r"cover 350.00 deg; half acquisition needs a 360 deg scan"):
        find_overlap(np.ones((350, 64)), np.radians(np.arange(350.0)))
    with pytest.raises(ValueError, match=r"needs a 360 deg scan"):
        stitch_half_acquisition(np.ones((180, 1, 64)), theta180, center=60.0)
    with pytest.raises(ValueError, match=r"cover 180.00 deg; half acquisition needs a 360 deg scan"):
        weight_displaced_detector(np.ones((180, 1, 64)), theta180, center=60.0)
    with pytest.raises(ValueError, match=r"within 15.75 columns of an edge \(center <= 15.75 or >= 47.25"):
        stitch_half_acquisition(sino, theta, center=31.5)
    with pytest.raises(ValueError, match=r"within 15.75 columns of an edge"):
        displaced_detector_weights(64, 30.0, r_src=300.0, r_det=150.0)
    with pytest.raises(ValueError, match=r"off the detector: half acquisition takes a column in \[0, 63\]"):
        stitch_half_acquisition(sino, theta, center=70.0)
    with pytest.raises(ValueError, match=r"side = 'left', but center = 60 .* near the right edge"):
        stitch_half_acquisition(sino, theta, center=60.0, side="left")
    with pytest.raises(ValueError, match=r"pick one of cosine, linear"):
        stitch_half_acquisition(sino, theta, center=60.0, blend="sine")
    with pytest.raises(ValueError, match=r"expected sinograms of shape \(n_angles, n_slices, n_det\)"):
        stitch_half_acquisition(sino[:, 0], theta, center=60.0)
    with pytest.raises(ValueError, match=r"strictly increasing"):
        find_overlap(np.ones((360, 64)), theta[::-1])
    with pytest.raises(ValueError, match=r"2 <= lo <= hi <= max_overlap \* \(n_det - 1\) = 31.5"):
        find_overlap(np.ones((360, 64)), theta, overlaps=(2, 40))
    with pytest.raises(ValueError, match=r"give both >= 0 for fan or cone beam, or neither"):
        displaced_detector_weights(64, 60.0, r_det=100.0)


def test_blend_and_side_helpers():
    assert axis_side(64, 60.0) == ("right", 3.0) and axis_side(64, 2.5) == ("left", 2.5)
    s = np.linspace(-3, 3, 13)
    for blend in ("cosine", "linear"):
        w = blend_weights(s, 2.0, side="right", blend=blend)
        np.testing.assert_allclose(w + w[::-1], 1.0)
        np.testing.assert_allclose(blend_weights(s, 2.0, side="left", blend=blend), w[::-1])


def test_doctests():
    assert doctest.testmod(halfacq).failed == 0
