"""Previews (``ctflow preview``) and the warnings a run's summary says: through the toy tasks."""

from __future__ import annotations

import numpy as np

from ctflow import Workflow

TOY = """
[workflow]
name = "toy"
store = "store"
chunks = [4, 8, 8]

[stages.a]
task = "make"
shape = [4, 8, 8]

[stages.b]
task = "scale"
input = "a"
factor = 3.0

[stages.c]
task = "total"
input = "b"
"""


def test_preview_computes_upstream_only_and_writes_the_file(write_workflow, tmp_path):
    path = write_workflow(TOY)
    out = tmp_path / "look" / "slice.npy"
    written = Workflow.load(path).preview("b", out, scheduler="sync")
    assert written == [out]
    np.testing.assert_allclose(np.load(out), 3.0 * np.arange(64, dtype=np.float32).reshape(8, 8))
    status = Workflow.load(path).status()
    assert status["a"]["status"] == "cached" and status["b"]["status"] == "missing"


def test_preview_of_a_stage_without_one_names_those_that_have_one(write_workflow, cli, tmp_path):
    path = write_workflow(TOY)
    proc = cli("preview", path, "c", "-o", tmp_path / "x.npy", "--scheduler", "sync")
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "offers no preview" in proc.stderr and "stages that do: b" in proc.stderr
    proc = cli("preview", path, "b", "--name", "nope", "-o", tmp_path / "x.npy", "--scheduler", "sync")
    assert proc.returncode == 2 and "has no preview 'nope'; it has: slice" in proc.stderr


def test_a_stages_warnings_lead_the_summary(write_workflow, cli):
    path = write_workflow(TOY.replace("factor = 3.0", "factor = 5.0"))
    proc = cli("run", path, "--scheduler", "sync")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "warnings:" in lines
    assert "  WARNING b: factor 5 is above 4" in lines
    assert lines.index("warnings:") < lines.index("results:") if "results:" in lines else True
    quiet = cli("run", write_workflow(TOY, name="quiet.toml"), "--scheduler", "sync")
    assert "warnings:" not in quiet.stdout.splitlines()
