"""The template method's steps (stations, sections, caps, sweep, fit, quality) on voxel phantoms."""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.kernels import hexfit, hexquality, hextemplate, spine
from ctflow.tasks.kernels.hextemplate import caps, fit, quality, sections, stations, sweep


def voxel_cylinder(radius, length, *, pad=3, rounded=False):
    """A z-aligned voxel cylinder (``rounded``: a capsule, half-balls on both ends); labels 0/1."""
    n = 2 * radius + 2 * pad
    nz = length + 2 * pad + (2 * radius if rounded else 0)
    z, y, x = np.mgrid[:nz, :n, :n].astype(float)
    c = (n - 1) / 2
    r2 = (x - c) ** 2 + (y - c) ** 2
    if rounded:
        z0, z1 = pad + radius, pad + radius + length
        zc = np.clip(z, z0, z1)
        return (r2 + (z - zc) ** 2 <= radius ** 2)
    return (r2 <= radius ** 2) & (z >= pad) & (z < pad + length)


def mc_surface(mask):
    from skimage.measure import marching_cubes

    v, f, _, _ = marching_cubes(np.pad(mask.astype(np.float32), 1), 0.5)
    return (v - 1)[:, ::-1], f


def test_stations_of_an_aligned_cylinder_are_planes_normal_to_z():
    mask = voxel_cylinder(6, 20)
    v, _ = mc_surface(mask)
    st = stations.spine_stations(mask, v, np.ones(3), element_size=1.0)
    assert np.allclose(st.tangents, [0, 0, 1]) and np.allclose(np.cross(st.normal_u, st.normal_v), st.tangents)
    # the stations run from one end face of the surface to the other, about an element apart
    assert st.centres[0, 2] == pytest.approx(v[:, 2].min()) and st.centres[-1, 2] == pytest.approx(v[:, 2].max())
    assert np.diff(st.centres[:, 2]) == pytest.approx(np.full(len(st) - 1, 20.0 / (len(st) - 1)))
    assert np.allclose(st.centres[:, :2], (2 * 6 + 6 - 1) / 2, atol=0.05)  # on the axis
    sub = st.take(2, 5)
    assert len(sub) == 4 and np.array_equal(sub.arc, st.arc[2:6])


def test_sections_of_a_cylinder_hold_its_disc():
    r = 6
    mask = voxel_cylinder(r, 20)
    v, _ = mc_surface(mask)
    st = stations.spine_stations(mask, v, np.ones(3), element_size=1.0)
    secs, errors, areas = sections.cut_sections(mask, st, np.ones(3))
    first, last, valid = sections.sweepable_stretch(errors, areas, st)
    assert (first, last) == (0, len(st) - 1) and valid.all()
    inner = areas[1:-1]
    assert np.median(inner) == pytest.approx(mask[10].sum(), rel=0.03)  # the voxel disc's area
    assert all(s.inner is None for s in secs)
    assert np.mean([s.mean_radius() for s in secs]) == pytest.approx(np.sqrt(np.median(inner) / np.pi), abs=0.1)


def test_flat_ends_need_no_cap_and_rounded_ends_get_one():
    for rounded, expect in ((False, set()), (True, {0, 1})):
        mask = voxel_cylinder(6, 16, rounded=rounded)
        v, f = mc_surface(mask)
        surf = hexfit.TriangleSurface(v, f)
        st = stations.spine_stations(mask, v, np.ones(3), element_size=1.0)
        secs, errors, areas = sections.cut_sections(mask, st, np.ones(3))
        first, last, _ = sections.sweepable_stretch(errors, areas, st)
        found = caps.choose_caps(secs, areas, st, first, last, surf)
        assert set(found) == expect
        for end, cap in found.items():
            # the cap's base lies a good part of a radius below the tip, not further than the taper limit
            assert caps.CAP_HEIGHT * 6 <= cap["height"] + 0.5 and cap["dir"] == (-1.0 if end == 0 else 1.0)


def test_ray_distance_to_a_surface_and_its_refusal():
    mask = voxel_cylinder(6, 16)
    v, f = mc_surface(mask)
    surf = hexfit.TriangleSurface(v, f)
    centre = np.array([8.5, 8.5, 11.0])
    d = caps.ray_distance(centre, np.array([[1.0, 0, 0], [0, 0, 1.0]]), surf)
    assert d[0] == pytest.approx(6.0, abs=0.05) and d[1] == pytest.approx(18.5 - 11.0, abs=0.05)
    with pytest.raises(spine.SpineError, match="star-shaped"):
        caps.ray_distance(centre + [100, 0, 0], np.array([[1.0, 0, 0]]), surf)


