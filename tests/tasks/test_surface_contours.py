"""The surface stage's contour method and slice interpolation, on analytic shapes at thick slices.

The shapes (:data:`SHAPES`) are given by closed-form signed distances in mm
``(x, y, z)`` and voxelised by their voxel centres (:func:`voxelise`), with
pixels of ``pixel`` mm and slices ``slice_mm`` apart; benchmarks/surface.py
(``--anisotropic``) runs the same shapes at full size.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from ctflow.tasks.kernels.surface import smoothing as meshlab
from ctflow.tasks.kernels.surface import topology

from ctflow import Workflow

# ---------------------------------------------------------------- analytic shapes (mm, (x, y, z))


def _capsule(p, a, b, r):
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - r


def _arc_capsule(p, center, rho, theta0, theta1, r):
    """Tube of radius r around the arc (x, z) = center + rho (cos θ, sin θ), y = center_y, θ in [θ0, θ1]."""
    q = p - np.asarray(center, float)
    th = np.clip(np.arctan2(q[:, 2], q[:, 0]), theta0, theta1)
    cands = [np.stack([rho * np.cos(t), np.zeros_like(t), rho * np.sin(t)], axis=1)
             for t in (th, np.full_like(th, theta0), np.full_like(th, theta1))]
    return np.min([np.linalg.norm(q - c, axis=1) for c in cands], axis=0) - r


def sphere_sdf(p, scale=1.0):
    return np.linalg.norm(p - np.array([0.31, -0.17, 0.23]) * scale, axis=1) - 20.0 * scale


def torus_sdf(p, scale=1.0):
    q = p - np.array([0.29, 0.13, -0.21]) * scale
    return np.hypot(np.hypot(q[:, 0], q[:, 1]) - 14.0 * scale, q[:, 2]) - 6.0 * scale


def y_sdf(p, scale=1.0):
    """A stem along z that branches into two arms (radius 5 mm)."""
    s = scale
    j = np.array([0.21, 0.11, 0.0]) * s
    return np.min([_capsule(p, j - (0, 0, 22 * s), j, 5 * s),
                   _capsule(p, j, j + (13 * s, 0, 20 * s), 5 * s),
                   _capsule(p, j, j + (-13 * s, 0, 20 * s), 5 * s)], axis=0)


def bent_sdf(p, scale=1.0):
    """A tube of radius 5 mm along a quarter circle of radius 22 mm in the x-z plane."""
    return _arc_capsule(p, np.array([0.23, 0.17, 0.0]) * scale, 22.0 * scale, -np.pi / 4, np.pi / 4,
                        5.0 * scale)


#: name: (signed distance, genus, exact volume at scale 1 or None, half-extent of the box, mm)
SHAPES = {
    "sphere": (sphere_sdf, 0, 4 / 3 * np.pi * 20.0**3, (21, 21, 21)),
    "torus": (torus_sdf, 1, 2 * np.pi**2 * 14.0 * 6.0**2, (21, 21, 7)),
    "y": (y_sdf, 0, None, (20, 6, 28)),
    "bent": (bent_sdf, 0, np.pi * 25 * 22 * np.pi / 2 + 4 / 3 * np.pi * 125, (28, 6, 21)),
}


def voxelise(name, *, pixel=1.0, slice_mm=1.0, scale=1.0, value=2, z_offset=0.41):
    """Voxel centres inside the shape: ``(labels (Z, Y, X) uint32, spacing (z, y, x), origin (z, y, x))``.

    ``z_offset``: where the slices fall, in slice spacings (the sampling's phase).
    """
    sdf, _, _, half = SHAPES[name]
    half = np.asarray(half, float) * scale
    nx, ny = (int(np.ceil(h / pixel)) + 2 for h in half[:2])
    nz = int(np.ceil(half[2] / slice_mm)) + 2
    x = np.arange(-nx, nx + 1) * pixel + 0.37 * pixel
    y = np.arange(-ny, ny + 1) * pixel - 0.29 * pixel
    z = np.arange(-nz, nz + 1) * slice_mm + z_offset * slice_mm
    zz, yy, xx = np.meshgrid(z, y, x, indexing="ij")
    inside = sdf(np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1), scale).reshape(zz.shape) <= 0
    return inside.astype(np.uint32) * value, (slice_mm, pixel, pixel), (z[0], y[0], x[0])


def shape_volume(name, scale=1.0, step=0.25):
    """Exact where known, else counted on a fine grid of ``step`` mm (the Y's junction)."""
    sdf, _, exact, half = SHAPES[name]
    if exact is not None:
        return exact * scale**3
    axes = [np.arange(-h * scale, h * scale, step * scale) + step * scale / 2 for h in half]
    total = 0
    for zv in axes[2]:
        yy, xx = np.meshgrid(axes[1], axes[0], indexing="ij")
        pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, zv)], axis=1)
        total += int((sdf(pts, scale) <= 0).sum())
    return total * (step * scale) ** 3


