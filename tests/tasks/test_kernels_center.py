"""The rotation centre (tasks/kernels/recon/center.py) on exact line integrals with a known axis.

Phantoms are random ellipses (exact projections, ``analytic.ellipse_projection``) placed about
an axis at a known, fractional detector column; "counts" scans add Poisson noise and a flat
field that is off by a gradient across the detector and a drift over the scan. The bar: the
true centre within 0.5 px, and algotom's ``find_center_vo`` (searching a range that covers the
truth) within 1 px where algotom itself is right.
"""

from __future__ import annotations

import numpy as np
import pytest
from analytic import ellipse_projection
from ctflow.tasks.kernels.acquire import project
from ctflow.tasks.kernels.acquire.phantoms import body
from ctflow.tasks.kernels.recon.center import (
    find_center,
    find_center_pair,
    find_center_vo,
    opposite_views,
)
from ctflow.tasks.kernels.recon.center_cone import find_center_cone

N = 256
HALF = np.arange(180) * np.pi / 180  # 180 deg, one step short of pi


def ellipses(rng, radius, count=6):
    """A large ellipse and ``count`` small ones (some holes), all within ``radius`` of the axis."""
    out = [(1.0, 0.0, 0.0, 0.9 * radius, 0.75 * radius, 10.0)]
    for _ in range(count):
        r = rng.uniform(0.05, 0.25) * radius
        rho, phi = rng.uniform(0, 0.9 * radius - 1.3 * r), rng.uniform(0, 2 * np.pi)
        out.append((rng.uniform(-0.5, 0.8), rho * np.cos(phi), rho * np.sin(phi), r,
                    r * rng.uniform(0.5, 1.0), rng.uniform(0, 180)))
    return out


def scan(fraction, *, seed=0, theta=HALF, radius=None, counts=False, n=N):
    """(sinogram, theta, centre): the axis at ``fraction`` of the width, plus a random part pixel."""
    rng = np.random.default_rng(seed)
    center = fraction * (n - 1) + rng.uniform(-0.5, 0.5)
    radius = 0.9 * min(center, n - 1 - center) if radius is None else radius
    t = np.arange(n) - center
    sino = ellipse_projection(np.asarray(theta)[:, None], t[None, :], ellipses(rng, radius))
    if counts:  # 2e4 counts in the open beam; the flat 15 % off across the detector, drifting 5 %
        sino = sino * (3.0 / sino.max())
        gradient = 1 + 0.15 * np.linspace(-1, 1, n)
        drift = 1 + 0.05 * np.linspace(0, 1, len(theta))
        flat = 2e4 * gradient[None, :] * drift[:, None]
        sino = -np.log(np.clip(rng.poisson(flat * np.exp(-sino)), 1, None) / 2e4)
    return sino, np.asarray(theta), center


def algotom_vo(sino, center):
    calc = pytest.importorskip("algotom.prep.calculation")
    half = sino[: len(HALF)]
    return float(calc.find_center_vo(half, start=center - 20, stop=center + 20, ncore=1))


# ---------------------------------------------------------------- Vo's method


@pytest.mark.parametrize("fraction", [0.5, 0.15, 0.85])
def test_vo_finds_the_axis_anywhere_on_the_detector(fraction):
    sino, theta, center = scan(fraction, seed=1)
    found = find_center_vo(sino, theta)
    assert abs(found - center) < 0.5
    assert abs(found - algotom_vo(sino, center)) < 1.0


@pytest.mark.parametrize("fraction, radius", [(0.4, 0.55 * N), (0.7, 0.45 * N)])
def test_vo_truncated_object(fraction, radius):
    """The object is wider than the field of view on one side."""
    sino, theta, center = scan(fraction, seed=2, radius=radius)
    assert max(sino[:, 0].max(), sino[:, -1].max()) > 0.2 * sino.max()  # truncated
    found = find_center_vo(sino, theta)
    assert abs(found - center) < 0.5
    assert abs(found - algotom_vo(sino, center)) < 1.0


@pytest.mark.parametrize("fraction, radius", [(0.5, None), (0.4, 0.55 * N)])
def test_vo_noise_and_flat_field_errors(fraction, radius):
    sino, theta, center = scan(fraction, seed=3, radius=radius, counts=True)
    assert abs(find_center_vo(sino, theta) - center) < 0.5


@pytest.mark.parametrize("theta", [
    np.arange(90) * np.pi / 90,  # half the angles
    np.arange(181) * np.pi / 180,  # 180 deg plus one step
    np.arange(360) * np.pi / 180,  # 360 deg: the first half turn
    np.sort(HALF + np.random.default_rng(4).uniform(-0.4, 0.4, HALF.size) * np.pi / 180),  # uneven
    0.3 + HALF,  # not starting at zero
], ids=["90-views", "180+1", "360", "uneven", "offset"])
def test_vo_angular_ranges(theta):
    sino, theta, center = scan(0.45, seed=5, theta=theta)
    assert abs(find_center_vo(sino, theta) - center) < 0.5


