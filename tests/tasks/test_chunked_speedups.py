"""The chunked pipeline's fused passes: each equals the single-array kernel it stands for, exactly."""

from __future__ import annotations

import dask.array as da
import numpy as np
import pytest
from ctflow.tasks import chunked
from ctflow.tasks.chunked import distance as cd
from ctflow.tasks.chunked import local, reconstruction
from ctflow.tasks.kernels.segment import distance as kd
from ctflow.tasks.kernels.segment import watershed as ws
from scipy import ndimage as ndi


def _blobs(shape=(40, 36, 30), seed=0, level=0.55):
    rng = np.random.default_rng(seed)
    return ndi.gaussian_filter(rng.random(shape), 2.0) > level


def test_label_source_reads_any_box_as_the_lookup(ex):
    mask = _blobs()
    parts, lut, k = chunked.components(da.from_array(mask, chunks=(16, 12, 10)), ex)
    whole = parts.lookup(lut).compute()
    source = parts.source(lut)
    for lo, hi in (((0, 0, 0), mask.shape), ((5, 3, 7), (37, 30, 21)), ((15, 11, 9), (17, 13, 11))):
        box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
        np.testing.assert_array_equal(source.box(lo, hi), whole[box])


def test_map_grown_equals_map_overlap_on_merged_blocks(ex):
    mask = _blobs(seed=1)
    core = _blobs(seed=2, level=0.45)
    dm = ex.persist("m", da.from_array(mask, chunks=(8, 12, 30)))
    dc = ex.persist("c", da.from_array(core, chunks=(8, 12, 30)))
    ref = kd.distance_map(mask & core, cap=6.0)
    for block_voxels in (0, 8 * 12 * 30 * 3, 10**9):  # each chunk its own block, merged along z, one block
        out = local.map_grown(ex, "dist", lambda m: kd.distance_map(m, cap=6.0), [dm, dc], depth=kd.halo(6.0),
                              dtype=np.float32, combine=np.logical_and, block_voxels=block_voxels, min_blocks=1)
        assert out.chunks == dm.chunks
        np.testing.assert_array_equal(out.compute(), ref)


def test_lowered_made_from_the_distance_equals_the_kernel(ex):
    mask = _blobs(seed=3, level=0.5)
    dist = kd.distance_map(mask, cap=8.0)
    dd = ex.persist("dist", da.from_array(dist, chunks=(16, 12, 10)))
    low, rounds = reconstruction.lowered(dd, ex, h=0.1, block_voxels=0)
    np.testing.assert_array_equal(low.compute(), kd.lowered(dist, h=0.1))
    assert rounds >= 2


def test_flood_of_local_and_spanning_components_equals_the_kernel(ex):
    """Components inside one chunk are flooded by the chunk's own task, the others in their boxes; a component
    with no marker stays 0 either way."""
    mask = _blobs(seed=4, level=0.52)
    dist = kd.distance_map(mask, cap=8.0)
    markers, n = kd.peak_markers(dist, h=0.1)
    markers[(markers > 0) & (markers % 5 == 0)] = 0  # some components lose their markers
    ref = kd.flood(dist, markers, mask)
    chunks = (10, 12, 15)
    dm = ex.persist("objects", da.from_array(mask, chunks=chunks))
    dd = ex.persist("dist", da.from_array(dist, chunks=chunks))
    parts = chunked.components(dm, ex, summary=cd._boxes_summary)
    lab, lut, k = parts
    box = cd.component_boxes(lab, lut, k, dm.chunks)
    starts = chunked.executor._chunk_starts(dm.chunks)
    local_ = [all(a == b for a, b in cd._grid_range(box[c, 0], box[c, 1], starts)) for c in range(1, k + 1)]
    assert any(local_) and not all(local_)  # both kinds
    # the markers as the pipeline hands them over: a look-up of chunk labels (here the values themselves)
    numbered = chunked.label_chunks(da.from_array(markers, chunks=chunks), ex, label=np.asarray, name="markers")
    source = numbered.source(_values_table(numbered))
    out = cd.flood(dd, source, parts, ex).compute()
    np.testing.assert_array_equal(out, ref)


def _values_table(lab):
    """The table from a chunk labelling of ``markers`` (labelled by value, ``label=np.asarray``) back to the
    values: chunk label l of chunk c is value l (its offset added)."""
    table = np.zeros(lab.n + 1, dtype=np.int64)
    for off, count in zip(lab.offsets.ravel(), np.diff(np.append(lab.offsets.ravel(), lab.n)), strict=True):
        table[int(off) + 1: int(off) + int(count) + 1] = np.arange(1, int(count) + 1)
    return table


def test_drop_fragments_of_a_lazy_array_equals_the_kernel(ex):
    from ctflow.tasks.kernels.segment import peel as pl

    rng = np.random.default_rng(5)
    regions = ndi.label(_blobs(seed=6, level=0.5), structure=ws.FULL_3D)[0]
    regions[rng.random(regions.shape) < 0.05] = 0  # fragments
    ref = pl.drop_fragments(regions, min_size=30)
    kept, sizes = chunked.drop_fragments(da.from_array(regions, chunks=(10, 12, 15)) + 0, ex, min_size=30)
    np.testing.assert_array_equal(kept.compute(), ref)
    np.testing.assert_array_equal(sizes[: int(ref.max()) + 1], np.bincount(ref.ravel(), minlength=len(sizes))[
        : int(ref.max()) + 1])


def test_a_reconstruction_over_its_state_budget_equals_the_kernel(hand, ex, monkeypatch):
    """With no budget every block drops its state after its round and keeps only its halo's values: the
    next round reads the box back and propagates from the halo voxels that fell since, exactly."""
    from ctflow.tasks.kernels.segment import morphology

    v, _ = hand
    ref = morphology.reconstruct_by_erosion(morphology.grey_dilation(v, radius=3), v)
    monkeypatch.setattr(reconstruction._STATES, "budget", 0)
    out, rounds = chunked.closing_by_reconstruction(da.from_array(v, chunks=(16, 12, 20)), ex, radius=3,
                                                    mode="3d", block_voxels=0)
    np.testing.assert_array_equal(out.compute(), ref)
    assert rounds >= 3


@pytest.mark.parametrize("end", ["first", "last"])
@pytest.mark.parametrize("mode", ["3d", "2d"])
def test_a_sweep_carries_a_value_across_the_whole_grid_in_one_round(ex, end, mode):
    """A low value at one end of a row of eight blocks reaches the other end: one block per round would take
    nine rounds; the sweeps (forward, then back) take at most four, and the result is the kernel's."""
    from ctflow.tasks.kernels.segment import morphology

    axis = 0 if mode == "3d" else 2  # in 2D the slices stay apart: the row lies along x
    shape = [8, 8, 8]
    shape[axis] = 64
    mask = np.zeros(shape, dtype=np.float32)  # flat: no path winds back across a border
    marker = np.ones(shape, dtype=np.float32)
    seed = [slice(None)] * 3
    seed[axis] = slice(0, 1) if end == "first" else slice(63, 64)
    marker[tuple(seed)] = 0
    ref = morphology.reconstruct_by_erosion(marker, mask, mode=mode)
    assert ref.max() == 0  # the low value reached every voxel
    out, rounds = chunked.reconstruct_by_erosion(da.from_array(marker, chunks=8), da.from_array(mask, chunks=8), ex,
                                                 mode=mode, block_voxels=0)
    np.testing.assert_array_equal(out.compute(), ref)
    assert rounds <= 4, rounds
