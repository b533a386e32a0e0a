"""Engine overhead: a fully cached 20-stage workflow, and key cost vs artifact size.

Prints two tables:

1. the wall time of ``Workflow.load(path).run()`` on a fully cached 20-stage
   workflow (load, validate, keys, cache checks, run record), excluding the
   interpreter's and a cluster's start (a fully cached run starts no cluster);
   target < 0.5 s;
2. the time to compute the key of a stage downstream of a 1 MB artifact and of
   a 1 GB artifact, which must be the same: keys never read artifact data.

Run: ``.venv/bin/python benchmarks/engine.py [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "toyplugin"))
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests" / "toyplugin"), os.environ.get("PYTHONPATH", "")])

from ctflow import Workflow  # noqa: E402


def chain_workflow(directory: Path, n_stages: int, shape: tuple[int, int, int], chunks) -> Path:
    lines = ["[workflow]", 'name = "bench"', 'store = "store"', f"chunks = {list(chunks)}", "",
             "[stages.s00]", 'task = "make"', f"shape = {list(shape)}", ""]
    for i in range(1, n_stages):
        up = f"s{(i - 1) // 2:02d}" if i > 1 else "s00"  # a binary tree of scale stages
        lines += [f"[stages.s{i:02d}]", 'task = "scale"', f'input = "{up}"', f"factor = {1 + i / 100}", ""]
    path = directory / "workflow.toml"
    path.write_text("\n".join(lines))
    return path


def median_time(fn, repeat: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="a 64 MB artifact instead of 1 GB")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # 1. cached overhead
        d = tmp / "cached"
        d.mkdir()
        path = chain_workflow(d, 20, (8, 32, 32), (8, 32, 32))
        first = Workflow.load(path).run("sync")
        assert first.ok and len(first.stages) == 20
        Workflow.load(path).run()  # warm the module caches

        def cached_run():
            r = Workflow.load(path).run()
            assert all(s.status == "cached" for s in r.stages.values())

        med, times = median_time(cached_run, 21)
        print("engine overhead, fully cached 20-stage workflow (default scheduler; no cluster starts)")
        print(f"{'runs':>6} {'median s':>10} {'min s':>8} {'max s':>8} {'target s':>9}")
        print(f"{len(times):>6} {med:>10.4f} {min(times):>8.4f} {max(times):>8.4f} {0.5:>9.1f}")
        print()

        # 2. key cost vs artifact size
        sizes = {"1 MB": (64, 64, 64), "1 GB" if not args.quick else "64 MB": (640, 640, 640) if not args.quick else (256, 256, 256)}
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

            med, _ = median_time(key_of_downstream, 31)
            rows.append((label, logical, nbytes, write_s, med))
        print("key of a stage downstream of an artifact (Workflow.load + keys; median of 31)")
        print(f"{'artifact':>8} {'array bytes':>13} {'on disk':>13} {'write s':>8} {'key ms':>8}")
        for label, logical, nbytes, write_s, med in rows:
            print(f"{label:>8} {logical:>13,} {nbytes:>13,} {write_s:>8.2f} {med * 1e3:>8.3f}")
        ratio = rows[1][4] / rows[0][4]
        print(f"ratio (large / small): {ratio:.2f}  (1.00 = independent of size)")


if __name__ == "__main__":
    main()
