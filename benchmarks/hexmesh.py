"""Benchmark of the hexmesh stage: voxel throughput, template time, and automesh 0.3.1 as a peer.

Run: ``.venv/bin/python benchmarks/hexmesh.py``. automesh (Sandia's voxel mesher,
``pip install automesh==0.3.1``) is a benchmark peer only, never imported by ctflow;
without it its rows are skipped. Prints one table; takes well under 5 minutes on 2 cores.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from ctflow.tasks import hexmesh as hm
from ctflow.tasks.kernels import hexquality as hq
from skimage.measure import marching_cubes

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tasks"))


def tube(radius, inner, length, *, pad=3, bend=0.0):
    n = 2 * radius + 2 * pad + 2 * int(np.ceil(bend))
    z, y, x = np.mgrid[: length + 2 * pad, :n, :n].astype(float)
    c = (n - 1) / 2 + bend * np.sin(np.pi * (z - pad) / length)
    r2 = (x - c) ** 2 + (y - (n - 1) / 2) ** 2
    m = (r2 <= radius ** 2) & (z >= pad) & (z < pad + length) & (r2 >= inner ** 2)
    return np.where(m, 2, 0).astype(np.uint32)


def hex_figures(points, hexes, voxels, analytic, end_z):
    sj = hq.scaled_jacobian(points[hexes])
    vol = hq.hex_volume(points[hexes]).sum()
    top = np.isclose(end_z[0], end_z[1])
    flat = float(np.ptp(points[top, 2])) if top.any() else float("nan")
    return sj.min(), (vol - voxels) / voxels * 100, (vol - analytic) / analytic * 100, flat


def _automesh(lab, include):
    """automesh 0.3.1 on the same labels: (points in voxel index (x, y, z), hexes VTK order, seconds)."""
    import automesh
    import meshio

    with tempfile.TemporaryDirectory() as d:
        np.save(Path(d) / "v.npy", lab.astype(np.uint8))
        t = time.perf_counter()
        fem = automesh.Voxels.from_npy(str(Path(d) / "v.npy")).as_finite_elements(
            remove=[v for v in np.unique(lab).tolist() if v not in include])
        fem.smooth(method="Taubin", hierarchical=True, iterations=20)
        dt = time.perf_counter() - t
        fem.write_inp(str(Path(d) / "smooth.inp"))
        sm = meshio.read(Path(d) / "smooth.inp")
    hx = np.concatenate([c.data for c in sm.cells if c.type == "hexahedron"])
    # automesh puts the npy's first axis (z) first, and its voxel corners at integers
    pts = sm.points[:, ::-1] - 0.5
    if np.median(hq.scaled_jacobian(pts[hx])) < 0:
        hx = hx[:, [4, 5, 6, 7, 0, 1, 2, 3]]
    return pts, hx, dt


def industrial(n):
    """The industrial part and its insert: flatness of the turned machined faces (issue bar 0.1 voxel)."""
    from industrial_faces import flatness, labels

    ph, lab = labels(n, seed=0)
    nvox = int(np.isin(lab, [2, 3]).sum())
    rows = []
    t = time.perf_counter()
    m = hm.voxel_mesh(lab, spacing=(1, 1, 1), include=[2, 3])
    dt = time.perf_counter() - t
    runs = [("ctflow voxel, planes + Taubin x20", m.points, m.cells_dict["hexahedron"], dt)]
    raw = hm.voxel_mesh(lab, spacing=(1, 1, 1), include=[2, 3], smoothing="none")
    runs.append(("voxels, unsmoothed", raw.points, raw.cells_dict["hexahedron"], float("nan")))
    try:
        runs.append(("automesh 0.3.1, Taubin x20 hierarchical",) + _automesh(lab, [2, 3]))
    except ImportError:
        pass
    for name, pts, hx, dt in runs:
        faces = np.unique(hm.boundary_faces(hx))
        f = flatness(ph, pts, faces, margin=1.0)
        vol = abs(hq.hex_volume(pts[hx]).sum())
        rows.append((name, len(hx), dt, hq.scaled_jacobian(pts[hx]).min(), (vol - nvox) / nvox * 100,
                     max(v["flatness"] for v in f.values()), max(v["flatness"] for k, v in f.items() if k[0] != "z")))
    print()
    print(f"industrial part + insert, {n}^3, turned {np.degrees(ph.arrays['part'][3]):.1f} deg ({nvox} voxels)")
    print(f"{'mesher':42s} {'elements':>9s} {'time s':>7s} {'min SJ':>7s} {'dV vox %':>9s} {'flat max':>9s} "
          f"{'turned':>7s}")
    for r in rows:
        print(f"{r[0]:42s} {r[1]:9d} {r[2]:7.2f} {r[3]:7.3f} {r[4]:9.3f} {r[5]:9.3f} {r[6]:7.3f}")
    print("flat: the largest distance (voxels) of a face's nodes from their best-fit plane, over the six block "
          "faces; turned: over the four faces not aligned with the grid")


def main():
    rows = []
    R, L = 20, 60
    lab = tube(R, 0, L)
    nvox = int((lab == 2).sum())
    analytic = np.pi * R * R * L
    # ctflow voxel method
    t = time.perf_counter()
    m = hm.voxel_mesh(lab, spacing=(1, 1, 1), iterations=20)
    dt = time.perf_counter() - t
    hx = m.cells_dict["hexahedron"]
    zmax = np.zeros(len(m.points), bool)
    zmax[m.point_sets["zmax"]] = True
    sj, ev, ea, _ = hex_figures(m.points, hx, nvox, analytic, (np.zeros(1), np.ones(1)))
    flat = float(np.ptp(m.points[zmax, 2]))
    rows.append(("ctflow voxel, Taubin x20 + back-off", len(hx), dt, len(hx) / dt, sj, ev, ea, flat))
    # automesh peer
    try:
        import automesh
        import meshio

        with tempfile.TemporaryDirectory() as d:
            np.save(Path(d) / "v.npy", (lab == 2).astype(np.uint8))
            t = time.perf_counter()
            fem = automesh.Voxels.from_npy(str(Path(d) / "v.npy")).as_finite_elements(remove=[0])
            fem.write_inp(str(Path(d) / "raw.inp"))
            fem.smooth(method="Taubin", hierarchical=True, iterations=20)
            dt = time.perf_counter() - t
            fem.write_inp(str(Path(d) / "smooth.inp"))
            raw = meshio.read(Path(d) / "raw.inp")
            sm = meshio.read(Path(d) / "smooth.inp")
        hx = np.concatenate([c.data for c in sm.cells if c.type == "hexahedron"])
        pz = raw.points[:, 0]  # automesh puts the npy's first axis (z) first in its coordinates
        top = np.isclose(pz, pz.max())
        pts = sm.points
        sj = hq.scaled_jacobian(pts[hx])
        if np.median(sj) < 0:
            hx = hx[:, [4, 5, 6, 7, 0, 1, 2, 3]]
            sj = hq.scaled_jacobian(pts[hx])
        vol = abs(hq.hex_volume(pts[hx]).sum())
        rows.append(("automesh 0.3.1, Taubin x20 hierarchical", len(hx), dt, len(hx) / dt, sj.min(),
                     (vol - nvox) / nvox * 100, (vol - analytic) / analytic * 100, float(np.ptp(pts[top, 0]))))
    except ImportError:
        rows.append(("automesh 0.3.1 (not installed)",) + (float("nan"),) * 7)
    print(f"voxel cylinder R = {R} voxels, L = {L} voxels ({nvox} voxels)")
    print(f"{'mesher':42s} {'elements':>9s} {'time s':>7s} {'elem/s':>9s} {'min SJ':>7s} "
          f"{'dV vox %':>9s} {'dV ana %':>9s} {'end flat':>9s}")
    for r in rows:
        print(f"{r[0]:42s} {r[1]:9.0f} {r[2]:7.2f} {r[3]:9.0f} {r[4]:7.3f} {r[5]:9.3f} {r[6]:9.3f} {r[7]:9.3f}")
    industrial(96)
    # template method
    print()
    print(f"{'template phantom':42s} {'elements':>9s} {'time s':>7s} {'min SJ':>7s} {'dV %':>7s}")
    for name, (r, ri, ln, bend, sp, h) in {
        "cylinder R 10 vox, L 30": (10, 0, 30, 0.0, 1.0, 1.2),
        "tube R 10/5 vox, L 30": (10, 5, 30, 0.0, 1.0, 1.2),
        "bent tube (finger-bone-like) R 7/3, L 40": (7, 3, 40, 4.0, 0.5, 0.6),
    }.items():
        lab = tube(r, ri, ln, bend=bend)
        v, f, _, _ = marching_cubes(np.pad((lab == 2).astype(np.float32), 1), 0.5)
        v = (v - 1)[:, ::-1] * sp
        t = time.perf_counter()
        m = hm.template_mesh(lab, (v, f), spacing=(sp, sp, sp), label=2, element_size=h)
        dt = time.perf_counter() - t
        hx = m.cells_dict["hexahedron"]
        ref = np.pi * (r * r - ri * ri) * ln * sp ** 3 if bend == 0 else (lab == 2).sum() * sp ** 3
        vol = hq.hex_volume(m.points[hx]).sum()
        print(f"{name:42s} {len(hx):9d} {dt:7.2f} {m.cell_data['scaled_jacobian'][0].min():7.3f} "
              f"{(vol - ref) / ref * 100:7.3f}")


if __name__ == "__main__":
    main()
