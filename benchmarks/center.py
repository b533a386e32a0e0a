"""The rotation centre against its peers, in one run (issue 28, item 1).

Synthetic scans: exact line integrals of random ellipses (``tests/tasks/analytic.py``) about
an axis at a known, fractional column; 181 views over 180 deg plus one step (so the 0/180
pair exists), ``--n`` columns, five detector rows of different phantoms about the same axis.
Conditions:

* ``clean``: the object inside the field of view at every angle;
* ``truncated``: the object's radius 1.25 times the axis' distance to the nearer detector edge
  (truncated on that side; on both with the axis in the middle);
* ``counts``: 2e4 open-beam counts (Poisson), a flat field 15 % off across the detector
  and drifting 5 % over the scan, then ``-log``; the object as in ``clean``.

Methods, each on the same sinograms (the single-row ones on row 0):

* ``ctflow``: ``center.find_center`` on the five rows (Vo per row, their median, the pair check);
* ``ctflow vo``: ``center.find_center_vo`` on row 0;
* ``centroid``: the sinusoid fit of the projections' centroids this replaces (``fbp.find_center``);
* ``algotom vo``: algotom's ``find_center_vo``, default range ``ncol/2 +- ncol/16``;
* ``algotom vo full``: the same with ``start=0, stop=ncol-1``;
* ``algotom pair``: algotom's ``find_center_based_phase_correlation`` on views 0 and 180.

Printed: per condition and axis position, the median and largest |error| (px) over the
seeds, then each method's median time per call; then the bundled real scans (data/real/), whole
and cropped to their first 62 % of columns (the axis then at 75-86 % of the width, the object cut
off), where algotom's Vo centre and its 0/180 pair are the references. The machine is shared:
compare times within one run. Run: .venv/bin/python benchmarks/center.py [--seeds 5] [--n 512]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "tasks"))
from analytic import ellipse_projection  # noqa: E402
from ctflow.tasks.kernels.recon import center  # noqa: E402
from ctflow.tasks.kernels.recon.fbp import find_center as centroid_fit  # noqa: E402

POSITIONS = (0.5, 0.3, 0.15, 0.85)
CONDITIONS = ("clean", "truncated", "counts")
THETA = np.arange(181) * np.pi / 180
ROWS = 5


def ellipses(rng, radius, count=12):
    out = [(1.0, 0.0, 0.0, 0.9 * radius, 0.75 * radius, 10.0)]
    for _ in range(count):
        r = rng.uniform(0.04, 0.2) * radius
        rho, phi = rng.uniform(0, 0.9 * radius - 1.3 * r), rng.uniform(0, 2 * np.pi)
        out.append((rng.uniform(-0.5, 0.8), rho * np.cos(phi), rho * np.sin(phi), r,
                    r * rng.uniform(0.5, 1.0), rng.uniform(0, 180)))
    return out


def make_scan(condition: str, fraction: float, seed: int, n: int):
    """(sinograms (181, ROWS, n), true centre)."""
    rng = np.random.default_rng(seed)
    c = fraction * (n - 1) + rng.uniform(-0.5, 0.5)
    near = min(c, n - 1 - c)
    radius = (1.25 if condition == "truncated" else 0.9) * near
    t = np.arange(n) - c
    rows = np.stack([ellipse_projection(THETA[:, None], t[None, :], ellipses(rng, radius))
                     for _ in range(ROWS)], axis=1)
    if condition == "counts":
        rows = rows * (3.0 / rows.max())
        flat = (2e4 * (1 + 0.15 * np.linspace(-1, 1, n))[None, None, :]
                * (1 + 0.05 * np.linspace(0, 1, THETA.size))[:, None, None])
        rows = -np.log(np.clip(rng.poisson(flat * np.exp(-rows)), 1, None) / 2e4)
    return rows, c


def methods(n: int) -> dict:
    runs = {
        "ctflow": lambda s, th: center.find_center(s, th).center,
        "ctflow vo": lambda s, th: center.find_center_vo(s[:, 0], th),
        "centroid": lambda s, th: centroid_fit(s[:, 0], th),
    }
    try:
        import algotom.prep.calculation as calc
    except ImportError as e:
        print(f"algotom: skipped ({e})")
        return runs
    half = THETA < np.pi - 1e-9
    runs["algotom vo"] = lambda s, th: float(calc.find_center_vo(s[half, 0], ncore=1))
    runs["algotom vo full"] = lambda s, th: float(calc.find_center_vo(s[half, 0], start=0, stop=n - 1,
                                                                      ncore=1))
    if hasattr(calc, "find_center_based_phase_correlation"):
        runs["algotom pair"] = lambda s, th: float(calc.find_center_based_phase_correlation(s[0], s[180]))
    return runs


def _cells(values, fmt="{:7.2f}") -> str:
    return " ".join(fmt.format(v).rjust(16) for v in values)


def synthetic(seeds: int, n: int) -> None:
    runs = methods(n)
    names = list(runs)
    errors = {(cond, pos): {m: [] for m in names} for cond in CONDITIONS for pos in POSITIONS}
    times = {m: [] for m in names}
    for cond in CONDITIONS:
        for pos in POSITIONS:
            for seed in range(seeds):
                sinos, truth = make_scan(cond, pos, 1000 * seed + int(100 * pos), n)
                for m in names:  # interleaved, scan by scan
                    t = time.perf_counter()
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        found = runs[m](sinos, THETA)
                    times[m].append(time.perf_counter() - t)
                    errors[cond, pos][m].append(abs(found - truth))
    print(f"|error| (px), median / max over {seeds} seeds; {n} columns, 181 views (180 deg + 1 step), "
          f"{ROWS} rows for ctflow")
    print("condition  axis".ljust(18) + " ".join(m.rjust(16) for m in names))
    for (cond, pos), per in errors.items():
        cells = [f"{np.median(per[m]):.2f} / {np.max(per[m]):.2f}" for m in names]
        print(f"{cond:10s} {pos:4.0%}".ljust(18) + " ".join(c.rjust(16) for c in cells))
    every = {m: np.concatenate([errors[k][m] for k in errors]) for m in names}
    print("all: median".ljust(18) + " ".join(f"{np.median(every[m]):.2f}".rjust(16) for m in names))
    print("all: <= 0.5 px".ljust(18) + " ".join(f"{np.mean(every[m] <= 0.5):.0%}".rjust(16) for m in names))
    print("all: <= 1 px".ljust(18) + " ".join(f"{np.mean(every[m] <= 1.0):.0%}".rjust(16) for m in names))
    print("time (s), median".ljust(18) + " ".join(f"{np.median(times[m]):.3f}".rjust(16) for m in names))


def _real_runs(sinos, theta, row, pair, calc) -> dict:
    half = theta - theta[0] < np.pi - 1e-6
    n = sinos.shape[-1]
    runs = {"ctflow": lambda: center.find_center(sinos, theta).center,
            "ctflow vo (row)": lambda: center.find_center_vo(sinos[:, row], theta),
            "centroid (row)": lambda: centroid_fit(sinos[:, row], theta)}
    if calc is not None:
        runs["algotom vo"] = lambda: float(calc.find_center_vo(sinos[half, row], ncore=1))
        runs["algotom vo full"] = lambda: float(calc.find_center_vo(sinos[half, row], start=0, stop=n - 1,
                                                                      ncore=1))
        runs["algotom pair"] = lambda: float(calc.find_center_based_phase_correlation(sinos[pair[0]],
                                                                                      sinos[pair[1]]))
    return runs


def real() -> None:
    try:
        from real_data import load_real_scan, minus_log, reference
    except ImportError as e:
        print(f"real scans: skipped ({e})")
        return
    try:
        import algotom.prep.calculation as calc
    except ImportError:
        calc = None
    ref = reference()
    heads = ("ctflow", "ctflow vo (row)", "centroid (row)", "algotom vo", "algotom vo full", "algotom pair")
    print("\nreal scans (data/real/): centre (column) and time; the single-row methods on the reference row;"
          " 'right 62 %': the detector's first 62 % of columns (the axis at 75-86 % of them, the object cut)")
    print("scan".ljust(24) + " ".join(h.rjust(18) for h in heads))
    for name, crop in [(n, c) for n in ("i13_24737", "tomopy_tooth") for c in ("whole", "right 62 %")]:
        s = load_real_scan(name)
        cols = slice(None) if crop == "whole" else slice(None, int(0.62 * s["projections"].shape[-1]))
        sinos = minus_log(s["projections"][..., cols], s["flats"][..., cols], s["darks"][..., cols])
        theta, row = s["theta_rad"], s["row"]
        i, j = ref[name]["pair_indices"]
        runs = _real_runs(sinos, theta, row, (i, j), calc)
        cells = []
        for h in heads:
            if h not in runs:
                cells.append("-")
                continue
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                value = runs[h]()
            cells.append(f"{value:.2f} {time.perf_counter() - t:.2f}s")
        print(f"{name} {crop}".ljust(24) + " ".join(c.rjust(18) for c in cells))
        res = center.find_center(sinos, theta)
        print(" " * 24 + f"ctflow: {res.method}, confidence {res.confidence:.2f}, rows {list(res.rows)}, "
              f"spread {res.spread:.2f} px, pair {res.pair if res.pair is None else round(res.pair, 2)}, "
              f"warning {res.warning}; algotom pair on views {i}, {j} "
              f"({np.degrees(theta[j] - theta[i]):.2f} deg apart)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--n", type=int, default=512, help="detector columns of the synthetic scans")
    a = ap.parse_args(argv)
    synthetic(a.seeds, a.n)
    real()


if __name__ == "__main__":
    from _report import recording  # writes docs/benchmarks/center.md from what main() prints

    with recording("center", "The rotation centre: the finders against each other"):
        main()
