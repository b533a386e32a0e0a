"""Issue 4 benchmark: ctflow fbp and gridrec against ASTRA CPU FBP and scikit-image iradon.

512^2 slice, 720 angles, parallel beam, exact line integrals of an ellipse
phantom; prints the median time and the RMSE (inside the reconstruction
circle) of each, and the ratios to ASTRA. Needs the bench extra (astra-toolbox).
Run: .venv/bin/python benchmarks/recon.py [--repeat 3]
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tasks"))
from analytic import ELLIPSES, ellipse_image, parallel_sinogram, scaled  # noqa: E402
from ctflow.tasks.reconstruct import reconstruct_slice  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--angles", type=int, default=720)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--volume", type=int, default=128, help="edge of the volume for the 1- vs 2-worker run (0: skip)")
    a = ap.parse_args()
    n, k = a.n, a.angles
    theta = np.linspace(0, np.pi, k, endpoint=False)
    ell = scaled(ELLIPSES, n / 2 * 0.9)
    sino = parallel_sinogram(theta, n, ell).astype(np.float32)
    truth = ellipse_image(n, ell)
    c = np.arange(n) - (n - 1) / 2
    mask = (c[None] ** 2 + c[:, None] ** 2) < (n / 2 - 2) ** 2

    def astra_fbp():
        import astra

        vg = astra.create_vol_geom(n, n)
        pg = astra.create_proj_geom("parallel", 1.0, n, theta)
        sid = astra.data2d.create("-sino", pg, sino)
        rid = astra.data2d.create("-vol", vg)
        cfg = astra.astra_dict("FBP")
        cfg.update(ReconstructionDataId=rid, ProjectionDataId=sid,
                   ProjectorId=astra.create_projector("linear", pg, vg))
        alg = astra.algorithm.create(cfg)
        astra.algorithm.run(alg)
        out = astra.data2d.get(rid)[::-1]  # ASTRA's rows run along -y
        astra.algorithm.delete(alg)
        astra.data2d.delete([sid, rid])
        return out

    def _iradon(offset, flip):
        from skimage.transform import iradon

        img = iradon(sino.T, theta=np.degrees(theta) + offset, filter_name="ramp", circle=True)
        return flip(img)

    # scikit-image's angle origin and image axes differ from ours: take the
    # mapping (of 16 candidates) that fits the phantom best, favouring the peer
    flips = {"id": lambda m: m, "ud": np.flipud, "lr": np.fliplr, "T": lambda m: m.T}
    best = min(((off, f) for off in (0, 90, -90, 180) for f in flips),
               key=lambda c: np.mean((_iradon(c[0], flips[c[1]]) - truth)[mask] ** 2))

    def skimage_iradon():
        return _iradon(best[0], flips[best[1]])

    runs = {"ctflow fbp": lambda: reconstruct_slice(sino, theta, algorithm="fbp"),
            "ctflow gridrec": lambda: reconstruct_slice(sino, theta, algorithm="gridrec"),
            "skimage iradon": skimage_iradon, "astra cpu fbp": astra_fbp}
    rows = {}
    for name, fn in runs.items():
        try:
            img = fn()  # warm-up (numba JIT, plans)
        except ImportError as e:
            print(f"{name}: skipped ({e})")
            continue
        times = []
        for _ in range(a.repeat):
            t = time.perf_counter()
            img = fn()
            times.append(time.perf_counter() - t)
        rows[name] = (float(np.median(times)), float(np.sqrt(np.mean((img - truth)[mask] ** 2))))
    print(f"scikit-image orientation: theta {best[0]:+d} deg, axes {best[1]}")
    ref = rows.get("astra cpu fbp")
    print(f"{n}^2 x {k} angles, median of {a.repeat}")
    print(f"{'method':16s} {'time s':>8s} {'RMSE':>9s} {'t/astra':>8s} {'rmse/astra':>10s}")
    for name, (t, r) in rows.items():
        tr = f"{t / ref[0]:8.2f}" if ref else "       -"
        rr = f"{r / ref[1]:10.3f}" if ref else "         -"
        print(f"{name:16s} {t:8.3f} {r:9.5f} {tr} {rr}")
    if a.volume:
        volume_speedup(a.volume)


def volume_speedup(size: int) -> None:
    """A full-volume reconstruction (the stage) on a LocalCluster of 1 and of 2 workers."""
    import os
    import tempfile

    from ctflow import Workflow

    text = f"""
[workflow]
name = "recon-bench"
store = "store"
chunks = [16, {size}, {size}]

[stages.scan]
task = "simulate"
phantom = "hand"
shape = [{size}, {size}, {size}]
geometry = "parallel"
angles = 360

[stages.prep]
task = "preprocess"
input = "scan"

[stages.recon]
task = "reconstruct"
input = "prep"
filter = "shepp-logan"
cutoff = 0.3
"""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "wf.toml"
        path.write_text(text)
        Workflow.load(path).run("threads", only=["prep"])
        seconds = {}
        for workers in (1, 2, 1, 2, 1, 2):
            os.environ["CTFLOW_WORKERS"] = str(workers)
            wf = Workflow.load(path)
            result = wf.run(None, force=["recon"])
            assert result.ok, result.failed
            seconds.setdefault(workers, []).append(wf.meta("recon")["seconds"])
        os.environ.pop("CTFLOW_WORKERS")
    t1, t2 = (float(np.median(seconds[w])) for w in (1, 2))
    print()
    print(f"reconstruct stage, {size}^3 from 360 parallel projections, LocalCluster (median of 3; cluster start excluded)")
    print(f"{'workers':>8s} {'stage s':>8s}")
    print(f"{1:>8d} {t1:8.2f}\n{2:>8d} {t2:8.2f}")
    print(f"speed-up 2 vs 1 worker: {t1 / t2:.2f}")


if __name__ == "__main__":
    main()
