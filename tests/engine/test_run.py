"""Running workflows: cache hits, exact re-runs downstream, failures, the API."""

from __future__ import annotations

import json
import shutil
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from ctflow import Workflow

TOY = """
[workflow]
name = "toy"
store = "store"
chunks = [4, 8, 8]

[stages.a]
task = "make"
shape = [8, 16, 16]

[stages.b]
task = "scale"
input = "a"
factor = 2.0

[stages.c]
task = "total"
input = "b"

[stages.d]
task = "scale"
input = "a"
factor = 5.0
"""


def statuses(result):
    return {name: s.status for name, s in result.stages.items()}


def test_first_run_computes_second_is_cached(write_workflow, cluster_address):
    path = write_workflow(TOY)
    first = Workflow.load(path).run(cluster_address)
    assert statuses(first) == dict.fromkeys("abcd", "computed")
    second = Workflow.load(path).run(cluster_address)
    assert statuses(second) == dict.fromkeys("abcd", "cached")
    assert {n: s.key for n, s in first.stages.items()} == {n: s.key for n, s in second.stages.items()}
    table = Workflow.load(path).artifact("c")
    assert table["rows"][0]["sum"] == pytest.approx(2 * np.arange(8 * 16 * 16).sum())


def test_parameter_change_reruns_exactly_downstream(write_workflow, cluster_address):
    path = write_workflow(TOY)
    Workflow.load(path).run(cluster_address)
    changed = Workflow.load(path, overrides={"b.factor": 3.0}).run(cluster_address)
    assert statuses(changed) == {"a": "cached", "b": "computed", "c": "computed", "d": "cached"}
    # and the old variant is still in the store
    back = Workflow.load(path).run("sync")
    assert statuses(back) == dict.fromkeys("abcd", "cached")


def test_chunk_parallel_result_matches_in_memory(write_workflow, cluster_address):
    path = write_workflow(TOY)
    wf = Workflow.load(path)
    wf.run(cluster_address)
    vol = wf.array("b").compute()
    assert vol.shape == (8, 16, 16)
    np.testing.assert_array_equal(vol, 2 * np.arange(8 * 16 * 16, dtype="float32").reshape(8, 16, 16))
    group = wf.artifact("b")
    assert group["volume"].chunks == (4, 8, 8)


def test_stages_are_dask_tasks_named_after_stages_and_run_concurrently(write_workflow, cluster_address):
    from distributed import Client, get_task_stream

    path = write_workflow("""
        [workflow]
        name = "par"
        store = "store"
        chunks = [2, 8, 8]

        [stages.a]
        task = "make"
        shape = [4, 8, 8]

        [stages.slow1]
        task = "sleepy"
        input = "a"
        seconds = 1.5

        [stages.slow2]
        task = "sleepy"
        input = "a"
        seconds = 1.6
    """)
    wf = Workflow.load(path)
    with Client(cluster_address) as client, get_task_stream(client) as ts:
        result = wf.run(cluster_address)
    assert result.ok
    names = {t["key"] for t in ts.data}
    for stage in ("a", "slow1", "slow2"):
        assert f"{stage}-{wf.key(stage)[:10]}" in names
    spans = []
    for stage in ("slow1", "slow2"):
        meta = wf.meta(stage)
        start = datetime.fromisoformat(meta["started"]).timestamp()
        spans.append((start, start + meta["seconds"]))
    (s1, e1), (s2, e2) = spans
    assert s1 < e2 and s2 < e1, f"independent stages did not overlap: {spans}"


def test_nested_parallelism_does_not_deadlock_on_two_workers(write_workflow, cluster_address):
    # two independent stages, each computing many chunks, on 2 single-thread workers
    path = write_workflow("""
        [workflow]
        name = "nested"
        store = "store"
        chunks = [1, 4, 4]

        [stages.a]
        task = "make"
        shape = [8, 16, 16]

        [stages.b]
        task = "scale"
        input = "a"
        factor = 2.0

        [stages.c]
        task = "scale"
        input = "a"
        factor = 3.0

        [stages.d]
        task = "join"
        inputs = { a = "b", b = "c" }
    """)
    result = Workflow.load(path).run(cluster_address)
    assert result.ok
    vol = Workflow.load(path).array("d").compute()
    np.testing.assert_array_equal(vol, 5 * np.arange(8 * 16 * 16, dtype="float32").reshape(8, 16, 16))


