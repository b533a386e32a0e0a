"""Resolving a workflow imports the stages' parameters, not their kernels.

``ctflow status`` and a cached ``ctflow run`` load every stage module and
compute every key; the heavy libraries that the stages compute with (numba,
dask.array, scikit-image, zarr, ...) must not be imported for that. Each check
runs in a fresh interpreter, since this one has imported everything already.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

WORKFLOWS = sorted((Path(__file__).parents[2] / "workflows").glob("*.toml"))
HEAVY = ("numba", "dask.array", "skimage", "zarr", "scipy", "distributed", "pymeshlab", "meshio", "skfem",
         "finufft", "tifffile", "matplotlib")

PROBE = """
import json, sys
from ctflow.workflow import Workflow
wf = Workflow.load(sys.argv[1])
keys = {stage: wf.key(stage) for stage in wf.stages}
wf.status()
print(json.dumps({"keys": keys, "modules": sorted(sys.modules)}))
"""


@pytest.mark.parametrize("workflow", WORKFLOWS, ids=[w.stem for w in WORKFLOWS])
def test_computing_keys_imports_no_heavy_library(workflow, tmp_path):
    out = subprocess.run([sys.executable, "-c", PROBE, str(workflow)], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout.splitlines()[-1])
    assert len(found["keys"]) >= 1 and all(len(k) == 64 for k in found["keys"].values())
    imported = [m for m in found["modules"] if any(m == h or m.startswith(h + ".") for h in HEAVY)]
    assert imported == [], f"{workflow.name}: resolving the workflow imported {imported[:8]}"
