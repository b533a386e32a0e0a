"""Benchmark of the segment stage against porespy's SNOW (issues 5 and 29).

The default: the segment stage as a user runs it, a workflow on a 2-worker
LocalCluster (1 thread each) reading the volume from the store, against
porespy's SNOW (:func:`peers.snow`) in one process, on the sphere packing of
``segment_generality.py --stage`` at each of ``--sizes`` (128³ and 256³), in
ONE run, side by side:

* **as shipped**: the stage's defaults (a volume up to ``in_memory_mib`` =
  32 MiB is one task, the in-memory pipeline; 256³ float32 is 64 MiB: chunked);
* **chunked**: ``in_memory_mib = 0``, the chunk-parallel pipeline whatever the size;

in the workflow's default chunks (``--chunks``, [32, 256, 256] as ctflow's
default). The cluster is started once and warmed by one run of each (imports and
numba's cache off the clock, as for SNOW); the runs are interleaved (the machine
may be shared) and the medians of ``--repeat`` printed, with each one's ratio to
SNOW's time, the larger worker's peak RSS (sampled every 50 ms), the fraction
of the truth's grains matched one-to-one at IoU >= 0.5 and whether the chunked
labels equal the as-shipped ones voxel for voxel.

    python benchmarks/segment.py [--sizes 128 256] [--repeat 3] [--chunks 32 256 256]

The 512³ hand's segment time and peak worker memory (against 256³'s, the
bar: within 1.5x) come from ``benchmarks/scale.py``, which runs
``workflows/large.toml`` through the CLI; to time the segment stage alone,
keeping the stores (the upstream stages take long at 512³)::

    python benchmarks/scale.py --sizes 256 512 --workers 2 --stages seg --reuse /tmp/ctflow-scale

``--pipeline`` prints instead the older table (issue 5): the pipeline's kernels
two ways on a 256³ hand-like volume: scikit-image/scipy in one process (
``skimage.morphology.reconstruction`` for the reconstruction) and
:func:`ctflow.tasks.chunked.segment` on 2 workers in 128³ chunks.

    python benchmarks/segment.py --pipeline [--n 256] [--repeat 3] [--chunk 128]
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
sys.path.insert(0, str(Path(__file__).resolve().parent))


def phantom(n: int) -> np.ndarray:
    from segment_phantoms import hand_like

    return hand_like(n, seed=0)[0]


def skimage_pipeline(v: np.ndarray) -> np.ndarray:
    from ctflow.tasks.kernels.segment import peel as pl
    from ctflow.tasks.kernels.segment import thresholds
    from ctflow.tasks.kernels.segment import watershed as ws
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


SNOW = "porespy SNOW, 1 process"


def _run(wf, address):
    """The segment stage, recomputed; run again once where the code changed on disk meanwhile (a shared checkout)."""
    r = wf.run(address, force=["seg"])
    if not r.ok and "CodeChanged" in str(r.stages["seg"].error):
        r = wf.run(address, force=["seg"])
    assert r.ok, r.stages["seg"].error
    return r


def stage_against_snow(sizes, *, chunks, repeat: int) -> None:
    """The table of the module's docstring: SNOW, the stage as shipped and chunked at each size, one run."""
    import tempfile

    import tifffile
    from ctflow.tasks.kernels.segment.matching import match_objects
    from distributed import Client, LocalCluster
    from peers import snow
    from segment_families import sphere_packing
    from segment_generality import STAGE_WORKFLOW

    from ctflow import Workflow

    snow(sphere_packing(48, radii=(4, 7), count=12, seed=99)[0])
    rows = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      worker_dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as client:
        address = cluster.scheduler_address
        pids = list(client.run(os.getpid).values())
        for n in sizes:
            vol, truth, info = sphere_packing(n, radii=(6, 10), count=int(40 * (n / 96) ** 3), seed=0)
            with tempfile.TemporaryDirectory() as tmp:
                tifffile.imwrite(Path(tmp) / "volume.tif", vol)
                flows = {}
                for name, mib in (("ctflow as shipped", 32), ("ctflow chunked", 0)):
                    path = Path(tmp) / f"{mib}.toml"
                    path.write_text(STAGE_WORKFLOW.format(name="segment-bench", chunks=", ".join(map(str, chunks)),
                                                          mib=mib))
                    flows[name] = Workflow.load(path)
                    _run(flows[name], address)  # the warm-up
                times = {SNOW: [], **{name: [] for name in flows}}
                peaks = {name: [] for name in flows}
                labels, pipeline = {}, {}
                for _ in range(repeat):  # interleaved: the machine is shared
                    with PeakRSS([os.getpid()]) as mem:
                        t0 = time.perf_counter()
                        labels[SNOW] = snow(vol)
                        times[SNOW].append(time.perf_counter() - t0)
                    peaks.setdefault(SNOW, []).append(mem.peak[0])
                    for name, wf in flows.items():
                        with PeakRSS(pids) as mem:
                            r = _run(wf, address)
                        times[name].append(r.stages["seg"].seconds)
                        peaks[name].append(max(mem.peak))
                        labels[name] = wf.artifact("seg")["labels"][...]
                        pipeline[name] = wf.meta("seg")["metrics"]["pipeline"]
            t_snow = statistics.median(times[SNOW])
            equal = bool(np.array_equal(labels["ctflow as shipped"], labels["ctflow chunked"]))
            for name in times:
                m = match_objects(truth, labels[name], truth_ids=2, label_ids=1 if name == SNOW else 2)
                t = statistics.median(times[name])
                rows.append((n, name + (f" ({pipeline[name]})" if name in pipeline else ""), t, t / t_snow,
                             statistics.median(peaks[name]) / 2**20, m["matched_fraction"],
                             "-" if name == SNOW else ("yes" if equal else "NO")))
            print(f"  {n}^3 done ({len(np.unique(truth[truth >= 2]))} grains): "
                  + ", ".join(f"{name} {t:.2f} s ({ratio:.2f}x)" for m, name, t, ratio, *_ in rows if m == n),
                  file=sys.stderr, flush=True)
    load = os.getloadavg()
    print(f"segment stage against SNOW, sphere packings (radius 6-10), chunks {list(chunks)}, 2 workers x 1 thread; "
          f"median of {repeat} (interleaved); load average {load[0]:.2f} / {load[1]:.2f} at the end")
    print(f"{'size':>5s}  {'':40s} {'time s':>7s} {'x SNOW':>7s} {'peak MiB':>9s} {'matched':>8s} {'= shipped':>9s}")
    for n, name, t, ratio, mib, matched, eq in rows:
        print(f"{f'{n}^3':>5s}  {name:40s} {t:7.2f} {ratio:7.2f} {mib:9.0f} {matched:8.3f} {eq:>9s}")
    print("peak MiB: SNOW's process; for ctflow, the larger worker's")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256], help="the packings' sides (default 128 256)")
    ap.add_argument("--chunks", type=int, nargs=3, default=[32, 256, 256], help="the workflow's chunk shape")
    ap.add_argument("--pipeline", action="store_true", help="instead: the older table of the pipeline's kernels")
    ap.add_argument("--n", type=int, default=256, help="--pipeline: the volume's side")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=128, help="--pipeline: the chunks' edge")
    args = ap.parse_args(argv)
    if not args.pipeline:
        stage_against_snow(args.sizes, chunks=args.chunks, repeat=args.repeat)
        return
    import dask.array as da
    from ctflow.tasks import chunked
    from ctflow.tasks.kernels.segment import morphology
    from ctflow.tasks.kernels.segment import watershed as ws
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
    from _report import recording  # writes docs/benchmarks/segment.md from what main() prints

    with recording("segment", "Segmentation: the segment stage against porespy's SNOW and scikit-image"):
        main()
