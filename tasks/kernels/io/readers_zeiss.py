"""Zeiss Xradia ``.txrm`` / ``.txm`` projections through olefile (OLE compound files).

Streams read (dxchange's ``read_txrm`` and CIL's ``ZEISSDataReader`` read the
same): ``ImageInfo/NoOfImages``, ``ImageWidth``, ``ImageHeight`` and
``DataType`` (5: uint16, 10: float32) as little-endian 32-bit integers;
``ImageInfo/PixelSize`` (µm, at the object) and ``ImageInfo/Angles``
(degrees, one per image) as 32-bit floats; ``ImageInfo/XrayGeometry`` (1:
cone), ``StoRADistance`` and ``DtoRADistance`` (mm, per image) where
present; ``ReferenceData/Image`` (the flat, its own ``ReferenceData/DataType``);
the images in ``ImageData{k}/Image{i}`` (``k = ceil(i / 100)``, ``i`` from 1).
A ``.txrm`` holds no dark image: the dark is 0 everywhere, and the scanner
record says so. The alignment shifts (``alignment/x-shifts``, ``y-shifts``)
are recorded, not applied.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np

from .readers import PARALLEL_BEYOND_MM, Scan, Source, constant

__all__ = ["DATA_TYPES", "image_stream", "open_scan", "read_images"]

#: Xradia's DataType codes
DATA_TYPES = {5: np.dtype("<u2"), 10: np.dtype("<f4")}


def image_stream(i: int) -> str:
    """The stream of image ``i`` (from 0)."""
    return f"ImageData{math.ceil((i + 1) / 100)}/Image{i + 1}"


def read_images(path: str, n_rows: int, n_cols: int, dtype: str, a0: int, a1: int) -> np.ndarray:
    import olefile

    out = np.empty((a1 - a0, n_rows, n_cols), dtype=np.dtype(dtype))
    with olefile.OleFileIO(path) as ole:
        for k, i in enumerate(range(a0, a1)):
            out[k] = np.frombuffer(ole.openstream(image_stream(i)).read(), dtype=np.dtype(dtype),
                                   count=n_rows * n_cols).reshape(n_rows, n_cols)
    return out


def _values(ole, path: Path, stream: str, fmt: str, n: int, *, required: bool = True):
    if not ole.exists(stream):
        if required:
            raise ValueError(f"{path}: no {stream} stream; a Zeiss .txrm gives ImageInfo/NoOfImages, ImageWidth, "
                             "ImageHeight, DataType, PixelSize, Angles and the images ImageData1/Image1...")
        return None
    raw = ole.openstream(stream).read()
    size = struct.calcsize(f"<{n}{fmt}")
    if len(raw) < size:
        raise ValueError(f"{path}: {stream} holds {len(raw)} bytes; {n} value(s) of {struct.calcsize(fmt)} bytes "
                         f"need {size}")
    return struct.unpack(f"<{n}{fmt}", raw[:size])


def open_scan(path: Path) -> Scan:
    """The projections, flat, implied dark, angles and geometry of a Zeiss ``.txrm`` (headers only).

    Raises
    ------
    ValueError
        One line naming the file and the missing or wrong stream.
    """
    import olefile

    if not olefile.isOleFile(str(path)):
        raise ValueError(f"{path}: not an OLE compound file; format 'zeiss' reads Xradia .txrm and .txm files")
    with olefile.OleFileIO(str(path)) as ole:
        (n,) = _values(ole, path, "ImageInfo/NoOfImages", "I", 1)
        (n_cols,) = _values(ole, path, "ImageInfo/ImageWidth", "I", 1)
        (n_rows,) = _values(ole, path, "ImageInfo/ImageHeight", "I", 1)
        (code,) = _values(ole, path, "ImageInfo/DataType", "I", 1)
        if code not in DATA_TYPES:
            raise ValueError(f"{path}: ImageInfo/DataType = {code}; accepted: 5 (uint16) or 10 (float32)")
        (pixel_um,) = _values(ole, path, "ImageInfo/PixelSize", "f", 1)
        if not pixel_um > 0:
            raise ValueError(f"{path}: ImageInfo/PixelSize = {pixel_um:g}; a pixel size in µm must be positive")
        angles = np.asarray(_values(ole, path, "ImageInfo/Angles", "f", n), dtype=np.float64)
        mode = _values(ole, path, "ImageInfo/AcquisitionMode", "i", 1, required=False)
        if mode is not None and mode[0] != 0:
            raise ValueError(f"{path}: ImageInfo/AcquisitionMode = {mode[0]}: a reconstructed volume, not "
                             "projections; format 'zeiss' reads projections (AcquisitionMode 0)")
        if not ole.exists(image_stream(0)) or not ole.exists(image_stream(n - 1)):
            missing = image_stream(0) if not ole.exists(image_stream(0)) else image_stream(n - 1)
            raise ValueError(f"{path}: no {missing} stream for NoOfImages = {n}; one ImageData*/Image* per image")
        nbytes = ole.get_size(image_stream(0))
        need = n_rows * n_cols * DATA_TYPES[code].itemsize
        if nbytes < need:
            raise ValueError(f"{path}: {image_stream(0)} holds {nbytes} bytes; ImageWidth x ImageHeight = "
                             f"{n_cols}x{n_rows} of DataType {code} need {need}")
        geometry_code = _values(ole, path, "ImageInfo/XrayGeometry", "i", 1, required=False)
        sod = _values(ole, path, "ImageInfo/StoRADistance", "f", n, required=False)
        odd = _values(ole, path, "ImageInfo/DtoRADistance", "f", n, required=False)
        flat = None
        if ole.exists("ReferenceData/Image"):
            ref_code = _values(ole, path, "ReferenceData/DataType", "I", 1, required=False)
            ref_code = code if ref_code is None else ref_code[0]
            if ref_code not in DATA_TYPES:
                raise ValueError(f"{path}: ReferenceData/DataType = {ref_code}; accepted: 5 (uint16) or 10 (float32)")
            raw = ole.openstream("ReferenceData/Image").read()
            flat = np.frombuffer(raw, DATA_TYPES[ref_code], count=n_rows * n_cols).reshape(1, n_rows, n_cols)
        shifts = [_values(ole, path, f"alignment/{axis}-shifts", "f", n, required=False) for axis in "xy"]
    dtype = DATA_TYPES[code]
    proj = Source(str(path), (n, n_rows, n_cols), dtype, read_images,
                  (str(path), n_rows, n_cols, dtype.str))
    pixel_mm = pixel_um / 1000
    cone = (geometry_code[0] == 1) if geometry_code is not None else (
        sod is not None and odd is not None and 0 < abs(sod[0]) < PARALLEL_BEYOND_MM)
    geometry: dict = {"type": "parallel", "pixel_pitch_mm": (pixel_mm, pixel_mm), "voxel_size_mm": pixel_mm}
    if cone:
        if sod is None or odd is None or not (math.isfinite(sod[0]) and math.isfinite(odd[0]) and sod[0]):
            raise ValueError(f"{path}: ImageInfo/XrayGeometry = 1 (cone) but no finite ImageInfo/StoRADistance "
                             "and DtoRADistance (mm)")
        r, d = abs(sod[0]), abs(odd[0])
        mag = (r + d) / r  # PixelSize is at the object; the detector's pitch is M times larger (as CIL)
        geometry.update(type="cone", source_origin_mm=r, origin_detector_mm=d,
                        pixel_pitch_mm=(pixel_mm * mag, pixel_mm * mag))
    # Orientation: CIL's ZEISSDataReader takes Zeiss's angles as they are in CIL's convention (CIL #829
    # and #830 removed the sign flip it had) with CIL's default panel origin "bottom-left" (no flip);
    # CIL negates its angles on the way to ASTRA. So Zeiss's angles turn against ASTRA's and ctflow's.
    geometry.update(rotation="cw", flip_cols=False, flip_rows=False)
    if flat is not None:
        flats = Source(f"{path}:ReferenceData/Image", flat.shape, flat.dtype, _given, (flat,))
    else:
        flats = None
    darks = constant(f"{path}: dark 0", 0, dtype, (n_rows, n_cols))
    scanner = {"maker": "Zeiss", "txrm": str(path), "pixel_size_um": pixel_um,
               "darks": "synthesised: 0 everywhere (a .txrm stores no dark image)"}
    moved = [float(np.max(np.abs(s))) for s in shifts if s is not None]
    if moved and max(moved) > 0:
        scanner["alignment_shifts"] = f"present (up to {max(moved):g} px), not applied"
    return Scan(proj, flats, darks, angles, "deg", geometry, scanner)


def _given(array: np.ndarray, a0: int, a1: int) -> np.ndarray:
    return np.asarray(array[a0:a1])
