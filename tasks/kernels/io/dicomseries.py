"""A reconstructed DICOM volume for the load stage: a classic series (one file a slice) or one enhanced CT file.

:func:`open_dicom` sorts the slices along the slice normal, checks that they
form one complete, evenly spaced series, and gives the volume's lazy source
with its spacing, origin and provenance. The readers are imported on first
use, so that importing this module imports no heavy library.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..._lazy import lazy_module

readers = lazy_module("ctflow.tasks.kernels.io.readers")
enhanced = lazy_module("ctflow.tasks.kernels.io.readers_dicom")


def slice_spacing(pos: np.ndarray, names: list[str], where: str) -> float:
    """The even step (mm) between sorted slice positions; a duplicate or a gap is one ValueError line."""
    steps = np.diff(pos)
    if np.any(steps <= 1e-6):
        i = int(np.argmax(steps <= 1e-6))
        raise ValueError(f"{where}{names[i + 1]}: the slice at {pos[i + 1]:g} mm duplicates {names[i]}; "
                         "a volume has one slice per position")
    dz = float(np.median(steps))
    bad = np.abs(steps - dz) > 0.1 * dz
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(f"{where}{names[i + 1]}: a gap in the series: {steps[i]:g} mm after {names[i]} where "
                         f"the slices are {dz:g} mm apart; the series must be complete and evenly spaced")
    return dz


def open_dicom(files: list[Path]):
    """The DICOM volume in ``files`` (a series, or one enhanced file).

    Returns
    -------
    source, scale, translation, attrs, summary
        the (z, y, x) float32 source in HU; its voxel [dz, dy, dx] and origin (mm); the ``source``
        attribute; the stage's summary (shape, spacing).
    """
    first = enhanced.read_header(files[0])
    if enhanced.is_enhanced(first):
        if len(files) > 1:
            raise ValueError(f"{files[0]}: an enhanced (multi-frame) DICOM file among {len(files)} files; "
                             "point path at the one file")
        return open_enhanced(files[0], first)
    heads = readers.dicom_headers(files)
    uids = {}
    for f, ds in zip(files, heads, strict=True):
        uids.setdefault(str(getattr(ds, "SeriesInstanceUID", "")), []).append(f)
    if len(uids) > 1:
        (u0, f0), (u1, f1) = list(uids.items())[:2]
        raise ValueError(f"{f1[0]}: belongs to series {u1}, but {f0[0]} to series {u0}; "
                         f"the files hold {len(uids)} series: point path at one series")
    orient = np.asarray(getattr(heads[0], "ImageOrientationPatient", [1, 0, 0, 0, 1, 0]), dtype=float)
    normal = np.cross(orient[:3], orient[3:])
    pos = np.array([float(np.dot(np.asarray(ds.ImagePositionPatient, float), normal)) for ds in heads])
    order = np.argsort(pos, kind="stable")
    files = [files[i] for i in order]
    heads = [heads[i] for i in order]
    pos = pos[order]
    shapes = {(int(ds.Rows), int(ds.Columns)) for ds in heads}
    if len(shapes) > 1:
        raise ValueError(f"{files[0].parent}: the slices differ in size ({sorted(shapes)}); a series has one size")
    if len(files) > 1:
        dz = slice_spacing(pos, [f.name for f in files], f"{files[0].parent}/")
    else:
        dz = float(getattr(heads[0], "SliceThickness", 1.0) or 1.0)
    dy, dx = (float(v) for v in heads[0].PixelSpacing)
    ny, nx = shapes.pop()
    src = readers.Source(str(files[0].parent), (len(files), ny, nx), np.float32, readers.read_dicom,
                         (tuple(map(str, files)),))
    origin = np.asarray(heads[0].ImagePositionPatient, float)
    attrs = {"format": "dicom", "folder": str(files[0].parent), "n_files": len(files),
             "series_uid": next(iter(uids)), "modality": str(getattr(heads[0], "Modality", ""))}
    return (src, [dz, dy, dx], [float(pos[0]), origin[1], origin[0]], attrs,
            {"shape": [len(files), ny, nx], "spacing_mm": [dz, dy, dx]})


def open_enhanced(path: Path, header):
    """One enhanced CT file: frames sorted along the slice normal, rescaled to HU; as :func:`open_dicom`."""
    info = enhanced.enhanced_frames(path, header)
    orient = info["orientation"]
    normal = np.cross(orient[:3], orient[3:])
    pos = info["positions"] @ normal
    order = np.argsort(pos, kind="stable")
    pos = pos[order]
    n = len(order)
    if n > 1:
        dz = slice_spacing(pos, [f"frame {i}" for i in order], f"{path}: ")
    else:
        dz = info["thickness"] or 1.0
    dy, dx = info["pixel_spacing"]
    ny, nx = info["shape"]
    src = readers.Source(str(path), (n, ny, nx), np.float32, enhanced.read_frames,
                         (str(path), tuple(int(i) for i in order), tuple(float(v) for v in info["slopes"][order]),
                          tuple(float(v) for v in info["intercepts"][order])))
    origin = info["positions"][order[0]]
    attrs = {"format": "dicom", "file": str(path), "enhanced": True, "n_frames": n,
             "series_uid": str(getattr(header, "SeriesInstanceUID", "")),
             "modality": str(getattr(header, "Modality", ""))}
    return (src, [dz, dy, dx], [float(pos[0]), float(origin[1]), float(origin[0])], attrs,
            {"shape": [n, ny, nx], "spacing_mm": [dz, dy, dx]})
