"""Sanity of the phantom families (tests/tasks/segment_families.py): seeds, objects, gaps, contacts."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi
from segment_families import industrial_part, sphere_packing, textured_tubes
from skimage.filters import threshold_otsu

N = 64  # small volumes keep these tests fast; the benchmark uses 96^3


def face_pairs(truth: np.ndarray) -> set[tuple[int, int]]:
    """The pairs of object ids (>= 2) that share a voxel face."""
    pairs = set()
    for axis in range(3):
        a = np.moveaxis(truth, axis, 0)
        x, y = a[:-1].ravel(), a[1:].ravel()
        m = (x >= 2) & (y >= 2) & (x != y)
        pairs |= set(zip(np.minimum(x[m], y[m]).tolist(), np.maximum(x[m], y[m]).tolist(), strict=True))
    return pairs


@pytest.mark.parametrize("make", [
    lambda seed: sphere_packing(N, radii=(4, 7), count=20, seed=seed),
    lambda seed: textured_tubes(N, radius=(6, 8), seed=seed),
    lambda seed: industrial_part(N, seed=seed),
], ids=["spheres", "tubes", "industrial"])
def test_deterministic_by_seed(make):
    v0, t0, i0 = make(3)
    v1, t1, i1 = make(3)
    v2, t2, _ = make(4)
    assert v0.dtype == np.float32 and t0.dtype == np.uint32 and v0.shape == t0.shape == (N, N, N)
    assert np.array_equal(v0, v1) and np.array_equal(t0, t1) and i0["blur"] == i1["blur"]
    assert not np.array_equal(v0, v2)
    assert 0.6 <= i0["blur"] <= 1.2


@pytest.mark.parametrize("radii", [(4, 7), (6, 10), (8, 14)])
def test_sphere_packing_grains_touch(radii):
    vol, truth, info = sphere_packing(96, radii=radii, seed=0)
    k = len(info["radii"])
    assert k == 40
    assert sorted(np.unique(truth).tolist()) == [0, *range(2, k + 2)]  # no envelope
    assert np.all((info["radii"] >= radii[0]) & (info["radii"] <= radii[1]))
    # the placed contacts show in the voxels: the grains share faces
    contacts = {tuple(sorted(p)) for p in info["contacts"]}
    assert len(contacts) >= k
    assert len(contacts & face_pairs(truth)) >= 0.9 * len(contacts)
    # overlaps are slight: every grain keeps most of its ball
    balls = 4 / 3 * np.pi * info["radii"] ** 3
    assert np.all(np.bincount(truth.ravel(), minlength=k + 2)[2:] >= 0.85 * balls)
    # and blurred, the thresholded grains fuse into a few clusters
    assert ndi.label(vol > threshold_otsu(vol))[1] <= k // 4


@pytest.mark.parametrize(("count", "tilt", "gap"), [(2, 0, 1.0), (2, 0, 1.5), (2, 30, 2.0), (2, 45, 1.5),
                                                   (3, 0, 1.5), (4, 0, 1.0)])
def test_tubes_narrowest_gap(count, tilt, gap):
    vol, truth, info = textured_tubes(96, count=count, gap=gap, tilt_deg=tilt, seed=1)
    assert sorted(np.unique(truth).tolist()) == [0, 1, *range(2, count + 2)]
    assert truth[0].max() == truth[-1].max() == truth[:, 0].max() == truth[:, :, -1].max() == 0  # air around
    narrowest, at_ends = np.inf, np.inf
    zyx = np.indices(truth.shape).reshape(3, -1).T - info["centre"]
    w = (zyx @ info["axis"]).reshape(truth.shape)
    for a in range(2, count + 2):
        d = ndi.distance_transform_edt(truth != a)  # voxel centres' distance to tube a
        for b in range(a + 1, count + 2):
            narrowest = min(narrowest, d[truth == b].min() - 1)
            at_ends = min(at_ends, d[(truth == b) & (np.abs(w) > 0.4 * info["length"])].min() - 1)
    assert abs(narrowest - gap) <= 0.5 + 1e-9
    assert narrowest == pytest.approx(info["gap_voxels"])
    assert at_ends >= gap + 1  # the gap widens towards the ends


def test_tubes_are_textured_bones_in_tissue():
    vol, truth, info = textured_tubes(N, radius=(6, 8), flare=1.3, seed=2)
    depth = ndi.distance_transform_edt(truth == 2)
    tissue = np.median(vol[ndi.binary_erosion(truth == 1, iterations=2)])
    shell, marrow = vol[(truth == 2) & (depth <= 1)], vol[depth > info["shell"] + 2]
    # a bright shell round a marrow that mostly reads as tissue, with brighter rods in it
    assert np.median(shell) > tissue + 0.4 * info["contrast"]
    assert abs(np.median(marrow) - tissue) < 0.25 * info["contrast"]
    assert np.percentile(marrow, 95) > tissue + 0.2 * info["contrast"]
    # the ends flare: the cross-section near an end is larger than in the middle
    w = ((np.indices(truth.shape).reshape(3, -1).T - info["centre"]) @ info["axis"]).reshape(truth.shape)
    mid = np.count_nonzero((truth == 2) & (np.abs(w) < 1))
    end = np.count_nonzero((truth == 2) & (np.abs(w - 0.45 * info["length"]) < 1))
    assert end > 1.3 * mid


def test_industrial_part_objects():
    vol, truth, info = industrial_part(96, seed=5)
    assert sorted(np.unique(truth).tolist()) == [0, 1, 2]
    # the pin touches the block, and is much denser
    assert face_pairs(np.where(truth == 1, 3, truth)) == {(2, 3)}
    assert np.median(vol[truth == 2]) > 3 * np.median(vol[truth == 1])
    # the bore goes through: air inside the block's hull that is connected to the outside
    hull = ndi.binary_fill_holes(truth > 0)
    assert np.array_equal(hull, truth > 0)
    # the thin wall, in the block's frame: between the pocket and the +x face, 1-2 voxels of metal
    zyx = np.indices(truth.shape).reshape(3, -1).T - (96 - 1) / 2 - info["shift"]
    bx, by, bz = (zyx[:, ::-1] @ info["rotation"]).T  # world (x, y, z) -> block (x, y, z)
    hz, hy, hx = info["half_sizes"]
    wall = (np.abs(by) < 0.5 * hy) & (bz > info["pocket_floor"] + 2) & (bz < hz - 2)
    across = wall & (bx > hx - 6) & (bx <= hx + 1)
    metal = (truth.ravel() == 1) & across
    thickness = ndi.distance_transform_edt(truth == 1).ravel()
    assert metal.sum() > 0.5 * (hy * (hz - info["pocket_floor"]))  # the wall is there, whole
    assert thickness[metal].max() <= 1.5  # and no voxel of it is deeper than the wall is thin


# ------------------------------------------------------------------ the thin and curved families

THIN = ("rings", "u", "helix", "shell", "y", "shell_blob")


def _thin(name: str, seed: int, n: int = N):
    from segment_families import THIN_FAMILIES

    return THIN_FAMILIES[name](n, seed)


def test_thin_families_are_served_from_segment_families():
    import segment_families
    import segment_families_thin
    from segment_families import THIN_FAMILIES, u_tube  # as the tests and the benchmark import them

    assert set(THIN_FAMILIES) == set(THIN) and u_tube is segment_families_thin.u_tube
    for name in ("helix", "shell", "shell_blob", "thin_ring", "u_tube", "y_branch"):
        assert getattr(segment_families, name) is getattr(segment_families_thin, name)
    with pytest.raises(AttributeError):
        segment_families.no_such_family  # noqa: B018


@pytest.mark.parametrize("name", THIN)
def test_thin_families_deterministic_by_seed(name):
    v0, t0, i0 = _thin(name, 3)
    v1, t1, i1 = _thin(name, 3)
    v2, t2, _ = _thin(name, 4)
    assert v0.dtype == np.float32 and t0.dtype == np.uint32 and v0.shape == t0.shape == (N, N, N)
    assert np.array_equal(v0, v1) and np.array_equal(t0, t1) and i0["blur"] == i1["blur"]
    assert not np.array_equal(v0, v2) and not np.array_equal(t0, t2)
    assert 0.6 <= i0["blur"] <= 1.2 and i0["family"] == name


#: each object's Euler number (6-connected): a ring has a tunnel (0), a U, a helix, a Y none (1); a shell
#: with h holes through it is a sphere with h discs cut out (2 - h); a cap and an ellipsoid are discs (1)
EULER = {"rings": 0, "u": 1, "helix": 1, "y": 1, "shell_blob": 1}


@pytest.mark.parametrize("name", THIN)
def test_thin_families_objects_whole_inside_and_visible(name):
    from skimage.measure import euler_number

    for seed in range(5):
        vol, truth, info = _thin(name, seed)
        k = {"rings": info.get("count"), "shell_blob": 2}.get(name, 1)
        assert sorted(np.unique(truth).tolist()) == [0, *([1] if info["envelope"] else []), *range(2, k + 2)]
        assert not truth[:3].any() and not truth[-3:].any()  # air round everything, the envelope included
        assert not truth[:, :3].any() and not truth[:, -3:].any()
        assert not truth[:, :, :3].any() and not truth[:, :, -3:].any()
        if info["envelope"]:  # the objects lie in the tissue: no object voxel faces the air
            assert ndi.binary_dilation(truth >= 2)[truth == 0].sum() == 0
        # an oracle's threshold at half height, each voxel given to the nearest object, finds each object
        level = (0.020 if info["envelope"] else 0.0) + 0.5 * info["contrast"]
        nearest = truth[tuple(ndi.distance_transform_edt(truth < 2, return_indices=True)[1])]
        for obj in range(2, k + 2):
            mask = truth == obj
            assert ndi.label(mask)[1] == 1, (name, seed, obj)  # one piece
            euler = 2 - len(info["hole_radii"]) if name == "shell" else EULER[name]
            assert euler_number(mask, connectivity=1) == euler, (name, seed, obj)
            assert ndi.distance_transform_edt(mask).max() >= 2.0  # at least 2 voxels to its middle
            seen = (vol > level) & (nearest == obj)
            assert (seen & mask).sum() / (seen | mask).sum() >= 0.6, (name, seed, obj)


def test_thin_families_envelope_drawn_or_given():
    from segment_families import helix, thin_ring

    drawn = {thin_ring(N, seed=s)[2]["envelope"] for s in range(5)}
    assert drawn == {True, False}
    for make in (thin_ring, helix):
        for envelope in (True, False):
            _, truth, info = make(N, envelope=envelope, seed=1)
            assert info["envelope"] is envelope and (1 in truth) is envelope


def _tube_volume(radius: float, length: float) -> float:
    """voxels of a tube with round ends: a cylinder of ``length`` and a ball."""
    return np.pi * radius ** 2 * length + 4 / 3 * np.pi * radius ** 3


@pytest.mark.parametrize("seed", range(3))
def test_rings_thin_and_apart(seed):
    _, truth, info = _thin("rings", seed)
    k = info["count"]
    assert 2 <= k <= 3
    assert np.all((info["tube_radii"] >= 2.0) & (info["tube_radii"] <= 3.5))
    assert np.all(info["ring_radii"] >= 3.5 * info["tube_radii"])
    for i in range(k):
        ring = truth == i + 2
        r, big = info["tube_radii"][i], info["ring_radii"][i]
        assert ring.sum() == pytest.approx(2 * np.pi ** 2 * big * r ** 2, rel=0.1)  # a whole torus
        assert r - 0.5 <= ndi.distance_transform_edt(ring).max() <= r + 1
        d = ndi.distance_transform_edt(~ring)
        for j in range(i + 1, k):  # no two rings touch: the drawn gap, less a voxel for the lattice
            assert d[truth == j + 2].min() - 1 >= max(info["gaps"][i], info["gaps"][j]) - 1


@pytest.mark.parametrize("seed", range(3))
def test_u_tube_and_helix_thickness_and_length(seed):
    _, truth, info = _thin("u", seed)
    r = info["radius"]
    assert 2.5 <= r <= 5.0 and info["bend_radius"] >= r + 3
    length = info["legs"].sum() + np.pi * info["bend_radius"]
    assert (truth == 2).sum() == pytest.approx(_tube_volume(r, length), rel=0.1)
    assert r - 0.5 <= ndi.distance_transform_edt(truth == 2).max() <= r + 1
    # the legs do not touch: across the U, between the legs, there is tissue
    assert 2 * (info["bend_radius"] - r) >= 6

    _, truth, info = _thin("helix", seed)
    r = info["radius"]
    assert 2.0 <= r <= 4.0 and 2.0 <= info["turns"] <= 3.0 and info["pitch"] >= 2 * r + 4
    length = info["turns"] * np.hypot(2 * np.pi * info["coil_radius"], info["pitch"])
    assert (truth == 2).sum() == pytest.approx(_tube_volume(r, length), rel=0.1)
    assert r - 0.5 <= ndi.distance_transform_edt(truth == 2).max() <= r + 1


@pytest.mark.parametrize("seed", range(3))
def test_y_branch_trunk_and_thinner_branches(seed):
    _, truth, info = _thin("y", seed)
    r0, r1, r2 = info["radii"]
    assert 2.5 <= r0 <= 5.0 and max(r1, r2) <= r0 and min(r1, r2) >= min(2.5, r0)
    assert np.all((info["angles_deg"] >= 20) & (info["angles_deg"] <= 40))
    y = truth == 2
    depth = ndi.distance_transform_edt(y)
    zyx = np.indices(truth.shape).reshape(3, -1).T
    for end, r in zip(info["ends"], info["radii"], strict=True):  # each end is in the Y, as thick as drawn
        assert y[tuple(np.round(end).astype(int))]
        near = np.linalg.norm(zyx - end, axis=1).reshape(truth.shape) <= r
        assert r - 0.5 <= depth[near].max() <= r + 1
    capsules = sum(_tube_volume(r, length) for r, length in zip(info["radii"], info["lengths"], strict=True))
    assert 0.8 * capsules <= y.sum() <= capsules  # the three fused at the junction


@pytest.mark.parametrize("seed", range(3))
def test_shell_thin_with_holes_through_it(seed):
    _, truth, info = _thin("shell", seed)
    t, big = info["thickness"], info["outer_radius"]
    assert 2.5 <= t <= 4.0 and 1 <= len(info["hole_radii"]) <= 3
    bone = truth == 2
    zyx = np.indices(truth.shape).reshape(3, -1).T - info["centre"]
    r = np.linalg.norm(zyx, axis=1).reshape(truth.shape)
    assert r[bone].min() >= big - t - 1e-6 and r[bone].max() <= big + 1e-6
    assert t / 2 <= ndi.distance_transform_edt(bone).max() <= t / 2 + 1
    # the tissue inside (a brain) and outside are one: the holes go through the shell
    assert ndi.label(~bone)[1] == 1 and truth[tuple(np.round(info["centre"]).astype(int))] == 1
    for axis, radius in zip(info["hole_axes"], info["hole_radii"], strict=True):
        # the hole's axis crosses no bone, and bone rims the hole, a voxel or two wider
        ray = np.round(info["centre"] + np.linspace(0, big + 2, 200)[:, None] * axis).astype(int)
        assert not bone[tuple(ray.T)].any()
        along = zyx @ axis
        off = np.linalg.norm(zyx - along[:, None] * axis, axis=1).reshape(truth.shape)
        assert bone[(along.reshape(truth.shape) > 0) & (off > radius) & (off <= radius + 2)].any()


@pytest.mark.parametrize(("seed", "side"), [(0, "outside"), (1, "outside"), (0, "inside"), (1, "inside")])
def test_shell_blob_touch_at_a_patch(seed, side):
    from segment_families import shell_blob

    _, truth, info = shell_blob(N, side=side, seed=seed)
    assert info["side"] == side and 2.5 <= info["thickness"] <= 4.0
    assert sorted(np.unique(truth).tolist()) == [0, 1, 2, 3]
    # the two touch: they share voxel faces, over a patch of the blob's surface
    assert (2, 3) in face_pairs(truth)
    contact = info["contact"]
    assert contact >= 4 and contact == sum(
        int(np.count_nonzero((np.moveaxis(truth, a, 0)[:-1] + np.moveaxis(truth, a, 0)[1:] == 5)
                             & (np.abs(np.diff(np.moveaxis(truth, a, 0).astype(int), axis=0)) == 1)))
        for a in range(3))
    faces = sum(int(np.count_nonzero(np.diff((np.moveaxis(truth, a, 0) == 3).astype(int), axis=0)))
                for a in range(3))  # the blob's surface, voxel faces
    assert contact <= 0.35 * faces  # a patch, not a socket
    blob = 4 / 3 * np.pi * info["blob_axes"].prod()
    assert (truth == 3).sum() == pytest.approx(blob, rel=0.1)  # the cap took little of it
    cap = truth == 2
    assert info["thickness"] / 2 <= ndi.distance_transform_edt(cap).max() <= info["thickness"] / 2 + 1
    # the cap is a cap: its voxels lie within its half angle of its axis
    zyx = np.indices(truth.shape).reshape(3, -1).T - info["centre"]
    cos = (zyx @ info["cap_axis"]) / np.maximum(np.linalg.norm(zyx, axis=1), 1e-9)
    assert np.degrees(np.arccos(cos.reshape(truth.shape)[cap].min())) <= info["cap_angle_deg"] + 1e-6
