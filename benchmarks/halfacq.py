"""Half acquisition (360 deg, offset axis) against a full-detector 180 deg scan, and against algotom.

Sections (``--sections``, all by default):

* ``parallel``: for each seed, a random ellipse phantom scanned over 360 deg
  (``--views``, exact line integrals, ``--noise`` Gaussian noise as a fraction
  of the sinogram's maximum, on the reference scan too) on ``--det`` columns, the axis at a random
  fractional column near a random edge (an overlap of 10-30% of the
  detector). ctflow finds the centre (``find_overlap``), then reconstructs
  through the stitched 180 deg sinogram (``stitch_half_acquisition``) and
  through the weighted 360 deg scan (``weight_displaced_detector``); algotom
  finds it (``find_center_360``, win_width 20, one core; on its own and
  told the side) and stitches
  (``convert_sinogram_360_to_180``, its defaults) on the same sinogram with
  the 360 deg view appended, as its pairing of rows needs. Every sinogram is
  reconstructed by ctflow's ``fbp_parallel``, and its RMSE (inside the
  circle the detector's far side reaches) is divided by that of a
  full-detector 180 deg scan of the same object with the same angular step,
  through the same FBP. Medians over the seeds of the centre error, the RMSE
  ratio and the time (centre finding, and stitching or weighting).
* ``cone``: a 360 deg cone-beam scan of three spheres on a displaced
  detector: ctflow ``weight_displaced_detector`` + ``fdk`` against ``fdk`` of
  a centred detector as wide as the padded one, and RTK's
  ``DisplacedDetectorImageFilter`` + ``FDKConeBeamReconstructionFilter``
  (itk-rtk, one thread) on the same projections; RMSE against the spheres
  (27 samples per voxel), inside radius 40 voxels; the axis at column 55.5
  (``2 center`` whole: a line's two rays on mirrored columns) and 55.4. RTK's
  weights are checked against ctflow's first.

The machine is shared: compare ratios within one run. Needs the bench extra
(algotom, itk-rtk). Run: .venv/bin/python benchmarks/halfacq.py [--seeds 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "tasks"))
from analytic import ellipse_image, ellipse_projection  # noqa: E402
from ctflow.tasks.kernels.recon.fbp import fbp_parallel, fdk  # noqa: E402
from ctflow.tasks.kernels.recon.halfacq import (  # noqa: E402
    displaced_detector_weights,
    find_overlap,
    stitch_half_acquisition,
    weight_displaced_detector,
)
from test_kernels_halfacq import _cone_spheres, _sphere_image  # noqa: E402


def _rmse(a, b, mask) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - b)[mask] ** 2)))


def _phantom(rng, radius: float) -> list:
    """A body of 0.85-0.95 ``radius`` holding six random inserts: (mu, x0, y0, a, b, phi) rows."""
    ell = [(1.0, 0.0, 0.0, radius * rng.uniform(0.85, 0.95), radius * rng.uniform(0.75, 0.9), rng.uniform(0, 180))]
    for _ in range(6):
        r = radius * 0.6 * np.sqrt(rng.uniform())
        phi = rng.uniform(0, 2 * np.pi)
        a, b = radius * rng.uniform(0.04, 0.2, 2)
        ell.append((rng.uniform(-0.5, 0.8), r * np.cos(phi), r * np.sin(phi), a, b, rng.uniform(0, 180)))
    return ell


def _sinogram(theta, n_det, center, ellipses):
    return ellipse_projection(np.asarray(theta)[:, None], (np.arange(n_det) - center)[None, :], ellipses)


def _clock(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` and the seconds it took."""
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t


