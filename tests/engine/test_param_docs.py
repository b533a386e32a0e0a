"""Every parameter of every stage ctflow ships, and of the ``[workflow]`` table, has a description.

The stage reference on the docs site is generated from these descriptions
(``docs/hooks.py``), so a parameter without one is a hole in the reference.
The message lists every offender as ``stage.key`` (nested tables dotted:
``fem.load.fix.set``).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from pydantic import BaseModel, Field

from ctflow.config import WorkflowSection
from ctflow.registry import get_task, known_tasks

HOOKS = Path(__file__).parents[2] / "docs" / "hooks.py"


def _hooks():
    if "ctflow_docs_hooks" not in sys.modules:
        spec = importlib.util.spec_from_file_location("ctflow_docs_hooks", HOOKS)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
    return sys.modules["ctflow_docs_hooks"]


def test_the_walk_reaches_nested_tables_and_lists_each_missing_key():
    class Inner(BaseModel):
        set: str = Field(description="a node set")
        axis: str = "x"

    class Outer(BaseModel):
        fix: list[Inner] | Inner = Field(default_factory=list, description="constraints")
        materials: dict[str, Inner] = Field(default_factory=dict)
        cutoff: float = Field(0.3, gt=0, le=1, description="a fraction of Nyquist")

    hooks = _hooks()
    assert hooks.missing_descriptions(Outer, "st") == ["st.fix.axis", "st.materials", "st.materials.axis"]
    rows = {key: f for key, _m, _n, f in hooks.field_rows(Outer)}
    assert hooks.bounds(rows["cutoff"]) == "> 0, ≤ 1"
    assert hooks.default(rows["cutoff"]) == "0.3" and hooks.default(rows["fix"]) == "[]"
    assert hooks.type_name(rows["fix"].annotation) == "list[table (Inner)] | table (Inner)"


def test_every_stage_parameter_has_a_description():
    hooks = _hooks()
    shipped = [n for n in known_tasks() if get_task(n).module.startswith("ctflow.tasks.")]  # not the tests' toy plugin
    assert {"simulate", "load", "preprocess", "reconstruct", "segment", "surface", "hexmesh", "fem"} <= set(shipped)
    missing = [key for name in shipped for key in hooks.missing_descriptions(get_task(name).params, name)]
    missing += hooks.missing_descriptions(WorkflowSection, "workflow")
    assert not missing, (f"{len(missing)} parameters have no description= (the stage reference shows a hole): "
                         + ", ".join(missing))
