"""Benchmark of the segment stage's pipeline on a 256³ volume (issue 5).

Runs the same morphological pipeline (grey-scale dilation, reconstruction by
erosion, thresholds, hole filling in 3D and per slice, markers, gradient,
marker-controlled watershed, the surface peel) two ways and prints a table:

* **scikit-image/scipy**: one process, the whole array
  (``skimage.morphology.reconstruction`` for the reconstruction);
* **ctflow**: the chunk-parallel pipeline (:mod:`ctflow.tasks.chunked`)
  on a 2-worker LocalCluster (1 thread each), 128³ chunks, reading the volume
  from a zarr array as the stage does (the volume is not in the task graph).

Time is the median of ``--repeat`` runs; peak memory is the resident set
size's peak (sampled every 50 ms), of the process or of each worker.

    python benchmarks/segment.py [--n 256] [--repeat 3] [--chunk 128]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tasks"))


def phantom(n: int) -> np.ndarray:
    from segment_phantoms import hand_like

    return hand_like(n, seed=0)[0]


def skimage_pipeline(v: np.ndarray) -> np.ndarray:
    from ctflow.tasks.kernels import peel as pl
    from ctflow.tasks.kernels import thresholds
    from ctflow.tasks.kernels import watershed as ws
    from scipy import ndimage as ndi
    from skimage.morphology import ball, reconstruction
    from skimage.segmentation import watershed

    d = ndi.maximum_filter(v, footprint=ball(3).astype(bool), mode="nearest")
    grey = reconstruction(d, v, method="erosion", footprint=np.ones((3, 3, 3))).astype(np.float32)
    edges = thresholds.histogram_edges(float(v.min()), float(v.max()))
    t_env = thresholds.multi_otsu(thresholds.histogram(v, edges), edges)[0]
    env = v > t_env
    t_ext, t_obj = thresholds.multi_otsu(thresholds.histogram(grey, edges, where=env), edges)
    env = ndi.binary_fill_holes(env)
    # the extent (cavities that the reconstruction filled included), its 3D holes, then the slices' holes
    # that hold no air
    obj = ndi.binary_fill_holes(env & (grey > t_ext))
    obj = ws.fill_slices(obj, env)
    markers = ws.markers_3d(obj, ws.SegmentOptions())  # in-plane distance ridges linked along z (scipy, skimage)
    grad = ndi.maximum_filter(v, size=3) - ndi.minimum_filter(v, size=3)
    regions = watershed(grad, markers, mask=obj)
    regions = pl.peel(regions, v, env, level=t_obj)  # surfaces at the half height
    return np.where(regions > 0, regions + 1, env).astype(np.uint32)


class PeakRSS:
    """Peak resident set size of some processes, sampled in a thread."""

    def __init__(self, pids):
        self.procs = [psutil.Process(p) for p in pids]
        self.peak = [0] * len(pids)
        self._stop = threading.Event()

    def __enter__(self):
        def loop():
            while not self._stop.is_set():
                for i, p in enumerate(self.procs):
                    try:
                        self.peak[i] = max(self.peak[i], p.memory_info().rss)
                    except psutil.Error:
                        pass
                time.sleep(0.05)

        self._t = threading.Thread(target=loop, daemon=True)
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=128)
    args = ap.parse_args(argv)
    import dask.array as da
    from ctflow.tasks import chunked
    from ctflow.tasks.kernels import morphology
    from ctflow.tasks.kernels import watershed as ws
    from distributed import Client, LocalCluster

    v = phantom(args.n)
    morphology.reconstruct_by_erosion(v[:8, :8, :8], v[:8, :8, :8])  # compile numba once
    rows = []
    times, peaks = [], []
    for _ in range(args.repeat):
        with PeakRSS([os.getpid()]) as mem:
            t0 = time.perf_counter()
            ref = skimage_pipeline(v)
            times.append(time.perf_counter() - t0)
        peaks.append(mem.peak[0])
    rows.append(("scikit-image + scipy, 1 process", statistics.median(times), statistics.median(peaks) / 2**20, "-"))
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        lab, _ = ws.segment_array(v)
        times.append(time.perf_counter() - t0)
    rows.append(("ctflow kernels in memory, 1 process", statistics.median(times), float("nan"), "-"))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      worker_dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as client:
        pids = list(client.run(os.getpid).values())
        client.run(lambda: morphology.reconstruct_by_erosion(np.zeros((4, 4, 4), np.float32),
                                                              np.zeros((4, 4, 4), np.float32)))
        times, peaks = [], []
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory() as tmp:
                import zarr

                src = zarr.create_array(store=f"{tmp}/volume.zarr", shape=v.shape, dtype=v.dtype,
                                        chunks=(args.chunk,) * 3, zarr_format=3)
                src[...] = v
                ex = chunked.Executor(f"{tmp}/scratch", compute=lambda cs: list(client.compute(cs, sync=True)))
                dv = da.from_zarr(f"{tmp}/volume.zarr")
                with PeakRSS(pids) as mem:
                    t0 = time.perf_counter()
                    labels, info = chunked.segment(dv, ex, ws.SegmentOptions())
                    out = ex.persist("labels", labels)
                    times.append(time.perf_counter() - t0)
                    result = out.compute(scheduler="sync")
                peaks.append(max(mem.peak))
        agree = float(((result >= 2) == (ref >= 2)).mean())
        rows.append((f"ctflow, 2 workers, {args.chunk}^3 chunks", statistics.median(times),
                     statistics.median(peaks) / 2**20, f"{100 * agree:.3f} %"))
    base = rows[0][1]
    print(f"segment pipeline on {args.n}^3 float32 ({v.nbytes / 2**20:.0f} MiB), median of {args.repeat}")
    print(f"{'':40s} {'time s':>8s} {'speed-up':>9s} {'peak MiB':>10s}  objects agree")
    for name, t, mib, agree in rows:
        print(f"{name:40s} {t:8.2f} {base / t:8.2f}x {mib:10.0f}  {agree}")
    print("peak memory: of the process; for ctflow, of the larger worker")


if __name__ == "__main__":
    main()
