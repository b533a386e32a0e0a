"""An existing dask cluster started with the distributed CLI, and a worker killed mid-stage."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ctflow import Workflow

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def external_cluster(tmp_path_factory):
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1, as a user would start them."""
    d = tmp_path_factory.mktemp("cluster")
    sched_file = d / "scheduler.json"
    env = dict(os.environ)
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    t0 = time.monotonic()
    while not sched_file.exists() and time.monotonic() - t0 < 60:
        time.sleep(0.1)
    for _ in range(2):
        procs.append(subprocess.Popen([str(BIN / "dask"), "worker", "--scheduler-file", str(sched_file),
                                       "--nthreads", "1", "--no-dashboard", "--memory-limit", "4GB"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
    address = json.loads(sched_file.read_text())["address"]
    from distributed import Client

    with Client(address, timeout="30s") as client:
        client.wait_for_workers(2, timeout=60)
    yield address
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()


def test_quick_workflow_on_an_existing_cluster_matches_a_local_run(external_cluster, tmp_path, cli):
    from distributed import Client

    quick = Path(__file__).parents[2] / "workflows" / "quick.toml"
    text = quick.read_text()
    ext = tmp_path / "ext.toml"
    ext.write_text(text.replace('store = ".ctflow"', f'store = "{tmp_path / "ext-store"}"'))
    loc = tmp_path / "loc.toml"
    loc.write_text(text.replace('store = ".ctflow"', f'store = "{tmp_path / "loc-store"}"'))
    proc = cli("run", ext, "--scheduler", external_cluster, "--json", timeout=600)
    assert proc.returncode == 0, proc.stderr
    remote = json.loads(proc.stdout)
    proc = cli("run", loc, "--json", timeout=600)  # a LocalCluster of its own
    assert proc.returncode == 0, proc.stderr
    local = json.loads(proc.stdout)
    assert {n: s["key"] for n, s in remote["stages"].items()} == {n: s["key"] for n, s in local["stages"].items()}
    a, b = Workflow.load(ext), Workflow.load(loc)
    for stage in a.stages:
        ma, mb = a.meta(stage), b.meta(stage)
        if stage in ("scan", "prep", "recon", "seg"):  # the stages that promise identical bytes
            assert ma["checksums"] == mb["checksums"], f"stage {stage} differs between the clusters"
        else:
            assert set(ma["checksums"]) == set(mb["checksums"]), f"stage {stage} wrote other files"
    # ctflow did not shut the cluster down
    with Client(external_cluster, timeout="10s") as client:
        assert len(client.scheduler_info()["workers"]) == 2


def test_worker_killed_mid_stage(external_cluster, write_workflow, tmp_path, cli):
    from distributed import Client

    marker = tmp_path / "started"
    path = write_workflow(f"""
        [workflow]
        name = "killworker"
        store = "store"
        chunks = [1, 8, 8]

        [stages.a]
        task = "make"
        shape = [16, 32, 32]

        [stages.slow]
        task = "sleepy"
        input = "a"
        seconds = 3
        marker = "{marker}"

        [stages.b]
        task = "scale"
        input = "slow"
    """)
    proc = subprocess.Popen([sys.executable, "-m", "ctflow.cli", "run", str(path), "--json", "--scheduler",
                             external_cluster], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ))
    t0 = time.monotonic()
    while not marker.exists():
        assert time.monotonic() - t0 < 120, "the stage never started"
        time.sleep(0.05)
    victim = int(marker.read_text())  # the worker process running the slow stage
    os.kill(victim, signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    if proc.returncode != 0:
        # allowed: one clear line per failed stage, no traceback
        assert "Traceback" not in err
        assert all(line.startswith("ctflow: ") for line in err.splitlines() if "ctflow" in line)
    # either way, the next run completes and nothing corrupt is left
    again = cli("run", path, "--json", "--scheduler", external_cluster, timeout=300)
    assert again.returncode == 0, again.stderr
    wf = Workflow.load(path)
    assert all(v["status"] == "ok" for v in wf.verify().values())
    with Client(external_cluster, timeout="10s") as client:
        client.wait_for_workers(1, timeout=30)


SLURM_TOY = """
[workflow]
name = "toy-slurm"
store = "store"
chunks = [4, 8, 8]

[workflow.cluster]
kind = "slurm"
workers = 2
threads = 1
memory = "2GiB"
options = { queue = "short", walltime = "00:10:00", scheduler_options = { host = "127.0.0.1" } }

[stages.a]
task = "make"
shape = [8, 16, 16]

[stages.b]
task = "scale"
input = "a"
factor = 2.0
"""

# stand-ins for SLURM's commands: a "job" is its script run in its own session
FAKE_SBATCH = """#!/bin/bash
job="$(dirname "$0")/job-$$.sh"
cp "$1" "$job"  # sbatch reads the script before it returns; the caller deletes it then
setsid bash "$job" > "$job.log" 2>&1 < /dev/null &
echo "$!" >> "$(dirname "$0")/submitted"
echo "Submitted batch job $!"
"""
FAKE_SCANCEL = """#!/bin/bash
for job in "$@"; do echo "$job" >> "$(dirname "$0")/cancelled"; kill -TERM -- "-$job" 2>/dev/null || true; done
"""


def test_slurm_cluster_from_the_workflow_table_submits_jobs_and_cancels_them(write_workflow, tmp_path, cli,
                                                                              require):
    """[workflow.cluster] kind = "slurm": dask-jobqueue writes the job script and calls sbatch,
    one dask worker per job; ctflow runs the workflow on them and cancels the jobs when done.
    SLURM itself cannot run here: sbatch and scancel are stand-ins that run a job's script
    locally, so everything else -- the script, the workers, the run -- is real."""
    import importlib.util

    require(importlib.util.find_spec("dask_jobqueue") is not None,
            "dask-jobqueue is in the dev extra: run make install")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in (("sbatch", FAKE_SBATCH), ("scancel", FAKE_SCANCEL), ("squeue", "#!/bin/bash\n")):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    path = write_workflow(SLURM_TOY)
    env = {"PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}

    script = cli("cluster", path, env=env)
    assert script.returncode == 0, script.stderr
    for line in ("#SBATCH -p short", "#SBATCH -t 00:10:00", "#SBATCH --mem=2G", "--nthreads 1",
                 "--preload ctflow._worker"):
        assert line in script.stdout, script.stdout

    proc = cli("run", path, "--json", env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    stages = json.loads(proc.stdout)["stages"]
    assert {n: s["status"] for n, s in stages.items()} == {"a": "computed", "b": "computed"}
    from ctflow.stores import open_store

    run = open_store(tmp_path / "store").runs()[-1]
    assert run["cluster"]["scheduler"].startswith("tcp://127.0.0.1:")
    submitted = (bin_dir / "submitted").read_text().split()
    assert len(submitted) == 2  # two jobs, one worker each
    assert sorted((bin_dir / "cancelled").read_text().split()) == sorted(submitted)
    # the jobs were cancelled: no worker of this run is left
    import psutil

    time.sleep(1.0)
    left = [p for p in psutil.process_iter(["cmdline"])
            if run["cluster"]["scheduler"] in " ".join(p.info["cmdline"] or [])]
    assert not left, [p.info["cmdline"] for p in left]


def test_cluster_table_errors_name_the_key(write_workflow, cli):
    path = write_workflow(SLURM_TOY.replace('kind = "slurm"', 'kind = "slurmm"'))
    proc = cli("run", path)
    assert proc.returncode == 2 and "workflow.cluster.kind" in proc.stderr and "slurm" in proc.stderr
    path = write_workflow(SLURM_TOY.replace("threads = 1", "threads = 1\ncores = 4"))
    proc = cli("run", path)
    assert proc.returncode == 2 and "workflow.cluster.cores" in proc.stderr