def test_failure_skips_dependents_and_finishes_the_rest(write_workflow, cli):
    path = write_workflow(TOY + """
[stages.bad]
task = "boom"
input = "a"
message = "disk on fire"

[stages.after]
task = "scale"
input = "bad"
""")
    proc = cli("run", path, "--scheduler", "threads", "--json")
    assert proc.returncode == 1
    doc = json.loads(proc.stdout)
    st = {n: s["status"] for n, s in doc["stages"].items()}
    assert st == {"a": "computed", "b": "computed", "c": "computed", "d": "computed",
                  "bad": "failed", "after": "skipped"}
    assert doc["stages"]["bad"]["error"] == "RuntimeError: disk on fire"
    assert "ctflow: stage bad (boom) failed: RuntimeError: disk on fire" in proc.stderr
    assert "Traceback" not in proc.stderr
    wf = Workflow.load(path)
    assert not Path(doc["stages"]["bad"]["artifact"]).exists()
    assert wf.status()["bad"]["status"] == "missing"
    # the failure is kept for inspection, with its traceback
    failure = wf.store.failure("boom", wf.key("bad"))
    assert "disk on fire" in failure["traceback"]
    # a second run retries only the failed stage (and what depends on it)
    again = json.loads(cli("run", path, "--scheduler", "sync", "--json").stdout)
    assert {n: s["status"] for n, s in again["stages"].items()} == {
        "a": "cached", "b": "cached", "c": "cached", "d": "cached", "bad": "failed", "after": "skipped"}


def test_json_output_is_one_object(write_workflow, cli):
    path = write_workflow(TOY)
    proc = cli("run", path, "--scheduler", "sync", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["workflow"] == "toy"
    assert doc["store"] == str((path.parent / "store").resolve())
    c = doc["stages"]["c"]
    assert set(c) >= {"task", "key", "status", "seconds", "artifact"}
    assert c["artifact"] == f"{doc['store']}/total/{c['key']}"
    proc = cli("status", path, "--json")
    doc = json.loads(proc.stdout)
    assert {s["status"] for s in doc["stages"].values()} == {"cached"}
    proc = cli("status", path, "--json", "--set", "b.factor=4")
    doc = json.loads(proc.stdout)
    assert {n: s["status"] for n, s in doc["stages"].items()} == {
        "a": "cached", "b": "stale", "c": "stale", "d": "cached"}


def test_only_and_force(write_workflow):
    path = write_workflow(TOY)
    wf = Workflow.load(path)
    only = wf.run("sync", only=["b"])
    assert statuses(only) == {"a": "computed", "b": "computed"}
    forced = wf.run("sync", force=["b"])
    assert statuses(forced) == {"a": "cached", "b": "computed", "c": "computed", "d": "computed"}
    assert statuses(wf.run("sync")) == dict.fromkeys("abcd", "cached")


def test_status_and_explain(write_workflow, cli):
    path = write_workflow(TOY)
    assert {s["status"] for s in Workflow.load(path).status().values()} == {"missing"}
    Workflow.load(path).run("sync")
    proc = cli("explain", path, "c", "--set", "b.factor=4")
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert "c (total) is stale" in text
    assert "input 'input' (stage b): its key changed" in text
    assert "param factor: 2 -> 4" in text
    proc = cli("explain", path, "b")
    assert "b (scale) is cached" in proc.stdout
    proc = cli("explain", path, "nope")
    assert proc.returncode == 2 and "no stage 'nope'; stages are: a, b, c, d" in proc.stderr


def test_code_version_change_invalidates(tmp_path, cli):
    plugin = tmp_path / "plugin"
    shutil.copytree(Path(__file__).parents[1] / "toyplugin", plugin)
    env = {"PYTHONPATH": str(plugin)}
    path = tmp_path / "wf.toml"
    path.write_text(TOY.replace('store = "store"', f'store = "{tmp_path / "store"}"'))
    assert cli("run", path, "--scheduler", "sync", env=env).returncode == 0
    helpers = plugin / "toytasks" / "helpers.py"
    helpers.write_text(helpers.read_text().replace('"""A helper module', '"""The helper module'))
    doc = json.loads(cli("run", path, "--scheduler", "sync", "--json", env=env).stdout)
    assert {s["status"] for s in doc["stages"].values()} == {"cached"}, "a docstring edit invalidated"
    helpers.write_text(helpers.read_text().replace("return 0.0", "return 1.0"))
    proc = cli("explain", path, "b", env=env)
    assert "b (scale) is stale" in proc.stdout and "code version: 1+" in proc.stdout
    doc = json.loads(cli("run", path, "--scheduler", "sync", "--json", env=env).stdout)
    # every toy task imports the helper module
    assert {s["status"] for s in doc["stages"].values()} == {"computed"}


def test_artifact_api_and_export(write_workflow, tmp_path):
    import meshio  # noqa: F401  (the mesh kind is covered by the stages' tests)
    import zarr

    path = write_workflow(TOY)
    wf = Workflow.load(path)
    wf.run("sync")
    group = wf.artifact("b")
    assert isinstance(group, zarr.Group)
    ome = dict(wf.artifact("a").attrs)["ome"]
    assert ome["multiscales"][0]["axes"][0] == {"name": "z", "type": "space", "unit": "millimeter"}
    assert isinstance(wf.artifact("c"), dict)
    for ext in (".npy", ".tif", ".zarr"):
        (out,) = wf.export("b", tmp_path / f"out{ext}")
        assert out.exists()
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), wf.array("b").compute())
    (out,) = wf.export("c", tmp_path / "t.csv")
    assert out.read_text().splitlines()[0] == "sum"
    from ctflow.errors import ArtifactError

    with pytest.raises(ArtifactError, match=r"cannot export stage 'b''s zarr artifact as \.stl; accepted: \.zarr"):
        wf.export("b", tmp_path / "x.stl")


