"""The template mesh keeps the voxels' own volume: voxel cylinders R 8-16 at element sizes 1-3 voxels, a taper, a bend.

The reference is the voxel count times the voxel volume (a voxel disc is not
pi R^2: +3.4 % at R = 8, -1.0 % at R = 12). The surfaces are the raw
marching-cubes surface and the one the ``surface`` stage makes of it by
default (Taubin x20, cleaning, quadric decimation of 70 % of the vertices).
The full grid (R 8, 10, 12, 16; element sizes 1, 1.5, 2, 3; two spacings) is
``benchmarks/hexmesh.py --volume``.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from ctflow.tasks import hexmesh as hm
from ctflow.tasks.kernels.mesh import hexquality
from ctflow.tasks.kernels.surface import smoothing
from skimage.measure import marching_cubes

BAR = 0.005  # the template mesh's volume within 0.5 % of the voxels'
FLOOR = 0.5  # and every element's scaled Jacobian at least this


def shaft(radius, length, *, pad=3, taper_to=None, bend=0.0):
    """A z-aligned voxel shaft, labels 0/2: a cylinder, tapered to ``taper_to`` at its far end, or bent in x."""
    r_max = max(radius, taper_to or 0)
    n = 2 * r_max + 2 * pad + 2 * int(np.ceil(bend))
    z, y, x = np.mgrid[: length + 2 * pad, :n, :n].astype(float)
    r = radius if taper_to is None else radius + (taper_to - radius) * (z - pad) / length
    cx = (n - 1) / 2 + bend * np.sin(np.pi * (z - pad) / length)
    inside = ((x - cx) ** 2 + (y - (n - 1) / 2) ** 2 <= r * r) & (z >= pad) & (z < pad + length)
    return np.where(inside, 2, 0).astype(np.uint32)


@functools.cache
def _surfaces(key, spacing, kind):
    lab = _SHAPES[key]()
    v, f, _, _ = marching_cubes(np.pad((lab == 2).astype(np.float32), 1), 0.5)
    v = (v - 1)[:, ::-1] * spacing
    if kind == "stage":  # the surface stage's defaults
        v, f = smoothing.smooth(v, f, method="taubin", iterations=20)
        v, f = smoothing.clean(v, f)
        v, f = smoothing.decimate(v, f, fraction=0.7, euler=2)
    return lab, v, f


_SHAPES = {
    **{("cylinder", r): functools.partial(shaft, r, 2 * r + 8) for r in (8, 10, 12, 16)},
    ("tapered", 12): functools.partial(shaft, 12, 40, taper_to=8),
    ("bent", 10): functools.partial(shaft, 10, 50, bend=5.0),
}


def _template(key, element_size, *, kind="marching", spacing=1.0):
    lab, v, f = _surfaces(key, spacing, kind)
    m = hm.template_mesh(lab, (v, f), spacing=(spacing,) * 3, label=2, element_size=element_size * spacing)
    volume = hexquality.hex_volume(m.points[m.cells_dict["hexahedron"]]).sum()
    return volume / ((lab == 2).sum() * spacing ** 3) - 1, m.cell_data["scaled_jacobian"][0].min()


@pytest.mark.parametrize("kind", ["marching", "stage"])
@pytest.mark.parametrize("element_size", [1.0, 2.0, 3.0])
@pytest.mark.parametrize("radius", [8, 12, 16])
def test_voxel_cylinder_volume_within_half_a_percent(radius, element_size, kind):
    error, sj = _template(("cylinder", radius), element_size, kind=kind)
    assert abs(error) <= BAR, f"volume {error:+.3%} of the voxels'"
    assert sj >= FLOOR


def test_non_unit_spacing_keeps_the_volume():
    error, sj = _template(("cylinder", 10), 3.0, spacing=0.35)
    assert abs(error) <= BAR and sj >= FLOOR


@pytest.mark.parametrize("shape", [("tapered", 12), ("bent", 10)])
@pytest.mark.parametrize("element_size", [1.5, 3.0])
def test_tapered_and_bent_shafts_keep_the_volume(shape, element_size):
    """The same code on shapes that are not cylinders: a taper R 12 -> 8 (cut flat at both ends) and a bend."""
    error, sj = _template(shape, element_size, kind="stage")
    assert abs(error) <= BAR, f"volume {error:+.3%} of the voxels'"
    assert sj >= FLOOR


@pytest.mark.parametrize("element_size", [2.0, 3.0])
def test_rounded_ends_keep_the_volume(element_size):
    """A capsule (R 10, half-balls on a 30-voxel shaft): the caps hold the voxels beyond their bases."""
    pad, r, length = 3, 10, 30
    n = 2 * r + 2 * pad
    z, y, x = np.mgrid[: length + 2 * pad + 2 * r, :n, :n].astype(float)
    zc = np.clip(z, pad + r, pad + r + length)
    lab = np.where((x - (n - 1) / 2) ** 2 + (y - (n - 1) / 2) ** 2 + (z - zc) ** 2 <= r * r, 2, 0).astype(np.uint32)
    v, f, _, _ = marching_cubes(np.pad((lab == 2).astype(np.float32), 1), 0.5)
    m = hm.template_mesh(lab, ((v - 1)[:, ::-1], f), spacing=(1, 1, 1), label=2, element_size=element_size)
    volume = hexquality.hex_volume(m.points[m.cells_dict["hexahedron"]]).sum()
    assert volume == pytest.approx((lab == 2).sum(), rel=BAR)
    assert m.cell_data["scaled_jacobian"][0].min() >= FLOOR
