"""Regenerate the bundled samples in data/sample/ from ctflow's own simulator.

    python data/make_samples.py

* ``sample/tiff/``: a simulated parallel-beam scan of the hand phantom
  (32 rows x 64 columns, 180 angles over 180 degrees), as multi-page TIFFs
  ``projections.tif``, ``flats.tif``, ``darks.tif`` (uint16 counts) and
  ``angles.txt`` (degrees, one a line).
* ``sample/dicom/``: a CT series of 16 axial slices of 64 x 64 pixels, the
  simulated hand's attenuation (``truth/mu``) in Hounsfield units, written
  with pydicom with CT Image Storage tags.
"""

from __future__ import annotations

import datetime
import shutil
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SAMPLE = HERE / "sample"

SCAN = """
[workflow]
name = "sample"
store = ".ctflow"
chunks = [32, 64, 64]

[stages.scan]
task = "simulate"
phantom = "hand"
shape = [32, 64, 64]
voxel_size = 0.15
seed = 1
geometry = "parallel"
angles = 180
kvp = 60.0
"""


def simulate(tmp: Path):
    from ctflow import Workflow

    (tmp / "scan.toml").write_text(SCAN)
    wf = Workflow.load(tmp / "scan.toml")
    assert wf.run(scheduler="threads").ok
    return wf.artifact("scan")


def write_tiff(group, out: Path) -> None:
    import tifffile

    out.mkdir(parents=True, exist_ok=True)
    for name in ("projections", "flats", "darks"):
        tifffile.imwrite(out / f"{name}.tif", np.asarray(group[name][...]), photometric="minisblack",
                         description=f"ctflow simulated {name} (hand phantom), see data/README.md")
    np.savetxt(out / "angles.txt", np.rad2deg(np.asarray(group["angles"][...])), fmt="%.6f")


def write_dicom(group, out: Path, n_slices: int = 16) -> None:
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    out.mkdir(parents=True, exist_ok=True)
    mu = np.asarray(group["truth/mu"][...])
    mu_water = dict(group.attrs)["scanner"]["mu_water_per_mm"]
    hu = 1000.0 * (mu - mu_water) / mu_water
    z0 = (mu.shape[0] - n_slices) // 2
    voxel = dict(group.attrs)["geometry"]["voxel_size_mm"]
    study, series, frame = generate_uid(), generate_uid(), generate_uid()
    now = datetime.datetime(2025, 1, 1, 12, 0, 0)
    for k in range(n_slices):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(str(out / f"slice_{k:03d}.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID, ds.SOPInstanceUID = CTImageStorage, meta.MediaStorageSOPInstanceUID
        ds.Modality, ds.PatientName, ds.PatientID = "CT", "Phantom^Hand", "CTFLOW-SIM"
        ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = study, series, frame
        ds.StudyDate = ds.SeriesDate = now.strftime("%Y%m%d")
        ds.StudyTime = ds.SeriesTime = now.strftime("%H%M%S")
        ds.Manufacturer, ds.SeriesDescription = "ctflow simulator", "simulated hand phantom (truth mu in HU)"
        ds.SeriesNumber, ds.InstanceNumber = 1, k + 1
        ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]
        ds.ImagePositionPatient = [-(mu.shape[2] - 1) / 2 * voxel, -(mu.shape[1] - 1) / 2 * voxel,
                                   (z0 + k - (mu.shape[0] - 1) / 2) * voxel]
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.SliceLocation = ds.ImagePositionPatient[2]
        ds.SliceThickness = voxel
        ds.PixelSpacing = [voxel, voxel]
        ds.Rows, ds.Columns = mu.shape[1], mu.shape[2]
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleIntercept, ds.RescaleSlope, ds.RescaleType = -1024, 1, "HU"
        ds.KVP = dict(group.attrs)["scanner"]["kvp"]
        stored = np.clip(np.round(hu[z0 + k] + 1024), -32768, 32767).astype(np.int16)
        ds.PixelData = stored.tobytes()
        ds.save_as(out / f"slice_{k:03d}.dcm", enforce_file_format=True)


def main() -> None:
    tmp = Path(tempfile.mkdtemp())
    try:
        group = simulate(tmp)
        for sub in ("tiff", "dicom"):
            shutil.rmtree(SAMPLE / sub, ignore_errors=True)
        write_tiff(group, SAMPLE / "tiff")
        write_dicom(group, SAMPLE / "dicom")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
