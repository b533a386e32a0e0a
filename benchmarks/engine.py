"""Engine overhead as a user pays it: fresh processes, side by side with Snakemake.

Prints two tables:

1. the wall time of fresh ``ctflow`` processes on a fully cached workflow
   (``status``, ``run`` with nothing to do, ``explain`` of its last stage),
   interleaved with Snakemake (``snakemake -n`` and ``snakemake`` with nothing
   to do) on a chain of as many rules as the workflow has stages, each rule
   copying its input; medians, and ctflow's time over Snakemake's. The bars:
   ``status`` at most ``snakemake -n``, a cached ``run`` at most 1.5 x
   Snakemake's nothing-to-do run;
2. the time to compute the key of a stage downstream of a 1 MB artifact and of
   a 1 GB artifact, which must be the same: keys never read artifact data.

The workflow (``--workflow``, default ``workflows/quick.toml``) is copied into a
temporary directory and computed there once, unless ``--in-place`` times it
with its own store (``ctflow run`` it first). Both tools run from this
interpreter's environment; the process start is part of every figure.

Run: ``.venv/bin/python benchmarks/engine.py [--quick] [--repeat 5]``, or
``.venv/bin/python benchmarks/engine.py --workflow workflows/hand.toml --in-place``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "toyplugin"))
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests" / "toyplugin"), os.environ.get("PYTHONPATH", "")])

from ctflow import Workflow  # noqa: E402

BIN = Path(sys.executable).parent


def chain_workflow(directory: Path, n_stages: int, shape: tuple[int, int, int], chunks) -> Path:
    lines = ["[workflow]", 'name = "bench"', 'store = "store"', f"chunks = {list(chunks)}", "",
             "[stages.s00]", 'task = "make"', f"shape = {list(shape)}", ""]
    for i in range(1, n_stages):
        up = f"s{(i - 1) // 2:02d}" if i > 1 else "s00"  # a binary tree of scale stages
        lines += [f"[stages.s{i:02d}]", 'task = "scale"', f'input = "{up}"', f"factor = {1 + i / 100}", ""]
    path = directory / "workflow.toml"
    path.write_text("\n".join(lines))
    return path


def snakemake_chain(directory: Path, n_rules: int) -> Path:
    """A Snakefile of ``n_rules`` rules, each copying the previous one's output, plus the ``all`` target."""
    directory.mkdir(parents=True, exist_ok=True)
    rules = [f"rule all:\n    input: 's{n_rules - 1}.txt'\n",
             "rule s0:\n    output: 's0.txt'\n    shell: 'echo 0 > {output}'\n"]
    rules += [f"rule s{i}:\n    input: 's{i - 1}.txt'\n    output: 's{i}.txt'\n    shell: 'cp {{input}} {{output}}'\n"
              for i in range(1, n_rules)]
    (directory / "Snakefile").write_text("\n".join(rules))
    return directory


def wall(cmd: list[str], cwd: Path, expect: str | None = None) -> float:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    refused = expect == "free in the store" and out.returncode == 2
    if (out.returncode != 0 and not refused) or (expect is not None and expect not in out.stdout + out.stderr):
        raise SystemExit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stdout[-2000:]}{out.stderr[-2000:]}")
    return seconds


