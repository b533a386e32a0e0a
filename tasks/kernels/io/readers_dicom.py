"""Enhanced (multi-frame) DICOM CT: one file, one frame per slice.

Where a classic CT series puts each slice's geometry in its own file, an
enhanced CT image (SOP class 1.2.840.10008.5.1.4.1.1.2.1) keeps it in
functional groups: ``PerFrameFunctionalGroupsSequence`` (one item per frame)
and ``SharedFunctionalGroupsSequence`` (one item for all). Each macro is read
from the frame's item, else from the shared one:

* ``PlanePositionSequence[0].ImagePositionPatient`` (mm; per frame),
* ``PlaneOrientationSequence[0].ImageOrientationPatient``,
* ``PixelMeasuresSequence[0].PixelSpacing`` (row, column spacing in mm) and ``SliceThickness``,
* ``PixelValueTransformationSequence[0].RescaleSlope`` / ``RescaleIntercept`` (to HU; 1 and 0 when absent).

Frames are read a slab at a time (``pydicom.pixels.iter_pixels`` decodes only
the frames asked for, on pydicom 3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["enhanced_frames", "is_enhanced", "read_frames", "read_header"]


def is_enhanced(ds) -> bool:
    """Whether the dataset (header) is a multi-frame image with functional groups."""
    return int(getattr(ds, "NumberOfFrames", 1) or 1) > 1 or "PerFrameFunctionalGroupsSequence" in ds


def _macro(path: Path, frame, shared, sequence: str, attribute: str, i: int, *, required: bool = True):
    for group in (frame, shared):
        if group is not None and sequence in group and len(getattr(group, sequence)) and \
                attribute in getattr(group, sequence)[0]:
            return getattr(getattr(group, sequence)[0], attribute)
    if required:
        raise ValueError(f"{path}: frame {i} has no {sequence}[0].{attribute}, in its "
                         "PerFrameFunctionalGroupsSequence item or the SharedFunctionalGroupsSequence; an enhanced "
                         f"CT image needs PlanePositionSequence, PlaneOrientationSequence and PixelMeasuresSequence")
    return None


def enhanced_frames(path: Path, ds) -> dict:
    """The frames' geometry and rescaling from an enhanced CT header.

    Returns
    -------
    dict
        ``positions`` (n, 3) mm, ``orientation`` (6,), ``pixel_spacing`` (row, col) mm,
        ``thickness`` mm or None, ``slopes`` and ``intercepts`` (n,), ``shape`` (rows, cols).
    """
    n = int(getattr(ds, "NumberOfFrames", 1) or 1)
    for tag in ("Rows", "Columns", "PerFrameFunctionalGroupsSequence"):
        if tag not in ds:
            raise ValueError(f"{path}: the enhanced DICOM file has no {tag}; a multi-frame CT image needs Rows, "
                             "Columns and PerFrameFunctionalGroupsSequence")
    frames = ds.PerFrameFunctionalGroupsSequence
    if len(frames) != n:
        raise ValueError(f"{path}: PerFrameFunctionalGroupsSequence has {len(frames)} items for NumberOfFrames = "
                         f"{n}; one item per frame")
    shared = ds.SharedFunctionalGroupsSequence[0] if len(getattr(ds, "SharedFunctionalGroupsSequence", [])) else None
    positions, slopes, intercepts, orients, spacings = [], [], [], [], []
    for i, item in enumerate(frames):
        positions.append([float(v) for v in _macro(path, item, shared, "PlanePositionSequence",
                                                   "ImagePositionPatient", i)])
        orients.append([float(v) for v in _macro(path, item, shared, "PlaneOrientationSequence",
                                                 "ImageOrientationPatient", i)])
        spacings.append([float(v) for v in _macro(path, item, shared, "PixelMeasuresSequence", "PixelSpacing", i)])
        slope = _macro(path, item, shared, "PixelValueTransformationSequence", "RescaleSlope", i, required=False)
        intercept = _macro(path, item, shared, "PixelValueTransformationSequence", "RescaleIntercept", i,
                           required=False)
        slopes.append(1.0 if slope is None else float(slope))
        intercepts.append(0.0 if intercept is None else float(intercept))
    orient = np.asarray(orients[0])
    for i, (o, s) in enumerate(zip(orients, spacings, strict=True)):
        if not np.allclose(o, orient, atol=1e-4) or not np.allclose(s, spacings[0]):
            raise ValueError(f"{path}: frame {i} differs from frame 0 in ImageOrientationPatient or PixelSpacing; "
                             "a volume's frames share one orientation and pixel spacing")
    thickness = _macro(path, frames[0], shared, "PixelMeasuresSequence", "SliceThickness", 0, required=False)
    return {"positions": np.asarray(positions), "orientation": orient, "pixel_spacing": tuple(spacings[0]),
            "thickness": None if thickness in (None, "") else float(thickness), "slopes": np.asarray(slopes),
            "intercepts": np.asarray(intercepts), "shape": (int(ds.Rows), int(ds.Columns))}


def read_frames(path: str, frames: tuple[int, ...], slopes: tuple[float, ...], intercepts: tuple[float, ...],
                a0: int, a1: int) -> np.ndarray:
    """Slices ``a0:a1`` of the sorted volume: frames ``frames[a0:a1]`` of the file, rescaled, float32."""
    pick = list(frames[a0:a1])
    try:
        from pydicom.pixels import iter_pixels
    except ImportError:  # pydicom 2: the whole pixel array, then the frames
        import pydicom

        every = pydicom.dcmread(path).pixel_array
        decoded = {i: every[i] for i in pick}
    else:
        order = sorted(set(pick))
        decoded = dict(zip(order, iter_pixels(path, indices=order), strict=True))
    out = np.empty((len(pick), *decoded[pick[0]].shape), np.float32)
    for k, i in enumerate(pick):
        out[k] = decoded[i].astype(np.float32) * np.float32(slopes[a0 + k]) + np.float32(intercepts[a0 + k])
    return out


def read_header(path: Path):
    """The DICOM header of ``path`` (no pixels); an unreadable file is one ValueError line."""
    import pydicom

    try:
        return pydicom.dcmread(path, stop_before_pixels=True)
    except Exception as e:  # pydicom raises several kinds
        raise ValueError(f"{path}: not a readable DICOM file ({type(e).__name__}: {e})") from e