def test_meta_records_what_made_the_entry(write_workflow):
    path = write_workflow(TOY)
    wf = Workflow.load(path)
    wf.run("sync")
    meta = wf.meta("b")
    assert meta["params"] == {"factor": 2.0, "mode": "plain"}
    assert meta["inputs"] == {"input": f"make/{wf.key('a')}"}
    assert meta["code_version"].startswith("1+")
    # the engine's libraries and those the task declares (Task.libraries), no others
    assert {"python", "ctflow", "dask", "distributed", "zarr", "numpy"} <= set(meta["versions"])
    assert "scikit-image" not in meta["versions"]
    assert meta["seconds"] >= 0 and meta["size_bytes"] > 0 and meta["host"]
    assert wf.store.verify("scale", wf.key("b")) == []
    assert all(v.startswith("sha256:") for v in meta["checksums"].values())


def test_graph_files(write_workflow, tmp_path, cli):
    path = write_workflow(TOY)
    Workflow.load(path).run("sync", only=["b"])
    for ext in (".dot", ".svg", ".png"):
        out = tmp_path / f"g{ext}"
        proc = cli("graph", path, "-o", out)
        assert proc.returncode == 0, proc.stderr
        assert out.stat().st_size > 100
    dot = (tmp_path / "g.dot").read_text()
    assert '"a" -> "b"' in dot and "cached" in dot and "missing" in dot
    assert (tmp_path / "g.png").read_bytes()[:4] == b"\x89PNG"


def test_dashboard_url_is_served_until_ctrl_c(write_workflow):
    import os
    import re
    import signal
    import subprocess
    import sys
    import urllib.request

    path = write_workflow(TOY)
    proc = subprocess.Popen([sys.executable, "-m", "ctflow.cli", "run", str(path), "--dashboard"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    url = None
    for line in proc.stderr:
        m = re.search(r"press Ctrl-C", line)
        if "dask dashboard:" in line:
            url = line.split("dask dashboard:")[1].strip()
        if m:
            break
    assert url and url.startswith("http://127.0.0.1:"), url
    # ctflow's own dashboard runs beside dask's
    board = re.search(r"ctflow dashboard at (http://127\.0\.0\.1:\d+/)", line).group(1)
    with urllib.request.urlopen(board, timeout=30) as r:
        assert r.status == 200 and b"<html" in r.read().lower()
    # the cluster is still up after the run: its dashboard answers
    with urllib.request.urlopen(url.replace("/status", "/info/main/workers.html"), timeout=30) as r:
        assert r.status == 200
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert "computed" in out


def test_existing_scheduler_by_address_is_left_running(write_workflow, cluster_address, cli):
    from distributed import Client

    path = write_workflow(TOY)
    proc = cli("run", path, "--scheduler", cluster_address, "--json")
    assert proc.returncode == 0, proc.stderr
    assert {s["status"] for s in json.loads(proc.stdout)["stages"].values()} == {"computed"}
    with Client(cluster_address, timeout="10s") as client:
        assert len(client.scheduler_info()["workers"]) == 2
    ref = Workflow.load(path)
    local = json.loads(cli("run", path, "--scheduler", "sync", "--json").stdout)
    assert {n: s["key"] for n, s in local["stages"].items()} == {n: ref.key(n) for n in ref.stages}


def test_bad_scheduler_is_one_line(write_workflow, cli):
    path = write_workflow(TOY)
    proc = cli("run", path, "--scheduler", "bogus")
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("ctflow: --scheduler 'bogus': must be local, threads, sync or a scheduler "
                                   "address such as tcp://127.0.0.1:8786")
    proc = cli("run", path, "--scheduler", "tcp://127.0.0.1:9", env={"CTFLOW_CONNECT_TIMEOUT": "2s"})
    assert proc.returncode == 2 and proc.stderr.startswith("ctflow: --scheduler tcp://127.0.0.1:9: cannot connect")
    assert len(proc.stderr.strip().splitlines()) == 1
