"""Out-of-core benchmark: the array stages' time and worker memory at 128³, 256³ and 512³.

The workflow is ``workflows/large.toml`` (the hand, 720 fan-beam projections,
chunks [32, 256, 256]) run through the real CLI, ``ctflow run --only STAGE
--json``, with ``--set scan.shape=[n, n, n]`` and ``scan.voxel_size`` set so
that the field of view is the file's at every size (the same hand scanned
coarser or finer). The other parameters are the file's at every size; with
``--scale-voxel-params`` the ones given in voxels (``gap_voxels``,
``texture_radius``, ``neck_depth``, ``min_size``) follow the voxel size as
well, so that 256³ is hand.toml's scan-to-segmentation and 512³ is large.toml.

Each size gets a fresh store in a temporary directory, removed afterwards.
The stages run one ``ctflow`` call each, in order (the upstream ones are then
cached), so every stage has a LocalCluster of its own (``CTFLOW_WORKERS``
workers of one thread, as ``ctflow run`` makes it) and all that its workers do
belongs to it. Measured per stage:

* **time**: the seconds the engine records in the stage's meta.json (the
  stage's own work, without the interpreter's and the cluster's start), at each
  size, and the growth per doubling of the side (the voxel count grows 8x);
* **peak RSS**: a thread reads, every ``--interval`` s, the resident memory of
  every dask worker process (with its children) -- on Linux the kernel's
  high-water mark ``VmHWM``, so a peak between two reads is not missed -- and
  keeps the largest worker's; the bar is RSS(512³) <= 1.5 RSS(256³): memory
  bounded by the chunks, not by the volume;
* **speed-up** of each stage from 1 to 2 workers at ``--speedup-size``.

The sizes up to ``--repeat-max-size`` are run ``--repeats`` times and their
medians shown; larger ones once. The full default run (128³ three times, 256³
and 512³ once on 2 workers, 256³ on 1 worker) should take some 30 to 45
minutes on 2 idle cores, most of it the 512³ chain, and needs about 16 GB free
in the temporary directory (segment's uncompressed scratch at 512³). The load
average is printed at the start and the end: on a busy machine the times, and
above all the speed-up, say little.

Run: ``.venv/bin/python benchmarks/scale.py [--sizes 128 256 512] [--workers 1 2]
[--speedup-size 256] [--stages scan prep recon seg] [--scale-voxel-params]
[--json results.json]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
BAR = 1.5  # RSS(512³) / RSS(256³) at the same chunk shape
# parameters given in voxels: (stage task, key) -> the power of the voxel-size ratio they scale with
VOXEL_PARAMS = {("simulate", "gap_voxels"): 1, ("segment", "texture_radius"): 1,
                ("segment", "neck_depth"): 1, ("segment", "min_size"): 3}
MiB = 2**20


# ---------------------------------------------------------------- worker memory


def _high_water(pid: int) -> int | None:
    """The process's peak resident memory (VmHWM) in bytes, where /proc has it."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _peak_of(proc: psutil.Process) -> int:
    """The peak (or, without /proc, the current) RSS of ``proc`` plus its children's."""
    total = 0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            rss = p.memory_info().rss
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        total += max(rss, _high_water(p.pid) or 0)
    return total


class WorkerMemory(threading.Thread):
    """Samples the dask worker processes under one ``ctflow run`` process.

    The LocalCluster's workers are the ``multiprocessing`` spawn children of
    the CLI process (its nannies live in the CLI process itself; the resource
    tracker is not a worker).
    """

    def __init__(self, root_pid: int, interval: float):
        super().__init__(daemon=True)
        self.root_pid, self.interval = root_pid, interval
        self.workers: dict[int, psutil.Process] = {}
        self.others: set[int] = set()
        self.peak: dict[int, int] = {}
        self._done = threading.Event()

    def run(self) -> None:
        while True:
            self.sample()
            if self._done.wait(self.interval):
                return

    def stop(self) -> None:
        self._done.set()
        self.join()

    def sample(self) -> None:
        try:
            children = psutil.Process(self.root_pid).children()
        except psutil.NoSuchProcess:
            children = []
        for child in children:
            if child.pid in self.workers or child.pid in self.others:
                continue
            try:
                cmd = " ".join(child.cmdline())
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            if "spawn_main" in cmd:
                self.workers[child.pid] = child
            else:
                self.others.add(child.pid)
        for pid, proc in list(self.workers.items()):
            try:
                self.peak[pid] = max(self.peak.get(pid, 0), _peak_of(proc))
            except psutil.NoSuchProcess:
                del self.workers[pid]

    @property
    def largest(self) -> int:
        return max(self.peak.values(), default=0)


