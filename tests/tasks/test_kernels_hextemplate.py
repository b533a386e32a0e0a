"""The template method's steps (stations, sections, caps, sweep, fit, quality) on voxel phantoms."""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.kernels.mesh import hexfit, hexquality, hextemplate, spine
from ctflow.tasks.kernels.mesh.hextemplate import caps, fit, quality, sections, stations, sweep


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
    st = stations.spine_stations(mask, np.ones(3), element_size=1.0)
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
    st = stations.spine_stations(mask, np.ones(3), element_size=1.0)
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
        st = stations.spine_stations(mask, np.ones(3), element_size=1.0)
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
    st = stations.spine_stations(mask, np.ones(3), element_size=1.0)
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


def _ring_area(p, ids):
    ring = p[ids, :2]
    return 0.5 * abs(np.sum(ring[:, 0] * np.roll(ring[:, 1], -1) - np.roll(ring[:, 0], -1) * ring[:, 1]))


@pytest.mark.parametrize("inner, element_size", [(0, 1.5), (0, 3.0), (3, 2.0)])
def test_side_rings_hold_the_voxels_section_area(inner, element_size):
    """The fitted ring's polygon misses the voxel disc (chords, staircase); the rings are set so that it does not."""
    mask = voxel_cylinder(8, 24)
    n = mask.shape[1]
    y, x = np.mgrid[:n, :n]
    in_hole = (x - (n - 1) / 2) ** 2 + (y - (n - 1) / 2) ** 2 < inner ** 2
    mask &= ~in_hole[None]
    v, f = mc_surface(mask)
    surf = hexfit.TriangleSurface(v, f)
    st = stations.spine_stations(mask, np.ones(3), element_size=element_size)
    secs, _, _ = sections.cut_sections(mask, st, np.ones(3))
    tpl = sweep.choose_template(secs, element_size=element_size, core=0.55)
    block = sweep.sweep_sections(tpl, secs, st, {}, surf, core=0.55)
    x = fit.fit_to_surface(block, surf, voxel=1.0)
    kept = fit.keep_section_areas(x, block)
    disc = float(mask[10].sum())
    hole = float(in_hole.sum())  # the voxels of the hole
    n_tpl = len(tpl["uv"])
    for k in range(len(st)):
        outer = k * n_tpl + tpl["outer"]
        # fitted to the staircase, the polygon is off by more than the bar; kept, it holds the voxels exactly
        assert _ring_area(kept, outer) == pytest.approx(disc + hole, rel=1e-9)
        if inner:
            assert _ring_area(kept, k * n_tpl + tpl["inner"]) == pytest.approx(hole, rel=1e-9)
    assert abs(_ring_area(x, tpl["outer"]) / (disc + hole) - 1) > 0.005
    # the ring layers inside move with the rings: the quality does not drop
    assert hexquality.scaled_jacobian(kept[block.hexes]).min() >= 0.95 * hexquality.scaled_jacobian(
        x[block.hexes]).min()


@pytest.mark.parametrize("offset", [0.0, 0.25, 0.5, 0.37])
def test_voxel_areas_are_the_voxels_area_wherever_the_grid_lies(offset):
    """Summed linear interpolation (not the 0.5-level count) is the voxel disc's area and its hole's, exactly."""
    mask = voxel_cylinder(7, 4)
    n = mask.shape[1]
    y, x = np.mgrid[:n, :n]
    hole = (x - (n - 1) / 2) ** 2 + (y - (n - 1) / 2) ** 2 < 3 ** 2
    mask &= ~hole[None]
    centre = np.array([(n - 1) / 2 + offset, (n - 1) / 2 - offset / 3, 5.0 + offset])
    cut, _ = spine.sample_section(mask.astype(np.float32), np.ones(3), centre, np.array([1.0, 0, 0]),
                                  np.array([0, 1.0, 0]), half_width=12.0, step=0.5)
    area, hole_area = sections.voxel_areas(cut, step=0.5, holes=True)
    assert area == pytest.approx(float(mask[5].sum()), rel=1e-9)
    assert hole_area == pytest.approx(float(hole.sum()), rel=1e-9)


