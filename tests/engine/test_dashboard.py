"""The web dashboard: its API on a real store, and the page in a real headless Chromium."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import textwrap
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from ctflow import Workflow, artifacts
from ctflow.dashboard import previews
from ctflow.dashboard.server import (
    CorrectionError,
    DashboardServer,
    DashboardState,
    write_corrections,
)
from ctflow.errors import CtflowError

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]

WORKFLOW = """\
# a toy workflow for the dashboard
[workflow]
name = "toy-dash"
store = "store"
chunks = [8, 16, 16]

[stages.scan]
task = "npyvolume"
path = "vol.npy"   # three balls in noise

[stages.seg]
task = "threshold"
input = "scan"
level = 0.5   # half way between air and the balls

[stages.seg.corrections]
# labels to remove after a look at the slices
drop = []

[stages.mesh]
task = "voxelhex"
input = "seg"

[stages.sum]
task = "total"
input = "scan"
"""

#: (z, y, x, radius) of the balls; ndimage.label numbers them in raster order
BALLS = [(8, 8, 8, 4), (8, 14, 20, 5), (8, 6, 26, 3)]


def phantom(shape=(16, 24, 32)) -> np.ndarray:
    z, y, x = np.indices(shape)
    vol = np.zeros(shape, np.float32)
    for cz, cy, cx, r in BALLS:
        vol += ((z - cz) ** 2 + (y - cy) ** 2 + (x - cx) ** 2 <= r * r).astype(np.float32)
    return vol + np.random.default_rng(0).normal(0, 0.05, shape).astype(np.float32)


@pytest.fixture(scope="module")
def toy(tmp_path_factory, workflow_files):
    """A computed toy workflow: a volume, its labels (with corrections), a hex mesh, a table."""
    path = workflow_files(tmp_path_factory.mktemp("dash"), WORKFLOW, arrays={"vol.npy": phantom()})
    result = Workflow.load(path).run("sync")
    assert result.ok, result.to_json()
    return path


@pytest.fixture
def server(toy):
    srv = DashboardServer(toy, port=0).start()
    yield srv
    srv.stop()


def get(url: str):
    with urllib.request.urlopen(url, timeout=10) as r:
        body = r.read()
        return r.status, r.headers.get("Content-Type"), body


def get_json(url: str):
    try:
        return json.loads(get(url)[2])
    except urllib.error.HTTPError as e:
        return json.loads(e.read())


# ---------------------------------------------------------------- previews on their own


def test_slices_are_oriented_and_picked_consistently():
    import zarr

    data = np.arange(4 * 5 * 6).reshape(4, 5, 6)
    arr = zarr.create_array(store={}, shape=data.shape, chunks=(2, 5, 6), dtype=data.dtype)
    arr[...] = data
    assert previews.read_slice(arr, 0, 1).shape == (5, 6)
    assert previews.read_slice(arr, 1, 2).shape == (4, 6)
    assert previews.read_slice(arr, 2, 3).shape == (4, 5)
    # y and x slices have z upwards: the first row is the last z
    assert (previews.read_slice(arr, 1, 2)[0] == data[3, 2, :]).all()
    for axis in range(3):
        plane = previews.read_slice(arr, axis, 1)
        rows, cols = plane.shape
        for r in range(rows):
            for c in range(cols):
                voxel = previews.voxel_at(arr.shape, axis, 1, (c + 0.5) / cols, (r + 0.5) / rows)
                assert data[voxel] == plane[r, c]
    with pytest.raises(CtflowError, match=r"slice y = 9: must be in \[0, 4\]"):
        previews.read_slice(arr, 1, 9)


def test_hex_boundary_is_the_outer_quads():
    import meshio

    pts = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1, 2)], float)
    # two unit hexahedra side by side in x: 10 boundary quads, 20 triangles
    idx = {tuple(p): i for i, p in enumerate(pts.astype(int).tolist())}

    def hexa(x0):
        c = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
        return [idx[(x0 + a, b, c_)] for a, b, c_ in c]

    mesh = meshio.Mesh(pts, [("hexahedron", np.array([hexa(0), hexa(1)]))],
                       cell_data={"scaled_jacobian": [np.array([0.3, 0.9])]})
    surf = previews.mesh_surface({"label-7": mesh})
    assert surf["triangles"].shape == (20, 3)
    sj = surf["fields"]["scaled_jacobian"]["values"]
    assert sorted(np.unique(sj).tolist()) == pytest.approx([0.3, 0.9])
    assert (np.abs(sj - 0.3) < 1e-6).sum() == 10  # five quads of each cell
    assert set(surf["fields"]["label"]["values"].tolist()) == {7.0}
    # every boundary triangle faces outwards from the pair's centre
    tri = surf["points"][surf["triangles"]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = tri.mean(axis=1) - np.array([1.0, 0.5, 0.5])
    assert ((normal * outward).sum(axis=1) > 0).all()
    blob = previews.mesh_binary(surf)
    n = int(np.frombuffer(blob[:4], "<u4")[0])
    header = json.loads(blob[4:4 + n])
    assert header["n_triangles"] == 20 and header["n_points"] == 12
    assert len(blob) == 4 + n + 12 * 3 * 4 + 20 * 3 * 4 + len(header["fields"]) * 20 * 4


# ---------------------------------------------------------------- who may ask


def request(url: str, *, method: str = "GET", headers: dict | None = None, body: bytes | None = None):
    """(status, headers, body) of a real HTTP request, errors included."""
    req = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.headers, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers, e.read()


def post_corrections(srv, stage: str, drop: list[int], headers: dict | None = None):
    body = json.dumps({"stage": stage, "drop": drop, "merge": []}).encode()
    return request(srv.url + "api/corrections", method="POST", body=body,
                   headers={"Content-Type": "application/json", **(headers or {})})


@pytest.fixture
def own_toy(toy, tmp_path):
    """A copy of the computed toy workflow (same store), for tests that write its file."""
    path = tmp_path / "workflow.toml"
    path.write_text(toy.read_text().replace('store = "store"', f'store = "{toy.parent / "store"}"'))
    return path


def test_a_foreign_host_header_gets_403(server):
    # a page on attacker.example that rebinds its name to 127.0.0.1 sends its own name as Host
    for path in ("", "api/workflow", "api/slice.png?stage=scan", "static/app.js"):
        status, _, body = request(server.url + path, headers={"Host": "attacker.example"})
        assert status == 403, path
        assert b"attacker.example" in body and b"Traceback" not in body
    status, _, _ = request(server.url + "api/workflow", headers={"Host": f"attacker.example:{server.port}"})
    assert status == 403
    for host in (f"127.0.0.1:{server.port}", f"localhost:{server.port}", f"LOCALHOST:{server.port}"):
        assert request(server.url + "api/workflow", headers={"Host": host})[0] == 200, host
    assert request(server.url + "api/workflow", headers={"Host": "127.0.0.1:1"})[0] == 403


def test_a_write_without_the_token_gets_403_and_leaves_the_file(own_toy):
    before = own_toy.read_bytes()
    with DashboardServer(own_toy, port=0) as srv:
        for headers in ({}, {"X-Ctflow-Token": "wrong"}, {"Cookie": f"ctflow-token-{srv.port}=wrong"}):
            status, _, body = post_corrections(srv, "seg", [2], headers)
            assert status == 403, headers
            assert "token" in json.loads(body)["error"]
        assert own_toy.read_bytes() == before
        # reading needs no token on the loopback
        assert request(srv.url + "api/workflow")[0] == 200
        status, _, body = post_corrections(srv, "seg", [2], {"X-Ctflow-Token": srv.token})
        assert status == 200 and json.loads(body)["ok"] is True
    assert Workflow.load(own_toy).config.stages["seg"].params.corrections.drop == [2]


def test_the_login_url_sets_a_cookie_and_gives_the_page_its_token(own_toy):
    with DashboardServer(own_toy, port=0) as srv:
        assert srv.login_url == f"{srv.url}?token={srv.token}" and len(srv.token) >= 32
        status, headers, body = request(srv.login_url)
        assert status == 200
        cookie = headers["Set-Cookie"]
        assert cookie.startswith(f"ctflow-token-{srv.port}={srv.token};") and "HttpOnly" in cookie
        assert f'<meta name="ctflow-token" content="{srv.token}">'.encode() in body
        # without the token the page carries none, so it cannot write
        assert b"ctflow-token" not in request(srv.url)[2]
        # the cookie alone is a valid token for the page's later requests
        status, _, _ = post_corrections(srv, "seg", [1], {"Cookie": cookie.split(";")[0]})
        assert status == 200


def test_beyond_the_loopback_every_request_needs_the_token(toy):
    with DashboardServer(toy, port=0, host="0.0.0.0") as srv:
        base = f"http://127.0.0.1:{srv.port}/"
        for path in ("", "api/workflow", "static/app.js"):
            status, _, body = request(base + path)
            assert status == 403 and b"token" in body, path
        assert request(base + "api/workflow?token=" + srv.token)[0] == 200
        assert request(base + "api/status", headers={"X-Ctflow-Token": srv.token})[0] == 200
        assert request(base + "api/status", headers={"X-Ctflow-Token": srv.token[:-1]})[0] == 403


def test_an_internal_error_replies_one_line_and_logs_the_traceback(toy, tmp_path, capfd):
    log = tmp_path / "dashboard.log"
    with DashboardServer(toy, port=0, log=log) as srv:
        def broken():  # a bug inside the server: a division by zero in the status document
            return {"stages": 1 / 0}

        srv.state.status_doc = broken
        status, _, body = request(srv.url + "api/status")
    assert status == 500
    doc = json.loads(body)
    assert set(doc) == {"error"}
    assert doc["error"] == f"internal error: ZeroDivisionError: division by zero (traceback in {log})"
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and "GET /api/status" in text and "1 / 0" in text
    # without a log file the traceback goes nowhere, not to the terminal
    with DashboardServer(toy, port=0) as srv:
        srv.state.status_doc = lambda: 1 / 0
        status, _, body = request(srv.url + "api/status")
    assert status == 500 and json.loads(body)["error"] == "internal error: ZeroDivisionError: division by zero"
    assert "Traceback" not in capfd.readouterr().err


# ---------------------------------------------------------------- corrections


def test_corrections_keep_comments_and_reject_bad_input(tmp_path, workflow_files):
    path = workflow_files(tmp_path, WORKFLOW, arrays={"vol.npy": phantom()})
    version = write_corrections(path, "seg", [3], [[1, 2]])
    text = path.read_text()
    assert "# labels to remove after a look at the slices" in text
    assert "level = 0.5   # half way between air and the balls" in text
    assert "drop = [3]" in text and "merge = [[1, 2]]" in text
    assert Workflow.load(path).config.stages["seg"].params.corrections.merge == [[1, 2]]
    # a page that saw an older version does not overwrite a newer file
    with pytest.raises(CorrectionError, match="changed on disk"):
        write_corrections(path, "seg", [], [], version="0" * 16)
    for drop, merge, match in [([2], [[2, 3]], "label 2 is both dropped and merged"),
                               ([-1], [], "label numbers are >= 0"),
                               (["a"], [], "must be a list of label numbers"),
                               ([], [[4]], "a merge names two or more different labels")]:
        with pytest.raises(CorrectionError, match=match):
            write_corrections(path, "seg", drop, merge, version=version)
    with pytest.raises(CorrectionError, match="stage 'scan' \\(task 'npyvolume'\\) takes no corrections"):
        write_corrections(path, "scan", [1], [])
    assert path.read_text() == text


# ---------------------------------------------------------------- server and API


def test_port_in_use_is_one_clear_line(server, toy, cli):
    with pytest.raises(CtflowError, match=f"^port {server.port} is in use; choose another with --port$"):
        DashboardServer(toy, port=server.port)
    r = cli("dashboard", toy, "--port", str(server.port), timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip() == f"ctflow: port {server.port} is in use; choose another with --port"


def test_api_previews_read_from_the_store(server, toy):
    wf = Workflow.load(toy)
    base = server.url
    doc = get_json(base + "api/workflow")
    assert [s["name"] for s in doc["stages"]] == ["scan", "seg", "mesh", "sum"]
    seg = get_json(base + "api/stage?stage=seg")
    assert seg["key"] == wf.key("seg")
    kinds = [p["type"] for p in seg["previews"]]
    assert kinds == ["labels", "histogram"]
    assert seg["previews"][0]["underlay"]["stage"] == "scan"
    status, ctype, png = get(base + "api/slice.png?stage=scan&axis=1&index=8")
    assert ctype == "image/png"
    import io

    from PIL import Image

    assert Image.open(io.BytesIO(png)).size == (32, 16)
    # the largest ball reaches up to z = 3 first: label 1 in raster order
    cz, cy, cx, _ = BALLS[1]
    picked = get_json(base + f"api/pick?stage=seg&axis=0&index={cz}&u={(cx + .5) / 32}&v={(cy + .5) / 24}")
    assert picked == {"voxel": [cz, cy, cx], "value": 1}
    labels = get_json(base + "api/slice_labels?stage=seg&axis=0&index=8")["labels"]
    assert [x["label"] for x in labels] == [1, 2, 3]
    bad = get_json(base + "api/slice.png?stage=seg&axis=0&index=99")
    assert bad["error"] == "slice z = 99: must be in [0, 15]"
    assert get_json(base + "api/stage?stage=nope")["error"].endswith("stages are: scan, seg, mesh, sum")
    mesh = get_json(base + "api/stage?stage=mesh")
    fields = {f["name"] for f in mesh["previews"][0]["fields"]}
    assert {"label", "scaled_jacobian", "von_mises"} <= fields
    # the task says which fields the view colours by first: its stresses, then its quality fields
    assert mesh["previews"][0]["preferred_fields"] == ["von_mises", "scaled_jacobian"]
    assert get(base + "api/histogram.png?stage=seg&name=histograms")[1] == "image/png"
    assert mesh["previews"][0]["meshes"][0]["cells"] == {"hexahedron": wf.meta("mesh")["metrics"]["cells"]}


def test_live_states_running_failed_and_dask_link(tmp_path, monkeypatch):
    path = tmp_path / "workflow.toml"
    marker = tmp_path / "marker"
    path.write_text(textwrap.dedent(f"""
        [workflow]
        name = "live"
        store = "store"
        chunks = [4, 8, 8]

        [stages.a]
        task = "make"
        shape = [4, 8, 8]

        [stages.slow]
        task = "sleepy"
        input = "a"
        seconds = 20
        marker = "{marker}"

        [stages.bad]
        task = "boom"
        input = "a"
        message = "no good"
    """))
    state = DashboardState(path)
    assert {s: v["status"] for s, v in state.status_doc()["stages"].items()} == \
        {"a": "missing", "slow": "missing", "bad": "missing"}
    wf = Workflow.load(path)
    t = threading.Thread(target=lambda: wf.run("sync"))
    t.start()
    try:
        deadline = time.monotonic() + 20
        while state.status_doc()["stages"]["slow"]["status"] != "running":
            assert time.monotonic() < deadline, state.status_doc()
            time.sleep(0.05)
        assert state.status_doc()["running"] is True
    finally:
        Path(str(marker) + ".fast").write_text("")
        t.join(timeout=30)
    doc = state.status_doc()
    assert doc["stages"]["slow"]["status"] == "cached"
    assert doc["stages"]["bad"]["status"] == "failed"
    assert doc["stages"]["bad"]["error"] == "RuntimeError: no good"
    assert "dask_dashboard" not in doc
    # a run on a cluster with --dashboard leaves its dask dashboard's address in the run record
    monkeypatch.setenv("CTFLOW_WORKERS", "1")
    Workflow.load(path, {"a.value": 2.0}).run("local", only=["a"], dashboard=True)
    link = state.status_doc()["dask_dashboard"]
    assert link["url"].startswith("http://127.0.0.1:") and link["finished"]


def test_sweep_results_are_shown(tmp_path):
    from ctflow.sweep import sweep

    path = tmp_path / "workflow.toml"
    path.write_text(textwrap.dedent("""
        [workflow]
        name = "swept"
        store = "store"
        chunks = [4, 8, 8]

        [stages.a]
        task = "make"
        shape = [4, 8, 8]

        [stages.b]
        task = "scale"
        input = "a"

        [stages.c]
        task = "total"
        input = "b"
    """))
    sweep(path, {"b.factor": [1.0, 2.0, 3.0]}, scheduler="sync")
    with DashboardServer(path, port=0) as srv:
        found = get_json(srv.url + "api/sweeps")["sweeps"]
        assert len(found) == 1 and Path(found[0]["path"]).parent.name == "sweeps"
        assert [v["metrics"]["c.sum"] for v in found[0]["doc"]["variants"]] == pytest.approx(
            [sum(range(256)) * f for f in (1, 2, 3)])
        assert get(srv.url + "api/sweep.png?id=0")[1] == "image/png"


# ---------------------------------------------------------------- the page in Chromium


@pytest.fixture
def browser_page(require):
    require(Path(CHROMIUM).exists(), "Debian's chromium is not installed (apt-get install chromium chromium-driver)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        require(False, "playwright is not installed (pip install playwright)")
    profile = tempfile.mkdtemp(prefix="ctflow-chromium-")
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                   args=CHROMIUM_ARGS, viewport={"width": 1400, "height": 1000})
        page = ctx.new_page()
        page.errors = []
        page.on("console", lambda m: page.errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: page.errors.append(str(e)))
        page.on("response", lambda r: page.errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
        yield page
        ctx.close()
    shutil.rmtree(profile, ignore_errors=True)


def test_page_in_chromium(browser_page, tmp_path, workflow_files):
    page = browser_page
    # its own workflow, so that the correction made here leaves the module's one alone
    path = workflow_files(tmp_path, WORKFLOW, arrays={"vol.npy": phantom()})
    wf = Workflow.load(path)
    assert wf.run("sync").ok
    with DashboardServer(path, port=0) as srv:
        page.goto(srv.login_url)  # the token in the URL lets the page write its corrections
        page.wait_for_selector("body[data-ready='1']")
        shown = page.eval_on_selector_all("#graph .node", "ns => ns.map(n => [n.dataset.stage, n.dataset.status])")
        assert shown == [[s, "cached"] for s in ("scan", "seg", "mesh", "sum")]

        # a stage's details show its key; its slices load
        page.click("#graph .node[data-stage='scan']")
        page.wait_for_function("document.querySelector('#stage-key') && "
                               "document.querySelector('#stage-key').textContent.length == 64")
        assert page.text_content("#stage-key") == wf.key("scan")
        page.wait_for_function("[...document.querySelectorAll('.preview-volume img.base')]"
                               ".every(i => i.complete && i.naturalWidth > 0)")
        assert page.eval_on_selector(".preview-volume img.base[data-axis='0']", "i => i.naturalWidth") == 32

        # the 3D view draws the mesh: the canvas is not all background
        page.click("#graph .node[data-stage='mesh']")
        page.wait_for_selector(".mesh3d[data-triangles]")
        page.wait_for_function("Number(document.querySelector('.mesh3d').dataset.rendered) > 0")
        painted = page.evaluate("""() => {
            const src = document.querySelector('.mesh3d canvas');
            const c = document.createElement('canvas'); c.width = src.width; c.height = src.height;
            const g = c.getContext('2d'); g.drawImage(src, 0, 0);
            const px = g.getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < px.length; i += 4)
                if (Math.abs(px[i] - 0xf4) + Math.abs(px[i + 1] - 0xf5) + Math.abs(px[i + 2] - 0xf7) > 30) n++;
            return n / (px.length / 4);
        }""")
        assert painted > 0.01, painted
        # coloured first by the stress field its task declares
        assert page.eval_on_selector(".colour-by", "s => s.value") == "von_mises"
        page.select_option(".colour-by", "scaled_jacobian")
        page.screenshot(path=str(tmp_path / "mesh.png"))

        # a correction made in the label view: pick label 2, drop it, write the workflow file
        page.click("#graph .node[data-stage='seg']")
        page.wait_for_selector(".labels-present .chip[data-label='2']")
        page.wait_for_function("[...document.querySelectorAll('.preview-labels img')]"
                               ".every(i => i.complete && i.naturalWidth > 0)")
        page.click(".labels-present .chip[data-label='2']")
        assert page.text_content(".corrections .picked") == "2"
        page.click(".corrections button.drop")
        page.click(".corrections button.save")
        page.wait_for_function("document.querySelector('.corrections .msg').textContent.includes('written')")
        text = path.read_text()
        assert "drop = [2]" in text
        assert "# labels to remove after a look at the slices" in text
        assert "level = 0.5   # half way between air and the balls" in text
        states = Workflow.load(path).status()
        assert {s: v["status"] for s, v in states.items()} == \
            {"scan": "cached", "seg": "stale", "mesh": "stale", "sum": "cached"}
        # the page follows: seg and mesh turn stale, with the reason
        page.wait_for_function("document.querySelector(\"#graph .node[data-stage='mesh']\").dataset.status == 'stale'")
        assert page.get_attribute("#graph .node[data-stage='seg']", "data-status") == "stale"
        assert "corrections.drop: [] -> [2]" in page.text_content("#graph .node[data-stage='seg'] title")

        # the workflow file changed by someone else: an in-page message and the new graph
        path.write_text(path.read_text() + '\n[stages.sum2]\ntask = "total"\ninput = "seg"\n')
        page.wait_for_selector("#graph .node[data-stage='sum2']")
        assert "changed on disk" in page.text_content("#banner-text")
        # an invalid file: a message, and the last valid graph stays
        path.write_text(path.read_text().replace('task = "total"\ninput = "seg"', 'task = "total"\ninput = "nope"'))
        page.wait_for_function("document.querySelector('#banner-text').textContent.includes('nope')")
        assert page.is_visible("#graph .node[data-stage='sum2']")
        page.screenshot(path=str(tmp_path / "page.png"), full_page=True)
        if os.environ.get("CTFLOW_SCREENSHOTS"):
            shutil.copy(tmp_path / "page.png", Path(os.environ["CTFLOW_SCREENSHOTS"]) / "dashboard.png")
            shutil.copy(tmp_path / "mesh.png", Path(os.environ["CTFLOW_SCREENSHOTS"]) / "dashboard-mesh.png")
    assert page.errors == []


def test_vendored_code_is_marked_and_the_page_uses_it():
    """Third-party code lives under static/vendor/<name>-<version>/ with its licence and a note of its source."""
    import re

    static = Path(previews.__file__).parent / "static"
    vendored = sorted(p for p in (static / "vendor").iterdir() if p.is_dir())
    assert [p.name for p in vendored] == ["three-r187"]
    for d in vendored:
        assert (d / "LICENSE").read_text().startswith("The MIT License")
        note = (d / "VENDORED.md").read_text()
        assert "three@0.187.0" in note and "registry.npmjs.org" in note
        assert sorted(js.name for js in d.glob("*.js")) == ["OrbitControls.min.js", "three.core.min.js",
                                                            "three.module.min.js"]
        for js in d.glob("three.*.js"):  # the builds keep their licence header
            assert "@license" in js.read_text()[:400]
    # nothing but the project's own files beside it
    assert sorted(p.name for p in static.iterdir()) == ["app.js", "index.html", "style.css", "vendor"]
    page = (static / "index.html").read_text()
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page, re.S).group(1))["imports"]
    for url in imports.values():
        assert (static / url.removeprefix("/static/")).is_file(), url


#: a chain as long as hand.toml's (seven stages, one input skipping a layer), with longer names
CHAIN = """\
[workflow]
name = "chain"
store = "store"
chunks = [4, 8, 8]

