"""``ctflow init DIR``: the example workflows and samples from the package data, with paths that work there."""

from __future__ import annotations

import tomllib
from pathlib import Path

from ctflow import Workflow
from ctflow.examples import plan

REPO = Path(__file__).parents[2]
NAMES = {"quick.toml", "hand.toml", "industrial.toml", "from-tiff.toml", "sweep-cutoff.toml", "large.toml"}


def test_init_writes_the_workflows_and_samples_and_says_what_next(cli, tmp_path):
    r = cli("init", tmp_path / "ex")
    assert r.returncode == 0, r.stderr
    ex = tmp_path / "ex"
    assert {p.name for p in ex.glob("*.toml")} == NAMES
    assert f"ctflow run {ex / 'quick.toml'}" in r.stdout
    for name in NAMES:
        Workflow.load(ex / name).plans()  # every one resolves there, keys and all
    scan = tomllib.loads((ex / "from-tiff.toml").read_text())["stages"]["scan"]
    for key in ("path", "flats", "darks", "angles"):
        target = ex / scan[key]
        assert target.is_file() and target.read_bytes() == (REPO / "data" / "sample" / "tiff" / target.name).read_bytes()
    # the other workflows are copied as they are
    assert (ex / "hand.toml").read_text() == (REPO / "workflows" / "hand.toml").read_text()


def test_init_refuses_to_overwrite_without_force(cli, tmp_path):
    assert cli("init", tmp_path).returncode == 0
    (tmp_path / "quick.toml").write_text("# mine\n")
    r = cli("init", tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "--force" in r.stderr and "exists" in r.stderr
    assert (tmp_path / "quick.toml").read_text() == "# mine\n"
    assert cli("init", tmp_path, "--force").returncode == 0
    assert (tmp_path / "quick.toml").read_text() == (REPO / "workflows" / "quick.toml").read_text()


def test_the_package_data_is_the_repositorys(tmp_path):
    from ctflow.tasks.kernels import spectrum

    assert spectrum.TABLE.is_file() and spectrum.TABLE.read_bytes() == (
        REPO / "data" / "attenuation" / "nist_xray_mass_attenuation.csv").read_bytes()
    names = {name for name, _ in plan()}
    assert NAMES <= names and "data/sample/tiff/projections.tif" in names
