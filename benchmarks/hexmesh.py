"""Benchmark of the hexmesh stage: voxel throughput, template time, and automesh 0.3.1 as a peer.

Run: ``.venv/bin/python benchmarks/hexmesh.py``. automesh (Sandia's voxel mesher,
``pip install automesh==0.3.1``) is a benchmark peer only, never imported by ctflow;
without it its rows are skipped. Prints one table; takes well under 5 minutes on 2 cores.

``--volume``: the template mesh's volume against the voxels' own (count x voxel
volume) and against pi R^2 L, on voxel cylinders R 8, 10, 12, 16 (L = 40) at
element sizes 1, 1.5, 2, 3 voxels, spacing 1 and 0.5 mm, fitted to the raw
marching-cubes surface and to the surface stage's default one (Taubin x20,
cleaned, 70 % decimated); then a cylinder along x, anisotropic spacing, a
taper, a bend, a tube and a capsule (rounded ends) against their voxels.
About 3 minutes on 2 cores.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from ctflow.tasks import hexmesh as hm
from ctflow.tasks.kernels.mesh import hexquality as hq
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
    print(f"{'template phantom':42s} {'elements':>9s} {'time s':>7s} {'min SJ':>7s} {'dV vox %':>9s}")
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
        ref = (lab == 2).sum() * sp ** 3  # the voxels' own volume (a voxel disc is not pi R^2)
        vol = hq.hex_volume(m.points[hx]).sum()
        print(f"{name:42s} {len(hx):9d} {dt:7.2f} {m.cell_data['scaled_jacobian'][0].min():7.3f} "
              f"{(vol - ref) / ref * 100:9.3f}")


def _shaft(radius, length, *, pad=3, taper_to=None, bend=0.0, inner=0, rounded=False, axis="z"):
    """Voxel labels 0/2 of a z-aligned shaft: cylinder, taper, bend, tube or capsule; ``axis="x"`` turns it."""
    r_max = max(radius, taper_to or 0)
    n = 2 * r_max + 2 * pad + 2 * int(np.ceil(bend))
    nz = length + 2 * pad + (2 * radius if rounded else 0)
    z, y, x = np.mgrid[:nz, :n, :n].astype(float)
    z0 = pad + (radius if rounded else 0)
    r = radius if taper_to is None else radius + (taper_to - radius) * (z - z0) / length
    cx = (n - 1) / 2 + bend * np.sin(np.pi * (z - z0) / length)
    zc = np.clip(z, z0, z0 + length) if rounded else z
    d2 = (x - cx) ** 2 + (y - (n - 1) / 2) ** 2 + (z - zc) ** 2
    inside = (d2 <= r * r) & (d2 >= inner ** 2)
    if not rounded:
        inside &= (z >= z0) & (z < z0 + length)
    lab = np.where(inside, 2, 0).astype(np.uint32)
    return np.ascontiguousarray(lab.transpose(2, 1, 0)) if axis == "x" else lab


def _surface(lab, spacing, kind, euler):
    """The label's surface, mm (x, y, z): raw marching cubes, or the surface stage's defaults on it."""
    from ctflow.tasks.kernels.surface import smoothing

    v, f, _, _ = marching_cubes(np.pad((lab == 2).astype(np.float32), 1), 0.5)
    v = (v - 1)[:, ::-1] * np.asarray(spacing, float)[::-1]
    if kind == "stage":
        v, f = smoothing.smooth(v, f, method="taubin", iterations=20)
        v, f = smoothing.clean(v, f)
        v, f = smoothing.decimate(v, f, fraction=0.7, euler=euler)
    return v, f


def _template_volume(lab, spacing, kind, h, *, euler=2):
    """(volume mm^3, min SJ, elements) of one template mesh of label 2 at element size ``h`` voxels."""
    v, f = _surface(lab, spacing, kind, euler)
    m = hm.template_mesh(lab, (v, f), spacing=spacing, label=2, element_size=h * max(spacing))
    hx = m.cells_dict["hexahedron"]
    vol = hq.hex_volume(m.points[hx]).sum()
    return vol, float(m.cell_data["scaled_jacobian"][0].min()), len(hx)


def volume(sizes=(1.0, 1.5, 2.0, 3.0)):
    """The template's volume bar: within 0.5 % of the voxels' volume, min SJ >= 0.5."""
    head = "".join(f" {'h ' + format(h, 'g'):>16s}" for h in sizes)
    print("template volume, % of the voxels' volume (min scaled Jacobian); elements h in voxels")
    print(f"{'shape':30s} {'spacing mm':>12s} {'surface':>8s} {'vs pi R2 L':>10s}{head}")
    worst, worst_sj = 0.0, 1.0
    rows = [(f"cylinder R {r}, L 40", _shaft(r, 40), np.pi * r * r * 40) for r in (8, 10, 12, 16)]
    for name, lab, analytic in rows:
        for sp in ((1.0,) * 3, (0.5,) * 3):
            for kind in ("marching", "stage"):
                cells, nvox = [], (lab == 2).sum() * np.prod(sp)
                for h in sizes:
                    vol, sj, _ = _template_volume(lab, sp, kind, h)
                    err = (vol / nvox - 1) * 100
                    worst, worst_sj = max(worst, abs(err)), min(worst_sj, sj)
                    cells.append(f" {err:+8.3f} ({sj:.2f})")
                ana = (nvox / (analytic * np.prod(sp)) - 1) * 100
                print(f"{name:30s} {sp[0]:12g} {kind:>8s} {ana:+9.2f}%{''.join(cells)}", flush=True)
    print(f"worst |dV| over the cylinders {worst:.3f} % of the voxels' volume, min SJ {worst_sj:.3f} "
          "(bar: 0.5 %, 0.5); 'vs pi R2 L': the voxels' own volume against the analytic one")
    others = [
        ("cylinder R 10 along x", _shaft(10, 40, axis="x"), (1.0, 1.0, 1.0)),
        ("cylinder R 10, anisotropic", _shaft(10, 40), (1.0, 0.7, 0.7)),
        ("taper R 12 -> 8, L 40", _shaft(12, 40, taper_to=8), (1.0, 1.0, 1.0)),
        ("bent R 10, L 50, sway 5", _shaft(10, 50, bend=5.0), (1.0, 1.0, 1.0)),
        ("tube R 10/5, L 40", _shaft(10, 40, inner=5), (1.0, 1.0, 1.0)),
        ("capsule R 10, L 30 (caps)", _shaft(10, 30, rounded=True), (1.0, 1.0, 1.0)),
    ]
    print()
    print(f"{'shape':30s} {'spacing mm':>12s} {'surface':>8s} {'':>10s}{head}")
    for name, lab, sp in others:
        cells, nvox = [], (lab == 2).sum() * np.prod(sp)
        for h in sizes:
            try:
                vol, sj, _ = _template_volume(lab, sp, "stage", h, euler=0 if "tube" in name else 2)
                cells.append(f" {(vol / nvox - 1) * 100:+8.3f} ({sj:.2f})")
            except hm.HexmeshError as e:
                cells.append(f" {'refused':>15s}")
                print(f"  {name}, h {h}: {e}")
        print(f"{name:30s} {'/'.join(format(s, 'g') for s in sp):>12s} {'stage':>8s} {'':>10s}{''.join(cells)}",
              flush=True)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volume", action="store_true", help="only the template's volume table")
    from _report import recording  # writes its docs/benchmarks page from what it prints

    if ap.parse_args().volume:
        with recording("hexmesh-template-volume", "The template mesh's volume against the voxels'"):
            volume()
    else:
        with recording("hexmesh", "Hex meshing: the voxel mesher against automesh"):
            main()
