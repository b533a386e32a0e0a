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
  :func:`~ctflow.tasks.kernels.surface.marching.surface_tasks` on the blocks of
  :func:`~ctflow.tasks.kernels.surface.marching.block_chunks` (whole stored chunks,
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

``--anisotropic``: thick slices instead. The analytic shapes of
tests/tasks/test_surface_contours.py (a sphere of radius 20 mm, a torus
14/6 mm, a Y tube of radius 5 mm that branches into two, a tube of radius 5 mm
bent along a quarter circle), voxelised by their voxel centres at 1 mm pixels
and slices 1, 3 and 5 mm apart, each at ``--phases`` slice phases (where the
slices fall), through four surfaces with the stage's defaults: marching cubes
as shipped, ``method = "contours"``, and either after ``interpolate_slices``;
and, as a peer, marching cubes after ITK's morphological contour
interpolation (``itk-morphologicalcontourinterpolation``, the bench extra)
onto the same fine slices.
Per case: the mean and the largest distance (mm) from the mesh's vertices and
face centroids to the analytic surface (closed form; the Y's is the union's,
exact outside and near the surface), the volume error (the first phase's, and
the mean and rms over the phases; the voxel count's, for the sampling's own
error), the genus (every phase) and the median time. Then VTK's head CT
(data/real/headsq, 3.2 mm pixels, 1.5 mm slices: bone above 1150, the largest
component) through marching cubes and contours, with pictures of both and of
the sphere at 5 mm slices in ``docs/surface-contours.png``.

Run: ``.venv/bin/python benchmarks/surface.py --anisotropic [--phases 4] [--picture PATH]``.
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


METHODS = {  # the benchmark's name: (method, interpolate_slices)
    "marching cubes": ("marching-cubes", False),
    "contours": ("contours", False),
    "mc + interpolate": ("marching-cubes", True),
    "contours + interpolate": ("contours", True),
    "ITK MCI + mc (peer)": ("marching-cubes", "itk"),
}
PHASES = (0.41, 0.08, 0.66, 0.87)


def itk_interpolated(labels, spacing, origin):
    """The peer: ITK's morphological contour interpolation onto the same fine slices, empty between."""
    import itk
    from ctflow.tasks.kernels.surface.slice_interpolation import refine_factor

    n = refine_factor(spacing)
    fine = np.zeros(((labels.shape[0] - 1) * n + 1, *labels.shape[1:]), np.uint8)
    fine[::n] = labels
    mci = itk.MorphologicalContourInterpolator.New(itk.image_from_array(fine))
    mci.SetAxis(2)  # ITK's index order is (x, y, z)
    mci.Update()
    out = itk.array_from_image(mci.GetOutput()).astype(labels.dtype)
    return out, (spacing[0] / n, spacing[1], spacing[2]), origin


def anisotropic(phases: int, picture: str) -> None:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tasks"))
    import test_surface_contours as shapes
    from ctflow.tasks.surface import extract_surfaces

    print(f"{'shape':7s} {'slice':>5s} {'surface':23s} {'mean mm':>8s} {'max mm':>7s} {'volume':>8s} "
          f"{'mean':>7s} {'rms':>6s} {'genus':>9s} {'time s':>7s}")
    for name, (_, genus, _, _) in shapes.SHAPES.items():
        truth = shapes.shape_volume(name)
        for h in (1.0, 3.0, 5.0):
            grids = [shapes.voxelise(name, slice_mm=h, z_offset=ph) for ph in PHASES[:phases]]
            counts = [(lab > 0).sum() * np.prod(sp) / truth - 1 for lab, sp, _ in grids]
            print(f"{name:7s} {h:5.0f} {'(voxel count)':23s} {'':8s} {'':7s} {counts[0]:+8.2%} "
                  f"{np.mean(counts):+7.2%} {np.sqrt(np.mean(np.square(counts))):6.2%}")
            for label, (method, interp) in METHODS.items():
                if interp == "itk" and (h == 1.0 or not has_itk_mci()):
                    continue
                dist, vols, genera, times = [], [], set(), []
                for lab, sp, org in grids:
                    rep = {}
                    t0 = time.perf_counter()
                    if interp == "itk":
                        lab, sp, org = itk_interpolated(lab, sp, org)
                    mesh = extract_surfaces(lab, spacing=sp, origin=org, method=method,
                                            interpolate_slices=interp is True, report=rep)[2]
                    times.append(time.perf_counter() - t0)
                    d = shapes.distances(name, mesh.points, mesh.cells_dict["triangle"])
                    dist.append((d.mean(), d.max()))
                    vols.append(rep[2]["volume_mm3"] / truth - 1)
                    genera.add(rep[2]["genus_total"])
                g = ",".join(map(str, sorted(genera))) + ("" if genera == {genus} else " !")
                print(f"{name:7s} {h:5.0f} {label:23s} {np.mean([a for a, _ in dist]):8.3f} "
                      f"{np.max([b for _, b in dist]):7.3f} {vols[0]:+8.2%} {np.mean(vols):+7.2%} "
                      f"{np.sqrt(np.mean(np.square(vols))):6.2%} {g:>9s} {statistics.median(times):7.2f}")
    print(f"mean/max distance: over {phases} slice phases {PHASES[:phases]} (mean of the means, max of "
          "the maxima); volume: first phase, mean and rms over the phases; genus: every phase's "
          "('!' where one is not the shape's); 1 mm pixels; surface stage defaults (Taubin 20, decimate 0.7)")
    if not has_itk_mci():
        print("(the ITK peer rows need itk-morphologicalcontourinterpolation: pip install -e .[bench])")
    head_pictures(picture, extract_surfaces, shapes)


def has_itk_mci() -> bool:
    try:
        import itk

        return hasattr(itk, "MorphologicalContourInterpolator")
    except ImportError:
        return False


def head_bone():
    """VTK's head CT as bone labels: above 1150 (VTK's Medical example's bone level), the largest component."""
    import sys
    from pathlib import Path

    from scipy import ndimage

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tasks"))
    from real_data import load_real_volume

    vol = load_real_volume()
    comp, _ = ndimage.label(vol["volume"] > 1150)
    sizes = np.bincount(comp.ravel())
    sizes[0] = 0
    return (comp == sizes.argmax()).astype(np.uint32) * 2, vol["spacing_mm"]


def head_pictures(path: str, extract_surfaces, shapes) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    labels, spacing = head_bone()
    sphere = shapes.voxelise("sphere", slice_mm=5.0)
    panels = []
    print(f"\nhead CT bone ({labels.shape} voxels, spacing {spacing} mm (z, y, x)):")
    for method in ("marching-cubes", "contours"):
        rep = {}
        t0 = time.perf_counter()
        mesh = extract_surfaces(labels, spacing=spacing, method=method, report=rep)[2]
        r = rep[2]
        print(f"  {method:15s} {r['vertices']:7d} vertices  volume {r['volume_mm3'] / 1e3:8.1f} cm³  "
              f"area {r['area_mm2'] / 1e2:7.1f} cm²  genus {r['genus_total']:3d} ({r['components']} "
              f"components)  {time.perf_counter() - t0:5.1f} s  {'; '.join(r.get('warnings', []))}")
        panels.append((f"head CT bone, {method}", mesh, (20, -60)))
    for method in ("marching-cubes", "contours"):
        lab, sp, org = sphere
        mesh = extract_surfaces(lab, spacing=sp, origin=org, method=method)[2]
        panels.append((f"sphere R 20 mm, 5 mm slices, {method}", mesh, (5, -60)))
    fig = plt.figure(figsize=(12, 11))
    for i, (title, mesh, (elev, azim)) in enumerate(panels):
        ax = fig.add_subplot(2, 2, i + 1, projection="3d")
        tri = mesh.points[mesh.cells_dict["triangle"]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        shade = 0.25 + 0.75 * np.clip(n @ np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7]), 0, 1)
        ax.add_collection3d(Poly3DCollection(tri, facecolors=plt.cm.bone(0.35 + 0.6 * shade),
                                             edgecolor="none"))
        lo, hi = mesh.points.min(axis=0), mesh.points.max(axis=0)
        c, half = (lo + hi) / 2, (hi - lo).max() / 2
        ax.set(xlim=(c[0] - half, c[0] + half), ylim=(c[1] - half, c[1] + half),
               zlim=(c[2] - half, c[2] + half), xlabel="x mm", ylabel="y mm", zlabel="z mm")
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    print(f"pictures: {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 320, 384])
    ap.add_argument("--chunk", type=int, default=64, help="stored (zarr) chunk edge")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--anisotropic", action="store_true",
                    help="thick slices: marching cubes against contours and interpolate_slices")
    ap.add_argument("--phases", type=int, default=4, choices=range(1, len(PHASES) + 1),
                    help="--anisotropic: slice phases per case")
    ap.add_argument("--picture", default="docs/surface-contours.png", help="--anisotropic: the pictures")
    args = ap.parse_args()
    if args.anisotropic:
        anisotropic(args.phases, args.picture)
        return

    import os
    import tempfile

    import zarr
    from ctflow.tasks.kernels.surface import marching
    from ctflow.tasks.kernels.surface import smoothing as meshlab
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
    import sys

    from _report import recording  # writes its docs/benchmarks page from what it prints

    if "--anisotropic" in sys.argv:
        with recording("surface-anisotropic", "Surfaces of thick-slice labels: contours against marching cubes"):
            main()
    else:
        with recording("surface", "Surfaces: chunked marching cubes and decimation against their peers"):
            main()
