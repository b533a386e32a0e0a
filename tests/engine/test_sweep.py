"""Sweeps: a grid of variants sharing cached stages, in one dask graph."""

from __future__ import annotations

import csv
import json

import pytest

from ctflow import Workflow
from ctflow.errors import WorkflowError
from ctflow.sweep import expand_range, parse_param, sweep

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
"""


def test_ranges_and_lists():
    assert expand_range("0.25:0.5:0.05", where="x") == [0.25, 0.3, 0.35, 0.4, 0.45, 0.5]
    assert expand_range("1:5:2", where="x") == [1, 3, 5]
    assert parse_param("recon.cutoff=0.3,0.4") == ("recon.cutoff", [0.3, 0.4])
    assert parse_param("seg.mode=2d,3d") == ("seg.mode", ["2d", "3d"])
    assert parse_param("a.shape=[4, 4, 4],[8, 8, 8]") == ("a.shape", [[4, 4, 4], [8, 8, 8]])
    with pytest.raises(WorkflowError, match="an empty range"):
        parse_param("recon.cutoff=0.5:0.25:0.05")
    with pytest.raises(WorkflowError, match="expected STAGE.KEY=V1,V2"):
        parse_param("cutoff")


def test_sweep_shares_upstream_and_repeats_cached(write_workflow, cluster_address):
    path = write_workflow(TOY)
    result = sweep(path, {"b.factor": [1.0, 2.0, 3.0], "b.mode": ["x", "y"]}, scheduler=cluster_address)
    assert result.ok and len(result.variants) == 6
    keys_a = {v["stages"]["a"]["key"] for v in result.variants}
    assert len(keys_a) == 1
    assert len({v["stages"]["b"]["key"] for v in result.variants}) == 6
    sums = {(v["params"]["b.factor"], v["params"]["b.mode"]): v["metrics"]["c.sum"] for v in result.variants}
    base = sums[(1.0, "x")]
    assert sums[(3.0, "y")] == pytest.approx(3 * base)
    # the shared stage ran once: one entry of the make task in the store
    assert len(list(Workflow.load(path).store.entries("make"))) == 1
    again = sweep(path, {"b.factor": [1.0, 2.0, 3.0], "b.mode": ["x", "y"]}, scheduler="sync")
    assert {s["status"] for v in again.variants for s in v["stages"].values()} == {"cached"}


def test_sweep_cli_writes_csv_json_plots(write_workflow, cli, tmp_path):
    path = write_workflow(TOY + '\n[sweep]\n"b.factor" = "1:3:1"\n')
    out = tmp_path / "res" / "results.csv"
    proc = cli("sweep", path, "--scheduler", "threads", "-o", out, "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["sweep"] == {"b.factor": [1, 2, 3]}
    assert [v["params"] for v in doc["variants"]] == [{"b.factor": 1}, {"b.factor": 2}, {"b.factor": 3}]
    assert set(doc["variants"][0]["stages"]) == {"a", "b", "c"}
    rows = list(csv.DictReader(open(out)))
    assert [r["b.factor"] for r in rows] == ["1", "2", "3"] and "c.sum" in rows[0]
    assert out.with_suffix(".json").exists()
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    assert b"<svg" in out.with_suffix(".svg").read_bytes()[:500]


def test_failing_variant_is_reported_and_others_finish(write_workflow, cli):
    path = write_workflow(TOY + '\n[stages.d]\ntask = "boom"\ninput = "b"\n')
    proc = cli("sweep", path, "--scheduler", "threads", "--param", "d.message=one,two", "--param",
               "b.factor=1,2", "--json")
    assert proc.returncode == 1
    doc = json.loads(proc.stdout)
    assert len(doc["variants"]) == 4
    for v in doc["variants"]:
        assert v["status"] == "failed" and v["failed"] == ["d"]
        assert v["stages"]["c"]["status"] in ("computed", "cached")
    assert "variant {'d.message': 'one', 'b.factor': 1} failed at d" in proc.stderr


@pytest.mark.parametrize("args,message", [
    (["--param", "b.factr=1,2"], "ctflow: --param: stages.b.factr = 1: unknown key; accepted keys: factor, mode"),
    (["--param", "b.factor=big,small"], 'ctflow: --param: stages.b.factor = "big": must be a valid number'),
    (["--param", "b.factor=3:1:1"], "ctflow: --param b.factor = '3:1:1': an empty range"),
    (["--param", "q.factor=1,2"], "ctflow: --param q.factor: no stage 'q'; stages are: a, b, c"),
    ([], "nothing to sweep"),
])
def test_bad_sweep_input_is_one_line(write_workflow, cli, args, message):
    path = write_workflow(TOY)
    proc = cli("sweep", path, "--scheduler", "sync", *args)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith(message) or message in proc.stderr, proc.stderr
    assert not (path.parent / "store" / "scale").exists()
