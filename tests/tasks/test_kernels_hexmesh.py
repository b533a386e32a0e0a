"""Kernels of the hexmesh stage: quality metrics, closest points, templates, frames, the .inp writer."""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.kernels.mesh import abaqus, hexfit, hexquality, ogrid, spine

# automesh's / Verdict's reference elements (one-based connectivity 1 2 4 3 5 6 8 7)
VALENCE3 = [[0, 0, 0], [1, 0, 0], [-0.5, 0.866025, 0], [0.5, 0.866025, 0],
            [0, 0, 1], [1, 0, 1], [-0.5, 0.866025, 1], [0.5, 0.866025, 1]]
NOISED4 = [[0.1, 0.2, 0.3], [1.2, 0.3, 0.4], [-0.2, 1.2, -0.1], [1.03, 1.102, -0.25],
           [-0.001, -0.021, 1.002], [1.2, -0.1, 1.1], [0.0, 1.0, 1.0], [1.01, 1.02, 1.03]]
ORDER = [0, 1, 3, 2, 4, 5, 7, 6]


@pytest.mark.parametrize("nodes, sj, er, sk", [
    (VALENCE3, 0.866025, 1.0, 0.5),
    (NOISED4, 0.374393, 1.167884, 0.486494),
])
def test_reference_elements(nodes, sj, er, sk):
    x = np.asarray(nodes, float)[ORDER][None]
    assert hexquality.scaled_jacobian(x)[0] == pytest.approx(sj, abs=1e-5)
    assert hexquality.edge_ratio(x)[0] == pytest.approx(er, abs=1e-5)
    assert hexquality.skew(x)[0] == pytest.approx(sk, abs=1e-5)


def test_volume_is_exact_for_a_trilinear_hex():
    x = np.asarray(NOISED4, float)[ORDER]
    # reference: 24 tets around the centroid on face-centre fans (exact for planar faces only);
    # so check against a fine Monte-Carlo-free quadrature: 10^3 midpoint rule of det J
    g = (np.arange(10) + 0.5) / 10 * 2 - 1
    xi = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    s = hexquality._XI
    d = np.empty((len(xi), 8, 3))
    t = 1 + s[None] * xi[:, None]
    d[..., 0] = s[:, 0] * t[..., 1] * t[..., 2] / 8
    d[..., 1] = s[:, 1] * t[..., 0] * t[..., 2] / 8
    d[..., 2] = s[:, 2] * t[..., 0] * t[..., 1] / 8
    jac = np.einsum("nj,qnk->qjk", x, d)
    ref = np.linalg.det(jac).sum() * (2 / 10) ** 3
    assert hexquality.hex_volume(x[None])[0] == pytest.approx(ref, rel=1e-3)


def test_inverted_element_is_negative():
    cube = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    assert hexquality.scaled_jacobian(cube[[4, 5, 6, 7, 0, 1, 2, 3]][None])[0] == pytest.approx(-1.0)
    s = hexquality.summary(np.array([0.1, 0.5, 1.0]), floor=0.3)
    assert s["below_floor"] == 1 and s["min"] == pytest.approx(0.1) and sum(s["histogram"]["counts"]) == 3


def test_closest_points_on_triangles_not_vertices():
    rng = np.random.default_rng(0)
    verts = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], float)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    s = hexfit.TriangleSurface(verts, faces)
    p = np.c_[rng.uniform(-3, 13, (200, 2)), rng.uniform(-2, 2, 200)]
    q, d = s.closest_points(p)
    inside = (p[:, 0] >= 0) & (p[:, 0] <= 10) & (p[:, 1] >= 0) & (p[:, 1] <= 10)
    np.testing.assert_allclose(q[inside], np.c_[p[inside, :2], np.zeros(inside.sum())], atol=1e-12)
    np.testing.assert_allclose(d[inside], np.abs(p[inside, 2]), atol=1e-12)
    clamp = np.c_[np.clip(p[:, :2], 0, 10), np.zeros(len(p))]
    np.testing.assert_allclose(q, clamp, atol=1e-12)


