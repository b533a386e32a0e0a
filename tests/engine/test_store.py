"""The store under crashes and concurrency: SIGKILL, two runs, stale locks, gc."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ctflow import Workflow
from ctflow.locks import Lock
from ctflow.stores import open_store

KILL = """
[workflow]
name = "kill"
store = "store"
chunks = [2, 8, 8]

[stages.a]
task = "make"
shape = [4, 8, 8]

[stages.slow]
task = "sleepy"
input = "a"
seconds = {seconds}
marker = "{marker}"

[stages.after]
task = "scale"
input = "slow"
"""


def _wait_for(path: Path, timeout: float = 60) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.05)


def _popen_run(path: Path, *args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ctflow.cli", "run", str(path), "--json", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, **(env or {})))


def test_code_edited_while_a_stage_runs_is_not_stored_under_the_planned_key(write_workflow, tmp_path, cli):
    plugin = tmp_path / "plugin"
    shutil.copytree(Path(__file__).parents[1] / "toyplugin", plugin)
    env = {"PYTHONPATH": str(plugin)}
    marker = tmp_path / "started"
    path = write_workflow(KILL.format(seconds=60, marker=marker))
    proc = _popen_run(path, "--scheduler", "sync", env=env)
    _wait_for(marker)
    helpers = plugin / "toytasks" / "helpers.py"  # every toy task imports it
    helpers.write_text(helpers.read_text().replace("return 0.0", "return 1.0"))
    st = helpers.stat()
    os.utime(helpers, ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))
    Path(str(marker) + ".fast").touch()
    out, err = proc.communicate(timeout=120)
    assert proc.returncode != 0, err
    doc = json.loads(out)
    slow = doc["stages"]["slow"]
    assert slow["status"] == "failed" and "changed on disk during the run" in slow["error"], slow
    assert doc["stages"]["after"]["status"] == "skipped"
    wf = Workflow.load(path)
    assert not any((wf.store.root / "sleepy").glob("*/meta.json")), "stored under the planned key"
    again = json.loads(cli("run", path, "--scheduler", "sync", "--json", env=env).stdout)
    assert {n: s["status"] for n, s in again["stages"].items()} == {"a": "computed", "slow": "computed",
                                                                     "after": "computed"}


def test_sigkill_mid_stage_leaves_no_entry_and_next_run_recomputes_only_that(write_workflow, tmp_path):
    marker = tmp_path / "started"
    path = write_workflow(KILL.format(seconds=30, marker=marker))
    proc = _popen_run(path)  # the default scheduler: a LocalCluster of worker processes
    _wait_for(marker, timeout=90)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    wf = Workflow.load(path)
    store = wf.store
    assert store.has("make", wf.key("a"))
    assert not store.has("sleepy", wf.key("slow"))
    assert not store.entry_path("sleepy", wf.key("slow")).exists(), "a partial entry was left"
    leftovers = list((store.root / "sleepy").glob(".tmp-*"))
    assert leftovers, "the killed stage should have left only a temporary directory"
    # the next run takes over the dead worker's lock and recomputes only what is missing
    lock = store.lock_path("sleepy", wf.key("slow"))
    if lock.exists():
        assert Lock.is_stale(lock)[0] or Lock.holder(lock)["pid"] != proc.pid
    Path(str(marker) + ".fast").touch()
    done = _popen_run(path, "--scheduler", "threads")
    out, err = done.communicate(timeout=120)
    doc = json.loads(out)
    assert {n: s["status"] for n, s in doc["stages"].items()} == {
        "a": "cached", "slow": "computed", "after": "computed"}, err
    assert store.verify("sleepy", wf.key("slow")) == []
    report = store.gc()
    assert report["leftovers_removed"] >= 1
    assert not list((store.root / "sleepy").glob(".tmp-*"))


def test_two_concurrent_runs_compute_each_stage_once(write_workflow, tmp_path):
    marker = tmp_path / "m"
    path = write_workflow(KILL.format(seconds=2, marker=marker))
    p1 = _popen_run(path, "--scheduler", "threads")
    p2 = _popen_run(path, "--scheduler", "threads")
    docs = []
    for p in (p1, p2):
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        docs.append(json.loads(out))
    assert Path(str(marker) + ".count").read_text() == "x", "the slow stage ran more than once"
    for stage in ("a", "slow", "after"):
        states = sorted(d["stages"][stage]["status"] for d in docs)
        assert states == ["cached", "computed"], (stage, states)
        assert docs[0]["stages"][stage]["key"] == docs[1]["stages"][stage]["key"]


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    path = tmp_path / "locks" / "t-k.lock"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"token": "old", "pid": dead.pid, "host": os.uname().nodename}))
    assert Lock.is_stale(path)[0]
    lock = Lock(path)
    lock.acquire(timeout=5)
    assert json.loads(path.read_text())["token"] == lock.token
    lock.release()
    assert not path.exists()


def test_live_lock_makes_others_wait(tmp_path):
    from ctflow.errors import LockTimeout

    path = tmp_path / "l.lock"
    holder = Lock(path)
    holder.acquire()
    assert not Lock.is_stale(path)[0]
    with pytest.raises(LockTimeout, match="held by pid"):
        Lock(path).acquire(timeout=0.3)
    holder.release()
    other = Lock(path)
    other.acquire(timeout=1)
    other.release()


def test_lock_without_heartbeat_is_stale(tmp_path, monkeypatch):
    import ctflow.locks as st

    path = tmp_path / "l.lock"
    path.write_text(json.dumps({"token": "x", "pid": 1, "host": "another-host"}))
    assert not Lock.is_stale(path)[0]
    old = time.time() - st.STALE_AFTER_S - 5
    os.utime(path, (old, old))
    assert Lock.is_stale(path) == (True, f"no heartbeat for {st.STALE_AFTER_S + 5:.0f} s")


def test_entry_without_meta_does_not_exist(tmp_path):
    store = open_store(tmp_path)
    d = store.entry_path("t", "k")
    d.mkdir(parents=True)
    (d / "data.bin").write_bytes(b"partial")
    assert not store.has("t", "k")
    (d / "meta.json").write_text("{not json")
    assert not store.has("t", "k")
    assert list(store.entries()) == []


def test_gc_keeps_what_kept_runs_use(write_workflow, cli):
    path = write_workflow("""
        [workflow]
        name = "gc"
        store = "store"
        chunks = [4, 8, 8]

        [stages.a]
        task = "make"
        shape = [8, 16, 16]

        [stages.b]
        task = "scale"
        input = "a"
        factor = 2.0
    """)
    keys = {}
    for f in (2.0, 3.0, 4.0):
        wf = Workflow.load(path, overrides={"b.factor": f})
        wf.run("sync")
        keys[f] = wf.key("b")
    store = wf.store
    assert len(list(store.entries("scale"))) == 3
    dry = json.loads(cli("gc", path, "--keep-runs", "1", "--dry-run", "--json").stdout)
    assert len(dry["removed"]) == 2 and len(list(store.entries("scale"))) == 3
    report = json.loads(cli("gc", path, "--keep-runs", "1", "--json").stdout)
    assert sorted(report["removed"]) == sorted(f"scale/{keys[f]}" for f in (2.0, 3.0))
    left = {e.key for e in store.entries()}
    assert left == {keys[4.0], Workflow.load(path).key("a")}
    assert len(store.runs()) == 1
    # --max-size removes least recently used first, and only until the store fits
    for f in (5.0, 6.0):
        Workflow.load(path, overrides={"b.factor": f}).run("sync")
    sizes = {e.key: e.size for e in store.entries()}
    total = sum(sizes.values())
    report = store.gc(keep_runs=0, max_size=total - 1)
    assert report["removed"] == [f"scale/{keys[4.0]}"], report
    proc = cli("gc", path, "--max-size", "lots")
    assert proc.returncode == 2 and "--max-size 'lots': expected a size such as 500M" in proc.stderr


CHAIN = """
[workflow]
name = "corrupt"
store = "store"
chunks = [4, 8, 8]

