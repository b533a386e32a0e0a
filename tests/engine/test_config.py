"""Bad workflow input: one line naming the file, stage and key; exit code 2."""

from __future__ import annotations

import sys

import pytest

from ctflow import Workflow
from ctflow.cli import _main

GOOD = """
[workflow]
name = "toy"
store = "store"
chunks = [4, 8, 8]

[stages.a]
task = "make"
shape = [8, 8, 8]

[stages.b]
task = "scale"
input = "a"
factor = 2.0

[stages.c]
task = "total"
input = "b"
"""


def invoke(capsys, monkeypatch, *args):
    monkeypatch.setattr(sys, "argv", ["ctflow", *map(str, args)])
    code = _main()  # main() itself ends the process
    out, err = capsys.readouterr()
    return code, out, err


BAD = [
    ("toml syntax", GOOD.replace('factor = 2.0', 'factor = = 2.0'), r"invalid TOML: .*line 14"),
    ("unknown stage key", GOOD.replace("factor = 2.0", "factr = 2.0"),
     r"stages\.b\.factr = 2\.0: unknown key; accepted keys: factor, mode"),
    ("unknown workflow key", GOOD.replace('store = "store"', 'stor = "store"'),
     r"workflow\.stor = \"store\": unknown key; accepted keys: chunks, cluster, description, name, scheduler, store"),
    ("wrong type", GOOD.replace("factor = 2.0", 'factor = "big"'),
     r"stages\.b\.factor = \"big\": must be a valid number.*, a factor"),
    ("out of range", GOOD.replace("factor = 2.0", "factor = 17.0"),
     r"stages\.b\.factor = 17\.0: must be in \(0, 10\], a factor"),
    ("unknown task", GOOD.replace('task = "scale"', 'task = "scael"'),
     r"stages\.b\.task = \"scael\": unknown task 'scael'; known tasks: .*make.*scale"),
    ("missing input stage", GOOD.replace('input = "a"', 'input = "z"'),
     r"stages\.b\.input = \"z\": no such stage; stages are: a, c"),
    ("kind mismatch", GOOD + '\n[stages.d]\ntask = "scale"\ninput = "c"\n',
     r"stages\.d\.input = \"c\": stage 'c' makes table, but slot 'input' of task 'scale' takes zarr/volume"),
    ("cycle", GOOD + '\n[stages.x]\ntask = "scale"\ninput = "y"\n\n[stages.y]\ntask = "scale"\ninput = "x"\n',
     r"stages form a cycle: x -> y -> x"),
    ("missing required input", GOOD.replace('input = "a"\n', ""),
     r"stages\.b\.input: this key is required: task 'scale' takes zarr/volume"),
    ("bad chunks", GOOD.replace("chunks = [4, 8, 8]", "chunks = [0, 8, 8]"),
     r"workflow\.chunks = \[0, 8, 8\]: must be a list of positive integers"),
    ("no workflow table", GOOD.replace('[workflow]\nname = "toy"\nstore = "store"\nchunks = [4, 8, 8]\n', ""),
     r"workflow: a \[workflow\] table with a name is required"),
    ("two slots need inputs", GOOD + '\n[stages.j]\ntask = "join"\ninput = "a"\n',
     r"stages\.j\.input: task 'join' takes 2 inputs; write inputs = \{ a = \"STAGE\", b = \"STAGE\" \}"),
    ("unknown slot", GOOD + '\n[stages.j]\ntask = "join"\ninputs = { a = "a", c = "b" }\n',
     r"stages\.j\.inputs\.c: task 'join' has no slot 'c'; its slots: a, b"),
]