def test_vo_restricted_range_and_errors():
    sino, theta, center = scan(0.3, seed=6)
    assert abs(find_center_vo(sino, theta, start=center - 10, stop=center + 10) - center) < 0.5
    with pytest.raises(ValueError, match="180 deg"):
        find_center_vo(sino[:120], theta[:120])
    with pytest.raises(ValueError, match=r"179 angles for a sinogram of shape \(180, 100\)"):
        find_center_vo(sino[:, :100], theta[:179])
    with pytest.raises(ValueError, match="start, stop"):
        find_center_vo(sino, theta, start=200, stop=100)


# ---------------------------------------------------------------- the 0/180 pair


@pytest.mark.parametrize("fraction, radius, counts", [
    (0.5, None, False), (0.15, None, False), (0.85, None, False),
    (0.4, 0.55 * N, True), (0.7, 0.45 * N, True),
], ids=["middle", "15%", "85%", "truncated-counts", "truncated-85-counts"])
def test_pair_registers_opposite_views(fraction, radius, counts):
    theta = np.arange(181) * np.pi / 180
    sino, theta, center = scan(fraction, seed=7, theta=theta, radius=radius, counts=counts)
    assert abs(find_center_pair(sino[0], sino[180]) - center) < 0.5
    # 2-D: several rows (here the same row twice) pool their evidence
    assert abs(find_center_pair(np.stack([sino[0]] * 2), np.stack([sino[180]] * 2)) - center) < 0.5


def test_opposite_views():
    assert opposite_views(np.arange(181) * np.pi / 180).tolist() == [[0, 180]]
    assert opposite_views(HALF).shape == (0, 2)
    assert len(opposite_views(np.arange(360) * np.pi / 180)) == 180


# ---------------------------------------------------------------- several rows, cross-checked


def rows_scan(fraction, theta, *, radius=None, n_rows=5):
    """(n_angles, n_rows, n_det) sinograms of different phantoms about one axis, and its centre."""
    rng = np.random.default_rng(8)
    center = fraction * (N - 1) + rng.uniform(-0.5, 0.5)
    radius = 0.9 * min(center, N - 1 - center) if radius is None else radius
    t = np.arange(N) - center
    rows = [ellipse_projection(theta[:, None], t[None, :], ellipses(rng, radius)) for _ in range(n_rows)]
    return np.stack(rows, axis=1), center


def test_find_center_rows_and_pair_agree():
    theta = np.arange(181) * np.pi / 180
    sinos, center = rows_scan(0.35, theta)
    res = find_center(sinos, theta)
    assert abs(res.center - center) < 0.5
    assert res.method == "vo+pair" and res.warning is None
    assert res.confidence == 1.0
    assert len(res.per_row) == 5 and res.rows == (0, 1, 2, 3, 4) and res.spread < 0.5
    assert abs(res.pair - center) < 0.5


def test_find_center_without_opposite_views_and_one_row():
    sinos, center = rows_scan(0.6, HALF, n_rows=2)
    res = find_center(sinos, HALF)
    assert abs(res.center - center) < 0.5 and res.method == "vo" and res.pair is None
    assert res.confidence == 0.75  # the pair check could not be made
    one = find_center(sinos[:, 0], HALF)
    assert one.confidence == 0.75 * 0.75 and one.rows == (0,)


def test_find_center_warns_when_the_pair_disagrees():
    theta = np.arange(181) * np.pi / 180
    sinos, center = rows_scan(0.5, theta, n_rows=3)
    sinos[180] = np.roll(sinos[180], 8, axis=-1)  # the view at 180 deg is off by 8 px (4 px of centre)
    res = find_center(sinos, theta)
    assert abs(res.center - center) < 0.5  # Vo's centre is kept
    assert res.confidence == 0.0 and "disagree" in res.warning


def test_find_center_skips_rows_without_signal():
    sinos, center = rows_scan(0.5, HALF, n_rows=3)
    sinos = np.concatenate([np.zeros_like(sinos[:, :1]), sinos], axis=1)
    res = find_center(sinos, HALF)
    assert res.rows == (1, 2, 3) and abs(res.center - center) < 0.5


def test_find_center_offset_axis_360():
    """A half acquisition (axis at 10 % of the width, the object twice the field of view): Vo's
    half-turn search finds nothing convincing; the opposite views give the centre, with a warning."""
    theta = np.arange(720) * np.pi / 360
    sinos, center = rows_scan(0.1, theta, radius=0.85 * N, n_rows=2)
    res = find_center(sinos, theta)
    assert res.method == "pair" and res.confidence == 0.25
    assert "360 deg" in res.warning and "no convincing minimum" in res.warning
    assert abs(res.center - center) < 0.5


