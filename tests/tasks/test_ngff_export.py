"""OME-Zarr as napari opens it: ``ctflow export WORKFLOW seg -o x.ome.zarr`` is the image the segment stage
cut, with its pyramid, and the segmentation as its NGFF labels, read here with ome-zarr-py's reader (what
napari-ome-zarr uses)."""

from __future__ import annotations

import numpy as np
import pytest

WORKFLOW = """
[workflow]
name = "ngff"
store = "store"
chunks = [16, 48, 48]

[stages.vol]
task = "npyvolume"
path = "vol.npy"
spacing = 0.5
origin = [1.0, 2.0, 3.0]

[stages.seg]
task = "segment"
input = "vol"
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory, workflow_files, hand):
    from ctflow import Workflow

    tmp = tmp_path_factory.mktemp("ngff")
    wf = Workflow.load(workflow_files(tmp, WORKFLOW, arrays={"vol.npy": hand[0]}))
    assert wf.run("sync").ok
    (out,) = wf.export("seg", tmp / "hand.ome.zarr")
    return wf, out


def test_ome_zarr_reader_finds_the_labels_of_the_image_and_its_levels(exported):
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Label, Multiscales, Reader

    wf, out = exported
    nodes = list(Reader(parse_url(str(out)))())
    image = nodes[0]
    assert image.load(Multiscales) is not None and len(image.data) == 2  # 48^3 and 24^3
    np.testing.assert_array_equal(np.asarray(image.data[0]), wf.array("vol").compute())
    labels = [n for n in nodes if n.load(Label) is not None]
    assert len(labels) == 1 and labels[0].zarr.path.rstrip("/").endswith("labels/seg")
    np.testing.assert_array_equal(np.asarray(labels[0].data[0]), wf.array("seg").compute())
    assert len(labels[0].data) == 2


def test_levels_keep_the_geometry_and_labels_are_never_averaged(exported):
    import zarr

    wf, out = exported
    root = zarr.open_group(str(out), mode="r")
    ms = dict(root.attrs)["ome"]["multiscales"]
    assert len(ms) == 1
    (s0, t0), (s1, t1) = ((d["coordinateTransformations"][0]["scale"], d["coordinateTransformations"][1]["translation"])
                          for d in ms[0]["datasets"])
    assert s0 == [0.5] * 3 and t0 == [1.0, 2.0, 3.0] and s1 == [1.0] * 3 and t1 == [1.25, 2.25, 3.25]
    assert root["0"].metadata.dimension_names == ("z", "y", "x")
    seg = wf.array("seg").compute()
    level1 = root["labels/seg/1"][...]
    assert set(np.unique(level1)) <= set(np.unique(seg))  # a mode of labels, no value between two
    # each coarse voxel holds the most frequent label of its 2x2x2 cell
    cell = seg[:2, :2, :2].ravel()
    assert level1[0, 0, 0] == np.bincount(cell).argmax()
    colours = dict(root["labels/seg"].attrs)["ome"]["image-label"]["colors"]
    assert {c["label-value"] for c in colours} >= set(np.unique(seg).tolist())


def test_a_volume_alone_exports_as_an_image_pyramid(exported, tmp_path):
    import zarr

    wf, _ = exported
    (out,) = wf.export("vol", tmp_path / "vol.ome.zarr")
    root = zarr.open_group(str(out), mode="r")
    assert "labels" not in root and len(dict(root.attrs)["ome"]["multiscales"][0]["datasets"]) == 2


def test_a_256_cubed_volume_gets_four_levels_down_to_32():
    from ctflow.artifacts import pyramid_shapes

    assert pyramid_shapes((256, 256, 256)) == [(256,) * 3, (128,) * 3, (64,) * 3, (32,) * 3]
    assert pyramid_shapes((32, 256, 256))[-1] == (16, 128, 128)
