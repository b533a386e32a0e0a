"""``format = "dicom"`` on one enhanced (multi-frame) CT file written with pydicom, checked by hand."""

from __future__ import annotations

import numpy as np
import pytest

ROWS, COLS = 6, 8
#: the frames' slice positions (z, mm) in file order: not sorted, 2.5 mm apart once sorted
Z = [5.0, 2.5, 7.5, 0.0, 10.0]


def write_enhanced_ct(path, *, drop_position_of=None, per_frame_slope=None):
    """An Enhanced CT Image: geometry and rescaling in the shared and per-frame functional groups."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.sequence import Sequence
    from pydicom.uid import EnhancedCTImageStorage, ExplicitVRLittleEndian, generate_uid

    raw = np.random.default_rng(6).integers(0, 3000, (len(Z), ROWS, COLS)).astype(np.int16)
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = EnhancedCTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = EnhancedCTImageStorage, meta.MediaStorageSOPInstanceUID
    ds.SeriesInstanceUID, ds.StudyInstanceUID = generate_uid(), generate_uid()
    ds.Modality = "CT"
    ds.Rows, ds.Columns, ds.NumberOfFrames = ROWS, COLS, len(Z)
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1

    def item(**seqs):
        out = Dataset()
        for name, attrs in seqs.items():
            inner = Dataset()
            for k, v in attrs.items():
                setattr(inner, k, v)
            setattr(out, name, Sequence([inner]))
        return out

    ds.SharedFunctionalGroupsSequence = Sequence([item(
        PixelMeasuresSequence={"PixelSpacing": [0.5, 0.4], "SliceThickness": 1.25},
        PlaneOrientationSequence={"ImageOrientationPatient": [1, 0, 0, 0, 1, 0]},
        PixelValueTransformationSequence={"RescaleIntercept": -1024, "RescaleSlope": 1, "RescaleType": "HU"})])
    frames = []
    for i, z in enumerate(Z):
        seqs = {} if i == drop_position_of else {"PlanePositionSequence": {"ImagePositionPatient": [-10.0, -20.0, z]}}
        if per_frame_slope is not None and i == per_frame_slope:
            seqs["PixelValueTransformationSequence"] = {"RescaleIntercept": -1000, "RescaleSlope": 2,
                                                        "RescaleType": "HU"}
        frames.append(item(**seqs))
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.PixelData = raw.tobytes()
    ds.save_as(path, enforce_file_format=True)
    return raw


def test_enhanced_ct_frames_sorted_rescaled_and_placed(run_stage, tmp_path):
    raw = write_enhanced_ct(tmp_path / "ct.dcm", per_frame_slope=2)
    wf, g = run_stage("load", {"format": "dicom", "path": str(tmp_path / "ct.dcm")}, chunks=(2, 8, 8))
    assert wf.config.stages["scan"].kind == "zarr/volume"
    order = np.argsort(Z)
    hu = raw.astype(np.float32) - 1024
    hu[2] = raw[2].astype(np.float32) * 2 - 1000  # frame 2's own rescaling wins over the shared one
    np.testing.assert_array_equal(g["volume"][...], hu[order])
    ms = dict(g.attrs)["ome"]["multiscales"][0]
    t = {x["type"]: x[x["type"]] for x in ms["datasets"][0]["coordinateTransformations"]}
    assert t["scale"] == pytest.approx([2.5, 0.5, 0.4])     # z from the positions, not SliceThickness
    assert t["translation"] == pytest.approx([0.0, -20.0, -10.0])
    assert dict(g.attrs)["units"] == "HU"
    source = dict(g.attrs)["source"]
    assert source["enhanced"] is True and source["n_frames"] == 5 and source["modality"] == "CT"


def test_a_frame_without_its_position_is_named(run_stage, tmp_path):
    write_enhanced_ct(tmp_path / "ct.dcm", drop_position_of=3)
    _, result = run_stage("load", {"format": "dicom", "path": str(tmp_path / "ct.dcm")}, expect_ok=False)
    err = result.stages["scan"].error
    assert err and "\n" not in err and str(tmp_path / "ct.dcm") in err, err
    assert "frame 3 has no PlanePositionSequence[0].ImagePositionPatient" in err, err


def test_slabs_decode_only_their_frames(tmp_path):
    from ctflow.tasks.kernels.io import readers_dicom

    raw = write_enhanced_ct(tmp_path / "ct.dcm")
    got = readers_dicom.read_frames(str(tmp_path / "ct.dcm"), (3, 1, 0), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 1, 3)
    np.testing.assert_array_equal(got, raw[[1, 0]].astype(np.float32))
