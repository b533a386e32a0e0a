"""``StageContext.fail``: one line naming the workflow file, the stage, the key and its value."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from ctflow import Params, StageContext
from ctflow.errors import StageError


class Hardening(Params):
    order: int = 3
    coefficients: list[float] | None = None


class ReconParams(Params):
    algorithm: str = "gridrec"
    cutoff: float = Field(0.3, gt=0, le=1)
    beam_hardening: Hardening = Hardening(coefficients=[0.1])


def _ctx(tmp_path: Path, **kw) -> StageContext:
    return StageContext(stage="recon", task="reconstruct", key="k" * 64, params=ReconParams(), path=tmp_path,
                        inputs={}, chunks=(16, 16, 16), scheduler="sync", workflow_dir=tmp_path, **kw)


def test_fail_names_file_stage_key_and_value(tmp_path):
    ctx = _ctx(tmp_path, workflow_file=str(tmp_path / "quick.toml"))
    e = ctx.fail("needs a parallel-beam scan; this one is 'cone': use 'fbp'", key="algorithm")
    assert isinstance(e, StageError)
    assert str(e) == ("quick.toml: stage 'recon' (reconstruct): stages.recon.algorithm = 'gridrec': "
                      "needs a parallel-beam scan; this one is 'cone': use 'fbp'")
    nested = ctx.fail("must list 2 values [a2 .. a3]", key="beam_hardening.coefficients")
    assert str(nested) == ("quick.toml: stage 'recon' (reconstruct): stages.recon.beam_hardening.coefficients "
                           "= [0.1]: must list 2 values [a2 .. a3]")


def test_fail_without_a_key_or_a_known_value(tmp_path):
    ctx = _ctx(tmp_path, workflow_file="hand.toml")
    assert str(ctx.fail("the input has no 'geometry' attribute")) == (
        "hand.toml: stage 'recon' (reconstruct): the input has no 'geometry' attribute")
    # a key the parameters do not hold is named without a value
    assert str(ctx.fail("no upstream volume", key="materials.density")) == (
        "hand.toml: stage 'recon' (reconstruct): stages.recon.materials.density: no upstream volume")
    assert "\n" not in str(ctx.fail("x" * 500, key="beam_hardening"))
    assert str(_ctx(tmp_path).fail("boom")).startswith("the workflow file: stage 'recon'")
