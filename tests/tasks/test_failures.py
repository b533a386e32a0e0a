"""What a user sees when a stage cannot work: one line, the log kept, impossible work refused.

The stages are the shipped ones, run by the real CLI in a subprocess on the
LocalCluster it starts (two worker processes).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

from ctflow import Workflow

SAMPLE = Path(__file__).parents[2] / "data" / "sample" / "tiff"
FROM_TIFF = Path(__file__).parents[2] / "workflows" / "from-tiff.toml"


@pytest.fixture
def truncated_tiff(tmp_path) -> Path:
    """from-tiff.toml's loader on a copy of the sample whose projections file lost its second half."""
    for f in SAMPLE.iterdir():
        shutil.copy(f, tmp_path / f.name)
    proj = tmp_path / "projections.tif"
    with open(proj, "r+b") as f:
        f.truncate(proj.stat().st_size // 2)
    text = FROM_TIFF.read_text().replace("../data/sample/tiff/", "").replace('store = ".ctflow"', 'store = "store"')
    path = tmp_path / "workflow.toml"
    path.write_text(text)
    return path


def test_a_chunk_that_raises_in_a_worker_is_one_line_and_its_log(truncated_tiff, cli):
    r = cli("run", truncated_tiff, "--only", "scan", env={"CTFLOW_WORKERS": "2"}, timeout=180)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr + r.stdout and "Compute Failed" not in r.stderr + r.stdout
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("ctflow: ")]
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("ctflow: stage scan (load) failed: TiffFileError: ")
    log = Path(lines[0].rpartition("; log: ")[2])
    assert log.parent == truncated_tiff.parent / "store" / "runs" and log.suffix == ".log"
    text = log.read_text()
    # distributed's report of the failed chunk, and the stage's own traceback, are in the log
    assert "Compute Failed" in text and "TiffFileError" in text
    assert "ctflow: stage 'scan' (load) failed" in text and "Traceback (most recent call last)" in text
    record = Workflow.load(truncated_tiff).store.runs()[-1]
    assert record["worker_log"] == str(log) and record["status"] == "failed"


def test_verbose_shows_the_workers_output_live(truncated_tiff, cli):
    r = cli("run", truncated_tiff, "--only", "scan", "--verbose", env={"CTFLOW_WORKERS": "2"}, timeout=180)
    assert r.returncode == 1
    assert "Compute Failed" in r.stderr and "TiffFileError" in r.stderr
    assert r.stderr.rstrip().splitlines()[-1].startswith("ctflow: stage scan (load) failed: TiffFileError: ")


@pytest.mark.parametrize("shape, what", [
    ([100000, 100000, 100000], "its artifact would be 6.0 PB (truth/mu [100000, 100000, 100000] float32"),
    ([8, 8, 400000000], "one chunk of flats [10, 8, 400000000] uint16"),
])
def test_impossible_work_is_refused_before_any_worker_starts(write_workflow, cli, shape, what):
    path = write_workflow(f"""
        [workflow]
        name = "absurd"
        store = "store"

        [stages.scan]
        task = "simulate"
        phantom = "sphere"
        shape = {shape}

        [stages.prep]
        task = "preprocess"
        input = "scan"
    """)
    t0 = time.perf_counter()
    r = cli("run", path, timeout=60)
    seconds = time.perf_counter() - t0
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"ctflow: workflow.toml: stage scan (simulate): {what}")
    assert ("free in the store" in r.stderr) if "artifact" in what else ("memory limit" in r.stderr)
    assert not (path.parent / "store").exists()  # nothing was started, not even a run record
    assert seconds < 30  # the figure (well under a second) is measured in benchmarks/engine.py


def test_work_that_fits_is_sized_along_the_chain(write_workflow):
    from ctflow.preflight import check, planned_arrays
    from ctflow.registry import fit_chunks

    path = write_workflow("""
        [workflow]
        name = "small"
        store = "store"
        chunks = [16, 64, 64]

        [stages.scan]
        task = "simulate"
        phantom = "sphere"
        shape = [16, 24, 32]
        angles = 30

        [stages.prep]
        task = "preprocess"
        input = "scan"

        [stages.recon]
        task = "reconstruct"
        input = "prep"
    """)
    wf = Workflow.load(path)
    planned = planned_arrays(wf.config)
    assert planned["recon"] is None  # it does not say: not sized
    sizes = check(wf.config, wf.config.order, store_root=path.parent / "store", memory_limit=1 << 30)
    assert sizes["prep"] == 30 * 16 * 32 * 4 + 30 * 8
    # what the stages write is what they planned: shapes, dtypes and chunks
    assert wf.run("sync", only=["prep"]).ok
    for stage in ("scan", "prep"):
        group = wf.artifact(stage)
        for name, a in planned[stage].items():
            arr = group[name]
            assert (arr.shape, str(arr.dtype)) == (a.shape, a.dtype), (stage, name)
            assert arr.chunks == (a.chunks or fit_chunks(tuple(wf.config.workflow.chunks), a.shape)), (stage, name)