[stages.scan]
task = "make"
shape = [4, 8, 8]

[stages.prep]
task = "scale"
input = "scan"

[stages.recon]
task = "scale"
input = "prep"

[stages.smooth]
task = "scale"
input = "recon"

[stages.fused]
task = "join"
inputs = { a = "smooth", b = "prep" }

[stages.segmentation]
task = "threshold"
input = "fused"

[stages.mesh]
task = "voxelhex"
input = "segmentation"
"""

#: the smallest text of the stage graph that reads at arm's length
MIN_FONT_PX = 11


def _open_stage_shown(page) -> str:
    page.wait_for_function("document.querySelector('#details h2') && document.querySelector('#stage-key')")
    return page.evaluate("document.querySelector('#details h2').firstChild.textContent.trim()")


def test_graph_reads_at_the_default_size_and_stages_link(browser_page, tmp_path):
    page = browser_page
    path = tmp_path / "workflow.toml"
    path.write_text(CHAIN)
    wf = Workflow.load(path)
    page.set_viewport_size({"width": 1280, "height": 800})
    with DashboardServer(path, port=0) as srv:
        # a link to a stage opens it
        page.goto(srv.url + "#stage=segmentation")
        page.wait_for_selector("body[data-ready='1']")
        assert _open_stage_shown(page) == "segmentation"
        page.wait_for_function(f"document.querySelector('#stage-key').textContent == '{wf.key('segmentation')}'")
        assert page.get_attribute("#graph .node[data-stage='segmentation']", "class") == "node selected"

        # every line of the graph at >= 11 px on screen, inside its box, the graph inside its pane
        sizes = page.evaluate("""() => {
            const g = document.querySelector('#graph'), m = g.getScreenCTM();
            return [...g.querySelectorAll('text')].map(t => parseFloat(getComputedStyle(t).fontSize) * Math.min(m.a, m.d));
        }""")
        assert len(sizes) == 3 * 7 and min(sizes) >= MIN_FONT_PX, sizes
        overflow = page.evaluate("""() => [...document.querySelectorAll('#graph .node')].flatMap(n => {
            const box = n.querySelector('rect.box').getBoundingClientRect();
            return [...n.querySelectorAll('text')].filter(t => {
                const r = t.getBoundingClientRect();
                return r.left < box.left || r.right > box.right || r.top < box.top || r.bottom > box.bottom;
            }).map(t => t.textContent);
        })""")
        assert overflow == []
        assert page.get_attribute("#graph", "data-layout") == "down"  # seven stages do not fit across 38 %
        assert page.evaluate("(() => { const p = document.querySelector('#graph-pane');"
                             " return p.scrollWidth <= p.clientWidth; })()")
        assert page.text_content("#graph .node[data-stage='segmentation'] text.name") == "segmentation"

        # selecting a stage updates the link; following a link opens its stage
        page.click("#graph .node[data-stage='mesh']")
        page.wait_for_function("location.hash == '#stage=mesh'")
        assert _open_stage_shown(page) == "mesh"
        page.evaluate("location.hash = 'stage=prep'")
        page.wait_for_function("document.querySelector('#details h2').firstChild.textContent.trim() == 'prep'")
        assert page.get_attribute("#graph .node[data-stage='prep']", "class") == "node selected"
        # a link to a stage that is not there says so, and names those that are
        page.evaluate("location.hash = 'stage=nope'")
        page.wait_for_function("document.querySelector('#banner-text').textContent.includes('nope')")
        assert page.text_content("#banner-text") == ("#stage=nope: no such stage in this workflow; stages are: "
                                                     "scan, prep, recon, smooth, fused, segmentation, mesh")
    assert page.errors == []


def test_stress_scale_is_clipped_with_the_true_range_beside(browser_page, server, toy):
    page = browser_page
    wf = Workflow.load(toy)
    v = previews.mesh_surface(artifacts.open_meshes(wf.artifact_path("mesh")))["fields"]["von_mises"]["values"]
    p1, p99 = np.percentile(v, [1, 99])
    assert p99 < 0.2 * v.max()  # the toy's one hot cell, as at a clamp, would take the whole scale
    page.set_viewport_size({"width": 1280, "height": 800})
    page.goto(server.url + "#stage=mesh")
    page.wait_for_selector(".mesh3d[data-triangles]")
    page.wait_for_function("Number(document.querySelector('.mesh3d').dataset.rendered) > 0")
    assert page.eval_on_selector(".colour-by", "s => s.value") == "von_mises"
    assert page.is_checked(".controls input.clip")
    bar = page.eval_on_selector(".colourbar > span", "b => ({...b.dataset})")
    assert float(bar["lo"]) == pytest.approx(p1, rel=1e-5) and float(bar["hi"]) == pytest.approx(p99, rel=1e-5)
    shown = page.evaluate("vs => vs.map(v => Number.isInteger(v) ? String(v) : v.toPrecision(5))",
                          [float(v.min()), float(v.max())])
    assert page.text_content(".colourbar .true-range") == \
        f" (1–99th percentile; true range {shown[0]} – {shown[1]}, cell data)"
    assert page.text_content(".colourbar .scale-hi").startswith("≥ ")

    def spread() -> float:
        """The share of the mesh's pixels coloured above viridis' purple end (green as strong as red or blue)."""
        return page.evaluate("""() => {
            const src = document.querySelector('.mesh3d canvas');
            const c = document.createElement('canvas'); c.width = src.width; c.height = src.height;
            const g = c.getContext('2d'); g.drawImage(src, 0, 0);
            const px = g.getImageData(0, 0, c.width, c.height).data;
            let mesh = 0, lit = 0;
            for (let i = 0; i < px.length; i += 4) {
                if (Math.abs(px[i] - 0xf4) + Math.abs(px[i + 1] - 0xf5) + Math.abs(px[i + 2] - 0xf7) <= 30) continue;
                mesh++;
                if (px[i + 1] > 0.6 * Math.max(px[i], px[i + 2])) lit++;
            }
            return lit / mesh;
        }""")

    clipped = spread()
    rendered = int(page.get_attribute(".mesh3d", "data-rendered"))
    page.uncheck(".controls input.clip")
    page.wait_for_function(f"Number(document.querySelector('.mesh3d').dataset.rendered) > {rendered}")
    full = spread()
    assert page.text_content(".colourbar .true-range").startswith(" (true range ")
    # over the true range the hot cell takes the scale and the rest is one colour
    assert full < 0.05 < 0.3 < clipped, (full, clipped)
    print(f"share of the mesh above viridis' purple end: true range {full:.3f}, clipped {clipped:.3f}")
    # the quality field its task declares is clipped by default too; labels have no scale to clip
    page.select_option(".colour-by", "scaled_jacobian")
    assert page.is_checked(".controls input.clip")
    page.select_option(".colour-by", "label")
    assert not page.is_visible(".controls input.clip")
    assert page.text_content(".colourbar") == "colour = label number"
    assert page.errors == []
