"""Issue 3 benchmark: the simulator's projector against ASTRA's CPU forward projector.

The same 2D parallel-beam slice geometry for both (an ``n x n`` slice, ``n``
detector columns, 720 angles over 180 degrees), over a stack of slices, on 1
and 2 workers (threads, one slice block each). Throughput is counted as
ray-samples per second: ``slices x angles x columns x n`` (one Joseph sample
per column of the slice that the ray crosses, the same count for both tools).

* ctflow: ``joseph_slices`` (numba), which interpolates every slice of a
  block at each sample (its layout (y, x, slices)); blocks of 32 slices.
* ASTRA: ``astra.create_sino`` with the CPU ``linear`` (Joseph) projector, one
  slice a call.

Then it times the simulate stage on ``workflows/hand.toml`` (256^3, 720
fan-beam projections), unless ``--no-hand``. astra-toolbox is the ``bench``
extra (GPL-3): a benchmark peer only, never imported by ctflow.

Run: .venv/bin/python benchmarks/simulate.py [--n 256] [--slices 64] [--repeat 3]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from ctflow.tasks.kernels.acquire import project

ROOT = Path(__file__).resolve().parents[1]


def ctflow_sinograms(volume: np.ndarray, theta: np.ndarray, workers: int, block: int = 32) -> np.ndarray:
    nz, n, _ = volume.shape
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    out = np.empty((theta.size, nz, n), np.float32)

    def one(z0):
        z1 = min(nz, z0 + block)
        slab = np.ascontiguousarray(volume[z0:z1].transpose(1, 2, 0))
        res = np.empty((theta.size, n, z1 - z0), np.float32)
        project.joseph_slices(slab, project.PARALLEL, cos_t, sin_t, n, (n - 1) / 2, 1.0, 0.0, 0.0, 1.0, res)
        out[:, z0:z1] = res.transpose(0, 2, 1)

    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(one, range(0, nz, block)))
    return out


def astra_sinograms(volume: np.ndarray, theta: np.ndarray, workers: int):
    import astra

    nz, n, _ = volume.shape
    vol_geom = astra.create_vol_geom(n, n)
    proj_geom = astra.create_proj_geom("parallel", 1.0, n, theta)
    out = np.empty((theta.size, nz, n), np.float32)

    def one(z):
        pid = astra.create_projector("linear", proj_geom, vol_geom)
        sid, sino = astra.create_sino(volume[z], pid)
        out[:, z] = sino
        astra.data2d.delete(sid)
        astra.projector.delete(pid)

    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(one, range(nz)))
    return out


def median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def hand_scan_seconds() -> tuple[float, dict]:
    from ctflow import Workflow

    tmp = Path(tempfile.mkdtemp())
    try:
        text = (ROOT / "workflows" / "hand.toml").read_text()
        (tmp / "hand.toml").write_text(text)
        wf = Workflow.load(tmp / "hand.toml", overrides={"workflow.store": str(tmp / "store")})
        t = time.perf_counter()
        result = wf.run(scheduler="threads", only=["scan"])
        seconds = time.perf_counter() - t
        assert result.ok, result.stages["scan"].error
        return seconds, wf.meta("scan")["metrics"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--angles", type=int, default=720)
    ap.add_argument("--slices", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-hand", action="store_true")
    a = ap.parse_args()
    n = a.n
    theta = np.linspace(0, np.pi, a.angles, endpoint=False)
    yy, xx = np.mgrid[:n, :n] - (n - 1) / 2
    disc = ((xx**2 + yy**2) < (0.4 * n) ** 2).astype(np.float32)
    rng = np.random.default_rng(0)
    volume = np.ascontiguousarray(disc[None] * (1 + 0.1 * rng.random((a.slices, n, n), dtype=np.float32)))
    samples = a.slices * a.angles * n * n
    ctflow_sinograms(volume[:2], theta[:4], 1)  # compile / load the numba cache
    try:
        import astra  # noqa: F401

        have_astra = True
    except ImportError:
        have_astra = False
    rows = []
    for workers in (1, 2):
        tc = median_time(lambda w=workers: ctflow_sinograms(volume, theta, w), a.repeat)
        ta = median_time(lambda w=workers: astra_sinograms(volume, theta, w), a.repeat) if have_astra else float("nan")
        rows.append((workers, tc, ta))
    if have_astra:
        c = ctflow_sinograms(volume[:4], theta, 1)
        s = astra_sinograms(volume[:4], theta, 1)
        agree = float(np.abs(c - s).max() / np.abs(s).max())
    print(f"projector: {a.slices} slices of {n}x{n}, {a.angles} angles, {n} columns, parallel beam; "
          f"median of {a.repeat}")
    print(f"{'workers':>7} {'ctflow s':>9} {'ctflow Gsample/s':>17} {'astra s':>8} {'astra Gsample/s':>16} {'ratio':>6}")
    for workers, tc, ta in rows:
        print(f"{workers:>7} {tc:>9.3f} {samples / tc / 1e9:>17.2f} {ta:>8.3f} {samples / ta / 1e9:>16.2f} "
              f"{ta / tc:>6.2f}")
    print("ratio = ASTRA time / ctflow time (above 1: ctflow is faster)")
    if have_astra:
        print(f"max |ctflow - astra| / max |astra| = {agree:.2e}")
    else:
        print("astra-toolbox is not installed (pip install -e .[bench]); its columns are nan")
    if not a.no_hand:
        seconds, metrics = hand_scan_seconds()
        print(f"hand scan (workflows/hand.toml, threads scheduler): {seconds:.1f} s "
              f"(truth {metrics['seconds_truth']} s, projections {metrics['seconds_projections']} s, "
              f"{metrics['n_rays'] / 1e6:.1f} M rays)")


if __name__ == "__main__":
    from _report import recording  # writes docs/benchmarks/simulate.md from what main() prints

    with recording("simulate", "The simulator's projector"):
        main()