def fresh_processes(workflow: Path, in_place: bool, repeat: int) -> None:
    if shutil.which("snakemake", path=str(BIN)) is None:
        raise SystemExit("snakemake is not installed: pip install -e '.[bench]'")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not in_place:
            doc = tomllib.loads(workflow.read_text())
            text = workflow.read_text().replace(f'store = "{doc["workflow"].get("store", ".ctflow")}"',
                                                'store = "store"', 1)
            workflow = tmp / workflow.name
            workflow.write_text(text)
        wf = Workflow.load(workflow)
        stages = wf.stages
        if not in_place:
            t0 = time.perf_counter()
            result = wf.run()
            if not result.ok:
                raise SystemExit(f"{workflow.name}: the first run failed: {result.failed}")
            print(f"{workflow.name}: computed once in {time.perf_counter() - t0:.1f} s")
        if any(s["status"] != "cached" for s in Workflow.load(workflow).status().values()):
            raise SystemExit(f"{workflow}: not every stage is cached; run: ctflow run {workflow}")
        smk = snakemake_chain(tmp / "snakemake", len(stages))
        wall([str(BIN / "snakemake"), "--cores", "1", "-q"], smk)  # make its outputs
        ctflow = str(BIN / "ctflow")
        commands = {
            "ctflow status": ([ctflow, "status", str(workflow)], workflow.parent, "cached"),
            "snakemake -n": ([str(BIN / "snakemake"), "-n", "--cores", "1"], smk, "Nothing to be done"),
            "ctflow run (cached)": ([ctflow, "run", str(workflow)], workflow.parent, "cached"),
            "snakemake (nothing to do)": ([str(BIN / "snakemake"), "--cores", "1"], smk, "Nothing to be done"),
            f"ctflow explain {stages[-1]}": ([ctflow, "explain", str(workflow), stages[-1]], workflow.parent,
                                             "is cached"),
        }
        absurd = tmp / "absurd" / "workflow.toml"
        absurd.parent.mkdir()
        absurd.write_text('[workflow]\nname = "absurd"\nstore = "store"\n\n[stages.scan]\ntask = "simulate"\n'
                          'phantom = "sphere"\nshape = [100000, 100000, 100000]\n')
        commands["ctflow run (refused: 100000^3)"] = ([ctflow, "run", str(absurd)], absurd.parent, "free in the store")
        times: dict[str, list[float]] = {name: [] for name in commands}
        for _ in range(repeat):  # interleaved, so that the machine's load falls on all alike
            for name, (cmd, cwd, expect) in commands.items():
                times[name].append(wall(cmd, cwd, expect))
        med = {name: statistics.median(t) for name, t in times.items()}
        print(f"fresh processes, {workflow.name} ({len(stages)} stages, all cached) and a {len(stages)}-rule "
              f"Snakemake chain; medians of {repeat}, interleaved")
        print(f"{'command':<28} {'median s':>9} {'min s':>7} {'max s':>7}")
        for name, t in times.items():
            print(f"{name:<28} {med[name]:>9.3f} {min(t):>7.3f} {max(t):>7.3f}")
        status_ratio = med["ctflow status"] / med["snakemake -n"]
        run_ratio = med["ctflow run (cached)"] / med["snakemake (nothing to do)"]
        print(f"ctflow status / snakemake -n: {status_ratio:.2f} (bar <= 1.00)")
        print(f"cached ctflow run / snakemake nothing to do: {run_ratio:.2f} (bar <= 1.50)")
        print()


def key_cost(quick: bool) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sizes = {"1 MB": (64, 64, 64), "1 GB" if not quick else "64 MB": (640, 640, 640) if not quick else (256, 256, 256)}
        rows = []
        for label, shape in sizes.items():
            d = tmp / label.replace(" ", "")
            d.mkdir()
            path = chain_workflow(d, 2, shape, (64, 256, 256))
            t0 = time.perf_counter()
            Workflow.load(path).run(os.environ.get("CTFLOW_SCHEDULER", "threads"), only=["s00"])
            write_s = time.perf_counter() - t0
            wf = Workflow.load(path)
            nbytes = wf.meta("s00")["size_bytes"]
            logical = 4 * shape[0] * shape[1] * shape[2]

            def key_of_downstream(path=path):
                Workflow.load(path).key("s01")

            times = []
            for _ in range(31):
                t0 = time.perf_counter()
                key_of_downstream()
                times.append(time.perf_counter() - t0)
            rows.append((label, logical, nbytes, write_s, statistics.median(times)))
        print("key of a stage downstream of an artifact (Workflow.load + keys, in this process; median of 31)")
        print(f"{'artifact':>8} {'array bytes':>13} {'on disk':>13} {'write s':>8} {'key ms':>8}")
        for label, logical, nbytes, write_s, med in rows:
            print(f"{label:>8} {logical:>13,} {nbytes:>13,} {write_s:>8.2f} {med * 1e3:>8.3f}")
        ratio = rows[1][4] / rows[0][4]
        print(f"ratio (large / small): {ratio:.2f}  (1.00 = independent of size)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="a 64 MB artifact instead of 1 GB")
    ap.add_argument("--workflow", type=Path, default=ROOT / "workflows" / "quick.toml")
    ap.add_argument("--in-place", action="store_true", help="time the workflow with its own (cached) store")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-keys", action="store_true", help="skip the key-cost table")
    args = ap.parse_args()
    fresh_processes(args.workflow.resolve(), args.in_place, args.repeat)
    if not args.no_keys:
        key_cost(args.quick)


if __name__ == "__main__":
    from _report import recording  # writes docs/benchmarks/engine.md from what main() prints

    with recording("engine", "The engine: the cached path against Snakemake"):
        main()
