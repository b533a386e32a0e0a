"""The docs site builds with ``mkdocs build --strict`` (a warning is an error), and the benchmarks' pages helper.

The build runs the hook that generates the stage reference from the code, so
this also checks that every registered stage's page renders and that every
link and nav entry points at a page that exists.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))


def _mkdocs() -> list[str]:
    try:
        import material  # noqa: F401
        import mkdocs  # noqa: F401
    except ImportError as e:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"{e.name} is not installed (the dev extra: pip install -e '.[dev]')")
    return [sys.executable, "-m", "mkdocs"]


def test_docs_site_builds_strict(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    env.pop("PYTHONPATH", None)  # the site documents what is installed, not the tests' toy plugin
    r = subprocess.run([*_mkdocs(), "build", "--strict", "-f", str(REPO / "mkdocs.yml"), "-d", str(site)],
                       cwd=REPO, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, f"mkdocs build --strict failed:\n{r.stderr[-4000:]}"
    for name in ("simulate", "load", "preprocess", "reconstruct", "segment", "surface", "hexmesh", "fem"):
        assert (site / "reference" / name / "index.html").is_file(), name  # one generated page per stage
    assert not (site / "reference" / "sleepy").exists()  # the tests' toy plugin is not installed
    segment = (site / "reference" / "segment" / "index.html").read_text()
    assert "keep_largest" in segment and "stages.NAME.corrections" in segment  # a nested table, with its keys
    assert (site / "index.html").is_file() and (site / "pipeline.png").is_file()  # the README as the home page


def test_benchmark_pages_are_written_from_what_a_benchmark_prints(tmp_path, capsys):
    import _report

    printed = ("## one slice (median of 5)\n\n| method | time s |\n|---|---|\n| astra | 0.964 |\n"
               "| ctflow | 0.459 |\n\nratio 0.476\n")
    tables, other = _report.parse_output(printed)
    assert tables == {"one slice (median of 5)": [{"method": "astra", "time s": "0.964"},
                                                  {"method": "ctflow", "time s": "0.459"}]}
    assert other == ["ratio 0.476"]
    page = _report.write_markdown("recon", "Reconstruction", tables, ["a note"], docs_dir=tmp_path,
                                  command="benchmarks/recon.py --repeat 5")
    text = page.read_text()
    assert page == tmp_path / "recon.md"
    assert text.startswith("# Reconstruction\n\nWritten by `benchmarks/recon.py --repeat 5`.")
    assert "| method | time s |\n|---|---|\n| astra | 0.964 |\n| ctflow | 0.459 |" in text and "a note" in text