@pytest.mark.parametrize("crop", ["whole", "axis near the right edge"])
def test_real_scans_match_algotom(crop):
    """The bundled real scans (as given, and cropped to 62 % of the width so that the axis sits at
    75-86 % of it and the object is cut off): within 1 px of algotom's Vo centre and of the 0/180
    pair (data/real/reference.json)."""
    from real_data import load_real_scan, minus_log, reference

    ref = reference()
    for name in ("i13_24737", "tomopy_tooth"):
        s = load_real_scan(name)
        cols = slice(None) if crop == "whole" else slice(None, int(0.62 * s["projections"].shape[-1]))
        sinos = minus_log(s["projections"][..., cols], s["flats"][..., cols], s["darks"][..., cols])
        res = find_center(sinos, s["theta_rad"])
        assert abs(res.center - ref[name]["vo_default"]) < 1.0, (name, res)
        assert abs(res.center - ref[name]["pair_least_squares"]) < 1.0, (name, res)
        assert res.method in ("vo", "vo+pair"), (name, res)
        # whole: every row agrees; cropped: most do (a row with little left in view may not)
        assert res.confidence >= (0.75 if crop == "whole" else 0.5), (name, res)


def test_the_centroid_fit_is_off_on_a_real_scan():
    """The centroid fit that find_center replaces is 4.4 px off on scan 24737 (the flat field varies)."""
    from ctflow.tasks.kernels.recon.fbp import find_center as centroid_fit
    from real_data import real_sinogram, reference

    sino, theta = real_sinogram("i13_24737")
    assert abs(centroid_fit(sino, theta) - reference()["i13_24737"]["vo_default"]) > 4
    assert abs(find_center_vo(sino, theta) - reference()["i13_24737"]["vo_default"]) < 0.5


# ---------------------------------------------------------------- fan and cone beam

R_SRC, R_DET = 400.0, 200.0


def beam_scan(kind, offset, *, seed=0, arc=2 * np.pi, n_angles=240, n_det=128, rows=(30, 31, 32, 33)):
    """Exact fan- or cone-beam projections of ellipsoids, the central ray ``offset`` px off the middle."""
    rng = np.random.default_rng(seed)
    n_rows = 64
    fov = 0.4 * n_det * R_SRC / (R_SRC + R_DET)
    bodies = [body(project.ELLIPSOID, centre=(0, 0, 0), sizes=(0.85 * fov, 0.7 * fov, 20.0), weight=0.02)]
    for _ in range(7):
        r = rng.uniform(0.06, 0.18) * fov
        rho, phi = rng.uniform(0, 0.6 * fov), rng.uniform(0, 2 * np.pi)
        centre = (rho * np.cos(phi), rho * np.sin(phi), rng.uniform(-3, 3))
        bodies.append(body(project.ELLIPSOID, centre=centre, sizes=(r, r * rng.uniform(0.6, 1.0), r),
                           weight=rng.uniform(0.01, 0.04)))
    theta = np.arange(n_angles) * arc / n_angles
    center = (n_det - 1) / 2 + offset
    out = project.project_bodies(np.array(bodies), 1, project.CONE if kind == "cone" else project.FAN,
                                 np.cos(theta), np.sin(theta), np.asarray(rows, np.int64), n_det,
                                 (n_rows - 1) / 2, center, 1.0, 1.0, R_SRC, R_DET)[..., 0]
    return out + rng.normal(0, 0.01, out.shape), theta, center, (n_rows - 1) / 2 - rows[0]


@pytest.mark.parametrize("offset", [5.3, -11.7])
def test_cone_full_scan(offset):
    proj, theta, center, center_row = beam_scan("cone", offset, seed=1)
    res = find_center_cone(proj, theta, r_src=R_SRC, r_det=R_DET, center_row=center_row)
    assert abs(res.center - center) < 0.5
    assert res.method == "sharpness" and res.confidence == 0.75 and res.warning is None


def test_cone_short_scan_and_given_range():
    arc = np.pi + 2 * np.arctan(64 / (R_SRC + R_DET)) + 0.05
    proj, theta, center, center_row = beam_scan("cone", 2.2, seed=2, arc=arc, n_angles=200)
    res = find_center_cone(proj, theta, r_src=R_SRC, r_det=R_DET, center_row=center_row)
    assert abs(res.center - center) < 0.5
    assert res.confidence < 0.5 and "short scan" in res.warning  # sharpness barely varies there
    ranged = find_center_cone(proj, theta, r_src=R_SRC, r_det=R_DET, center_row=center_row,
                              start=center - 6, stop=center + 6)
    assert abs(ranged.center - center) < 0.5


def test_fan_rows():
    proj, theta, center, _ = beam_scan("fan", -4.6, seed=3, rows=(20, 32, 44))
    res = find_center_cone(proj, theta, r_src=R_SRC, r_det=R_DET, beam="fan")
    assert abs(res.center - center) < 0.5 and len(res.per_row) == 3 and res.confidence == 1.0
    with pytest.raises(ValueError, match="pick one of"):
        find_center_cone(proj, theta, r_src=R_SRC, r_det=R_DET, beam="parallel")
    with pytest.raises(ValueError, match="central row must lie"):
        find_center_cone(proj, theta, r_src=R_SRC, r_det=R_DET, center_row=10.0)
