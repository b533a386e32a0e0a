"""Benchmark: does the segment stage separate touching objects on volumes it did not make?

The volumes come from the phantom families of ``tests/tasks/segment_families.py``
(made without ctflow's simulator): sphere packings (sand / powder grains) at
three radius ranges, pairs of bone-like tubes along z and tilted, bundles of
three and four, an industrial part, and the thin and curved families of
``tests/tasks/segment_families_thin.py`` (thin rings, U-shaped and helical
tubes, a holed shell, a Y-branching tube, a cap touching a blob; one summary
row each). Each volume is segmented by

* **porespy's SNOW** (:func:`peers.snow`: Otsu, then
  ``snow_partitioning(binary, r_max=4, sigma=0.4)``), the yardstick;
* **ctflow** (:func:`ctflow.tasks.segment.segment_volume`), once per marker
  strategy of ``CTFLOW_STRATEGIES``, with ``phases = "auto"`` and ctflow's
  default parameters otherwise (nothing is tuned per family);

and scored against the truth objects (ids >= 2; 1 is an envelope, 0 air) with
:func:`ctflow.tasks.kernels.segment.matching.match_objects`: one-to-one matches at
IoU >= 0.5, merged labels, split objects, the matched pairs' smallest Dice.
The rows of one volume are printed together, then a summary per family.
Times are wall-clock seconds of one call, after a warm-up call (numba's
compilation excluded), on one process.

    python benchmarks/segment_generality.py [--n 96] [--families spheres,tubes,rings,u,...]
                                            [--seeds 5] [--markers auto,study,distance]
                                            [--no-ctflow] [--no-snow]
    python benchmarks/segment_generality.py --stage 128 [--chunk 64] [--repeat 3]

``--stage`` times the chunked stage (``markers = "auto"``) on a 2-worker
LocalCluster (1 thread each), reading the volume from zarr as the stage does,
against SNOW in one process, on one sphere packing.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "tasks"))
sys.path.insert(0, str(HERE))

# ----------------------------------------------------------------------------------------------
# ctflow's marker strategies to compare (the segment stage's ``markers`` parameter)
CTFLOW_STRATEGIES = ["auto", "study", "distance"]
# ----------------------------------------------------------------------------------------------

FAMILIES = ("spheres", "tubes", "bundle", "industrial", "rings", "u", "helix", "shell", "y", "shell_blob")

#: the thin families' rows in the tables (their generators: ``segment_families_thin.THIN_FAMILIES``)
THIN_ROWS = {"rings": "thin rings", "u": "U tube", "helix": "helix", "shell": "holed shell",
             "y": "Y branch", "shell_blob": "cap touching a blob"}


#: the materials: "auto" (grains in air are two phases, bones in tissue three), as a user of such scans sets it
PHASES = "auto"


def run_ctflow(volume: np.ndarray, markers: str) -> np.ndarray:
    """ctflow's segment_volume with its defaults, ``markers`` and :data:`PHASES`."""
    from ctflow.tasks.segment import segment_volume

    return segment_volume(volume, markers=markers, phases=PHASES)


def volumes(n: int, families: tuple[str, ...], seeds: int):
    """Yield (family, seed, volume, truth, info) for the benchmark's volumes."""
    from segment_families import THIN_FAMILIES, industrial_part, sphere_packing, textured_tubes

    if "spheres" in families:
        for radii in ((4, 7), (6, 10), (8, 14)):
            for seed in range(seeds):
                yield (f"spheres r{radii[0]}-{radii[1]}", seed, *sphere_packing(n, radii=radii, seed=seed))
    if "tubes" in families:
        for tilt in (0, 40):  # the case: pairs whose gap narrows to 1.5 voxels, along z and tilted
            for seed in range(seeds):
                yield (f"tubes tilt {tilt} gap 1.5", seed, *textured_tubes(n, gap=1.5, tilt_deg=tilt, seed=seed))
        for tilt, gap, seed in ((0, 1.0, 0), (0, 2.0, 2), (30, 1.5, 3), (45, 1.5, 4)):
            yield (f"tubes tilt {tilt} gap {gap}", seed, *textured_tubes(n, gap=gap, tilt_deg=tilt, seed=seed))
    if "bundle" in families:
        for seed in range(seeds):
            yield ("bundle of 3 gap 1.5", seed, *textured_tubes(n, count=3, gap=1.5, seed=seed))
        yield ("bundle of 4 gap 1.5", 1, *textured_tubes(n, count=4, gap=1.5, seed=1))
    if "industrial" in families:
        for seed in range(seeds):
            yield ("industrial part", seed, *industrial_part(n, seed=seed))
    for name, row in THIN_ROWS.items():
        if name in families:
            for seed in range(seeds):
                yield (row, seed, *THIN_FAMILIES[name](n, seed))


def timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t


def methods(args) -> list[tuple[str, object]]:
    """[(name, volume -> labels)], after one warm-up call each on a small sphere packing."""
    from segment_families import sphere_packing

    out = []
    warm = sphere_packing(48, radii=(4, 7), count=12, seed=99)[0]
    if not args.no_snow:
        from peers import snow

        snow(warm)
        out.append(("porespy SNOW", snow))
    if not args.no_ctflow:
        for strategy in dict.fromkeys(args.markers.split(",")):  # each once, in the order given
            run_ctflow(warm, strategy)
            out.append((f"ctflow {strategy}", lambda v, s=strategy: run_ctflow(v, s)))
    return out


#: the segment stage on a volume read from TIFF, as a user runs it (also benchmarks/segment.py's)
STAGE_WORKFLOW = """
[workflow]
name = "{name}"
store = "store"
chunks = [{chunks}]
[stages.vol]
task = "load"
format = "tiff-volume"
path = "volume.tif"
spacing_mm = [1.0, 1.0, 1.0]

[stages.seg]
task = "segment"
input = "vol"
markers = "auto"
in_memory_mib = {mib}
"""


def stage_time(n: int, *, chunk: int, repeat: int) -> None:
    """The segment stage as a user runs it (a workflow on a 2-worker LocalCluster, 1 thread each, the
    volume read from the store) against SNOW in one process, on one sphere packing: the stage's defaults
    (a volume this small is one task) and the chunked pipeline (``in_memory_mib = 0``). The cluster is
    started once and warmed by one run of each (imports and numba's cache off the clock, as SNOW's)."""
    import tempfile

    import tifffile
    from ctflow.tasks.kernels.segment.matching import match_objects
    from distributed import LocalCluster
    from peers import snow
    from segment_families import sphere_packing

    from ctflow import Workflow

    vol, truth, info = sphere_packing(n, radii=(6, 10), count=int(40 * (n / 96) ** 3), seed=0)
    snow(vol[:48, :48, :48])
    rows = {}
    with tempfile.TemporaryDirectory() as tmp, LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
            worker_dashboard_address=None, silence_logs=40) as cluster:
        address = cluster.scheduler_address
        tifffile.imwrite(Path(tmp) / "volume.tif", vol)
        flows = {}
        for name, mib in (("ctflow auto, as shipped", 32), ("ctflow auto, chunked", 0)):
            path = Path(tmp) / f"{mib}.toml"
            path.write_text(STAGE_WORKFLOW.format(name="generality-stage", chunks=f"{chunk}, {chunk}, {chunk}",
                                                  mib=mib))
            flows[name] = Workflow.load(path)
            assert flows[name].run(address).ok
        rows = {"porespy SNOW, 1 process": [], **{name: [] for name in flows}}
        results = {}
        for _ in range(repeat):  # interleaved: the machine is shared
            labels, secs = timed(snow, vol)
            rows["porespy SNOW, 1 process"].append(secs)
            results["porespy SNOW, 1 process"] = labels
            for name, wf in flows.items():
                r = wf.run(address, force=["seg"])
                assert r.ok, r.stages["seg"].error
                rows[name].append(r.stages["seg"].seconds)
                results[name] = wf.artifact("seg")["labels"][...]
                pipeline = wf.meta("seg")["metrics"]["pipeline"]
                rows.setdefault(f"{name} pipeline", pipeline)
    t_snow = statistics.median(rows["porespy SNOW, 1 process"])
    print(f"stage time at {n}^3, {len(np.unique(truth[truth >= 2]))} grains (radius 6-10, blur {info['blur']:.2f}), "
          f"{chunk}^3 chunks, 2 workers, median of {repeat} (interleaved)")
    for name in ("porespy SNOW, 1 process", *flows):
        m = match_objects(truth, results[name], truth_ids=2, label_ids=2 if name in flows else 1)
        t = statistics.median(rows[name])
        extra = f" ({rows[name + ' pipeline']})" if name in flows else ""
        print(f"{name + extra:44s} {t:7.2f} s  matched {m['matched_fraction']:.3f}  ({t / t_snow:.2f}x SNOW's time)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=96, help="the volumes' edge, voxels (default 96)")
    ap.add_argument("--families", default=",".join(FAMILIES), help=f"comma-separated, of {', '.join(FAMILIES)}")
    ap.add_argument("--seeds", type=int, default=5, help="seeds per sphere radius range, tube tilt, thin family (default 5)")
    ap.add_argument("--no-ctflow", action="store_true", help="porespy only")
    ap.add_argument("--markers", default=",".join(CTFLOW_STRATEGIES),
                    help=f"ctflow's marker strategies to run, comma-separated (default {','.join(CTFLOW_STRATEGIES)})")
    ap.add_argument("--no-snow", action="store_true", help="ctflow only")
    ap.add_argument("--stage", type=int, default=0, metavar="N",
                    help="instead: time the chunked stage on 2 workers at N^3 against SNOW (the issue's 128)")
    ap.add_argument("--chunk", type=int, default=64, help="chunk edge for --stage (default 64)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per timing for --stage (default 3)")
    args = ap.parse_args(argv)
    if args.stage:
        stage_time(args.stage, chunk=args.chunk, repeat=args.repeat)
        return
    families = tuple(f.strip() for f in args.families.split(",") if f.strip())
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        ap.error(f"--families: unknown family {unknown[0]!r}; pick from {', '.join(FAMILIES)}")
    bad = [m for m in args.markers.split(",") if m not in CTFLOW_STRATEGIES]
    if bad:
        ap.error(f"--markers: unknown strategy {bad[0]!r}; pick from {', '.join(CTFLOW_STRATEGIES)}")

    from ctflow.tasks.kernels.segment.matching import match_objects

    runs = methods(args)
    head = (f"{'family':24s} {'seed':>4s} {'blur':>5s} {'noise':>5s} {'n_truth':>7s}  {'method':16s} "
            f"{'found':>5s} {'matched':>7s} {'merges':>6s} {'splits':>6s} {'min Dice':>8s} {'s':>6s}")
    print(f"segment generality at {args.n}^3; matched: one-to-one at IoU >= 0.5, of the truth objects "
          f"(ids >= 2); noise: sd / contrast")
    print(head)
    print("-" * len(head))
    summary: dict[tuple[str, str], list[dict]] = {}
    for family, seed, vol, truth, info in volumes(args.n, families, args.seeds):
        first = True
        n_truth = int(len(np.unique(truth[truth >= 2])))
        for name, fn in runs:
            try:
                labels, secs = timed(fn, vol)
                m = match_objects(truth, labels, truth_ids=2, label_ids=2)
            except Exception as e:  # a failure is a row of the table, not the end of the benchmark
                m, secs = None, float("nan")
                err = f"{type(e).__name__}: {str(e).splitlines()[0][:60]}"
            lead = (f"{family:24s} {seed:4d} {info['blur']:5.2f} {info['noise'] / info['contrast']:5.2f} "
                    f"{n_truth:7d}") if first else " " * 49
            first = False
            if m is None:
                print(f"{lead}  {name:16s} failed: {err}")
                summary.setdefault((family, name), []).append({
                    "matched_fraction": 0.0, "merges": 0, "splits": 0, "min_dice": None, "s": secs, "failed": True,
                    "matched": (), "n_truth": n_truth})
                continue
            md = f"{m['min_dice']:8.3f}" if m["min_dice"] is not None else f"{'-':>8s}"
            print(f"{lead}  {name:16s} {m['n_found']:5d} {m['matched_fraction']:7.3f} {m['merges']:6d} "
                  f"{m['splits']:6d} {md} {secs:6.2f}")
            summary.setdefault((family, name), []).append({**m, "s": secs})
        sys.stdout.flush()

    print()
    print("summary per family: mean matched fraction, objects matched of all, total merges and splits, the "
          "smallest Dice of a matched object, median seconds, volumes where the method matched fewer than SNOW")
    print(f"{'family':24s} {'method':16s} {'volumes':>7s} {'matched':>7s} {'objects':>9s} {'merges':>6s} "
          f"{'splits':>6s} {'min Dice':>8s} {'s':>6s} {'< SNOW':>6s}")
    for (family, name), rows in summary.items():
        fails = sum(r.get("failed", False) for r in rows)
        note = f"  ({fails} failed)" if fails else ""
        dice = [r["min_dice"] for r in rows if r.get("min_dice") is not None]
        md = f"{min(dice):8.3f}" if dice else f"{'-':>8s}"
        found = sum(len(r.get("matched", ())) for r in rows)
        total = sum(r.get("n_truth", 0) for r in rows)
        snow = summary.get((family, "porespy SNOW"))
        fewer = "-" if snow is None or name == "porespy SNOW" else str(sum(
            len(r.get("matched", ())) < len(s.get("matched", ())) for r, s in zip(rows, snow, strict=True)))
        print(f"{family:24s} {name:16s} {len(rows):7d} {statistics.mean(r['matched_fraction'] for r in rows):7.3f} "
              f"{f'{found}/{total}':>9s} {sum(r['merges'] for r in rows):6d} {sum(r['splits'] for r in rows):6d} "
              f"{md} {statistics.median(r['s'] for r in rows):6.2f} {fewer:>6s}{note}")

if __name__ == "__main__":
    # writes docs/benchmarks/segment_generality.md from what main() prints
    from _report import recording

    with recording("segment_generality", "Segmentation on volumes ctflow did not make"):
        main()