# ---------------------------------------------------------------- running the workflow


def ctflow_command() -> list[str]:
    script = Path(sys.executable).with_name("ctflow")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "from ctflow.cli import main; main()"]


def size_overrides(config, n: int, *, scale_voxel_params: bool) -> dict[str, object]:
    """``--set`` values for an ``n``³ scan with the workflow file's field of view."""
    sets: dict[str, object] = {}
    scan = next(s for s in config.order if config.stages[s].task.name == "simulate")
    p = config.stages[scan].params
    n_ref = max(p.shape)
    factor = n / n_ref  # voxels per mm, relative to the file's
    sets[f"{scan}.shape"] = [n, n, n]
    sets[f"{scan}.voxel_size"] = p.voxel_size / factor
    if scale_voxel_params:
        for name in config.order:
            spec = config.stages[name]
            for (task, key), power in VOXEL_PARAMS.items():
                if spec.task.name != task:
                    continue
                value = getattr(spec.params, key) * factor**power
                sets[f"{name}.{key}"] = max(1, round(value)) if isinstance(getattr(spec.params, key), int) \
                    else value
    return sets


def toml_value(value: object) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return json.dumps(value)


def run_stage(workflow: Path, stage: str, sets: dict[str, object], workers: int, interval: float,
              force: bool = False) -> dict:
    """One ``ctflow run --only stage`` (``--force stage`` with ``force``): the engine's record of the stage and
    its workers' peak RSS."""
    cmd = [*ctflow_command(), "run", str(workflow), "--only", stage, "--json"] + (["--force", stage] if force else [])
    for k, v in sets.items():
        cmd += ["--set", f"{k}={toml_value(v)}"]
    env = {**os.environ, "CTFLOW_WORKERS": str(workers)}
    env.pop("CTFLOW_SCHEDULER", None)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    memory = WorkerMemory(proc.pid, interval)
    memory.start()
    out, err = proc.communicate()
    memory.stop()
    wall = time.perf_counter() - t0
    try:
        record = json.loads(out.strip().splitlines()[-1])["stages"]
    except (IndexError, ValueError, KeyError):
        record = {}
    info = record.get(stage, {})
    others = [s for s, r in record.items() if s != stage and r.get("status") != "cached"]
    status = info.get("status", "failed")
    ok = ("computed", "cached")  # an upstream stage of a reused store comes from its cache
    error = info.get("error") or (err.strip().splitlines()[-1] if status not in ok and err.strip() else None)
    if others:
        status, error = "mixed", f"upstream stages computed in the same call: {', '.join(others)}"
    return {"stage": stage, "status": status, "error": error, "seconds": info.get("seconds"), "wall": wall,
            "peak_rss": memory.largest, "workers": len(memory.peak), "rc": proc.returncode}


def run_chain(workflow: Path, chain: list[str], n: int, workers: int, args, config) -> dict[str, dict]:
    """Every stage of ``chain`` at ``n``³ in a fresh store, one ``ctflow run`` each; with ``--reuse DIR`` in the
    store ``DIR/{n}-{workers}w``, kept, where the stages of ``--stages`` are recomputed and the others cached."""
    reuse = getattr(args, "reuse", None)
    tmp = Path(reuse) / f"{n}-{workers}w" if reuse else Path(tempfile.mkdtemp(prefix=f"ctflow-scale-{n}-", dir=args.tmp))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        sets = {"workflow.store": str(tmp / "store"),
                **size_overrides(config, n, scale_voxel_params=args.scale_voxel_params)}
        results: dict[str, dict] = {}
        for stage in chain:
            r = run_stage(workflow, stage, sets, workers, args.interval, force=bool(reuse) and stage in args.stages)
            results[stage] = r
            seconds = f"{r['seconds']:.1f} s" if r["seconds"] is not None else "-"
            print(f"  {n}³ {workers}w {stage:<6} {r['status']:<8} {seconds:>9}  (call {r['wall']:.1f} s)  "
                  f"largest worker {r['peak_rss'] / MiB:.0f} MiB" + (f"  {r['error']}" if r["error"] else ""),
                  file=sys.stderr, flush=True)
            if r["status"] not in ("computed", "cached"):
                break
        return results
    finally:
        if not reuse:
            shutil.rmtree(tmp, ignore_errors=True)


