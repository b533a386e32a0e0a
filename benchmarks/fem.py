"""Benchmark of the fem stage's solvers: a voxel box in compression, 10^4 to 10^6 dofs and beyond.

The box is n × n × 2n voxels of 0.1 mm (``--sizes`` counts elements: 3.3e5 is 1.04 M dofs),
E = 17 GPa, ν = 0.3, fixed at z = 0 and pressed 0.01 mm at the top. Each run is a
subprocess of its own, so its peak RSS is that solve's own:

- ``skfem``: the built-in solver, timed over the whole solve (geometry, assembly,
  constraints, AMG set-up, CG, reactions, element fields), CG to ``--rtol``;
- ``ccx-scaling``, ``ccx-cholesky``: CalculiX on the same deck with
  ``*STATIC, SOLVER=ITERATIVE SCALING`` / ``ITERATIVE CHOLESKY`` (deck writing, ccx, reading);
- ``ccx-spooles``: ccx's default direct solver (slow beyond 10^5 dofs: only up to ``--direct-max``).

Prints, per size and solver, the median wall time of ``--repeat`` runs, CPU time, dofs per
second, peak RSS, CG iterations and the relative differences from the built-in
solver's answer (reaction force and displacement L2); then the largest model that fits
in ``--memory`` GiB, extrapolated linearly from the peak RSS of the two largest sizes.
ccx runs on ``--threads`` threads; the built-in solver runs on one.

    python benchmarks/fem.py [--sizes 1e4 1e5 3.3e5] [--solvers skfem ccx-scaling] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CCX_SOLVERS = {"ccx-scaling": "ITERATIVE SCALING", "ccx-cholesky": "ITERATIVE CHOLESKY", "ccx-spooles": "SPOOLES"}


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


def box_model(n_elements: int):
    from ctflow.tasks.kernels.fem import femodel, fesolve

    mesh = box_mesh(n_elements)
    points, cells, cell_sets = fesolve.hexahedra(mesh)
    return femodel.build_model(points, cells, point_sets=dict(mesh.point_sets), cell_sets=cell_sets,
                               materials={"default": {"E": 17000.0, "nu": 0.3}},
                               load={"fix": "zmin", "displace": {"set": "zmax", "axis": "z", "value": -0.01}},
                               analysis="static")


def one(n_elements: int, solver: str, *, element: str, rtol: float, threads: int, out: Path) -> dict:
    from ctflow.tasks.kernels.fem import calculix, skfem_solver

    t = time.perf_counter()
    model = box_model(n_elements)
    row = {"elements": len(model.cells), "dofs": model.n_dofs, "solver": solver, "model_s": time.perf_counter() - t}
    cpu0, t0 = time.process_time(), time.perf_counter()
    if solver == "skfem":
        geometry = skfem_solver.hex_geometry(model.points, model.cells)
        t_geometry = time.perf_counter() - t0
        sol = skfem_solver.solve_static(model, rtol=rtol, geometry=geometry, element=element)
        t_fields = time.perf_counter()
        skfem_solver.element_fields(geometry, sol.displacement, E=model.E, nu=model.nu)
        phases = {**sol.seconds, "geometry": t_geometry, "fields": time.perf_counter() - t_fields}
        reaction, displacement, iterations = float(sol.reaction[model.loaded_dofs()].sum()), sol.displacement, \
            sol.iterations
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        cpu = time.process_time() - cpu0
    else:
        work = Path(tempfile.mkdtemp(prefix="ctflow-bench-ccx-"))
        try:
            deck = calculix.write_deck(model, work / f"{calculix.JOB}.inp", element=element)
            deck.write_text(deck.read_text().replace("*STATIC\n", f"*STATIC, SOLVER={CCX_SOLVERS[solver]}\n"))
            res = calculix.run_ccx(deck, timeout=7200, threads=threads)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        phases = {"ccx": res.seconds}
        reaction, displacement, iterations = float(res.reaction[model.loaded_axis]), res.displacement, None
        child = resource.getrusage(resource.RUSAGE_CHILDREN)
        peak = child.ru_maxrss / 1024
        cpu = time.process_time() - cpu0 + child.ru_utime + child.ru_stime
    row.update(seconds=time.perf_counter() - t0, cpu_s=cpu, peak_MiB=peak, iterations=iterations,
               reaction_N=reaction, phases=phases)
    np.save(out, displacement)
    return row


def _run(size: float, solver: str, args, out: Path) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    cmd = [sys.executable, __file__, "--one", str(size), solver, "--element", args.element, "--rtol",
           str(args.rtol), "--threads", str(args.threads), "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=7200, env=env)
    if proc.returncode:
        return {"elements": int(size), "solver": solver, "error": proc.stderr.strip()[-300:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e4, 1e5, 3.3e5], help="elements")
    ap.add_argument("--solvers", nargs="+", default=["skfem", "ccx-scaling"],
                    choices=["skfem", *CCX_SOLVERS])
    ap.add_argument("--element", default="C3D8", choices=["C3D8", "C3D8I"])
    ap.add_argument("--rtol", type=float, default=1e-8, help="CG's relative residual (built-in solver)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of the built-in solver per size (median)")
    ap.add_argument("--ccx-repeat", type=int, default=1, help="runs of each ccx solver per size (median)")
    ap.add_argument("--threads", type=int, default=2, help="ccx's threads")
    ap.add_argument("--direct-max", type=float, default=1e5, help="largest size for ccx-spooles, elements")
    ap.add_argument("--memory", type=float, default=24.0, help="GiB for the largest-model estimate")
    ap.add_argument("--one", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        row = one(int(float(args.one[0])), args.one[1], element=args.element, rtol=args.rtol,
                  threads=args.threads, out=Path(args.out))
        print(json.dumps(row))
        return
    solvers = [s for s in args.solvers if s == "skfem" or shutil.which("ccx")]
    tmp = Path(tempfile.mkdtemp(prefix="ctflow-bench-fem-"))
    rows = []
    try:
        for size in args.sizes:
            reference = None
            for solver in solvers:
                if solver == "ccx-spooles" and size > args.direct_max:
                    continue
                runs = []
                for k in range(args.repeat if solver == "skfem" else args.ccx_repeat):
                    out = tmp / f"{solver}-{size:g}-{k}.npy"
                    runs.append(_run(size, solver, args, out))
                    if "error" in runs[-1]:
                        break
                    runs[-1]["u"] = out
                rows.append(_summarise(runs, reference))
                if solver == "skfem" and "error" not in rows[-1]:
                    reference = rows[-1]
        _print(rows, args)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _summarise(runs: list[dict], reference: dict | None) -> dict:
    if "error" in runs[-1]:
        return runs[-1]
    row = dict(runs[0])
    for key in ("seconds", "cpu_s", "model_s"):
        row[key] = float(np.median([r[key] for r in runs]))
    row["phases"] = {k: float(np.median([r["phases"][k] for r in runs])) for k in runs[0]["phases"]}
    row["peak_MiB"] = max(r["peak_MiB"] for r in runs)
    row["runs"] = len(runs)
    if reference is not None:
        u, u_ref = np.load(row["u"]), np.load(reference["u"])
        row["d_reaction"] = abs(row["reaction_N"] - reference["reaction_N"]) / abs(reference["reaction_N"])
        row["d_displacement"] = float(np.linalg.norm(u - u_ref) / np.linalg.norm(u_ref))
    return row


def _print(rows: list[dict], args) -> None:
    print(f"element {args.element}, CG rtol {args.rtol:g}, ccx on {args.threads} threads; "
          f"medians of {args.repeat} (built-in) and {args.ccx_repeat} (ccx) runs")
    head = (f"{'solver':12} {'elements':>9} {'dofs':>9} {'wall s':>8} {'CPU s':>8} {'dofs/s':>8} {'peak MiB':>9} "
            f"{'CG its':>6} {'reaction N':>11} {'dRF':>8} {'dU L2':>8}")
    print(head)
    for r in rows:
        if "error" in r:
            print(f"{r['solver']:12} {r['elements']:>9} failed: {r['error']}")
            continue
        its = "" if r["iterations"] is None else r["iterations"]
        diff = (f"{r['d_reaction']:>8.1e} {r['d_displacement']:>8.1e}" if "d_reaction" in r else f"{'':>8} {'':>8}")
        print(f"{r['solver']:12} {r['elements']:>9} {r['dofs']:>9} {r['seconds']:>8.2f} {r['cpu_s']:>8.2f} "
              f"{r['dofs'] / r['seconds']:>8.0f} {r['peak_MiB']:>9.0f} {its:>6} {r['reaction_N']:>11.4f} {diff}")
    print("dRF, dU L2: relative differences from the built-in solver's reaction force and displacement")
    print("\nbuilt-in solver's phases (median wall s):")
    for r in rows:
        if r.get("solver") == "skfem" and "phases" in r:
            print(f"  {r['dofs']:>9} dofs: model {r['model_s']:.2f} (not timed above) | "
                  + " ".join(f"{k} {v:.2f}" for k, v in r["phases"].items()))
    print(f"\nlargest model in {args.memory:g} GiB (linear in dofs through the two largest sizes' peak RSS):")
    for solver in dict.fromkeys(r["solver"] for r in rows):
        ok = sorted((r for r in rows if r["solver"] == solver and "error" not in r), key=lambda r: r["dofs"])
        if len(ok) < 2:
            continue
        a, b = ok[-2], ok[-1]
        slope = (b["peak_MiB"] - a["peak_MiB"]) / (b["dofs"] - a["dofs"])
        if slope <= 0:
            continue
        dofs = b["dofs"] + (args.memory * 1024 - b["peak_MiB"]) / slope
        print(f"  {solver:12} {slope * 1e6 / 1024:.2f} GiB per million dofs -> about {dofs / 1e6:.1f} M dofs "
              f"({dofs / 3 / 1e6:.2f} M nodes)")


if __name__ == "__main__":
    from _report import recording  # writes docs/benchmarks/fem.md from what main() prints

    with recording("fem", "The FE solver: the built-in solver against CalculiX"):
        main()