[stages.a]
task = "make"
shape = [8, 16, 16]

[stages.b]
task = "scale"
input = "a"

[stages.c]
task = "total"
input = "b"
"""


@pytest.mark.parametrize("damage", ["truncate", "delete", "flip"])
def test_corrupt_artifact_is_detected_and_recomputed(write_workflow, cli, damage):
    path = write_workflow(CHAIN)
    wf = Workflow.load(path)
    wf.run("sync")
    entry = wf.store.entry_path("make", wf.key("a"))
    chunk = sorted(p for p in (entry / "data.zarr" / "volume").rglob("*") if p.is_file() and p.name != "zarr.json")[0]
    if damage == "truncate":
        chunk.write_bytes(chunk.read_bytes()[:-3])
    elif damage == "delete":
        chunk.unlink()
    else:  # same size, other bytes: only the checksums see it
        data = bytearray(chunk.read_bytes())
        data[len(data) // 2] ^= 0xFF
        chunk.write_bytes(bytes(data))
    proc = cli("verify", path, "--json")
    assert proc.returncode == 1
    doc = json.loads(proc.stdout)
    assert doc["stages"]["a"]["status"] == "corrupt" and doc["stages"]["b"]["status"] == "ok"
    assert "corrupt artifacts: a" in proc.stderr
    if damage == "flip":
        # a stat check cannot see it; a stage that reads it verifies it first
        doc = json.loads(cli("run", path, "--scheduler", "sync", "--json", "--force", "b").stdout)
    else:
        doc = json.loads(cli("run", path, "--scheduler", "sync", "--json").stdout)
    a = doc["stages"]["a"]
    assert a["status"] == "computed" and "corrupt" in a["note"]
    assert json.loads(cli("verify", path, "--json").stdout)["stages"]["a"]["status"] == "ok"
    assert list((wf.store.root / "corrupt").glob("make-*"))


def test_verify_quarantine(write_workflow, cli):
    path = write_workflow(CHAIN)
    wf = Workflow.load(path)
    wf.run("sync")
    table = wf.store.entry_path("total", wf.key("c")) / "table.json"
    table.write_text(table.read_text().replace("sum", "sun"))
    proc = cli("verify", path, "--quarantine")
    assert proc.returncode == 1 and "c                corrupt: table.json (quarantined)" in proc.stdout
    assert Workflow.load(path).status()["c"]["status"] == "missing"
    doc = json.loads(cli("run", path, "--scheduler", "sync", "--json").stdout)
    assert {n: s["status"] for n, s in doc["stages"].items()} == {"a": "cached", "b": "cached", "c": "computed"}


def test_full_disk_is_one_clear_error_and_keeps_what_was_there(write_workflow, tmp_path, cli, require):
    require(os.geteuid() == 0 and shutil.which("mount") is not None, "mounting a small tmpfs needs root")
    store = tmp_path / "tiny"
    store.mkdir()
    rc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(store)]).returncode
    require(rc == 0, "mount -t tmpfs is not permitted here")
    try:
        path = write_workflow(CHAIN.replace('store = "store"', f'store = "{store}"'))
        first = json.loads(cli("run", path, "--scheduler", "sync", "--json").stdout)
        assert {s["status"] for s in first["stages"].values()} == {"computed"}
        # 64^3 float32 of noise-free ramp is 1 MiB raw per copy; make b need far more than 2 MiB
        big = cli("run", path, "--scheduler", "sync", "--json", "--set", "a.shape=[128, 128, 128]")
        assert big.returncode == 1
        doc = json.loads(big.stdout)
        failed = [n for n, s in doc["stages"].items() if s["status"] == "failed"]
        assert failed, doc
        err = doc["stages"][failed[0]]["error"]
        assert "No space left on device" in err
        assert "Traceback" not in big.stderr
        assert f"stage {failed[0]} " in big.stderr and len([ln for ln in big.stderr.splitlines()
                                                              if ln.startswith("ctflow:")]) <= 3
        # no partial entry, no leftovers, and the earlier artifacts intact
        wf = Workflow.load(path)
        assert all(s["status"] == "ok" for s in wf.verify().values())
        for task_dir in store.iterdir():
            assert not list(task_dir.glob(".tmp-*")), list(task_dir.iterdir())
    finally:
        subprocess.run(["umount", str(store)])


def test_four_concurrent_runs_with_overlapping_workflows(write_workflow, tmp_path):
    marker = tmp_path / "m"
    base = KILL.format(seconds=1, marker=marker)
    paths = [write_workflow(base, "w0.toml"),
             write_workflow(base + '\n[stages.extra]\ntask = "scale"\ninput = "a"\nfactor = 3.0\n', "w1.toml"),
             write_workflow(base + '\n[stages.extra]\ntask = "scale"\ninput = "a"\nfactor = 3.0\n', "w2.toml"),
             write_workflow(base.replace("shape = [4, 8, 8]", "shape = [4, 8, 8]\nvalue = 1.0"), "w3.toml")]
    procs = [_popen_run(p, "--scheduler", "threads") for p in paths]
    docs = []
    for p in procs:
        out, err = p.communicate(timeout=180)
        assert p.returncode == 0, err
        docs.append(json.loads(out))
    assert Path(str(marker) + ".count").read_text() == "x", "the slow stage ran more than once"
    computed: dict[str, int] = {}
    for d in docs:
        for s in d["stages"].values():
            if s["status"] == "computed":
                computed[s["key"]] = computed.get(s["key"], 0) + 1
    assert set(computed.values()) == {1}, computed
    keys = {s["key"] for d in docs for s in d["stages"].values()}
    assert set(computed) == keys


def test_open_store_picks_the_implementation_and_the_interface_is_abstract(tmp_path):
    from ctflow.errors import StoreError
    from ctflow.localstore import LocalStore
    from ctflow.objstore import ObjectStore
    from ctflow.store import Store

    local = open_store(tmp_path / "s")
    assert type(local) is LocalStore and isinstance(local, Store) and local.root == (tmp_path / "s").resolve()
    assert type(open_store(f"file://{tmp_path}/t")) is LocalStore
    remote = open_store("s3://bucket/prefix")
    assert type(remote) is ObjectStore and remote.url.startswith("s3://bucket/prefix")
    with pytest.raises(TypeError, match="abstract"):
        Store()
    with pytest.raises(StoreError, match="unknown scheme.*s3://bucket/prefix"):
        open_store("gs://bucket/prefix")
