"""``ctflow report``: one self-contained HTML file, with sections by artifact kind."""

from __future__ import annotations

import base64
import re
import textwrap

import numpy as np
import pytest

from ctflow import Workflow
from ctflow.errors import CtflowError
from ctflow.report import build_report, write_report

WORKFLOW = """\
[workflow]
name = "toy-report"
store = "store"
chunks = [8, 16, 16]

[stages.scan]
task = "npyvolume"
path = "vol.npy"

[stages.seg]
task = "threshold"
input = "scan"
level = 0.5

[stages.mesh]
task = "voxelhex"
input = "seg"

[stages.sum]
task = "total"
input = "scan"
"""


def _phantom(shape=(12, 16, 20)) -> np.ndarray:
    z, y, x = np.indices(shape)
    vol = ((z - 6) ** 2 + (y - 8) ** 2 + (x - 6) ** 2 <= 16).astype(np.float32)
    vol += ((z - 6) ** 2 + (y - 8) ** 2 + (x - 14) ** 2 <= 9).astype(np.float32)
    return vol


@pytest.fixture(scope="module")
def toy(tmp_path_factory, workflow_files):
    path = workflow_files(tmp_path_factory.mktemp("report"), WORKFLOW, arrays={"vol.npy": _phantom()})
    assert Workflow.load(path).run("sync").ok
    return path


def _sections(html: str) -> list[str]:
    return re.findall(r"<h2>([^<]+)</h2>", html)


def test_report_has_every_kind_and_is_self_contained(toy, tmp_path, cli):
    out = tmp_path / "report.html"
    r = cli("report", toy, "-o", out, timeout=120)
    assert r.returncode == 0, r.stderr
    html = out.read_text()
    assert _sections(html) == ["Stages", "Parameters and metrics", "Slices", "Histograms", "Surfaces and meshes",
                               "Mesh quality", "Results", "Software"]
    # offline: no scripts, no stylesheets or pictures from elsewhere
    assert "<script" not in html and "<link" not in html
    sources = re.findall(r'src="([^"]+)"', html)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    for s in sources:
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    # the pictures: graph, three slices of the volume and of the labels, the histogram,
    # the mesh by label, its quality histogram and the stress picture
    assert len(sources) == 7
    wf = Workflow.load(toy)
    assert wf.key("seg")[:16] in html
    assert "von_mises" in html and "scaled_jacobian" in html
    assert f"{wf.artifact('sum')['rows'][0]['sum']:.5g}" in html  # the table
    assert "over scan" in html  # labels are laid over the volume


def test_report_leaves_out_what_the_workflow_lacks(tmp_path):
    path = tmp_path / "workflow.toml"
    path.write_text(textwrap.dedent("""
        [workflow]
        name = "plain"
        store = "store"
        chunks = [4, 8, 8]

        [stages.a]
        task = "make"
        shape = [4, 8, 8]

        [stages.c]
        task = "total"
        input = "a"

        [stages.late]
        task = "scale"
        input = "a"
    """))
    wf = Workflow.load(path)
    wf.run("sync", only=["c"])
    html = build_report(wf)
    assert _sections(html) == ["Stages", "Parameters and metrics", "Slices", "Results", "Software"]
    assert "Not computed for their current keys (no pictures): late" in html


def test_report_bad_output_is_one_line(toy, tmp_path):
    with pytest.raises(CtflowError, match=r"give a path ending in \.html"):
        write_report(Workflow.load(toy), tmp_path / "report.pdf")
