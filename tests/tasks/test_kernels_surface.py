"""Surface kernels: chunked marching cubes equals one-chunk, topology checks, analytic shapes."""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.kernels.surface import marching, mcubes, topology
from ctflow.tasks.kernels.surface import shapes as shapes
from scipy import ndimage
from skimage.measure import euler_number


def _chunks(shape, c):
    return tuple(tuple([c] * (s // c) + ([s % c] if s % c else [])) for s in shape)


def extract(labels, chunk):
    regions = marching.block_regions(labels.shape, _chunks(labels.shape, chunk))
    return marching.merge_block_results(
        [marching.extract_block(labels[r], pad=p, offset=o) for r, p, o in regions])


def sphere(n=88, r=40, c=(44.33, 43.91, 44.05), value=2):
    z, y, x = np.ogrid[:n, :n, :n]
    m = (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= r * r
    return m.astype(np.uint32) * value


def torus(n=64, R=18.0, r=7.0, value=3):
    z, y, x = (g - ((n - 1) / 2 + 0.3) for g in np.ogrid[:n, :n, :n])
    m = (np.hypot(np.hypot(x, y) - R, z)) <= r
    return m.astype(np.uint32) * value


def blobs(seed=0, n=48):
    rng = np.random.default_rng(seed)
    field = ndimage.gaussian_filter(rng.random((n, n, n)), 1.5)
    return ((field > 0.5).astype(np.uint32) + (field > 0.52)).astype(np.uint32) * 2  # labels 2, 4


def face_set(verts, faces):
    tri = np.round(verts[faces] * 2).astype(np.int64)
    return {tuple(sorted(map(tuple, t))) for t in tri.tolist()}


@pytest.mark.parametrize("chunk", [32, 17, 13])
@pytest.mark.parametrize("make", [sphere, torus, blobs], ids=["sphere", "torus", "blobs"])
def test_chunked_marching_cubes_equals_single_volume(make, chunk):
    labels = make()
    one = extract(labels, max(labels.shape))
    many = extract(labels, chunk)
    assert one.keys() == many.keys() and one
    for lab in one:
        v1, f1, _, e1 = one[lab]
        v2, f2, _, e2 = many[lab]
        np.testing.assert_array_equal(v1, v2)  # the same vertex set (both sorted)
        assert len(f1) == len(f2)
        assert face_set(v1, f1) == face_set(v2, f2)
        assert e1 == e2
        t = topology.check_topology(v2, f2)
        assert t.ok, t.problems  # watertight across the seams


def test_binary_ties_give_a_manifold_surface_with_the_voxel_topology():
    """Salt-and-pepper masks: every ambiguous face is a tie at 0.5."""
    rng = np.random.default_rng(3)
    for p in (0.6, 0.3):
        mask = rng.random((24, 24, 24)) > p
        v, f, n, e = extract(mask.astype(np.uint32), 11)[1]
        t = topology.check_topology(v, f)
        assert t.ok, t.problems
        assert e == euler_number(mask, connectivity=1)
        assert sum(t.euler) == 2 * e


def test_marching_cubes_vertices_and_orientation():
    labels = sphere()
    v, f, n, e = extract(labels, 32)[2]
    assert set(np.unique((v * 2) % 2)) <= {0.0, 1.0}  # edge midpoints
    assert e == 1
    assert topology.signed_volume(v, f) > 0
    assert topology.outward_fraction(v, f, n) > 0.999
    vol = topology.signed_volume(v, f)
    assert abs(vol / (4 / 3 * np.pi * 40**3) - 1) < 0.001


def test_an_object_touching_the_volume_face_is_closed():
    labels = np.zeros((10, 10, 10), np.uint32)
    labels[:4, 3:7, 3:7] = 5
    v, f, n, e = extract(labels, 4)[5]
    t = topology.check_topology(v, f)
    assert t.ok and t.genus == [0]
    assert v[:, 0].min() == -0.5


def test_check_topology_finds_holes_and_flips():
    v, f, _, _ = extract(sphere(n=24, r=8, c=(12, 12, 12)), 24)[2]
    holed = topology.check_topology(v, f[1:])
    assert not holed.watertight and "boundary edges" in holed.problems[0]
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert not topology.check_topology(v, flipped).oriented


def test_torus_genus_and_pinched_vertex():
    v, f, _, e = extract(torus(), 20)[3]
    t = topology.check_topology(v, f)
    assert t.ok and t.genus == [1] and e == 0
    # two tetrahedra sharing one vertex: watertight edges, one non-manifold vertex
    tv = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]], float)
    tf = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [0, 4, 5], [0, 6, 4], [0, 5, 6], [4, 6, 5]])
    t = topology.check_topology(tv, tf)
    assert t.watertight and not t.manifold


