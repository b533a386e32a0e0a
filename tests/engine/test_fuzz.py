"""Fuzzing the workflow file and --set: the CLI exits 0 or 2 with one line, never a traceback."""

from __future__ import annotations

import sys
import tomllib

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctflow.cli import _main

BASE = {
    "workflow": {"name": "fuzz", "store": "store", "chunks": [4, 8, 8]},
    "stages": {
        "a": {"task": "make", "shape": [4, 4, 4]},
        "b": {"task": "scale", "input": "a", "factor": 2.0},
        "c": {"task": "total", "input": "b"},
    },
}

keys = st.sampled_from(["workflow", "stages", "a", "b", "c", "task", "input", "inputs", "factor", "mode",
                        "shape", "value", "seed", "name", "store", "chunks", "scheduler", "x", "sweep"]) | st.text(
    alphabet="abcdefghijklmnopqrstuvwxyz_.-", min_size=1, max_size=8)
scalars = (st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False, allow_infinity=False, width=32)
           | st.text(max_size=12) | st.sampled_from(["make", "scale", "total", "a", "b", "c", "nope"]))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=4),
                      max_leaves=10)


def _toml(value, path=()):
    """A small TOML writer for the generated documents (tables inline)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.encode("unicode_escape").decode("ascii").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return "{" + ", ".join(f'"{k}" = {_toml(v)}' for k, v in value.items()) + "}"


def _document(doc) -> str:
    lines = []
    for table, body in doc.items():
        if isinstance(body, dict) and table == "stages":
            for name, stage in body.items():
                if isinstance(stage, dict):
                    lines.append(f'[stages."{name}"]')
                    lines += [f'"{k}" = {_toml(v)}' for k, v in stage.items()]
                else:
                    lines.append(f'stages."{name}" = {_toml(stage)}')
        elif isinstance(body, dict):
            lines.append(f'["{table}"]')
            lines += [f'"{k}" = {_toml(v)}' for k, v in body.items()]
        else:
            lines.insert(0, f'"{table}" = {_toml(body)}')
    return "\n".join(lines) + "\n"


@st.composite
def workflows(draw):
    doc = {k: dict(v) if isinstance(v, dict) else v for k, v in BASE.items()}
    doc["stages"] = {k: dict(v) for k, v in BASE["stages"].items()}
    for _ in range(draw(st.integers(0, 4))):
        where = draw(st.sampled_from(["workflow", "a", "b", "c", "new", "top"]))
        k, v = draw(keys), draw(values)
        if where == "workflow":
            doc["workflow"][k] = v
        elif where == "top":
            doc[k] = v if k not in ("workflow", "stages") else doc[k]
        elif where == "new":
            doc["stages"][k] = v
        elif isinstance(doc["stages"].get(where), dict):
            if draw(st.booleans()):
                doc["stages"][where].pop(draw(st.sampled_from(["task", "input", "factor", "shape"])), None)
            doc["stages"][where][k] = v
    return doc


def _invoke(monkeypatch, capsys, *args):
    monkeypatch.setattr(sys, "argv", ["ctflow", *map(str, args)])
    code = _main()  # main() itself ends the process
    out, err = capsys.readouterr()
    return code, out, err


FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(doc=workflows())
def test_random_workflow_files(doc, tmp_path, monkeypatch, capsys):
    text = _document(doc)
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        pass  # invalid TOML is a case too
    path = tmp_path / "wf.toml"
    path.write_text(text)
    code, out, err = _invoke(monkeypatch, capsys, "status", path, "--json")
    assert code in (0, 2), (text, err)
    assert "Traceback" not in err
    if code == 2:
        assert len(err.strip().splitlines()) == 1, (text, err)
        assert err.startswith("ctflow: ")
    assert not (tmp_path / "store" / "scale").exists()


sets = st.tuples(st.sampled_from(["a", "b", "c", "workflow", "stages.b", "q", "b.x", ""]),
                 st.sampled_from(["factor", "mode", "shape", "chunks", "name", "task", "input", "x.y", ""]),
                 st.text(alphabet="0123456789.,[]{}=\"'abc xyz-+:", max_size=14))


@FUZZ
@given(items=st.lists(sets, min_size=1, max_size=3), bare=st.booleans())
def test_random_set_strings(items, bare, tmp_path, monkeypatch, capsys):
    path = tmp_path / "wf.toml"
    path.write_text(_document(BASE))
    args = []
    for stage, key, value in items:
        args += ["--set", f"{stage}.{key}{'' if bare else '='}{value}"]
    code, out, err = _invoke(monkeypatch, capsys, "status", path, *args)
    assert code in (0, 2), (args, err)
    assert "Traceback" not in err
    if code == 2:
        assert len(err.strip().splitlines()) == 1, (args, err)