def distances(name, points, faces, scale=1.0):
    """Unsigned distance (mm) of the mesh's vertices and face centroids to the analytic surface."""
    sdf = SHAPES[name][0]
    samples = np.concatenate([points, points[faces].mean(axis=1)])
    return np.abs(sdf(samples, scale))


# ---------------------------------------------------------------- the tests

if meshlab.missing_filters() and os.environ.get("CI") != "true":
    pytest.skip(f"pymeshlab lacks {', '.join(meshlab.missing_filters())}: {meshlab.INSTALL_HINT}",
                allow_module_level=True)

from ctflow.tasks.surface import extract_surfaces  # noqa: E402

#: the tests' shapes are the benchmark's (sphere radius 20 mm) at 1 mm pixels and 3 mm slices
SCALE, SLICE = 1.0, 3.0


def surface_of(name, *, method, interpolate_slices=False, slice_mm=SLICE, scale=SCALE, **kw):
    labels, spacing, origin = voxelise(name, slice_mm=slice_mm, scale=scale)
    rep = {}
    mesh = extract_surfaces(labels, spacing=spacing, origin=origin, method=method,
                            interpolate_slices=interpolate_slices, report=rep,
                            genus={2: SHAPES[name][1]}, **kw)[2]
    return mesh, rep[2]


@pytest.mark.parametrize("interpolate_slices", [False, True], ids=["contours", "contours+interp"])
@pytest.mark.parametrize("name", list(SHAPES))
def test_contour_surface_is_closed_with_the_shapes_genus(name, interpolate_slices):
    mesh, r = surface_of(name, method="contours", interpolate_slices=interpolate_slices)
    tri = mesh.cells_dict["triangle"]
    t = topology.check_topology(mesh.points, tri)
    assert t.watertight and t.manifold and t.oriented and t.components == 1
    assert t.genus == [SHAPES[name][1]] and r["genus"] == [SHAPES[name][1]]
    assert topology.signed_volume(mesh.points, tri) > 0  # outward, mm


@pytest.mark.parametrize("name", ["sphere", "torus"])
def test_contours_are_closer_to_the_shape_than_marching_cubes(name):
    """At 3 mm slices and 1 mm pixels (the issue's bar). Measured, mean distance (mm) and volume error:
    sphere: marching cubes 0.203, -0.37%; contours 0.120, -0.45%; marching cubes after
    interpolate_slices 0.124, -0.41%. Torus: 0.263, +2.02%; 0.113, +1.54%; 0.191, +3.84%."""
    got = {}
    for method, interp in (("marching-cubes", False), ("contours", False), ("marching-cubes", True)):
        mesh, _ = surface_of(name, method=method, interpolate_slices=interp)
        d = distances(name, mesh.points, mesh.cells_dict["triangle"], SCALE)
        vol = topology.signed_volume(mesh.points, mesh.cells_dict["triangle"])
        got[method, interp] = (d.mean(), vol / shape_volume(name, SCALE) - 1)
    mc, contours, mc_interp = got["marching-cubes", False], got["contours", False], got["marching-cubes", True]
    assert contours[0] < 0.8 * mc[0] and mc_interp[0] < mc[0]
    assert abs(contours[1]) <= max(0.005, abs(mc[1]))