def parallel(seeds: int, n_det: int, n_views: int, noise: float) -> None:
    from algotom.prep.calculation import find_center_360
    from algotom.prep.conversion import convert_sinogram_360_to_180

    rows = {}

    def add(method, **values):
        for k, v in values.items():
            rows.setdefault(method, {}).setdefault(k, []).append(v)

    theta = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    # warm-up: numba's JIT and imports
    fbp_parallel(np.ones((8, 1, 16), np.float32), np.linspace(0, np.pi, 8, endpoint=False))
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        overlap = rng.uniform(0.1, 0.3) * (n_det - 1)
        right = bool(rng.integers(2))
        center = n_det - 1 - overlap / 2 if right else overlap / 2
        far = max(center, n_det - 1 - center)
        ellipses = _phantom(rng, 0.92 * far)
        sino = _sinogram(theta, n_det, center, ellipses)
        sigma = noise * sino.max()
        sino = sino + sigma * rng.standard_normal(sino.shape)
        n = int(2 * far)
        c = np.arange(n) - (n - 1) / 2
        mask = c[None] ** 2 + c[:, None] ** 2 < (far - 2) ** 2

        # the full-detector 180 deg scan, on the stitched detector's columns
        n_wide = n_det + int(np.floor(abs(2 * center - (n_det - 1)) + 1e-6))
        c180 = center if right else center + n_wide - n_det
        theta180 = theta[: n_views // 2]
        # the same noise per measurement (the 360 deg scan has twice the views)
        full = _sinogram(theta180, n_wide, c180, ellipses) + sigma * rng.standard_normal((theta180.size, n_wide))
        ref = fbp_parallel(full[:, None], theta180, center=c180, shape=(n, n))[0]
        truth = ellipse_image(n, ellipses)
        if _rmse(ref, truth[::-1], mask) < _rmse(ref, truth, mask):  # the back-projector's row order
            truth = truth[::-1]
        e_ref = _rmse(ref, truth, mask)
        add("full-detector 180 deg scan (reference)", err=0.0, rmse=e_ref, ratio=1.0)

        found, t_find = _clock(find_overlap, sino, theta)
        (s180, th180, cs), t_stitch = _clock(stitch_half_acquisition, sino[:, None], theta, center=found.center)
        img = fbp_parallel(s180, th180, center=cs, shape=(n, n))[0]
        add("ctflow find_overlap + stitch_half_acquisition", err=found.center - center, rmse=_rmse(img, truth, mask),
            ratio=_rmse(img, truth, mask) / e_ref, t_find=t_find, t_convert=t_stitch, conf=found.confidence)
        (q, cq), t_weight = _clock(weight_displaced_detector, sino[:, None], theta, center=found.center)
        img = fbp_parallel(q, theta, center=cq, shape=(n, n))[0]
        add("ctflow find_overlap + weight_displaced_detector (360 deg FBP)", err=found.center - center,
            rmse=_rmse(img, truth, mask), ratio=_rmse(img, truth, mask) / e_ref, t_find=t_find, t_convert=t_weight)
        s180, th180, cs = stitch_half_acquisition(sino[:, None], theta, center=center)
        img = fbp_parallel(s180, th180, center=cs, shape=(n, n))[0]
        add("ctflow stitch_half_acquisition, true centre", err=0.0, rmse=_rmse(img, truth, mask),
            ratio=_rmse(img, truth, mask) / e_ref)

        sino_end = np.concatenate([sino, sino[:1]], axis=0).astype(np.float32)
        (cor, *_), t_find = _clock(find_center_360, sino_end, 20, ncore=1)
        (cor_side, *_), t_side = _clock(find_center_360, sino_end, 20, side=int(right), ncore=1)
        for label, cor_used, t_found in (
                ("algotom find_center_360 + convert_sinogram_360_to_180", float(cor), t_find),
                ("algotom find_center_360 (side given) + convert_sinogram_360_to_180", float(cor_side), t_side),
                ("algotom convert_sinogram_360_to_180, true centre", center, float("nan"))):
            (a180, acor), t_conv = _clock(convert_sinogram_360_to_180, sino_end, cor_used)
            a180 = np.asarray(a180)[: n_views // 2]  # rows 0 .. 180 deg inclusive: the last repeats the first
            img = fbp_parallel(a180[:, None], theta180, center=float(acor), shape=(n, n))[0]
            add(label, err=cor_used - center, rmse=_rmse(img, truth, mask), ratio=_rmse(img, truth, mask) / e_ref,
                t_find=t_found, t_convert=t_conv)
        print(f"seed {seed}: axis {'right' if right else 'left'} at {center:.3f}, overlap {overlap:.2f}; "
              f"ctflow {found.center:.3f} (conf {found.confidence:.3f}), algotom {float(cor):.3f}, "
              f"algotom with the side {float(cor_side):.3f}", flush=True)

    print(f"\n## 360 deg half acquisition, {n_det} columns, {n_views} views, noise {noise:g}: medians over "
          f"{seeds} seeds\n")
    print("| method | centre error px (median abs / max abs) | RMSE | RMSE / full-detector 180 deg | "
          "centre s | stitch or weight s |")
    print("|---|---|---|---|---|---|")
    for method, v in rows.items():
        err = np.abs(v["err"])
        print(f"| {method} | {np.median(err):.3f} / {np.max(err):.3f} | {np.median(v['rmse']):.5f} | "
              f"{np.median(v['ratio']):.3f} (max {np.max(v['ratio']):.3f}) | {_median(v, 't_find')} | "
              f"{_median(v, 't_convert')} |")


def _median(values: dict, key: str) -> str:
    m = np.median(values[key]) if key in values else float("nan")
    return f"{m:.4f}" if np.isfinite(m) else "-"


def cone(n_det: int = 64, n_rows: int = 16, n_views: int = 200, center: float = 55.5) -> None:
    import itk
    from itk import RTK as rtk

    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(1)
    r_src, r_det = 300.0, 150.0
    theta = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    spheres = [(1.0, 0.0, 0.0, 0.0, 28.0), (0.5, 10.0, -8.0, 0.5, 7.0), (-0.4, -12.0, 9.0, -0.5, 5.0)]
    pixel = r_src / (r_src + r_det)
    shape = (4, 110, 110)
    proj = _cone_spheres(theta, n_rows, n_det, spheres, r_src=r_src, r_det=r_det, center=center).astype(np.float32)
    image_type = itk.Image[itk.F, 3]

    def geometry():
        g = rtk.ThreeDCircularProjectionGeometry.New()
        for a in np.degrees(theta):  # the central ray at column (n_det - 1) / 2 - offset
            g.AddProjection(r_src, r_src + r_det, float(a), (n_det - 1) / 2 - center, 0.0)
        return g

    def stack(p):
        img = itk.image_from_array(np.ascontiguousarray(p, dtype=np.float32))
        img.SetSpacing([1.0, 1.0, 1.0])
        img.SetOrigin([-(n_det - 1) / 2.0, -(n_rows - 1) / 2.0, 0.0])
        return img

    t = time.perf_counter()
    weigh = rtk.DisplacedDetectorImageFilter[image_type].New()
    weigh.SetInput(stack(np.ones_like(proj)))
    weigh.SetGeometry(geometry())
    weigh.SetPadOnTruncatedSide(False)
    weigh.Update()
    rtk_w = itk.array_from_image(weigh.GetOutput())[0, 0]
    ours = 2 * displaced_detector_weights(n_det, center, r_src=r_src, r_det=r_det)
    print(f"\nRTK's displaced-detector weights against ctflow's (x 2): max difference "
          f"{np.abs(rtk_w - ours).max():.2e} ({time.perf_counter() - t:.1f} s, with RTK's loading on the first call)")

    def rtk_fdk():
        weigh = rtk.DisplacedDetectorImageFilter[image_type].New()
        weigh.SetInput(stack(proj))
        weigh.SetGeometry(geometry())
        src = rtk.ConstantImageSource[image_type].New()
        src.SetOrigin([-(shape[2] - 1) / 2.0 * pixel, -(shape[0] - 1) / 2.0 * pixel, -(shape[1] - 1) / 2.0 * pixel])
        src.SetSpacing([pixel] * 3)
        src.SetSize([shape[2], shape[0], shape[1]])  # RTK (x, y, z) = ctflow (x, z, y)
        src.SetConstant(0.0)
        f = rtk.FDKConeBeamReconstructionFilter[image_type].New()
        f.SetInput(0, src.GetOutput())
        f.SetInput(1, weigh.GetOutput())
        f.SetGeometry(geometry())
        f.Update()
        return itk.array_from_image(f.GetOutput())  # (z_rtk, y_rtk, x) = (y, z, x) of ctflow, up to signs

    def ctflow_fdk():
        q, c_wide = weight_displaced_detector(proj, theta, center=center, r_src=r_src, r_det=r_det)
        return fdk(q, theta, r_src=r_src, r_det=r_det, center=c_wide, shape=shape, pixel=pixel)

    n_wide = n_det + int(np.floor(abs(2 * center - (n_det - 1)) + 1e-6))
    c_wide = center if center > (n_det - 1) / 2 else center + n_wide - n_det
    wide = _cone_spheres(theta, n_rows, n_wide, spheres, r_src=r_src, r_det=r_det, center=c_wide)
    ref = fdk(wide, theta, r_src=r_src, r_det=r_det, center=c_wide, shape=shape, pixel=pixel)
    c = np.arange(shape[-1]) - (shape[-1] - 1) / 2
    mask = np.broadcast_to(c[None, :, None] ** 2 + c[None, None, :] ** 2 < 40.0**2, shape)
    truth = min((_sphere_image(spheres, shape, pixel, flip=f) for f in (False, True)),
                key=lambda t: _rmse(ref, t, mask))
    ctflow_fdk()  # numba's JIT
    results = {}
    for name, fn in (("ctflow weight_displaced_detector + fdk", ctflow_fdk), ("RTK displaced + FDK (1 thread)", rtk_fdk)):
        vol, seconds = _clock(fn)
        if vol.shape != shape:  # RTK's axes: the map that best matches the centred reference
            maps = [np.swapaxes(vol, 0, 1), np.swapaxes(vol, 0, 1)[:, ::-1], np.swapaxes(vol[::-1], 0, 1),
                    np.swapaxes(vol[::-1], 0, 1)[:, ::-1]]
            vol = min(maps, key=lambda m: _rmse(m, ref, mask))
        results[name] = (vol, seconds)
    e_ref = _rmse(ref, truth, mask)
    print(f"\n## cone beam, {n_views} views over 360 deg, {n_rows} x {n_det} displaced detector (axis at column "
          f"{center:g}), {shape} volume\n")
    print("| method | s | RMSE | RMSE / centred detector's | RMSE against the centred reconstruction |")
    print("|---|---|---|---|---|")
    print(f"| ctflow fdk, centred detector of {n_wide} columns (reference) | - | {e_ref:.5f} | 1.000 | - |")
    for name, (vol, seconds) in results.items():
        print(f"| {name} | {seconds:.2f} | {_rmse(vol, truth, mask):.5f} | {_rmse(vol, truth, mask) / e_ref:.3f} | "
              f"{_rmse(vol, ref, mask):.5f} |")
    (ours, _), (theirs, _) = results.values()
    print(f"\nRTK's volume against ctflow's: RMSE {_rmse(theirs, ours, mask):.1e} inside radius 40, "
          f"max difference {np.abs(theirs - ours).max():.4f} anywhere (the phantom's maximum is 1.5)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--det", type=int, default=256, help="detector columns")
    ap.add_argument("--views", type=int, default=720, help="views over 360 deg")
    ap.add_argument("--noise", type=float, default=0.0, help="Gaussian noise, a fraction of the sinogram's maximum")
    ap.add_argument("--sections", default="parallel,cone")
    a = ap.parse_args()
    sections = a.sections.split(",")
    if "parallel" in sections:
        parallel(a.seeds, a.det, a.views, a.noise)
    if "cone" in sections:
        for center in (55.5, 55.4):  # 2 center whole, and not (see test_kernels_halfacq's cone test)
            cone(center=center)


if __name__ == "__main__":
    from _report import recording  # writes docs/benchmarks/halfacq.md from what main() prints

    with recording("halfacq", "Half acquisitions: 360° scans with the axis near an edge"):
        main()
