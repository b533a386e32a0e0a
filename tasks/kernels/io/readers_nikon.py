"""Nikon (X-Tek) cone-beam scans: the ``.xtekct`` INI file and its TIFF projections.

Fields read (lengths in mm): ``SrcToObject``, ``SrcToDetector``,
``DetectorPixelsX/Y``, ``DetectorPixelSizeX/Y``, ``InitialAngle`` and
``AngularStep`` (degrees), ``Projections``, ``DetectorOffsetX/Y`` (mm at the
detector), ``ObjectOffsetX`` (mm at the object) or, in older files,
``CentreOfRotationTop/Bottom`` (mm at the detector), ``WhiteLevel`` and
``InputFolderName`` (the TIFFs' folder, beside the file; empty: the file's own).
The angles are ``InitialAngle + i * AngularStep``; like CIL, the ``.ang`` and
``_ctdata.txt`` files are not read. Nikon stores no flat or dark images:
the flat is ``WhiteLevel`` and the dark 0 everywhere, and the scanner record
says so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .readers import TIFF_SUFFIXES, Scan, constant, ini_value, open_tiff, read_ini, resolve

__all__ = ["open_scan"]

#: what a number field accepts, for the messages
NUMBER, COUNT = "a number", "a whole number"


def _count(text: str) -> int:
    return int(float(text)) if float(text).is_integer() else int(text)


def open_scan(path: Path) -> Scan:
    """The TIFF projections, the implied flat and dark, the angles and the cone-beam geometry of a ``.xtekct``.

    Raises
    ------
    ValueError
        One line naming the file and the field that is missing or wrong.
    """
    cfg = read_ini(path, what="Nikon .xtekct")

    def num(key, **kw):
        return ini_value(cfg, path, key, float, accepted=NUMBER, **kw)

    n = ini_value(cfg, path, "Projections", _count, accepted=COUNT)
    n_cols = ini_value(cfg, path, "DetectorPixelsX", _count, accepted=COUNT)
    n_rows = ini_value(cfg, path, "DetectorPixelsY", _count, accepted=COUNT)
    pitch_x, pitch_y = num("DetectorPixelSizeX"), num("DetectorPixelSizeY")
    sod, sdd = num("SrcToObject"), num("SrcToDetector")
    if not 0 < sod < sdd:
        raise ValueError(f"{path}: SrcToObject = {sod:g} and SrcToDetector = {sdd:g} mm; the object must lie "
                         "between the source and the detector (0 < SrcToObject < SrcToDetector)")
    for key, value in (("DetectorPixelSizeX", pitch_x), ("DetectorPixelSizeY", pitch_y)):
        if value <= 0:
            raise ValueError(f"{path}: {key} = {value:g}; a pixel size in mm must be positive")
    initial, step = num("InitialAngle", default=0.0), num("AngularStep")
    white = num("WhiteLevel")
    offset_x, offset_y = num("DetectorOffsetX", default=0.0), num("DetectorOffsetY", default=0.0)
    mag = sdd / sod
    object_offset = num("ObjectOffsetX", default=None)
    if object_offset is None:  # the older files' axis, in mm at the detector (CIL's NikonDataReader likewise)
        top, bottom = num("CentreOfRotationTop", default=0.0), num("CentreOfRotationBottom", default=0.0)
        object_offset = 0.5 * (top + bottom) / mag
    folder = ini_value(cfg, path, "InputFolderName", str, default="", accepted="a folder name")
    tiffs = resolve(folder or ".", Path(path).parent, what="Nikon projections (InputFolderName)",
                    suffixes=TIFF_SUFFIXES)
    label = str(tiffs[0].parent)
    proj = open_tiff(tiffs, label)
    proj.check("projections")
    if proj.shape[0] != n:
        raise ValueError(f"{label}: {proj.shape[0]} TIFF projections, but {path.name} says Projections = {n}; "
                         "the folder (InputFolderName) must hold one TIFF per projection")
    if proj.shape[1:] != (n_rows, n_cols):
        raise ValueError(f"{tiffs[0]}: the projections are {proj.shape[1]}x{proj.shape[2]} pixels, but "
                         f"{path.name} says DetectorPixelsY x DetectorPixelsX = {n_rows}x{n_cols}")
    # Orientation, as CIL's NikonDataReader (cil/io/NikonDataReader.py) sets it: its angles are
    # -(InitialAngle + i * AngularStep) + 180 in CIL's convention, whose angles CIL negates on the way to
    # ASTRA (plugins/astra/utilities/convert_geometry_to_astra_vec_3D.py rotates by -theta); so Nikon's
    # own angles turn as ASTRA's and ctflow's (ccw; the constant 180 only turns the slice). Its panel
    # origin is "top-right" (``fliplr`` reverses the columns to "top-left"): the columns run against
    # ASTRA's detector axis, and the rows downwards where ctflow's rows run up z. So flip both axes
    # (together, a half turn of the image: no mirror).
    mid_col, mid_row = (n_cols - 1) / 2, (n_rows - 1) / 2
    # the axis projects to u = -ObjectOffsetX * M and the detector's centre sits at u = -DetectorOffsetX
    # (CIL: rotation_axis_position [-ObjectOffsetX, 0, 0], detector_position [-DetectorOffsetX, ..]),
    # with columns counted against u; the central ray meets v = 0 with the detector's centre at
    # v = DetectorOffsetY and rows counted downwards
    geometry = {"type": "cone", "pixel_pitch_mm": (pitch_y, pitch_x), "source_origin_mm": sod,
                "origin_detector_mm": sdd - sod,
                "center_col": mid_col + (object_offset * mag - offset_x) / pitch_x,
                "center_row": mid_row + offset_y / pitch_y,
                "rotation": "ccw", "flip_cols": True, "flip_rows": True}
    dark_dtype = proj.dtype
    flat_dtype = (proj.dtype if proj.dtype.kind in "ui" and float(white).is_integer()
                  and 0 <= white <= np.iinfo(proj.dtype).max else np.dtype(np.float32))
    flats = constant(f"{path}: WhiteLevel", white, flat_dtype, (n_rows, n_cols))
    darks = constant(f"{path}: dark 0", 0, dark_dtype, (n_rows, n_cols))
    scanner = {"maker": "Nikon", "xtekct": str(path), "white_level": white,
               "flats": f"synthesised: WhiteLevel = {white:g} everywhere (Nikon stores no flat images)",
               "darks": "synthesised: 0 everywhere (Nikon stores no dark images)",
               "detector_offset_mm": [offset_x, offset_y], "object_offset_x_mm": object_offset,
               "angles": f"InitialAngle + i * AngularStep = {initial:g} + i * {step:g} deg"}
    if offset_x:
        scanner["note"] = ("ctflow's cone beam puts the central ray on the axis' column: a detector offset "
                           "(DetectorOffsetX) is taken into the centre, not modelled apart")
    angles = initial + step * np.arange(n, dtype=np.float64)
    return Scan(proj, flats, darks, angles, "deg", geometry, scanner)