def test_isotropic_contours_are_as_close_as_marching_cubes():
    got = {}
    for method in ("marching-cubes", "contours"):
        mesh, _ = surface_of("sphere", method=method, slice_mm=1.0)
        got[method] = distances("sphere", mesh.points, mesh.cells_dict["triangle"], SCALE).mean()
    assert got["contours"] <= 1.5 * got["marching-cubes"]


def test_a_thin_slice_object_survives_as_one_slab():
    """A disc in one slice only: a closed slab about its slice, 1 to 1.5 slices thick at its middle.

    (Linear interpolation would make it one slice thick, the half slice either side that the
    slice stands for; the monotone cubic, flat at the slice, reaches 0.7 slices out.)"""
    labels = np.zeros((5, 24, 24), np.uint32)
    yy, xx = np.mgrid[:24, :24]
    labels[2][(yy - 11.6) ** 2 + (xx - 12.3) ** 2 <= 64] = 2
    rep = {}
    mesh = extract_surfaces(labels, spacing=(3.0, 1.0, 1.0), method="contours", report=rep, decimate=0,
                            smoothing="none")[2]
    z = mesh.points[:, 2]
    assert rep[2]["genus"] == [0]
    assert z.max() - 6.0 == pytest.approx(6.0 - z.min(), abs=0.01)
    assert 1.5 <= z.max() - 6.0 <= 2.25  # measured 2.1 mm


# ---------------------------------------------------------------- the stage, into hexmesh

WORKFLOW = """
[workflow]
name = "contours"
store = "store"
chunks = [16, 16, 16]

[stages.seg]
task = "npylabels"
path = "labels.npy"
spacing = 0.5

[stages.surf]
task = "surface"
input = "seg"
labels = [2]
method = "contours"
interpolate_slices = {interpolate}
genus = {{ 2 = 1 }}

[stages.mesh]
task = "hexmesh"
inputs = {{ labels = "seg", surface = "surf" }}
method = "template"
include = [2]
element_size = 0.6
"""


def tube(radius=7, inner=3, length=16, pad=3):
    """A straight tube along z (label 2), voxels: outer and inner radius, length."""
    n = 2 * radius + 2 * pad
    z, y, x = np.mgrid[: length + 2 * pad, :n, :n].astype(float)
    r2 = (x - (n - 1) / 2) ** 2 + (y - (n - 1) / 2) ** 2
    inside = (r2 <= radius**2) & (r2 >= inner**2) & (z >= pad) & (z < pad + length)
    return np.where(inside, 2, 0).astype(np.uint32)


@pytest.mark.parametrize("interpolate", [False, True], ids=["contours", "contours+interp"])
def test_stage_contours_into_the_hexmesh_template(tmp_path, interpolate):
    lab = tube()
    np.save(tmp_path / "labels.npy", lab)
    (tmp_path / "workflow.toml").write_text(WORKFLOW.format(interpolate=str(interpolate).lower()))
    wf = Workflow.load(tmp_path / "workflow.toml")
    res = wf.run(scheduler="sync")
    assert res.ok, res.to_json()
    entry = next((tmp_path / "store" / "surface").iterdir())
    side = json.loads((entry / "meshes.json").read_text())
    assert side["method"] == "contours" and side["interpolate_slices"] is interpolate
    s2 = side["labels"]["2"]
    assert s2["genus"] == [1] and s2["watertight"] and s2["manifold"] and s2["oriented"]
    assert s2["input_voxel_euler"] == 0 and "warnings" not in s2
    # the labelled volume (0.125 mm³ voxels), within 2%
    assert s2["volume_mm3"] == pytest.approx((lab == 2).sum() * 0.125, rel=0.02)
    from ctflow.tasks.kernels.mesh import hexquality

    m = wf.artifact("mesh")
    assert m.cell_data["scaled_jacobian"][0].min() >= 0.5
    vol = hexquality.hex_volume(m.points[m.cells_dict["hexahedron"]]).sum()
    assert vol == pytest.approx((lab == 2).sum() * 0.125, rel=0.02)
