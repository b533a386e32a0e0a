"""The simulate stage end to end: exact line integrals, cupping, detector defects, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from ctflow.tasks.kernels.acquire import spectrum
from scipy import ndimage

NOISELESS = {"noise": False, "gain_sigma": 0.0, "ring_fraction": 0.0, "dead_fraction": 0.0, "hot_fraction": 0.0,
             "zinger_fraction": 0.0, "photons_per_pixel": 16000.0}


def line_integrals(group) -> np.ndarray:
    """-log of the flat- and dark-corrected projections."""
    proj = group["projections"][...].astype(np.float64)
    flat = group["flats"][...].astype(np.float64).mean(0)
    dark = group["darks"][...].astype(np.float64).mean(0)
    return -np.log((proj - dark) / (flat - dark))


def exact_sphere_chords(geom: dict, theta: np.ndarray, centre_xyz, radius: float) -> np.ndarray:
    """Chord lengths (mm) of a sphere, from the documented geometry alone."""
    n_rows, n_cols = geom["n_rows"], geom["n_cols"]
    pr, pc = geom["pixel_pitch_mm"]
    rows = (np.arange(n_rows) - geom["center_row"]) * pr
    cols = (np.arange(n_cols) - geom["center_col"]) * pc
    cx, cy, cz = centre_xyz
    out = np.zeros((theta.size, n_rows, n_cols))
    for a, t in enumerate(theta):
        u = np.array([math.cos(t), math.sin(t), 0.0])
        d = np.array([-math.sin(t), math.cos(t), 0.0])
        zr, s = np.meshgrid(rows, cols, indexing="ij")
        if geom["type"] == "parallel":
            origin = s[..., None] * u + zr[..., None] * np.array([0, 0, 1.0])
            direction = np.broadcast_to(d, origin.shape)
        else:
            R, D = geom["source_origin_mm"], geom["origin_detector_mm"]
            mag = (R + D) / R
            src = -R * d
            det = D * d + s[..., None] * u
            if geom["type"] == "fan":
                origin = np.broadcast_to(src, det.shape).copy()
                origin[..., 2] = zr / mag
                det = det.copy()
                det[..., 2] = zr / mag
            else:
                origin = np.broadcast_to(src, det.shape)
                det = det + zr[..., None] * np.array([0, 0, 1.0])
            direction = det - origin
            direction = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
        rel = np.array([cx, cy, cz]) - origin
        along = (rel * direction).sum(-1)
        dist2 = (rel**2).sum(-1) - along**2
        out[a] = 2 * np.sqrt(np.clip(radius**2 - dist2, 0, None))
    return out


@pytest.mark.parametrize("geometry", ["parallel", "fan", "cone"])
def test_sphere_matches_exact_line_integrals(run_stage, geometry):
    radius = 1.3
    centre_zyx = (0.25, -0.3, 0.45)
    params = {"phantom": "sphere", "shape": [32, 32, 32], "voxel_size": 0.15, "radius_mm": radius,
              "center_mm": list(centre_zyx), "material": "aluminium", "geometry": geometry, "angles": 12,
              "spectrum": "mono", "energy_kev": 40.0, **NOISELESS}
    if geometry == "cone":
        params["half_cone_deg"] = 4.0
    _, group = run_stage("simulate", params, chunks=(8, 32, 32))
    geom = dict(group.attrs)["geometry"]
    theta = group["angles"][...]
    assert np.all(np.diff(theta) > 0)
    mu = float(spectrum.mu("aluminium", np.array([40.0]))[0])
    expected = mu * exact_sphere_chords(geom, theta, centre_zyx[::-1], radius)
    measured = line_integrals(group)
    assert measured.shape == expected.shape == (12, geom["n_rows"], geom["n_cols"])
    big = expected > 0.1 * expected.max()
    rel = np.abs(measured[big] / expected[big] - 1)
    assert rel.max() < 0.005, rel.max()
    assert np.abs(measured - expected).max() < 0.005 * expected.max()


def _cylinder_profile(run_stage, spectrum_kind, subdir):
    params = {"phantom": "cylinder", "shape": [8, 48, 48], "voxel_size": 0.5, "radius_mm": 10.0, "length_mm": 3.0,
              "material": "aluminium", "geometry": "parallel", "angles": 2, "spectrum": spectrum_kind,
              "kvp": 80.0, "energy_kev": 50.0, **NOISELESS}
    _, group = run_stage("simulate", params, chunks=(8, 48, 48), subdir=subdir)
    geom = dict(group.attrs)["geometry"]
    p = line_integrals(group)[0, geom["n_rows"] // 2]
    s = (np.arange(geom["n_cols"]) - geom["center_col"]) * geom["pixel_pitch_mm"][1]
    length = 2 * np.sqrt(np.clip(10.0**2 - s**2, 0, None))
    inside = length > 2.0
    return p[inside] / length[inside], length[inside]


def test_polychromatic_cylinder_cups_and_monochromatic_does_not(run_stage):
    mono, length = _cylinder_profile(run_stage, "mono", "mono")
    poly, _ = _cylinder_profile(run_stage, "kramers", "poly")
    centre, edge = np.argmax(length), np.argmin(length)
    # monochromatic: -log(I/I0) is proportional to the path length
    assert np.ptp(mono) / mono.mean() < 0.005
    # polychromatic: the beam hardens, so long paths attenuate less per mm (cupping)
    assert poly[centre] < 0.9 * poly[edge]
    assert np.all(np.diff(poly[np.argsort(length)]) < 1e-6)


def test_detector_defect_fractions_match_parameters(run_stage):
    frac = {"dead_fraction": 0.02, "hot_fraction": 0.02, "ring_fraction": 0.05, "zinger_fraction": 0.01}
    params = {"phantom": "sphere", "shape": [32, 64, 64], "radius_mm": 1.0, "geometry": "parallel", "angles": 30,
              "material": "soft_tissue", "photons_per_pixel": 10000.0, "gain_sigma": 0.01, "ring_strength": 0.04,
              "zinger_strength": 0.5, **frac}
    _, group = run_stage("simulate", params)
    proj = group["projections"][...].astype(np.float64)
    flats = group["flats"][...].astype(np.float64)
    darks = group["darks"][...].astype(np.float64)
    n_pix = flats.shape[1] * flats.shape[2]
    dead = np.all(flats == 0, axis=0) & np.all(proj == 0, axis=0)
    hot = np.all(flats == 16383, axis=0) & np.all(darks == 16383, axis=0) & np.all(proj == 16383, axis=0)

    def close(measured, expected, n):
        assert abs(measured - expected) < 4 * math.sqrt(expected * (1 - expected) / n) + 1e-9, (measured, expected)

    close(dead.sum() / n_pix, frac["dead_fraction"], n_pix)
    close(hot.sum() / n_pix, frac["hot_fraction"], n_pix)
    good = ~(dead | hot)
    flat = np.median(flats, axis=0)
    dark = np.median(darks, axis=0)
    # zingers: at least a quarter of full scale above the open beam
    zingers = (proj > flat + 3000) & good
    n = proj.shape[0] * good.sum()
    close(zingers.sum() / n, frac["zinger_fraction"], n)
    # ring pixels: their gain in the projections differs from that in the flats
    ratio = np.ones_like(flat)
    ratio[good] = (np.median(proj, axis=0)[good] - dark[good]) / (flat[good] - dark[good])
    local = ndimage.median_filter(ratio, size=(1, 7), mode="nearest")
    rings = (np.abs(ratio / local - 1) > 0.02) & good
    close(rings.sum() / good.sum(), frac["ring_fraction"], good.sum())
    # per-pixel gain: the spread of the flats beyond photon noise (medians: zingers hit flats too)
    gain = ((flat - dark) / 10000.0)[good]
    spread = math.sqrt(max(0.0, gain.var() - (math.pi / 2) / (10000.0 * flats.shape[0])))
    assert 0.008 < spread < 0.012


@pytest.mark.parametrize("phantom,geometry", [("hand", "fan"), ("hand", "cone"), ("industrial", "parallel")])
def test_chunking_does_not_change_the_bytes(run_stage, phantom, geometry):
    params = {"phantom": phantom, "shape": [24, 32, 32], "geometry": geometry, "angles": 10, "seed": 7}
    _, a = run_stage("simulate", params, chunks=(24, 32, 32), subdir="one")
    _, b = run_stage("simulate", params, chunks=(5, 16, 16), subdir="many", scheduler="threads")
    assert b["projections"].chunks[1] == 5
    for name in ("projections", "flats", "darks", "angles", "truth/labels", "truth/mu", "truth/materials"):
        x, y = a[name][...], b[name][...]
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name


def test_scan_layout_and_metadata(run_stage):
    _, g = run_stage("simulate", {"phantom": "hand", "shape": [16, 32, 32], "geometry": "fan", "angles": 8},
                     chunks=(8, 32, 32))
    geom, scanner = dict(g.attrs)["geometry"], dict(g.attrs)["scanner"]
    assert g["projections"].shape == (8, 16, geom["n_cols"]) and g["projections"].dtype == np.uint16
    assert g["projections"].chunks == (8, 8, geom["n_cols"])
    assert g["flats"].shape[1:] == g["darks"].shape[1:] == (16, geom["n_cols"])
    assert g["truth/labels"].shape == g["truth/mu"].shape == (16, 32, 32)
    assert g["truth/mu"].dtype == np.float32
    assert dict(g.attrs)["ctflow"]["main"] == "projections"
    ms = dict(g["truth"].attrs)["ome"]["multiscales"]
    assert [m["datasets"][0]["path"] for m in ms] == ["mu"]  # one multiscale per group; labels beside it
    assert g["truth/labels"].metadata.dimension_names == ("z", "y", "x")
    assert ms[0]["datasets"][0]["coordinateTransformations"][0]["scale"] == [0.15] * 3
    assert geom["arc_deg"] == 360 and geom["center_col"] == (geom["n_cols"] - 1) / 2
    for key in ("kvp", "photons_per_pixel", "spectrum", "effective_energy_kev", "polychromatic", "materials",
                "mu_water_per_mm"):
        assert key in scanner
    assert abs(sum(w for _, w in scanner["spectrum"]) - 1) < 1e-9


def test_hand_is_the_studys_case():
    from ctflow.tasks.kernels.acquire import phantoms

    ph = phantoms.hand((96, 96, 96), 0.15, seed=3, n_bones=5, gap_voxels=1.5)
    frac, labels, mats = ph.rasterise(0, 96)
    assert set(np.unique(labels)) == {0, 1, 2, 3, 4, 5, 6}
    assert len(ph.arrays["rods"]) > 50 and len(ph.arrays["plates"]) > 10
    # bones 1 and 2 (labels 3 and 4) run 1-2 voxels apart in the middle and diverge at the ends
    bones = ph.arrays["bones"]
    gap = np.abs(bones[2, :, 0] - bones[1, :, 0]) - bones[1, :, 2] - bones[2, :, 2]
    both = (bones[1, :, 2] > 0) & (bones[2, :, 2] > 0)
    mid = slice(40, 56)
    assert 1.0 <= gap[mid].min() <= 2.0
    assert gap[both].max() > 4.0
    k = 48
    a, b = labels[k] == 3, labels[k] == 4
    assert not (ndimage.binary_dilation(a) & b).any()  # separate in 3D truth
    assert (ndimage.binary_dilation(a, iterations=3) & b).any()  # but within a few voxels
    # marrow attenuates within a few per cent of flesh, and flesh itself varies
    mu = frac @ np.array([spectrum.mu(m, np.array([40.0]))[0] for m in ph.channels])
    flesh = mu[ndimage.binary_erosion(labels == 1, iterations=2)]
    marrow = mu[(mats == 2) & (frac[..., 1] == 0) & (frac[..., 0] > 0.95)]
    assert marrow.size > 100
    assert abs(marrow.mean() / flesh.mean() - 1) < 0.05
    assert 0.005 < flesh.std() / flesh.mean() < 0.04
    bone = mu[mats == 3]
    assert bone.mean() > 1.5 * flesh.mean()
