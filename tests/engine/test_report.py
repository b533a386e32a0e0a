"""``ctflow report``: one self-contained HTML file, with sections by artifact kind."""

from __future__ import annotations

import base64
import json
import re
import textwrap

import numpy as np
import pytest

from ctflow import Workflow, artifacts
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


def _phantom(shape=(14, 20, 26)) -> np.ndarray:
    z, y, x = np.indices(shape)
    vol = ((z - 7) ** 2 + (y - 10) ** 2 + (x - 7) ** 2 <= 25).astype(np.float32)
    vol += ((z - 7) ** 2 + (y - 10) ** 2 + (x - 18) ** 2 <= 16).astype(np.float32)
    return vol


@pytest.fixture(scope="module")
def toy(tmp_path_factory, workflow_files):
    path = workflow_files(tmp_path_factory.mktemp("report"), WORKFLOW, arrays={"vol.npy": _phantom()})
    assert Workflow.load(path).run("sync").ok
    return path


def _sections(html: str) -> list[str]:
    """The page's sections: their h2 titles, without the muted notes beside them."""
    return [re.sub(r"<span.*", "", t).strip() for t in re.findall(r"<h2>(.*?)</h2>", html)]


def _stage(html: str, name: str) -> str:
    return re.search(rf"<section class='stage' id='stage-{name}'>(.*?)</section>", html, re.S).group(1)


def test_report_has_every_kind_and_is_self_contained(toy, tmp_path, cli):
    out = tmp_path / "report.html"
    r = cli("report", toy, "-o", out, timeout=120)
    assert r.returncode == 0, r.stderr
    html = out.read_text()
    # results first, then one section per stage in the workflow's order, then the provenance
    assert _sections(html) == ["Results", "scan", "seg", "mesh", "sum", "Provenance"]
    # offline: no scripts, no stylesheets or pictures from elsewhere
    assert "<script" not in html and "<link" not in html
    sources = re.findall(r'src="([^"]+)"', html)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    for s in sources:
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    # the pictures: graph, three slices of the volume and of the labels, the histogram,
    # the stress picture, the mesh by label and its quality histogram
    assert len(sources) == 7
    wf = Workflow.load(toy)
    assert wf.key("seg") in html
    assert "von_mises" in html and "scaled_jacobian" in html
    assert f"{wf.artifact('sum')['rows'][0]['sum']:.5g}" in html  # the table
    assert "over scan" in html  # labels are laid over the volume


def test_report_leads_with_results_and_folds_parameters_away(toy):
    wf = Workflow.load(toy)
    html = build_report(wf)
    lead = html[html.index("<h2>Results</h2>"):html.index("<section class='stage'")]
    # the headline metrics that the tasks declare, before any stage's section
    assert f"objects <b>{wf.meta('seg')['metrics']['objects']}</b>" in lead
    cells = wf.meta("mesh")["metrics"]["cells"]
    assert f"cells <b>{cells}</b>" in lead and "min_scaled_jacobian <b>0.5</b>" in lead
    assert "<details" not in lead and "<pre>" not in lead
    for name in ("scan", "seg", "mesh", "sum"):
        sec = _stage(html, name)
        params = json.dumps(wf.config.stages[name].param_dict, indent=1)
        folded = re.findall(r"<details class='parameters'>(.*?)</details>", sec, re.S)
        # exactly one fold, at the end, holding the parameters, the key and all metrics
        assert len(folded) == 1 and sec.rstrip().endswith("</details>")
        assert html_escape(params) in folded[0] and wf.key(name) in folded[0]
        for k in wf.meta(name)["metrics"]:
            assert f"<td>{k}</td>" in folded[0]
        # nothing of the parameters outside the fold; the results and pictures come before it
        before = sec[:sec.index("<details")]
        assert "<pre>" not in before
        assert "<img" in before or "<table" in before, name
    # the stress picture leads the mesh's section, its scale clipped to the 1st-99th percentile
    mesh = _stage(html, "mesh")
    assert mesh.index("coloured by von_mises") < mesh.index("coloured by mesh (label) number") < mesh.index("<details")
    from ctflow.dashboard import previews

    surf = previews.mesh_surface(artifacts.open_meshes(wf.artifact_path("mesh")))
    v = surf["fields"]["von_mises"]["values"]
    p1, p99 = np.percentile(v, [1, 99])
    assert p99 < 0.2 * v.max()  # the toy's one hot cell would take the whole scale
    assert f"colour scale {p1:.5g} – {p99:.5g}; true range {v.min():.5g} – {v.max():.5g}" in mesh
    assert "clipped to the 1–99th percentile; the true range is given beside it" in mesh


def html_escape(text: str) -> str:
    import html

    return html.escape(text)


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
    assert _sections(html) == ["Results", "a", "c", "late", "Provenance"]
    assert "Not computed for their current keys (no pictures): late" in html
    late = _stage(html, "late")
    assert "stale: not computed for its current key" in late or "missing: not computed" in late
    assert "<img" not in late and "<details class='parameters'>" in late


def test_report_bad_output_is_one_line(toy, tmp_path):
    with pytest.raises(CtflowError, match=r"give a path ending in \.html"):
        write_report(Workflow.load(toy), tmp_path / "report.pdf")
