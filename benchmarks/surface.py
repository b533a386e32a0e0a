"""Surface benchmark: chunked marching cubes on 2 workers vs scikit-image on the whole volume,
and ctflow's decimation vs pymeshlab called directly.

Phantom: a ``n³`` labels volume with one label, a sphere of radius ``0.4 n``
plus a torus, which is how a segmented part fills its scan. The chunked run
extracts the same surface (same vertices; see the tests) from 64³ chunks on
a 2-worker LocalCluster (1 thread each) and welds the seams; the baseline is
``skimage.measure.marching_cubes(mask, 0.5)`` on the whole padded mask, in
this process. Throughput is the volume's voxels over the median wall time.

Run: ``.venv/bin/python benchmarks/surface.py [--sizes 256 320] [--repeats 3]``.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 320])
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import dask.array as da
    from dask import delayed
    from distributed import Client, LocalCluster
    from skimage.measure import marching_cubes

    from ctflow.tasks.kernels import marching
    from ctflow.tasks.kernels import smoothing as meshlab

    rows = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=40) as cluster, Client(cluster) as client:
        for n in args.sizes:
            labels = phantom(n)
            darr = da.from_array(labels, chunks=args.chunk)
            darr = client.persist(darr)  # the volume lives on the workers, as a zarr read would put it

            def chunked(darr=darr, n=n):
                blocks = [delayed(marching.extract_block)(darr[r], pad=p, offset=o)
                          for r, p, o in marching.block_regions((n, n, n), darr.chunks)]
                return marching.merge_block_results(client.compute(blocks, sync=True))

            def whole(labels=labels):
                return marching_cubes(np.pad(labels == 2, 1).astype(np.float32), 0.5, method="lewiner")

            chunked()  # warm the workers' imports
            t_c, res = median_time(chunked, args.repeats)
            t_w, (v, f, _, _) = median_time(whole, args.repeats)
            assert len(res[2][0]) == len(v), (len(res[2][0]), len(v))
            vox = n**3 / 1e6
            rows.append((f"marching cubes {n}³", f"{vox / t_w:.1f} Mvox/s ({t_w:.2f} s)",
                         f"{vox / t_c:.1f} Mvox/s ({t_c:.2f} s)", t_w / t_c))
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
                 f"{t_o:.2f} s (ctflow)", t_d / t_o))

    print(f"{'case':44s} {'baseline':28s} {'ctflow':28s} {'speed-up':>8s}")
    for case, base, ours_, ratio in rows:
        print(f"{case:44s} {base:28s} {ours_:28s} {ratio:8.2f}")
    print(f"medians of {args.repeats}; chunked = {args.chunk}³ chunks on a 2-worker LocalCluster; "
          f"baseline = skimage.measure.marching_cubes on the whole volume, one process")


if __name__ == "__main__":
    main()