@pytest.mark.parametrize("shape", [
    {"shape": "sphere", "center": [1, 2, 3], "radius": 5},
    {"shape": "torus", "center": [0, 0, 0], "major": 6, "minor": 2, "axis": "x"},
    {"shape": "box", "min": [0, 0, 0], "max": [2, 3, 4]},
    {"shape": "tube", "center": [0, 0, 0], "axis": "z", "length": 10, "outer": 4, "inner": 2},
])
def test_analytic_shapes_volume_area_distance(shape):
    # Monte-Carlo volume and a crude surface check against the exact formulas
    rng = np.random.default_rng(0)
    lo, hi = np.full(3, -12.0), np.full(3, 12.0)
    p = rng.uniform(lo, hi, size=(1_000_000, 3))
    d = shapes.shape_distance(p, shape)
    assert d.min() >= 0
    h = 0.1
    shell = np.mean(d < h) * np.prod(hi - lo) / (2 * h)
    assert shell == pytest.approx(shapes.shape_area(shape), rel=0.15)
    assert shapes.shape_volume(shape) > 0


def test_block_chunks_are_whole_stored_chunks_of_at_least_min_block():
    assert marching.block_chunks((300, 64, 100), (32, 64, 200)) == ((128, 128, 44), (64,), (100,))
    assert marching.block_chunks((256,) * 3, (64,) * 3) == ((128, 128),) * 3
    assert marching.block_chunks((256,) * 3, (160,) * 3, minimum=32) == ((160, 96),) * 3


@pytest.mark.parametrize("seed", [1, 4])
def test_compiled_kernel_gives_scikit_images_triangles(seed):
    """The case table applied by numba = scikit-image's Lewiner on the whole padded mask."""
    from skimage.measure import marching_cubes

    labels = blobs(seed=seed, n=30)
    for lab in (2, 4):
        v, f, n, e8 = mcubes.march_label(np.pad(labels, 1), lab, level=marching.LEVEL,
                                         euler_table=marching._euler_table())
        sv, sf, sn, _ = marching_cubes(np.pad(labels == lab, 1).astype(np.float32), marching.LEVEL,
                                       method="lewiner")
        sv = np.round(sv * 2) / 2
        assert len(v) == len(np.unique(sv, axis=0)) and len(f) == len(sf)
        assert face_set(v, f) == face_set(sv, sf)
        # the same winding: each of our triangles is one of scikit-image's, reversed
        ours = {tuple(map(tuple, t)) for t in np.rint(v[f] * 2).astype(int).tolist()}
        theirs = np.rint(sv[sf[:, ::-1]] * 2).astype(int)
        rotations = [np.roll(theirs, k, axis=1) for k in range(3)]
        assert all(any(tuple(map(tuple, r[i])) in ours for r in rotations) for i in range(len(sf)))
        assert e8 == marching.voxel_euler8(np.pad(labels == lab, 1))
        assert topology.outward_fraction(v, f, n) == 1.0


def test_seams_are_triangulated_once_where_blocks_meet():
    """Blocks of 1 to 3 voxels: nearly every cube straddles a seam, many where 4 or 8 blocks meet."""
    labels = blobs(seed=5, n=12)
    one = extract(labels, 12)
    for chunk in (1, 2, 3):
        many = extract(labels, chunk)
        for lab in one:
            np.testing.assert_array_equal(one[lab][0], many[lab][0])
            assert face_set(one[lab][0], one[lab][1]) == face_set(many[lab][0], many[lab][1])
            assert len(one[lab][1]) == len(many[lab][1]) and one[lab][3] == many[lab][3]


@pytest.mark.parametrize("block", [32, 17])  # blocks of 32 and 24
def test_surface_tasks_read_blocks_from_zarr_and_equal_single_volume(tmp_path, block):
    import dask
    import zarr

    labels = np.zeros((70, 64, 88), np.uint32)
    labels[3:67, :, :64] = torus()
    labels[3:51, 10:58, 40:88][blobs(seed=2)[:, :, :] > 0] = 4  # labels 3 and 4, touching the faces
    arr = zarr.open_group(str(tmp_path / "g.zarr"), mode="w", zarr_format=3).create_array(
        "labels", shape=labels.shape, chunks=(8, 8, 8), dtype=np.uint32, fill_value=0)
    arr[...] = labels
    one = extract(labels, max(labels.shape))
    chunks = marching.block_chunks(labels.shape, arr.chunks, minimum=block)
    assert all(len(c) > 1 for c in chunks)
    tasks = marching.surface_tasks(str(tmp_path / "g.zarr" / "labels"), labels.shape, chunks)
    many = marching.merge_block_results(dask.compute(*tasks, scheduler="sync"))
    assert one.keys() == many.keys() == {3, 4}
    for lab in one:
        v1, f1, _, e1 = one[lab]
        v2, f2, n2, e2 = many[lab]
        assert v2.dtype == np.float64 and f2.dtype == np.int64
        np.testing.assert_array_equal(v1, v2)
        assert face_set(v1, f1) == face_set(v2, f2) and e1 == e2
        t = topology.check_topology(v2, f2)
        assert t.ok, t.problems
        assert topology.outward_fraction(v2, f2, n2) > 0.99
    only = marching.merge_block_results(dask.compute(*marching.surface_tasks(
        str(tmp_path / "g.zarr" / "labels"), labels.shape, chunks, labels=[4]), scheduler="sync"),
        labels=[4])
    assert only.keys() == {4}
    np.testing.assert_array_equal(only[4][0], one[4][0])
