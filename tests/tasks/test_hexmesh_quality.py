"""The hexmesh stage's quality floor holds: measured in mm, repaired where it is missed, said when it cannot be.

The real head (VTK's headsq, voxels 1.5 x 3.2 x 3.2 mm) is the case that missed it: the voxel
back-off measured the scaled Jacobian on voxel indices, where the elements are cubes, and the
floor then fell to 0.155 in mm.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from ctflow.tasks import hexmesh as hm
from ctflow.tasks.kernels.mesh import hexquality, hexrepair, voxelhex

from ctflow import Workflow
from ctflow.summary import lines as summary_lines

FLOOR = 0.3


def _index_space_smoothing(labels, include, spacing):
    """The voxel smoothing with its back-off measured on voxel indices (as before the fix), in mm, and the grid."""
    el = voxelhex.block_labels(labels, include=include)
    pts, hexes, _, cell_index = voxelhex.hex_grid(el)
    quads = voxelhex.boundary_quads(el, hexes, cell_index)
    smoothed, _ = voxelhex.smooth_voxel_mesh(pts, hexes, quads)  # spacing (1, 1, 1): index space
    mm = np.asarray(spacing, float)[::-1]
    return smoothed * mm, pts * mm, hexes


# ------------------------------------------------------------------ the real head


def test_the_real_head_meets_the_floor_at_its_own_spacing(write_workflow):
    """load -> segment -> hexmesh with the defaults on the head at 1.5 x 3.2 x 3.2 mm: every element holds 0.3,
    and the summary says min SJ beside the floor. The same labels smoothed with the old index-space back-off
    fall to 0.155 (301 elements below 0.3)."""
    from real_data import REAL_VOLUME_SPACING_MM, real_volume_path

    path = write_workflow(f"""
        [workflow]
        name = "head"
        store = ".ctflow"

        [stages.head]
        task = "load"
        format = "tiff-volume"
        path = "{real_volume_path()}"
        spacing_mm = {list(REAL_VOLUME_SPACING_MM)}

        [stages.seg]
        task = "segment"
        input = "head"

        [stages.mesh]
        task = "hexmesh"
        inputs = {{ labels = "seg" }}
        """)
    wf = Workflow.load(path)
    res = wf.run(scheduler="sync")
    assert res.ok, res.stages["mesh"].error
    m = wf.meta("mesh")["metrics"]
    assert m["scaled_jacobian_floor"] == FLOOR and m["elements_below_floor"] == 0, m
    assert m["min_scaled_jacobian"] >= FLOOR and "warnings" not in m
    mesh = wf.artifact("mesh")
    assert mesh.cell_data["scaled_jacobian"][0].min() == pytest.approx(m["min_scaled_jacobian"])
    assert hexquality.scaled_jacobian(mesh.points[mesh.cells_dict["hexahedron"]]).min() >= FLOOR
    shown = "\n".join(summary_lines(wf, res))
    assert "min_scaled_jacobian" in shown and "scaled_jacobian_floor 0.3" in shown and "elements_below_floor 0" in shown
    # the cause: the same labels, the back-off measured on voxel indices
    labels = wf.array("seg").compute()
    smoothed, _, hexes = _index_space_smoothing(labels, hm._default_include(labels), REAL_VOLUME_SPACING_MM)
    old = hexquality.scaled_jacobian(smoothed[hexes])
    assert old.min() < 0.2 and (old < FLOOR).sum() > 100, (old.min(), (old < FLOOR).sum())


# ------------------------------------------------------------------ synthetic cases


def contacts():
    """A block with a voxel touching it at a vertex only, two voxels meeting at an edge, a one-voxel-thick plate."""
    lab = np.zeros((12, 16, 16), np.uint32)
    lab[3:9, 2:8, 2:8] = 2
    lab[9, 8, 8] = 2  # a vertex contact
    lab[6, 9, 9] = 2
    lab[7, 10, 10] = 2  # an edge-and-vertex chain
    lab[5, 2:14, 10] = 3  # a one-voxel rod
    lab[2:10, 10:14, 12] = 3  # a one-voxel plate
    return lab


@pytest.mark.parametrize("spacing", [(2.0, 0.6, 0.6), (0.5, 2.0, 2.0)])
def test_anisotropic_voxels_below_the_floor_are_repaired(spacing):
    lab = contacts()
    smoothed, grid, hexes = _index_space_smoothing(lab, [2, 3], spacing)
    before = hexquality.scaled_jacobian(smoothed[hexes])
    assert before.min() < 0.2 and 0 < (before < FLOOR).sum() <= 10  # measured: 0.105 and 0.189, 5 elements each
    x, info = hexrepair.repair(smoothed, hexes, floor=FLOOR, reference=grid)
    after = hexquality.scaled_jacobian(x[hexes])
    assert after.min() >= FLOOR and info["below_floor_after"] == 0 and info["below_floor_before"] == 5
    assert 0 < info["moved_nodes"] <= 40  # local: the nodes of the bad elements and a few more
    assert (after[before >= FLOOR] >= FLOOR).all()
    # the stage's function, back-off in mm and repair: the floor holds, the volume stays near the voxels'
    m = hm.voxel_mesh(lab, spacing=spacing)
    sj = m.cell_data["scaled_jacobian"][0]
    assert sj.min() >= FLOOR and hm.low_quality(m, floor=FLOOR) is None
    voxels = (lab > 0).sum() * np.prod(spacing)
    assert hexquality.hex_volume(m.points[m.cells_dict["hexahedron"]]).sum() == pytest.approx(voxels, rel=0.1)


def block_grid(n=2):
    """An n x n x n block of unit cubes: (points (N, 3), hexes (n^3, 8) VTK order, boundary node mask)."""
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)  # (z, y, x)
    k, j, i = np.indices((n, n, n)).reshape(3, -1)
    hexes = np.stack([idx[k, j, i], idx[k, j, i + 1], idx[k, j + 1, i + 1], idx[k, j + 1, i],
                      idx[k + 1, j, i], idx[k + 1, j, i + 1], idx[k + 1, j + 1, i + 1], idx[k + 1, j + 1, i]], axis=1)
    z, y, x = np.indices((n + 1,) * 3).reshape(3, -1)
    points = np.stack([x, y, z], axis=1).astype(float)
    boundary = ((points == 0) | (points == n)).any(axis=1)
    return points, hexes, boundary


def test_repair_untangles_an_inverted_block():
    """The shared centre of 2 x 2 x 2 cubes pushed out past a corner: four elements are inverted; with the
    outside fixed, the repair brings the centre back inside and every element to the floor."""
    points, hexes, boundary = block_grid(2)
    centre = 13
    tangled = points.copy()
    tangled[centre] = [2.3, 1.9, 1.7]
    sj = hexquality.scaled_jacobian(tangled[hexes])
    assert (sj < 0).sum() >= 4, sj
    x, info = hexrepair.repair(tangled, hexes, floor=FLOOR, fixed=boundary)
    assert hexquality.scaled_jacobian(x[hexes]).min() >= FLOOR, info
    assert info["below_floor_before"] == 8 - (sj >= FLOOR).sum() and info["below_floor_after"] == 0
    np.testing.assert_array_equal(x[boundary], points[boundary])
    assert np.all(np.abs(x[centre] - 1.0) < 0.7)  # inside the block's middle again


def test_repair_leaves_what_it_cannot_mend_and_never_breaks_a_held_element():
    """The centre of 2 x 2 x 2 flat boxes pushed through the bottom: with every node fixed nothing moves, the
    repair stops, and the line says where; with the centre free it is lifted and no held element is lost."""
    points, hexes, boundary = block_grid(2)
    squashed = points.copy()
    squashed[:, 2] *= 0.2
    squashed[13, 2] = -0.05  # the centre through the bottom: the four lower elements inverted
    before = hexquality.scaled_jacobian(squashed[hexes])
    x, info = hexrepair.repair(squashed, hexes, floor=0.99, fixed=np.ones(len(points), bool))
    np.testing.assert_array_equal(x, squashed)
    assert info["below_floor_after"] == (before < 0.99).sum() and info["moved_nodes"] == 0
    line = hexrepair.low_quality_line(x, hexes, before, floor=0.99, labels=np.full(8, 4))
    assert "\n" not in line and line.startswith("8 of 8 elements below the floor 0.99") and "label 4" in line
    assert "z -0.05..0.4 mm" in line and (before < 0).sum() == 4
    # a free centre is lifted: every element reaches the floor, the held ones keep it
    y, info = hexrepair.repair(squashed, hexes, floor=FLOOR, fixed=boundary)
    after = hexquality.scaled_jacobian(y[hexes])
    assert info["below_floor_before"] == 4 and after.min() >= FLOOR and 0 < y[13, 2] < 0.4


# ------------------------------------------------------------------ a floor that cannot be met


def test_a_template_that_cannot_meet_the_floor_fails_in_one_line_or_is_returned():
    from test_hexmesh import cylinder, mc_surface

    lab = cylinder(radius=5, length=10)
    v, f = mc_surface(lab == 2)
    with pytest.raises(hm.HexmeshError) as e:
        hm.template_mesh(lab, (v, f), spacing=(1, 1, 1), label=2, element_size=1.2, min_scaled_jacobian=0.9)
    msg = str(e.value)
    assert "\n" not in msg and "elements below the floor 0.9" in msg and "worst 0.5" in msg
    assert "label 2" in msg and " mm)" in msg and 'method = "voxel"' in msg
    m = hm.template_mesh(lab, (v, f), spacing=(1, 1, 1), label=2, element_size=1.2, min_scaled_jacobian=0.9,
                         on_low_quality="warn")
    assert 0.5 < m.cell_data["scaled_jacobian"][0].min() < 0.9


def test_the_stage_fails_with_the_line_or_writes_with_a_warning(tmp_path):
    """The template after the surface stage at a floor of 0.9 (its O-grid reaches about 0.52): "error" fails
    with one line naming the key; "warn" writes the mesh and puts the same line in its metrics' warnings."""
    from ctflow.registry import known_tasks

    if "surface" not in known_tasks():
        pytest.skip("the surface stage is not installed")
    from test_hexmesh import cylinder

    np.save(tmp_path / "labels.npy", cylinder(radius=5, length=10))
    (tmp_path / "workflow.toml").write_text(textwrap.dedent("""\
        [workflow]
        name = "hexfloor"
        store = ".ctflow"

        [stages.seg]
        task = "npylabels"
        path = "labels.npy"

        [stages.surf]
        task = "surface"
        input = "seg"
        labels = [2]
        smoothing = "none"
        decimate = 0.0

        [stages.strict]
        task = "hexmesh"
        inputs = { labels = "seg", surface = "surf" }
        method = "template"
        element_size = 1.2
        min_scaled_jacobian = 0.9

        [stages.lenient]
        task = "hexmesh"
        inputs = { labels = "seg", surface = "surf" }
        method = "template"
        element_size = 1.2
        min_scaled_jacobian = 0.9
        on_low_quality = "warn"
        """))
    # in a child process: the surface stage's pymeshlab can abort at interpreter exit
    code = textwrap.dedent(f"""
        import json, os, sys
        from ctflow import Workflow
        from ctflow.summary import lines
        wf = Workflow.load({str(tmp_path / "workflow.toml")!r})
        res = wf.run(scheduler="sync")
        out = {{"strict": str(res.stages["strict"].error), "status": res.stages["lenient"].status}}
        if res.stages["lenient"].status in ("computed", "cached"):
            m = wf.artifact("lenient")
            out.update(metrics=wf.meta("lenient")["metrics"], elements=len(m.cells_dict["hexahedron"]),
                       summary=lines(wf, res))
        print("RESULT " + json.dumps(out)); sys.stdout.flush(); os._exit(0)
        """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    found = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert found, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = json.loads(found[0][len("RESULT "):])
    err = out["strict"]
    assert "\n" not in err and "stages.strict.min_scaled_jacobian = 0.9" in err, err
    assert "elements below the floor 0.9" in err and "label 2" in err and 'on_low_quality = "warn"' in err
    assert out["status"] in ("computed", "cached"), out
    m = out["metrics"]
    assert m["scaled_jacobian_floor"] == 0.9 and 0 < m["elements_below_floor"] <= out["elements"]
    assert m["min_scaled_jacobian"] < 0.9
    (warning,) = m["warnings"]
    assert "elements below the floor 0.9" in warning and "label 2" in warning
    assert any("WARNING lenient" in ln and "below the floor" in ln for ln in out["summary"]), out["summary"]
