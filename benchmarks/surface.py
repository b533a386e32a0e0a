"""Surface benchmark: chunked marching cubes on 2 workers vs scikit-image on the whole volume,
and ctflow's decimation vs pymeshlab called directly.

Phantom: a ``n³`` labels volume with one label, a sphere of radius ``0.3 n``
plus a torus, which is how a segmented part fills its scan. It is stored as
the stage gets it: a zarr v3 array (uint32, ``--chunk``³ chunks, zstd), and
both contenders start from the store and do the same work:

* **baseline**: read the whole array, then
  ``skimage.measure.marching_cubes(pad(labels == 2), LEVEL, method="lewiner")``
  in this process;
* **ctflow**: what the ``surface`` stage runs --
  :func:`~ctflow.tasks.kernels.marching.surface_tasks` on the blocks of
  :func:`~ctflow.tasks.kernels.marching.block_chunks` (whole stored chunks,
  at least 128³), each task reading its own block (no halo) from the store, on a
  2-worker LocalCluster (1 thread each), then the seams triangulated and welded here. The
  result is checked to have the baseline's vertex and face counts.

Each is run once to warm up (imports, the workers' first task), then
``--repeats`` times; throughput is the volume's voxels over the median wall
time. The ``1 process`` column runs ctflow's blocks one after another in this
process (no dask), to show how much of the gain is parallelism; the load
average is printed too, since on a shared machine the 2-worker figure needs
two idle cores.

Run: ``.venv/bin/python benchmarks/surface.py [--sizes 256 320 384] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def phantom(n: int) -> np.ndarray:
    z, y, x = (g - (n - 1) / 2 + 0.37 for g in np.ogrid[:n, :n, :n])
    r = 0.3 * n
    m = x**2 + y**2 + z**2 <= r * r
    R, rr = 0.3 * n, 0.08 * n
    m |= np.hypot(np.hypot(x - 0.1 * n, z - 0.1 * n) - R, y) <= rr
    return m.astype(np.uint32) * 2


def median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def write_zarr(labels: np.ndarray, path: str, chunk: int):
    import zarr

    group = zarr.open_group(path, mode="w", zarr_format=3)
    arr = group.create_array("labels", shape=labels.shape, chunks=(chunk,) * 3, dtype=np.uint32,
                             fill_value=0)
    arr[...] = labels
    return arr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 320, 384])
    ap.add_argument("--chunk", type=int, default=64, help="stored (zarr) chunk edge")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import os
    import tempfile

    import zarr
    from ctflow.tasks.kernels import marching
    from ctflow.tasks.kernels import smoothing as meshlab
    from distributed import Client, LocalCluster
    from skimage.measure import marching_cubes

    load_before = os.getloadavg()[0]
    rows = []
    tmp = tempfile.TemporaryDirectory()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=40) as cluster, Client(cluster) as client:
        for n in args.sizes:
            path = f"{tmp.name}/labels-{n}.zarr"
            arr = write_zarr(phantom(n), path, args.chunk)
            source = f"{path}/labels"
            blocks = marching.block_chunks(arr.shape, arr.chunks)

            def chunked(source=source, shape=arr.shape, blocks=blocks):
                tasks = marching.surface_tasks(source, shape, blocks)
                return marching.merge_block_results(client.compute(tasks, sync=True))

            def in_process(source=source, shape=arr.shape, blocks=blocks):
                return marching.merge_block_results(
                    marching.extract_stored_block(source, r, pad=p, offset=o)
                    for r, p, o in marching.block_regions(shape, blocks))

            def whole(source=source):
                labels = zarr.open_array(source, mode="r")[...]
                return marching_cubes(np.pad(labels == 2, 1).astype(np.float32), marching.LEVEL,
                                      method="lewiner")

            for fn in (chunked, in_process, whole):  # warm-up: imports, the workers' first task
                fn()
            t_c, res = median_time(chunked, args.repeats)
            t_p, _ = median_time(in_process, args.repeats)
            t_w, (v, f, _, _) = median_time(whole, args.repeats)
            assert (len(res[2][0]), len(res[2][1])) == (len(v), len(f)), (len(res[2][0]), len(v))
            vox = n**3 / 1e6
            nblocks = len(blocks[0]) * len(blocks[1]) * len(blocks[2])
            rows.append((f"marching cubes {n}³ ({nblocks} blocks)", f"{vox / t_w:.1f} Mvox/s ({t_w:.2f} s)",
                         f"{vox / t_c:.1f} Mvox/s ({t_c:.2f} s)", f"{vox / t_p:.1f} Mvox/s ({t_p:.2f} s)",
                         t_w / t_c))
            if n == args.sizes[0]:
                verts, faces = res[2][0].astype(float), res[2][1]

    import pymeshlab

    def ours():
        return meshlab.decimate(verts, faces, fraction=0.7, euler=2)

    def direct():
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(verts, faces.astype(np.int32)))
        ms.meshing_decimation_quadric_edge_collapse(  # the same filter call as ctflow's
            targetfacenum=2 * (round(0.3 * len(verts)) - 2), qualitythr=0.3, preserveboundary=True,
            boundaryweight=1.0, preservenormal=True, preservetopology=True, optimalplacement=True,
            planarquadric=False, autoclean=True)
        return ms.current_mesh().vertex_number()

    t_d, _ = median_time(direct, args.repeats)
    t_o, (v2, _) = median_time(ours, args.repeats)
    rows.append((f"decimate 70% ({len(verts)} → {len(v2)} vertices)", f"{t_d:.2f} s (pymeshlab)",
                 f"{t_o:.2f} s (ctflow)", "", t_d / t_o))
    tmp.cleanup()

    print(f"{'case':44s} {'baseline':26s} {'ctflow, 2 workers':26s} {'ctflow, 1 process':26s} "
          f"{'speed-up':>8s}")
    for case, base, ours_, single, ratio in rows:
        print(f"{case:44s} {base:26s} {ours_:26s} {single:26s} {ratio:8.2f}")
    print(f"medians of {args.repeats} after a warm-up; both read the volume from a zarr store "
          f"({args.chunk}³ chunks); ctflow = blocks of whole chunks >= {marching.MIN_BLOCK}³ on a "
          f"2-worker LocalCluster (speed-up = baseline time / 2-worker time); baseline = "
          f"skimage.measure.marching_cubes on the whole volume, one process")
    print(f"{os.cpu_count()} CPUs; load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after "
          f"(2 workers need 2 idle cores to beat the 1-process column)")


if __name__ == "__main__":
    main()