def median_of(runs: list[dict[str, dict]], stage: str, field: str) -> float | None:
    values = [r[stage][field] for r in runs if stage in r and r[stage]["status"] == "computed"]
    return statistics.median(values) if values else None


# ---------------------------------------------------------------- the tables


def per_doubling(a: float | None, b: float | None, n_a: int, n_b: int) -> float | None:
    """The growth factor of ``a -> b`` per doubling of the side from ``n_a`` to ``n_b``."""
    if not a or not b or n_b == n_a:
        return None
    return (b / a) ** (1 / math.log2(n_b / n_a))


def fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workflow", type=Path, default=ROOT / "workflows" / "large.toml")
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256, 512], help="sides n of the n³ volumes")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                    help="worker counts for the speed-up; the sizes run on the largest")
    ap.add_argument("--speedup-size", type=int, default=256, help="the side at which the speed-up is measured")
    ap.add_argument("--stages", nargs="+", default=["scan", "prep", "recon", "seg"])
    ap.add_argument("--repeats", type=int, default=3, help="runs of each size up to --repeat-max-size")
    ap.add_argument("--repeat-max-size", type=int, default=128, help="larger sizes run once")
    ap.add_argument("--scale-voxel-params", action="store_true",
                    help="scale the parameters given in voxels with the voxel size (the same segmentation)")
    ap.add_argument("--interval", type=float, default=0.2, help="seconds between memory samples")
    ap.add_argument("--tmp", default=None, help="where the temporary stores go (default: the system's)")
    ap.add_argument("--json", type=Path, default=None, help="also write every run's numbers here")
    ap.add_argument("--reuse", default=None, metavar="DIR",
                    help="keep each size's store in DIR/{n}-{w}w and reuse it: the upstream stages come from its "
                         "cache, the stages of --stages are recomputed (to time the segment stage alone at 512³: "
                         "--sizes 256 512 --workers 2 --stages seg --reuse DIR)")
    args = ap.parse_args()

    from ctflow import Workflow

    config = Workflow.load(args.workflow).config
    for s in args.stages:
        if s not in config.stages:
            ap.error(f"--stages {s}: {args.workflow.name} has no such stage; it has {', '.join(config.order)}")
    needed: set[str] = set()
    for s in args.stages:
        needed.update(config.upstream(s))
    chain = [s for s in config.order if s in needed]
    stages = [s for s in chain if s in args.stages]
    sizes = sorted(set(args.sizes))
    top = max(args.workers)
    others = sorted(set(args.workers) - {top})
    plan = [(n, top) for n in sizes]
    if others:
        if args.speedup_size not in sizes:
            plan.append((args.speedup_size, top))
        plan += [(args.speedup_size, w) for w in others]
    repeats = {n: args.repeats if n <= args.repeat_max_size else 1 for n, _ in plan}

    load = os.getloadavg()[0]
    print(f"{args.workflow.name}: stages {', '.join(stages)}; chunks {list(config.workflow.chunks)}; "
          f"{os.cpu_count()} cores, load average {load:.2f} at the start", flush=True)
    runs: dict[tuple[int, int], list[dict[str, dict]]] = {}
    t_all = time.perf_counter()
    for n, w in plan:
        for _ in range(repeats[n]):
            runs.setdefault((n, w), []).append(run_chain(args.workflow, chain, n, w, args, config))
    total = time.perf_counter() - t_all

    def med(n, w, stage, field):
        return median_of(runs.get((n, w), []), stage, field)

    rep = ", ".join(f"{n}³: {'median of ' + str(repeats[n]) if repeats[n] > 1 else 'one run'}" for n in sizes)
    sets = size_overrides(config, sizes[-1], scale_voxel_params=args.scale_voxel_params)
    print()
    print(f"stage time (s, the engine's meta.json 'seconds'), {top} worker{'s' * (top > 1)}; {rep}")
    print("parameters in voxels: " + ("scaled with the voxel size" if args.scale_voxel_params
                                      else f"{args.workflow.name}'s at every size") +
          f"; voxel size {sets[next(k for k in sets if k.endswith('.voxel_size'))]:g} mm at {sizes[-1]}³")
    steps = list(zip(sizes, sizes[1:], strict=False))
    head = f"{'stage':<8}" + "".join(f"{f'{n}³':>10}" for n in sizes)
    head += "".join(f"{f'x/2 {a}-{b}':>14}" for a, b in steps)
    print(head + f"{'voxels x/2':>12}")
    for stage in stages:
        t = [med(n, top, stage, "seconds") for n in sizes]
        line = f"{stage:<8}" + "".join(f"{fmt(v, '.1f'):>10}" for v in t)
        line += "".join(f"{fmt(per_doubling(t[i], t[i + 1], a, b), '.2f'):>14}" for i, (a, b) in enumerate(steps))
        print(line + f"{8:>12}")
    tot = [sum(med(n, top, s, "seconds") or 0 for s in stages) for n in sizes]
    line = f"{'total':<8}" + "".join(f"{v:>10.1f}" for v in tot)
    line += "".join(f"{fmt(per_doubling(tot[i], tot[i + 1], a, b), '.2f'):>14}" for i, (a, b) in enumerate(steps))
    print(line + f"{8:>12}")

    print()
    lo, hi = sizes[-2] if len(sizes) > 1 else sizes[-1], sizes[-1]
    bar_note = "" if (lo, hi) == (256, 512) else f" (the bar is set for 256³ -> 512³; here {lo}³ -> {hi}³)"
    print(f"largest worker's peak RSS (MiB, VmHWM of the worker and its children), {top} workers; "
          + (f"bar: RSS({hi}³) / RSS({lo}³) <= {BAR}{bar_note}" if len(sizes) > 1 else "one size: no ratio"))
    print(f"{'stage':<8}" + "".join(f"{f'{n}³':>10}" for n in sizes) + f"{'ratio':>8}{'bar':>6}")
    worst = None
    for stage in stages:
        m = [med(n, top, stage, "peak_rss") for n in sizes]
        ratio = m[-1] / m[-2] if len(m) > 1 and m[-1] and m[-2] else None
        verdict = "-" if ratio is None else ("PASS" if ratio <= BAR else "FAIL")
        if ratio is not None:
            worst = ratio if worst is None else max(worst, ratio)
        print(f"{stage:<8}" + "".join(f"{fmt(v and v / MiB, '.0f'):>10}" for v in m)
              + f"{fmt(ratio, '.2f'):>8}{verdict:>6}")
    if worst is not None:
        print(f"worst stage: {worst:.2f} -> {'PASS' if worst <= BAR else 'FAIL'}")

    if others:
        n = args.speedup_size
        print()
        print(f"speed-up at {n}³ ({'median of ' + str(repeats[n]) if repeats[n] > 1 else 'one run'})")
        ws = sorted(set(args.workers))
        print(f"{'stage':<8}" + "".join(f"{f'{w}w s':>10}" for w in ws)
              + "".join(f"{f'speed-up {w}w':>13}" for w in ws[1:]))
        for stage in stages:
            t = {w: med(n, w, stage, "seconds") for w in ws}
            print(f"{stage:<8}" + "".join(f"{fmt(t[w], '.1f'):>10}" for w in ws)
                  + "".join(f"{fmt(t[ws[0]] / t[w] if t[w] and t[ws[0]] else None, '.2f'):>13}" for w in ws[1:]))

    failed = [(n, w, s, r[s]["error"]) for (n, w), rs in runs.items() for r in rs for s in r
              if r[s]["status"] not in ("computed", "cached")]
    print()
    print(f"benchmark wall time {total / 60:.1f} min (with every call's interpreter and cluster start); "
          f"load average {os.getloadavg()[0]:.2f} at the end")
    for n, w, s, e in failed:
        print(f"FAILED: {n}³ on {w} worker(s), stage {s}: {e}")
    if args.json:
        args.json.write_text(json.dumps({
            "workflow": str(args.workflow), "stages": stages, "sizes": sizes, "workers": args.workers,
            "speedup_size": args.speedup_size, "scale_voxel_params": args.scale_voxel_params,
            "runs": [{"size": n, "workers": w, "stages": r} for (n, w), rs in runs.items() for r in rs],
        }, indent=1))
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    from _report import recording  # writes docs/benchmarks/scale.md from what main() prints

    with recording("scale", "Out-of-core volumes: time and worker memory from 128³ to 512³"):
        main()