@pytest.mark.parametrize("n, m", [(2, 1), (4, 3), (8, 5)])
def test_ogrid_sweep_is_valid_and_fills_the_disk(n, m):
    t = ogrid.ogrid_template(n, m)
    uv = ogrid.place_section(t, np.full(4 * n, 5.0), None)
    pts = np.stack([np.c_[uv, np.full(len(uv), z)] for z in (0.0, 1.0, 2.0)])
    hx = ogrid.sweep(pts, t["quads"])
    x = pts.reshape(-1, 3)
    assert hexquality.scaled_jacobian(x[hx]).min() >= 0.7
    area = hexquality.hex_volume(x[hx]).sum() / 2
    nn = 4 * n
    assert area == pytest.approx(nn / 2 * np.sin(2 * np.pi / nn) * 25, rel=1e-9)  # the inscribed polygon


def test_annulus_template():
    t = ogrid.annulus_template(16, 2)
    uv = ogrid.place_section(t, np.full(16, 10.0), np.full(16, 5.0))
    pts = np.stack([np.c_[uv, np.full(len(uv), z)] for z in (0.0, 1.0)])
    hx = ogrid.sweep(pts, t["quads"])
    assert hexquality.scaled_jacobian(pts.reshape(-1, 3)[hx]).min() > 0.9


def test_rotation_minimising_frames_on_a_helix():
    s = np.linspace(0, 4 * np.pi, 400)
    p = np.c_[np.cos(s), np.sin(s), 0.3 * s]
    tan = np.c_[-np.sin(s), np.cos(s), np.full_like(s, 0.3)]
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    n1, n2 = spine.rotation_minimising_frames(p, tan)
    np.testing.assert_allclose(np.einsum("ij,ij->i", n1, tan), 0, atol=1e-9)
    np.testing.assert_allclose(np.cross(n1, n2), tan, atol=1e-9)
    # rotation-minimising: n1' has no component along n2 (no twist about the tangent)
    dn1 = np.diff(n1, axis=0)
    twist = np.abs(np.einsum("ij,ij->i", dn1, n2[:-1])).max()
    assert twist < 1e-3


def test_star_radius_and_its_refusal():
    th = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    circle = np.c_[3 * np.cos(th), 3 * np.sin(th)]
    np.testing.assert_allclose(spine.star_radius(circle, np.zeros(2), np.array([0.0, 1.0, 3.0]), where="x"), 3,
                               rtol=1e-3)
    # a C shape, not star-shaped about its centroid
    a = np.linspace(0.3, 2 * np.pi - 0.3, 100)
    c_shape = np.r_[np.c_[4 * np.cos(a), 4 * np.sin(a)], np.c_[2 * np.cos(a[::-1]), 2 * np.sin(a[::-1])]]
    with pytest.raises(spine.SpineError, match="star-shaped"):
        spine.star_radius(c_shape, c_shape.mean(0), th, where="section 3")


def test_inp_writer_narrow_fields(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    pts[0, 0] = -1.234567890123456789e-100
    p = abaqus.write_inp(tmp_path / "a.inp", pts, np.arange(8)[None], point_sets={"end0": [0, 1]},
                         cell_sets={"label-2": [0]})
    text = p.read_text()
    assert "TYPE=C3D8," in text and "C3D8RH" not in text
    assert "*NSET, NSET=end0" in text and "*ELSET, ELSET=label-2" in text
    node_lines = text.split("*NODE\n")[1].split("*ELEMENT")[0].strip().splitlines()
    assert all(len(f.strip()) <= 20 for line in node_lines for f in line.split(","))
    with pytest.raises(ValueError, match="20"):
        abaqus.write_inp(tmp_path / "b.inp", pts, np.arange(8)[None], float_fmt=".16e")
