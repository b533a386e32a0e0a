"""Determinism: the same workflow twice, and with other chunk shapes, gives identical bytes.

simulate, preprocess, reconstruct and segment promise it: run twice, the
files' checksums in meta.json agree; with other chunk shapes (other files),
every array's decoded content agrees.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from ctflow import Workflow

QUICK = Path(__file__).parents[2] / "workflows" / "quick.toml"
STAGES = ("scan", "prep", "recon", "seg")


def _small(tmp: Path, name: str, chunks: str) -> Path:
    text = QUICK.read_text()
    text = text.replace('store = ".ctflow"', f'store = "{tmp / name}"').replace("chunks = [16, 64, 64]",
                                                                               f"chunks = {chunks}")
    text = text.replace("shape = [64, 64, 64]", "shape = [32, 48, 48]").replace("angles = 180", "angles = 90")
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def _digests(wf: Workflow, stage: str) -> dict[str, str]:
    group = wf.artifact(stage)
    out = {}

    def walk(g, prefix=""):
        for name, arr in g.arrays():
            out[prefix + name] = hashlib.sha256(np.ascontiguousarray(arr[...]).tobytes()).hexdigest()
        for name, sub in g.groups():
            walk(sub, prefix + name + "/")

    walk(group)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("det")
    out = {}
    for name, chunks in (("one", "[8, 48, 48]"), ("two", "[8, 48, 48]"), ("other", "[16, 16, 16]")):
        wf = Workflow.load(_small(tmp, name, chunks))
        result = wf.run("threads", only=["seg"])
        assert result.ok, {n: s.error for n, s in result.stages.items()}
        out[name] = wf
    return out


@pytest.mark.parametrize("stage", STAGES)
def test_same_workflow_twice_gives_the_same_files(runs, stage):
    a, b = runs["one"].meta(stage), runs["two"].meta(stage)
    assert a["checksums"] == b["checksums"]


@pytest.mark.parametrize("stage", STAGES)
def test_other_chunk_shapes_give_the_same_arrays(runs, stage):
    assert _digests(runs["one"], stage) == _digests(runs["other"], stage)
