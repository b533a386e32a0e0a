"""Shared fixtures of the stage tests.

* ``workflow(text, name=..., overrides=...)``: a workflow file in tmp_path, loaded;
  the ``testscan`` plugin (tests/tasks/scanplugin) is on the path for it.
* ``run_stage(task, params, ...)``: run a one-stage workflow named ``scan`` on a
  tmp_path store and return (Workflow, its opened zarr group).
* ``hand``: the 48^3 hand-like segmentation phantom (volume, truth), per module.
* ``ex``: a chunked executor on a tmp_path scratch directory, dask's sync scheduler.
"""

from __future__ import annotations

import os
import sys
import textwrap
from pathlib import Path

import pytest

from ctflow import Workflow

HERE = Path(__file__).parent
SCANPLUGIN = HERE / "scanplugin"

# a real plugin: a dist-info with entry points on sys.path (workers find it through PYTHONPATH)
for extra in (SCANPLUGIN, HERE):
    if str(extra) not in sys.path:
        sys.path.insert(0, str(extra))
os.environ["PYTHONPATH"] = os.pathsep.join([str(SCANPLUGIN), *filter(None, [os.environ.get("PYTHONPATH")])])


@pytest.fixture(scope="module")
def hand():
    from segment_phantoms import hand_like

    return hand_like(48)


@pytest.fixture
def ex(tmp_path):
    import dask
    from ctflow.tasks import chunked

    with dask.config.set(scheduler="sync"):
        yield chunked.Executor(tmp_path / "scratch")


@pytest.fixture
def workflow(tmp_path):
    """workflow(text, name="workflow.toml", overrides=None) -> a loaded Workflow in tmp_path."""

    def make(text: str, name: str = "workflow.toml", overrides: dict | None = None) -> Workflow:
        path = Path(tmp_path) / name
        path.write_text(textwrap.dedent(text))
        return Workflow.load(path, overrides=overrides)

    return make


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return repr(v)


def workflow_text(stage: str, task: str, params: dict, *, chunks=(32, 64, 64), name: str = "t") -> str:
    lines = [f"[workflow]\nname = \"{name}\"\nstore = \".ctflow\"\nchunks = {_toml_value(list(chunks))}\n",
             f"[stages.{stage}]", f'task = "{task}"']
    lines += [f"{k} = {_toml_value(v)}" for k, v in params.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture
def run_stage(tmp_path):
    """run_stage(task, params, chunks=..., subdir=...) -> (Workflow, opened zarr group)."""

    def run(task: str, params: dict, *, chunks=(32, 64, 64), subdir: str = "wf", scheduler: str = "sync",
            expect_ok: bool = True):
        d = Path(tmp_path) / subdir
        d.mkdir(parents=True, exist_ok=True)
        path = d / "workflow.toml"
        path.write_text(workflow_text("scan", task, params, chunks=chunks))
        wf = Workflow.load(path)
        result = wf.run(scheduler=scheduler)
        if not expect_ok:
            return wf, result
        assert result.ok, result.stages["scan"].error
        return wf, wf.artifact("scan")

    return run

# the fem stage's test plugin (tests/tasks/femplugin): hex meshes with analytic answers
FEMPLUGIN = HERE / "femplugin"
if str(FEMPLUGIN) not in sys.path:
    sys.path.insert(0, str(FEMPLUGIN))
os.environ["PYTHONPATH"] = os.pathsep.join([str(FEMPLUGIN), *filter(None, [os.environ.get("PYTHONPATH")])])