@pytest.mark.parametrize("name,text,pattern", BAD, ids=[b[0] for b in BAD])
def test_bad_workflow_gives_one_line_and_exit_2(name, text, pattern, write_workflow, capsys, monkeypatch):
    path = write_workflow(text)
    for command in ("run", "status"):
        extra = ("--scheduler", "sync") if command == "run" else ()
        code, out, err = invoke(capsys, monkeypatch, command, path, *extra)
        assert code == 2, (name, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert lines[0].startswith(f"ctflow: {path}: ") or lines[0].startswith("ctflow: --set"), lines[0]
        import re

        assert re.search(pattern, lines[0]), lines[0]
        assert "Traceback" not in err and out == ""
    # nothing was written to the store
    assert not (path.parent / "store").exists()


def test_missing_file(tmp_path, capsys, monkeypatch):
    code, out, err = invoke(capsys, monkeypatch, "run", tmp_path / "nope.toml")
    assert code == 2 and err.strip() == f"ctflow: {tmp_path / 'nope.toml'}: no such workflow file"


def test_set_overrides_are_toml_values(write_workflow):
    path = write_workflow(GOOD)
    wf = Workflow.load(path, overrides={"b.factor": 3, "b.mode": "fancy", "stages.a.shape": [4, 4, 4]})
    assert wf.config.stages["b"].params.factor == 3.0
    assert wf.config.stages["b"].params.mode == "fancy"
    assert wf.config.stages["a"].params.shape == (4, 4, 4)


def test_set_on_the_command_line(write_workflow, capsys, monkeypatch):
    path = write_workflow(GOOD)
    code, out, err = invoke(capsys, monkeypatch, "status", path, "--json", "--set", "b.factor=3",
                            "--set", "b.mode=fancy", "--set", "workflow.chunks=[2, 4, 4]")
    assert code == 0, err
    import json

    doc = json.loads(out)
    ref = Workflow.load(path, overrides={"b.factor": 3.0, "b.mode": "fancy", "workflow.chunks": [2, 4, 4]})
    assert doc["stages"]["b"]["key"] == ref.key("b")
    assert doc["stages"]["b"]["key"] != Workflow.load(path).key("b")


def test_bad_set_names_the_override(write_workflow, capsys, monkeypatch):
    path = write_workflow(GOOD)
    code, _, err = invoke(capsys, monkeypatch, "status", path, "--set", "b.factor=17")
    assert code == 2
    assert err.strip() == "ctflow: --set: stages.b.factor = 17: must be in (0, 10], a factor"
    code, _, err = invoke(capsys, monkeypatch, "status", path, "--set", "q.factor=1")
    assert code == 2 and "no stage 'q'; stages are: a, b, c" in err
    code, _, err = invoke(capsys, monkeypatch, "status", path, "--set", "factor")
    assert code == 2 and "expected STAGE.KEY=VALUE" in err


def test_cli_subprocess_prints_no_traceback(write_workflow, cli):
    path = write_workflow(GOOD.replace("factor = 2.0", "factor = 17.0"))
    proc = cli("run", path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"ctflow: {path}: stages.b.factor = 17.0: must be in (0, 10], a factor"]


@pytest.mark.parametrize("argv, message", [
    (["run"], "Missing argument 'workflow'."),
    (["export", "wf.toml"], "Missing argument 'stage'."),
    (["run", "--bogus"], "No such option: --bogus (Possible options: --verbose)"),  # click suggests the nearest
])
def test_cli_usage_errors_are_one_line_and_exit_2(argv, message, cli):
    proc = cli(*argv)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"ctflow: {message}"]


def test_errors_inside_unions_and_nested_tables_name_the_key_as_written():
    from typing import Literal

    from pydantic import BaseModel, ConfigDict, Field, ValidationError

    from ctflow.config import explain_validation, resolve_loc

    class Material(BaseModel):
        model_config = ConfigDict(extra="forbid")
        E: float = Field(gt=0, description="Young's modulus, MPa")

    class Density(BaseModel):
        model_config = ConfigDict(extra="forbid")
        mode: Literal["density"]

    class Model(BaseModel):
        model_config = ConfigDict(extra="forbid")
        materials: dict[str, Material | Density] = {}
        groups: list[Material] = []

    for raw, loc, text in [
        ({"materials": {"bone": {"E": -5}}}, ("materials", "bone", "E"), "must be > 0, Young's modulus, MPa"),
        ({"materials": {"bone": {"E": 1, "G": 2}}}, ("materials", "bone", "G"), "unknown key; accepted keys: E"),
        ({"groups": [{"E": 1}, {"E": 0}]}, ("groups", 1, "E"), "must be > 0, Young's modulus, MPa"),
    ]:
        with pytest.raises(ValidationError) as e:
            Model.model_validate(raw)
        err = e.value.errors()[0]
        assert resolve_loc(Model, tuple(err["loc"]))[0] == loc
        assert explain_validation(err, Model) == text


def test_a_bad_value_in_a_union_of_tables_reads_as_written(capsys, monkeypatch):
    from pathlib import Path

    hand = Path(__file__).parents[2] / "workflows" / "hand.toml"
    code, _, err = invoke(capsys, monkeypatch, "status", hand, "--set", "fe.materials.default.E=-5")
    assert code == 2
    assert err == "ctflow: --set: stages.fe.materials.default.E = -5: must be > 0, Young's modulus, MPa\n"
    code, _, err = invoke(capsys, monkeypatch, "status", hand, "--set", 'fe.load.displace.value="x"')
    assert code == 2
    assert err.startswith('ctflow: --set: stages.fe.load.displace.value = "x": must be a valid number')
