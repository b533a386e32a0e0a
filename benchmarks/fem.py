"""Benchmark of the fem stage's solvers: a voxel box in compression at 10^4, 10^5 (10^6) hexahedra.

Each size runs in its own subprocess (so peak memory is that solve's own), with the
built-in solver (scikit-fem + AMG-CG) and CalculiX (ccx, one thread). Prints a table of
time, peak RSS, CG iterations and the time growth exponent between sizes.

    python benchmarks/fem.py [--sizes 1e4 1e5] [--solvers skfem calculix]
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time

import numpy as np


def box_mesh(n_elements: int):
    import meshio

    n = max(2, round((n_elements / 2) ** (1 / 3)))
    nx, ny, nz = n, n, 2 * n
    i, j, k = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij")
    pts = np.c_[i.ravel(), j.ravel(), k.ravel()].astype(float) * 0.1

    def nid(a, b, c):
        return (a * (ny + 1) + b) * (nz + 1) + c

    a, b, c = (v.ravel() for v in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"))
    cells = np.stack([nid(a, b, c), nid(a + 1, b, c), nid(a + 1, b + 1, c), nid(a, b + 1, c),
                      nid(a, b, c + 1), nid(a + 1, b, c + 1), nid(a + 1, b + 1, c + 1), nid(a, b + 1, c + 1)], 1)
    z = pts[:, 2]
    sets = {"zmin": np.flatnonzero(z < 1e-9), "zmax": np.flatnonzero(z > z.max() - 1e-9)}
    return meshio.Mesh(pts, [("hexahedron", cells)], point_sets=sets)


def one(n_elements: int, solver: str) -> dict:
    from ctflow.tasks.fem import solve

    mesh = box_mesh(n_elements)
    t0 = time.perf_counter()
    r = solve(mesh, materials={"default": {"E": 17000.0, "nu": 0.3}},
              load={"fix": "zmin", "displace": {"set": "zmax", "axis": "z", "value": -0.01}},
              solver=solver, rtol=1e-8, timeout=600)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if solver == "calculix":
        peak = max(peak, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)
    return {"elements": len(mesh.cells[0].data), "solver": solver, "seconds": seconds, "peak_MiB": peak,
            "iterations": r.iterations, "stiffness": r.stiffness}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e4, 1e5])
    ap.add_argument("--solvers", nargs="+", default=["skfem", "calculix"])
    ap.add_argument("--one", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(int(float(args.one[0])), args.one[1])))
        return
    solvers = [s for s in args.solvers if s != "calculix" or shutil.which("ccx")]
    rows = []
    for solver in solvers:
        for size in args.sizes:
            out = subprocess.run([sys.executable, __file__, "--one", str(size), solver], capture_output=True,
                                 text=True, timeout=900)
            if out.returncode:
                rows.append({"elements": int(size), "solver": solver, "error": out.stderr.strip()[-200:]})
                continue
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"{'solver':9} {'elements':>9} {'seconds':>8} {'peak MiB':>9} {'CG its':>6} {'growth':>7} {'k N/mm':>11}")
    last: dict[str, dict] = {}
    for r in rows:
        if "error" in r:
            print(f"{r['solver']:9} {r['elements']:>9} failed: {r['error']}")
            continue
        prev = last.get(r["solver"])
        growth = (np.log(r["seconds"] / prev["seconds"]) / np.log(r["elements"] / prev["elements"])
                  if prev else float("nan"))
        its = "" if r["iterations"] is None else r["iterations"]
        print(f"{r['solver']:9} {r['elements']:>9} {r['seconds']:>8.2f} {r['peak_MiB']:>9.0f} {its:>6} "
              f"{growth:>7.2f} {r['stiffness']:>11.1f}")
        last[r["solver"]] = r
    print("growth: the exponent p of time ~ elements^p since the previous size")


if __name__ == "__main__":
    main()
