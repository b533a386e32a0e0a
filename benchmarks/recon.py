"""Reconstruction against its peers, side by side in one run (issues 4 and 19).

Sections (``--sections``, all by default):

* ``slices``: one 512^2 parallel-beam slice from 720 angles (exact line
  integrals of an ellipse phantom): ASTRA's CPU FBP, algotom's numba FBP (1
  and 2 threads), ctflow ``fbp`` and ``gridrec`` (1 and 2 finufft threads),
  and the Fourier floor (one finufft type-1 transform of 720 x 1024 points
  onto 512^2, double precision, eps 1e-6); and one 512^2 fan-beam slice of
  the same phantom (720 views over 360 deg, a 10 deg half fan, as in
  ``blocks``) through ctflow's direct fan ``fbp`` on 1 and 2 threads. Median
  time, RMSE inside the reconstruction circle against the pixel-averaged
  phantom, ratios to ASTRA; then the fan slice against algotom's parallel
  slice, thread count for thread count.
* ``blocks``: the time per slice in a block of 32 slices (the stage's unit of
  work): algotom (1 thread) on 32 parallel sinograms, ctflow ``fbp`` parallel
  and fan, ``gridrec`` parallel and fan; and the fan slice's RMSE (720 views
  over 360 deg, a 10 deg half fan) of the direct fan FBP and of gridrec's
  rebinning.
* ``fdk``: a 96^3 cone-beam volume from 240 views of two spheres: RTK's CPU
  FDK (itk-rtk) against ctflow ``fdk``, one thread each, and their RMSE
  against the spheres (8 samples per voxel).
* ``volumes``: the whole reconstruct stage of hand.toml (256^3, 720 fan
  views) and of large.toml (512^3), per algorithm, on a LocalCluster of 2
  workers (median of ``--repeat``; the cluster's start excluded), with the RMSE
  against the simulated attenuation; the peers' time for the same work is
  their slice time (from ``slices``, the same slice size) times the number
  of slices. Scanning and preprocessing run once, before the timings.

* ``real``: the bundled real scans (data/real/: Diamond I13-2 scan 24737,
  TomoPy's tooth), each as given, with its detector cropped on one side (the
  axis far from the middle) and with every other angle: the rotation centre
  by ctflow's ``center = "auto"`` (kernels/recon/axis.py), algotom's
  ``find_center_vo`` (its default search, and told where to look) and
  algotom's 0/180 phase correlation; then the slice at ctflow's centre by
  ctflow ``fbp``, algotom's FBP and ASTRA's CPU FBP (the sinogram shifted so
  the centre is ASTRA's), their times, and their correlations inside the
  scanned circle, as is and flipped.

Every section interleaves its methods repeat by repeat; the machine is shared,
so compare ratios within one run. Needs the bench extra (astra-toolbox,
algotom, itk-rtk). Run: .venv/bin/python benchmarks/recon.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "tasks"))
from analytic import (  # noqa: E402
    ELLIPSES,
    cone_sphere_projections,
    ellipse_image,
    fan_sinogram,
    parallel_sinogram,
    scaled,
)
from ctflow.tasks.kernels.recon.fbp import fbp_fan, fbp_parallel, fdk  # noqa: E402
from ctflow.tasks.kernels.recon.gridrec import gridrec, gridrec_fan  # noqa: E402
from recon_peers import astra_fbp  # noqa: E402


def timed(runs: dict, repeat: int) -> dict:
    """{name: (median seconds, last result)}, the methods interleaved repeat by repeat."""
    results, times = {}, {}
    for name, fn in list(runs.items()):
        try:
            results[name] = fn()  # warm-up: numba JIT, plans, imports
        except ImportError as e:
            print(f"{name}: skipped ({e})")
            runs.pop(name)
    for _ in range(repeat):
        for name, fn in runs.items():
            t = time.perf_counter()
            results[name] = fn()
            times.setdefault(name, []).append(time.perf_counter() - t)
    return {name: (float(np.median(times[name])), results[name]) for name in runs}


def _disc_mask(n: int) -> np.ndarray:
    c = np.arange(n) - (n - 1) / 2
    return (c[None] ** 2 + c[:, None] ** 2) < (n / 2 - 2) ** 2


def _rmse(img, truth, mask) -> float:
    return float(np.sqrt(np.mean((np.asarray(img) - truth)[mask] ** 2)))


# ---------------------------------------------------------------- peers

def algotom_fbp(sino: np.ndarray, theta: np.ndarray, *, ncore: int) -> np.ndarray:
    """algotom's CPU FBP (ramp, no smoothing window) on ``ncore`` threads.

    ``ncore`` alone sets only the threads of algotom's filtering of a stack; its
    back-projection is a numba ``prange`` over the angles on numba's threads,
    so those are set to ``ncore`` too (and restored).
    """
    import numba
    from algotom.rec.reconstruction import fbp_reconstruction

    before = numba.get_num_threads()
    numba.set_num_threads(min(ncore, numba.config.NUMBA_NUM_THREADS))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = fbp_reconstruction(np.array(sino, dtype=np.float32), (sino.shape[-1] - 1) / 2.0, angles=theta,
                                     apply_log=False, gpu=False, ncore=ncore, filter_name=None, ratio=None)
    finally:
        numba.set_num_threads(before)
    return out


def _orient(img: np.ndarray, truth: np.ndarray, mask: np.ndarray):
    """The flip or transpose (of 8) that maps a peer's axes onto ctflow's, favouring the peer."""
    cands = {"id": lambda m: m, "ud": lambda m: m[..., ::-1, :], "lr": lambda m: m[..., ::-1],
             "T": lambda m: np.swapaxes(m, -1, -2), "rot180": lambda m: m[..., ::-1, ::-1],
             "T-ud": lambda m: np.swapaxes(m, -1, -2)[..., ::-1, :], "T-lr": lambda m: np.swapaxes(m, -1, -2)[..., ::-1],
             "T-rot180": lambda m: np.swapaxes(m, -1, -2)[..., ::-1, ::-1]}
    name = min(cands, key=lambda k: _rmse(cands[k](img if img.ndim == 2 else img[0]), truth, mask))
    return cands[name]


def _fan_case(n: int, k: int):
    """An n^2 fan slice: k views over 360 deg, a 10 deg half fan over the phantom's circle, as hand.toml's.

    Returns the views, the sinogram (k, n_det) float32, its column count and
    the keywords of :func:`fbp_fan` (lengths in detector pixels).
    """
    half_fan = np.radians(10.0)
    r_src = (n / 2) / np.sin(half_fan) / 2  # source to axis, detector pixels (magnification 2)
    r_det = r_src
    pixel = r_src / (r_src + r_det)
    theta = np.linspace(0, 2 * np.pi, k, endpoint=False)
    n_det = 2 * int(np.ceil((r_src + r_det) * np.tan(np.arcsin(0.5 * n * pixel / r_src)) + 1))
    fan = fan_sinogram(theta, n_det, scaled(ELLIPSES, n / 2 * 0.9 * pixel), r_src=r_src, r_det=r_det)
    return theta, fan.astype(np.float32), n_det, dict(r_src=r_src, r_det=r_det, pixel=pixel, shape=(n, n))


# ---------------------------------------------------------------- sections

def slices(repeat: int, n: int = 512, k: int = 720) -> dict:
    import finufft

    theta = np.linspace(0, np.pi, k, endpoint=False)
    ell = scaled(ELLIPSES, n / 2 * 0.9)
    sino = parallel_sinogram(theta, n, ell).astype(np.float32)
    truth, mask = ellipse_image(n, ell), _disc_mask(n)
    one = sino[:, None]
    rng = np.random.default_rng(0)
    pts = rng.uniform(-np.pi, np.pi, (2, k * 2 * n))
    strengths = rng.standard_normal(k * 2 * n) + 0j
    orient = _orient(algotom_fbp(sino, theta, ncore=1), truth, mask)
    theta_fan, fan, _, fan_kw = _fan_case(n, k)
    fan_one = fan[:, None]
    runs = {
        "astra cpu fbp": lambda: astra_fbp(sino, theta),
        "algotom fbp 1 thread": lambda: orient(algotom_fbp(sino, theta, ncore=1)),
        "algotom fbp 2 threads": lambda: orient(algotom_fbp(sino, theta, ncore=2)),
        "ctflow fbp": lambda: fbp_parallel(one, theta)[0],
        "ctflow gridrec 1 thread": lambda: gridrec(one, theta, threads=1)[0],
        "ctflow gridrec 2 threads": lambda: gridrec(one, theta, threads=2)[0],
        "ctflow fbp, fan slice, 1 thread": lambda: fbp_fan(fan_one, theta_fan, threads=1, **fan_kw)[0],
        "ctflow fbp, fan slice, 2 threads": lambda: fbp_fan(fan_one, theta_fan, threads=2, **fan_kw)[0],
        "finufft type-1 (floor)": lambda: finufft.nufft2d1(pts[0], pts[1], strengths, (n, n), eps=1e-6, nthreads=1),
    }
    res = timed(runs, repeat)
    ref_t, ref_img = res["astra cpu fbp"]
    ref_r = _rmse(ref_img, truth, mask)
    print(f"\n## one {n}^2 parallel-beam slice, {k} angles (median of {repeat})\n")
    print("| method | time s | t / ASTRA | RMSE | RMSE / ASTRA |")
    print("|---|---|---|---|---|")
    for name, (t, img) in res.items():
        floor = "floor" in name
        r = "" if floor else f"{_rmse(img, truth, mask):.5f}"
        rr = "" if floor else f"{_rmse(img, truth, mask) / ref_r:.3f}"
        print(f"| {name} | {t:.3f} | {t / ref_t:.3f} | {r} | {rr} |")
    print(f"\none {n}^2 fan slice (ctflow's direct fan fbp) against algotom's {n}^2 parallel slice:")
    for threads in ("1 thread", "2 threads"):
        fan_t = res[f"ctflow fbp, fan slice, {threads}"][0]
        peer = res.get(f"algotom fbp {threads}")
        print(f"- {threads}: {fan_t:.3f} s against {peer[0]:.3f} s, ratio {fan_t / peer[0]:.3f}" if peer
              else f"- {threads}: {fan_t:.3f} s (algotom skipped)")
    return {name: t for name, (t, _) in res.items()}


def blocks(repeat: int, n: int = 512, k: int = 720, slices_per_block: int = 32) -> dict:
    theta = np.linspace(0, np.pi, k, endpoint=False)
    ell = scaled(ELLIPSES, n / 2 * 0.9)
    sino = parallel_sinogram(theta, n, ell).astype(np.float32)
    stack = np.repeat(sino[:, None], slices_per_block, axis=1)
    theta_fan, fan, n_det, kw = _fan_case(n, k)
    fan_stack = np.repeat(fan[:, None], slices_per_block, axis=1)
    truth, mask = ellipse_image(n, ell), _disc_mask(n)
    runs = {
        "algotom fbp, parallel (1 thread)": lambda: algotom_fbp(stack, theta, ncore=1),
        "ctflow fbp, parallel": lambda: fbp_parallel(stack, theta),
        "ctflow fbp, fan": lambda: fbp_fan(fan_stack, theta_fan, **kw),
        "ctflow gridrec, parallel (1 thread)": lambda: gridrec(stack, theta, threads=1),
        "ctflow gridrec, fan (1 thread)": lambda: gridrec_fan(fan_stack, theta_fan, threads=1, **kw),
    }
    res = timed(runs, max(1, repeat - 1))
    print(f"\n## per slice in a block of {slices_per_block} slices of {n}^2, {k} views (the stage's unit of work)\n")
    print("| method | s per slice | / algotom's |")
    print("|---|---|---|")
    ref = res["algotom fbp, parallel (1 thread)"][0] / slices_per_block if "algotom fbp, parallel (1 thread)" in res \
        else None
    per_slice = {}
    for name, (t, _) in res.items():
        per_slice[name] = t / slices_per_block
        print(f"| {name} | {t / slices_per_block:.4f} | {t / slices_per_block / ref:.3f} |" if ref else
              f"| {name} | {t / slices_per_block:.4f} | |")
    direct = _rmse(res["ctflow fbp, fan"][1][0], truth, mask)
    fourier = _rmse(res["ctflow gridrec, fan (1 thread)"][1][0], truth, mask)
    print(f"\nfan slice RMSE ({n_det} columns, {k} views over 360 deg, half fan "
          f"{np.degrees(np.arctan(n_det / 2 / (kw['r_src'] + kw['r_det']))):.1f} deg): direct fan FBP {direct:.5f}, "
          f"gridrec (rebinned) {fourier:.5f}, ratio {fourier / direct:.3f}")
    return per_slice


def fdk_vs_rtk(repeat: int, n: int = 96, k: int = 240) -> None:
    import itk
    from itk import RTK as rtk

    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(1)
    r_src, r_det = 2.5 * n, 2.5 * n
    pixel = r_src / (r_src + r_det)
    theta = np.linspace(0, 2 * np.pi, k, endpoint=False)
    spheres = [(1.0, 0.0, 0.0, 0.0, 0.4 * n * pixel), (0.5, 0.15 * n * pixel, -0.1 * n * pixel, 0.1 * n * pixel,
                                                       0.12 * n * pixel)]
    proj = cone_sphere_projections(theta, n, n, spheres, r_src=r_src, r_det=r_det).astype(np.float32)
    # the truth: each sphere's indicator averaged over 2^3 samples per voxel
    s = (np.arange(2) + 0.5) / 2 - 0.5
    c = (np.arange(n) - (n - 1) / 2)
    truth = np.zeros((n, n, n))
    for dz in s:
        for dy in s:
            for dx in s:
                # row 0 at the largest y (ctflow's orientation, ASTRA's)
                z, y, x = ((c + dz)[:, None, None], (-c + dy)[None, :, None], (c + dx)[None, None, :])
                for mu, x0, y0, z0, r in spheres:
                    truth += mu * ((x * pixel - x0) ** 2 + (y * pixel - y0) ** 2 + (z * pixel - z0) ** 2 < r * r)
    truth /= 8
    zz, yy, xx = np.meshgrid(c, c, c, indexing="ij")
    mask = (xx**2 + yy**2 < (n / 2 - 2) ** 2) & (np.abs(zz) < n / 2 - n / 8)  # inside the cone's full views

    image_type = itk.Image[itk.F, 3]

    def rtk_fdk():
        geometry = rtk.ThreeDCircularProjectionGeometry.New()
        for a in np.degrees(theta):
            geometry.AddProjection(r_src, r_src + r_det, float(a), 0.0, 0.0)
        p = itk.image_from_array(proj)
        p.SetSpacing([1.0, 1.0, 1.0])
        p.SetOrigin([-(n - 1) / 2.0, -(n - 1) / 2.0, 0.0])
        src = rtk.ConstantImageSource[image_type].New()
        src.SetOrigin([-(n - 1) / 2.0 * pixel] * 3)
        src.SetSpacing([pixel] * 3)
        src.SetSize([n] * 3)
        src.SetConstant(0.0)
        f = rtk.FDKConeBeamReconstructionFilter[image_type].New()
        f.SetInput(0, src.GetOutput())
        f.SetInput(1, p)
        f.SetGeometry(geometry)
        f.Update()
        return itk.array_from_image(f.GetOutput())

    first = rtk_fdk()
    maps = {"(z,y,x) = (-y,+z,+x)": lambda v: np.swapaxes(v[::-1], 0, 1), "(z,y,x) = (+y,+z,+x)": lambda v:
            np.swapaxes(v, 0, 1), "(z,y,x) = (y,-z,x)": lambda v: np.swapaxes(v, 0, 1)[:, ::-1],
            "(z,y,x) = (-y,-z,x)": lambda v: np.swapaxes(v[::-1], 0, 1)[:, ::-1]}
    best = min(maps, key=lambda m: _rmse(maps[m](first), truth, mask))
    runs = {"rtk fdk (1 thread)": lambda: maps[best](rtk_fdk()),
            "ctflow fdk (1 thread)": lambda: fdk(proj, theta, r_src=r_src, r_det=r_det, pixel=pixel,
                                                 shape=(n, n, n))}
    import numba

    numba.set_num_threads(1)
    res = timed(runs, repeat)
    ref = res["rtk fdk (1 thread)"]
    print(f"\n## FDK, {n}^3 from {k} cone-beam views of {n}^2, one thread each (median of {repeat}; RTK axes {best})\n")
    print("| method | time s | t / RTK | RMSE | RMSE / RTK's |")
    print("|---|---|---|---|---|")
    for name, (t, vol) in res.items():
        print(f"| {name} | {t:.2f} | {t / ref[0]:.3f} | {_rmse(vol, truth, mask):.5f} | "
              f"{_rmse(vol, truth, mask) / _rmse(ref[1], truth, mask):.3f} |")


def volumes(repeat: int, names: list[str], slice_times: dict, per_slice: dict, *, downstream: bool,
            store: str | None) -> None:
    from ctflow import Workflow

    print("\n## the reconstruct stage, whole volumes, LocalCluster of 2 workers "
          f"(median of {repeat}; the cluster's start excluded)\n")
    print("| workflow | volume | algorithm | stage s | RMSE 1/mm | peers for the same work (slice time x slices) |")
    print("|---|---|---|---|---|---|")
    for name in names:
        text = (ROOT / "workflows" / f"{name}.toml").read_text()
        with contextlib.nullcontext(store) if store else tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name / f"{name}.toml"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            wf = Workflow.load(path)
            result = wf.run(None, only=["prep"])
            assert result.ok, result.failed
            mu = wf.artifact("scan")["truth/mu"]
            nz = mu.shape[0]
            seconds, rmse = {}, {}
            os.environ["CTFLOW_WORKERS"] = "2"
            try:
                for _ in range(repeat):
                    for algorithm in ("fbp", "gridrec"):
                        w = Workflow.load(path, overrides={"recon.algorithm": algorithm})
                        result = w.run(None, only=["recon"], force=["recon"])
                        assert result.ok, {n: s.error for n, s in result.stages.items()}
                        seconds.setdefault(algorithm, []).append(w.meta("recon")["seconds"])
                        if algorithm not in rmse:
                            rec = w.array("recon")
                            err = [float(np.sum((np.asarray(rec[z0:z0 + 32]) - mu[z0:z0 + 32]) ** 2))
                                   for z0 in range(0, nz, 32)]
                            rmse[algorithm] = float(np.sqrt(sum(err) / mu.size))
                if downstream:  # the segmentation of each reconstruction, scored against the truth
                    for algorithm in ("fbp", "gridrec"):
                        w = Workflow.load(path, overrides={"recon.algorithm": algorithm})
                        result = w.run(None, only=["seg"])
                        assert result.ok, {n: s.error for n, s in result.stages.items()}
                        score = w.meta("seg")["metrics"]["score"]
                        dice = {k: v for k, v in score["dice"].items()}
                        print(f"{name}.toml, {algorithm}: segmentation Dice per truth label {dice}, "
                              f"min object {score['min_object_dice']}, merged {score['merged']}, "
                              f"split {score['split']}", flush=True)
            finally:
                os.environ.pop("CTFLOW_WORKERS", None)
            shape = "x".join(str(v) for v in mu.shape)
            n = mu.shape[1]
            peers = []
            if n == 512 and slice_times:
                peers.append(f"ASTRA {slice_times['astra cpu fbp'] * nz:.0f} s (1 thread)")
                peers.append(f"algotom {slice_times['algotom fbp 2 threads'] * nz:.0f} s (2 threads)")
            elif slice_times:
                scale = (n / 512) ** 2  # a back-projector's work goes with the pixels
                peers.append(f"ASTRA ~{slice_times['astra cpu fbp'] * scale * nz:.0f} s (1 thread, 512^2 time x "
                             f"{scale:.2f})")
                peers.append(f"algotom ~{slice_times['algotom fbp 2 threads'] * scale * nz:.0f} s (2 threads)")
            for algorithm in ("fbp", "gridrec"):
                print(f"| {name}.toml | {shape} | {algorithm} | {np.median(seconds[algorithm]):.1f} | "
                      f"{rmse[algorithm]:.5f} | {'; '.join(peers)} |", flush=True)


def real(repeat: int) -> None:
    """The bundled real scans: centres and slices against algotom and ASTRA (see the module docstring)."""
    import astra  # noqa: F401
    from algotom.prep import calculation as calc
    from algotom.rec import reconstruction as arec
    from ctflow.tasks.kernels.recon import axis
    from real_data import disk_corr, load_real_scan, minus_log
    from scipy import ndimage

    def astra_at(sino, theta, c):
        shifted = ndimage.shift(sino, (0, (sino.shape[1] - 1) / 2 - c), order=3, mode="nearest")
        return astra_fbp(shifted.astype(np.float32), theta)

    print("\n## Real scans: the rotation centre and the slice (medians of", repeat, "runs)\n")
    print("| scan | variant | truth (algotom on the whole detector) | ctflow centre (method, confidence) | "
          "algotom default | algotom told | algotom 0/180 | centre s: ctflow / algotom told | "
          "fbp s: ctflow / algotom / ASTRA | corr ctflow-algotom | corr ctflow-ASTRA | corr flipped |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    from real_data import reference

    for name in ("i13_24737", "tomopy_tooth"):
        scan = load_real_scan(name)
        for variant in ("as given", "axis near the left edge", "axis near the right edge", "every other angle"):
            p, f, d, t = scan["projections"], scan["flats"], scan["darks"], scan["theta_rad"]
            n = p.shape[-1]
            cols = {"axis near the left edge": slice(int(0.35 * n), None),
                    "axis near the right edge": slice(None, int(0.62 * n))}.get(variant, slice(None))
            views = slice(None, None, 2) if variant == "every other angle" else slice(None)
            p, f, d, t = p[views][..., cols], f[..., cols], d[..., cols], t[views]
            truth = reference()[name]["vo_default"] - (cols.start or 0)
            sinos = minus_log(p, f, d).astype(np.float32)  # (angles, rows, cols)
            row = scan["row"]
            sino = sinos[:, row]
            n = sino.shape[1]
            times: dict[str, list[float]] = {k: [] for k in ("ctflow centre", "algotom centre", "ctflow", "algotom",
                                                             "astra")}
            for _ in range(repeat):
                t0 = time.perf_counter()
                found = axis.locate(lambda rows, s=sinos: s[:, list(rows)], t, beam="parallel", n_rows=sinos.shape[1],
                                    n_det=n, center_row=(sinos.shape[1] - 1) / 2, requested="auto",
                                    scan_center=None)
                times["ctflow centre"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    told = float(calc.find_center_vo(sino.astype(np.float64), start=truth - 10, stop=truth + 10))
                times["algotom centre"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                ours = fbp_parallel(sino[:, None], t, center=found.center)[0]
                times["ctflow"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                theirs = np.asarray(arec.fbp_reconstruction(sino, found.center, angles=t, apply_log=False,
                                                            gpu=False, ratio=None, filter_name=None))
                times["algotom"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                ast = astra_at(sino, t, found.center)
                times["astra"].append(time.perf_counter() - t0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                default = float(calc.find_center_vo(sino.astype(np.float64)))
                i1 = int(np.argmin(np.abs(t - (t[0] + np.pi))))
                pair = (float(calc.find_center_based_phase_correlation(p[0].astype(float), p[i1].astype(float)))
                        if abs(t[i1] - t[0] - np.pi) < 0.6 * np.median(np.diff(t)) else float("nan"))
            radius = 0.45 * min(1.0, 2 * (min(found.center, n - 1 - found.center) + 0.5) / n)
            c1 = disk_corr(ours, theirs, radius=radius)
            c2 = disk_corr(ours, ast, radius=radius)
            cf = max(disk_corr(ours[::-1], theirs, radius=radius), disk_corr(ours[:, ::-1], theirs, radius=radius))
            conf = f"{found.confidence:.2f}" if found.confidence is not None else "-"
            med = {k: float(np.median(v)) for k, v in times.items()}
            print(f"| {name} | {variant} | {truth:.2f} | {found.center:.2f} ({found.method}, {conf}) | {default:.2f} | "
                  f"{told:.2f} | {pair:.2f} | {med['ctflow centre']:.3f} / {med['algotom centre']:.3f} | "
                  f"{med['ctflow']:.3f} / {med['algotom']:.3f} / {med['astra']:.3f} | {c1:.4f} | {c2:.4f} | "
                  f"{cf:.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sections", default="slices,blocks,fdk,volumes,real")
    ap.add_argument("--volumes", default="hand,large", help="workflows whose reconstruct stage to time")
    ap.add_argument("--downstream", action="store_true", help="also segment each volume and print the Dice")
    ap.add_argument("--store", help="a directory to keep the workflows' stores in (scans and sinograms are "
                                    "then cached between runs); a temporary one by default")
    a = ap.parse_args()
    sections = a.sections.split(",")
    slice_times = slices(a.repeat) if "slices" in sections else {}
    per_slice = blocks(a.repeat) if "blocks" in sections else {}
    if "fdk" in sections:
        fdk_vs_rtk(a.repeat)
    if "real" in sections:
        real(a.repeat)
    if "volumes" in sections:
        volumes(max(1, a.repeat - 1), a.volumes.split(","), slice_times, per_slice, downstream=a.downstream,
                store=a.store)


if __name__ == "__main__":
    from _report import recording  # writes docs/benchmarks/recon.md from what main() prints

    with recording("recon", "Reconstruction: ctflow against ASTRA, algotom and RTK"):
        main()
