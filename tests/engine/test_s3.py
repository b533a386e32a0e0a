"""The store on an object store: moto's S3 server on 127.0.0.1, through fsspec and s3fs."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ctflow.errors import LockTimeout

BUCKET = "ctflow-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3():
    """A local S3-compatible server; yields the environment that points clients at it."""
    try:
        import moto.server  # noqa: F401
        import s3fs  # noqa: F401
    except ImportError as e:
        from conftest import _require

        _require(False, f"the object-store tests need moto[server] and s3fs ({e}); run make install")
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        t0 = time.monotonic()
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() - t0 > 30:
                    raise
                time.sleep(0.2)
        import fsspec

        fsspec.filesystem("s3", skip_instance_cache=True).mkdir(BUCKET)
        yield env
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _statuses(proc) -> dict[str, str]:
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {name: s["status"] for name, s in json.loads(proc.stdout)["stages"].items()}


def test_quick_workflow_on_s3_computes_then_is_cached_and_reads_back(s3, tmp_path, cli):
    from ctflow import Workflow
    from ctflow.stores import open_store

    url = f"s3://{BUCKET}/runs/quick"
    text = (Path(__file__).parents[2] / "workflows" / "quick.toml").read_text()
    wf_file = tmp_path / "quick-s3.toml"
    wf_file.write_text(text.replace('store = ".ctflow"', f'store = "{url}"'))

    first = _statuses(cli("run", wf_file, "--json", env=s3, timeout=900))
    assert set(first.values()) == {"computed"}, first
    again = _statuses(cli("run", wf_file, "--json", env=s3, timeout=300))
    assert set(again.values()) == {"cached"}, again

    # nothing was written locally: the entries are objects under the prefix
    assert not (tmp_path / ".ctflow").exists()
    store = open_store(url)
    wf = Workflow.load(wf_file)
    entries = {(e.task, e.key) for e in store.entries()}
    assert len(entries) == len(first)
    for task, key in entries:
        assert store.verify(task, key) == [], (task, key)

    # zarr chunks went straight to the object store, and read back lazily
    assert str(wf.artifact_path("recon")).startswith(f"{url}/reconstruct/")
    vol = wf.array("recon")
    assert vol.ndim == 3
    vol = vol.compute()
    assert np.isfinite(vol).all() and vol.std() > 0

    # a mesh artifact exported from the object store, and the FE result read back
    out = tmp_path / "surf.stl"
    proc = cli("export", wf_file, "surf", "-o", out, env=s3, timeout=300)
    assert proc.returncode == 0, proc.stderr
    written = sorted(tmp_path.glob("surf*.stl"))  # one file per label's mesh
    assert written and all(f.stat().st_size > 1000 for f in written), proc.stdout
    fe = wf.artifact("fe")
    assert "hexahedron" in {c.type for c in fe.cells}

    # a damaged object is found by verify, then recomputed by the next run
    seg = next(e for e in store.entries() if e.task == "segment")
    chunk = next(n for n in store.fs.find(seg.path.path) if "/c/" in n)
    store.fs.pipe_file(chunk, b"not a chunk")
    proc = cli("verify", wf_file, env=s3, timeout=300)
    assert proc.returncode != 0 and "corrupt: data.zarr/" in proc.stdout and "seg" in proc.stderr
    third = _statuses(cli("run", wf_file, "--json", env=s3, timeout=900))
    assert third["seg"] == "computed" and third["recon"] == "cached", third
    assert store.verify("segment", seg.key) == []


def test_object_locks_are_exclusive_leased_and_taken_over_when_stale(s3, monkeypatch):
    from ctflow import locks
    from ctflow.stores import open_store

    st = open_store(f"s3://{BUCKET}/locks-test")
    first = st.lock("task", "k1")
    first.acquire()
    try:
        second = st.lock("task", "k1")
        with pytest.raises(LockTimeout):
            second.acquire(timeout=0.5)
        assert second.holder()[0]["token"] == first.token
    finally:
        first.release()
    assert first.holder() is None

    # a lock whose process is gone (same host) is taken over at once
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    body = json.dumps({"token": "dead", "pid": int(dead.stdout), "host": socket.gethostname(),
                       "process_start": 0.0})
    path = st.lock_path("task", "k2")
    st.fs.pipe_file(path.path, body.encode())
    taker = st.lock("task", "k2")
    taker.acquire(timeout=5)
    assert taker.holder()[0]["token"] == taker.token
    taker.release()

    # a lease not renewed for STALE_AFTER_S (another host) is taken over; a renewed one is not
    # (S3 keeps LastModified to the second: a lease of 3 s reads as 2-3 s at once)
    monkeypatch.setattr(locks, "STALE_AFTER_S", 3.0)
    body = json.dumps({"token": "elsewhere", "pid": 1, "host": "another-host", "process_start": 0.0})
    st.fs.pipe_file(st.lock_path("task", "k3").path, body.encode())
    lapsed = st.lock("task", "k3")
    with pytest.raises(LockTimeout):
        lapsed.acquire(timeout=0.3)  # still within its lease
    time.sleep(3.5)
    lapsed.acquire(timeout=5)
    assert lapsed.holder()[0]["token"] == lapsed.token
    # of two processes that judged the old lock stale, only one may delete it:
    # the delete is conditional on the ETag they saw, which our renewal changes
    old_etag = lapsed.etag
    lapsed.etag = lapsed._put(IfMatch=lapsed.etag)
    lapsed._break(old_etag)
    assert lapsed.holder()[0]["token"] == lapsed.token
    lapsed.release()


def test_a_killed_writer_leaves_no_entry_and_gc_clears_its_objects(s3):
    from ctflow.stores import open_store

    st = open_store(f"s3://{BUCKET}/gc-test")
    lock = st.lock("task", "abc")
    lock.acquire()
    entry = st.begin("task", "abc")
    (entry / "data.bin").write_bytes(b"x" * 100)
    lock.release()  # as if the writer died before commit: objects, no meta.json
    assert not st.has("task", "abc") and list(st.entries()) == []
    assert st.gc()["leftovers_removed"] == 1
    assert not st.fs.exists(entry.path)

    lock.acquire()
    entry = st.begin("task", "abc")
    (entry / "data.bin").write_bytes(b"y" * 10)
    st.commit("task", "abc", entry, {"stage": "s"})
    lock.release()
    assert st.has("task", "abc") and st.verify("task", "abc") == [] and st.quick_check("task", "abc") == []
    (entry / "data.bin").write_bytes(b"z" * 10)  # the same size, other content: a new ETag
    assert st.verify("task", "abc") == ["data.bin"]
    (entry / "extra").write_text("?")
    assert st.verify("task", "abc") == ["data.bin", "extra"]
    assert st.quarantine("task", "abc", "test") is not None and not st.has("task", "abc")