def test_sweep_then_fit_puts_the_side_on_the_surface():
    mask = voxel_cylinder(6, 12)
    v, f = mc_surface(mask)
    surf = hexfit.TriangleSurface(v, f)
    st = stations.spine_stations(mask, v, np.ones(3), element_size=1.0)
    secs, _, _ = sections.cut_sections(mask, st, np.ones(3))
    tpl = sweep.choose_template(secs, element_size=1.0, core=0.55)
    block = sweep.sweep_sections(tpl, secs, st, {}, surf, core=0.55)
    assert len(block.points) == block.n_swept == len(st) * len(tpl["uv"])
    assert hexquality.scaled_jacobian(block.points[block.hexes]).min() > 0  # right-handed
    x = fit.fit_to_surface(block, surf, voxel=1.0)
    side = block.side & ~block.end
    _, dist = surf.closest_points(x[side])
    assert dist.max() < 1e-6
    assert np.allclose(x[block.end_sets[0], 2], x[block.end_sets[0], 2][0])  # the flat end stays flat


def test_quality_floor_is_one_line_naming_where():
    cube = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1.0]])
    hexes = np.arange(8)[None]
    assert quality.check_floor(cube, hexes, floor=0.5, origin_xyz=np.zeros(3)) == pytest.approx([1.0])
    sheared = cube + np.c_[cube[:, 2] * 3, np.zeros((8, 2))]
    with pytest.raises(spine.SpineError, match=r"scaled Jacobian of 0\.\d+ \(floor 0.5\) near") as e:
        quality.check_floor(sheared, hexes, floor=0.5, origin_xyz=np.array([10.0, 0, 0]))
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("inner, element_size", [(0, None), (0, 1.0), (0, 1.2), (0, 1.5), (5, None), (5, 1.2)])
def test_template_volume_bar_on_the_voxel_cylinder(inner, element_size):
    """The bar: on a voxel cylinder (and tube) of R = 10 voxels, within 1% of pi R^2 L and min SJ >= 0.5."""
    r, length = 10, 24
    mask = voxel_cylinder(r, length)
    if inner:
        n = mask.shape[1]
        y, x = np.mgrid[:n, :n]
        mask &= ((x - (n - 1) / 2) ** 2 + (y - (n - 1) / 2) ** 2 >= inner ** 2)[None]
    v, f = mc_surface(mask)
    points, hexes, sets = hextemplate.template_hexes(mask, v, f, spacing=(1, 1, 1), element_size=element_size)
    volume = hexquality.hex_volume(points[hexes]).sum()
    assert volume == pytest.approx(np.pi * (r * r - inner * inner) * length, rel=0.01)
    assert hexquality.scaled_jacobian(points[hexes]).min() >= 0.5
    assert set(sets) == {"end0", "end1", "surface"}


def test_side_rings_keep_the_section_area():
    """A ring of n nodes on a circle bounds less than the circle; the rings are set so that it does not."""
    mask = voxel_cylinder(6, 12)
    v, f = mc_surface(mask)
    surf = hexfit.TriangleSurface(v, f)
    st = stations.spine_stations(mask, v, np.ones(3), element_size=1.5)
    secs, _, _ = sections.cut_sections(mask, st, np.ones(3))
    tpl = sweep.choose_template(secs, element_size=1.5, core=0.55)
    block = sweep.sweep_sections(tpl, secs, st, {}, surf, core=0.55)
    x = fit.fit_to_surface(block, surf, voxel=1.0)
    kept = fit.keep_section_areas(x, block)

    def ring_area(p, k):
        ring = p[k * len(tpl["uv"]) + tpl["outer"], :2]
        return 0.5 * abs(np.sum(ring[:, 0] * np.roll(ring[:, 1], -1) - np.roll(ring[:, 0], -1) * ring[:, 1]))

    k = len(st) // 2
    n, t = tpl["n_around"], 2 * np.pi / tpl["n_around"]
    assert ring_area(kept, k) / ring_area(x, k) == pytest.approx(t / np.sin(t), rel=1e-9)
    radius = np.hypot(*(x[k * len(tpl["uv"]) + tpl["outer"], :2] - 8.5).T).mean()
    assert ring_area(kept, k) == pytest.approx(np.pi * radius ** 2, rel=2e-3) and n >= 16