def test_stations_end_at_the_voxels_ends_not_at_a_bulging_surface():
    """A smoothed surface sticks out past a flat end; the stations (and so the mesh) stop at the voxels' faces."""
    mask = voxel_cylinder(6, 20)
    v, f = mc_surface(mask)
    bulged = v.copy()
    top = v[:, 2] > v[:, 2].max() - 1e-6
    bulged[top, 2] += 0.12  # what 20 Taubin passes do to a flat end (0.10-0.12 voxel measured)
    st = stations.spine_stations(mask, np.ones(3), element_size=1.5)
    assert st.centres[0, 2] == pytest.approx(2.5) and st.centres[-1, 2] == pytest.approx(22.5)
    points, hexes, _ = hextemplate.template_hexes(mask, bulged, f, spacing=(1, 1, 1), element_size=1.5)
    assert hexquality.hex_volume(points[hexes]).sum() == pytest.approx(mask.sum(), rel=1e-3)


def test_a_tapered_end_cut_flat_is_not_taken_for_a_rounded_one():
    """R 12 narrowing to 8 over 40 voxels: the narrow end's section is 0.8 of the one a radius in, and flat."""
    pad, length = 3, 40
    n = 2 * 12 + 2 * pad
    z, y, x = np.mgrid[:length + 2 * pad, :n, :n].astype(float)
    r = 12 - 4 * (z - pad) / length
    mask = ((x - (n - 1) / 2) ** 2 + (y - (n - 1) / 2) ** 2 <= r * r) & (z >= pad) & (z < pad + length)
    v, f = mc_surface(mask)
    surf = hexfit.TriangleSurface(v, f)
    st = stations.spine_stations(mask, np.ones(3), element_size=3.0)
    secs, errors, areas = sections.cut_sections(mask, st, np.ones(3))
    first, last, _ = sections.sweepable_stretch(errors, areas, st)
    assert caps.choose_caps(secs, areas, st, first, last, surf) == {}


def test_enclosed_volume_of_a_box_from_its_base_centre():
    """Five faces of a 2 x 3 x 4 box, seen from the centre of the sixth: the box's volume, exactly."""
    box = np.array([[0, 0, 0], [2, 0, 0], [2, 3, 0], [0, 3, 0], [0, 0, 4], [2, 0, 4], [2, 3, 4], [0, 3, 4.0]])
    faces = hexquality.FACES[1:]  # all but the base (0, 3, 2, 1), outward
    assert fit.enclosed_volume(faces, box, np.array([1.0, 1.5, 0.0])) == pytest.approx(24.0, rel=1e-12)
    bent = box.copy()
    bent[6, 2] += 1.0  # a twisted (bilinear) top face: the patch integral is still exact
    assert fit.enclosed_volume(faces, bent, np.array([1.0, 1.5, 0.0])) == pytest.approx(
        hexquality.hex_volume(bent[None])[0], rel=1e-12)


def test_closest_points_are_exact_on_a_decimated_surface():
    """Long slivers fanned across a decimated flat end are searched apart: the same answer as brute force."""
    from ctflow.tasks.kernels.surface import smoothing

    mask = voxel_cylinder(6, 16)
    v, f = mc_surface(mask)
    v, f = smoothing.smooth(v, f, method="taubin", iterations=20)
    v, f = smoothing.decimate(*smoothing.clean(v, f), fraction=0.7, euler=2)
    surf = hexfit.TriangleSurface(v, f)
    assert len(surf._large) > 0
    rng = np.random.default_rng(0)
    q = v[rng.integers(0, len(v), 400)] + rng.normal(0, 1.5, (400, 3))
    _, d = surf.closest_points(q)
    tri = v[f]
    brute = np.full(len(q), np.inf)
    for t in tri:
        x = hexfit.closest_point_triangles(q, *(np.broadcast_to(t[i], q.shape) for i in range(3)))
        brute = np.minimum(brute, np.linalg.norm(x - q, axis=1))
    assert np.allclose(d, brute, atol=1e-12)
