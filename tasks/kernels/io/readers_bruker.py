"""Bruker SkyScan scans: the acquisition ``.log`` (INI) and its TIFF projections.

Fields read: ``Object to Source (mm)``, ``Camera to Source (mm)``, ``Image
Pixel Size (um)`` (at the object), ``Rotation Step (deg)``, ``Number of
Files``, ``Depth (bits)``, ``Use 360 Rotation``, ``Filename Prefix``, and where
present ``Number of Rows``/``Columns``, ``Optical Axis (line)`` (the row that
the central ray meets) and ``Flat Field Correction``. The projections are the
TIFFs ``<prefix><digits>.tif`` beside the log. The centre of rotation is not
in the log. SkyScan projections usually come flat-corrected (``Flat Field
Correction=ON``, the default here): then the flat is the dtype's largest
value and the dark 0, and the scanner record says so. Beyond 10 m from the
source the log's beam is parallel (the log's own rule).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .readers import (
    PARALLEL_BEYOND_MM,
    TIFF_SUFFIXES,
    Scan,
    constant,
    ini_value,
    open_tiff,
    read_ini,
)

__all__ = ["open_scan"]

YES, NO = ("yes", "on", "true", "1"), ("no", "off", "false", "0")


def _count(text: str) -> int:
    return int(float(text)) if float(text).is_integer() else int(text)


def _flag(text: str) -> bool:
    if text.lower() in YES:
        return True
    if text.lower() in NO:
        return False
    raise ValueError(text)


def open_scan(path: Path) -> Scan:
    """The projections, implied flat and dark, angles and geometry of a SkyScan ``.log``.

    Raises
    ------
    ValueError
        One line naming the file and the field that is missing or wrong.
    """
    cfg = read_ini(path, what="Bruker SkyScan .log")

    def num(key, **kw):
        return ini_value(cfg, path, key, float, accepted="a number", **kw)

    n = ini_value(cfg, path, "Number of Files", _count, accepted="a whole number")
    prefix = ini_value(cfg, path, "Filename Prefix", str, accepted="the projections' file name prefix")
    voxel_um = num("Image Pixel Size (um)")
    step = num("Rotation Step (deg)")
    sod = num("Object to Source (mm)")
    sdd = num("Camera to Source (mm)", default=None)
    depth = ini_value(cfg, path, "Depth (bits)", _count, default=None, accepted="a whole number of bits")
    full_turn = ini_value(cfg, path, "Use 360 Rotation", _flag, default=False, accepted="YES or NO")
    corrected = ini_value(cfg, path, "Flat Field Correction", _flag, default=True, accepted="ON or OFF")
    optical_axis = num("Optical Axis (line)", default=None)
    if voxel_um <= 0 or step <= 0:
        bad = "Image Pixel Size (um)" if voxel_um <= 0 else "Rotation Step (deg)"
        raise ValueError(f"{path}: {bad} = {voxel_um if voxel_um <= 0 else step:g}; it must be positive")
    pattern = re.compile(re.escape(prefix) + r"\d+$", re.IGNORECASE)
    folder = Path(path).parent
    tiffs = sorted((f for f in folder.iterdir() if f.is_file() and f.suffix.lower() in TIFF_SUFFIXES
                    and pattern.match(f.stem)), key=lambda f: int(re.findall(r"\d+$", f.stem)[0]))
    if len(tiffs) != n:
        raise ValueError(f"{folder}: {len(tiffs)} TIFF files named {prefix}<digits>.tif, but {path.name} says "
                         f"Number of Files = {n}; the folder must hold one TIFF per projection (BMP is not read)")
    proj = open_tiff(tiffs, str(folder))
    proj.check("projections")
    for key, want in (("Number of Rows", proj.shape[1]), ("Number of Columns", proj.shape[2])):
        given = ini_value(cfg, path, key, _count, default=None, accepted="a whole number")
        if given is not None and given != want:
            raise ValueError(f"{tiffs[0]}: {want} {key.split()[-1].lower()} but {path.name} says {key} = {given}")
    voxel_mm = voxel_um / 1000
    geometry: dict = {"type": "parallel", "pixel_pitch_mm": (voxel_mm, voxel_mm), "voxel_size_mm": voxel_mm}
    if 0 < sod < PARALLEL_BEYOND_MM:
        if sdd is None or not sdd > sod:
            raise ValueError(f"{path}: Object to Source (mm) = {sod:g} needs Camera to Source (mm) beyond it; "
                             f"found {sdd}")
        mag = sdd / sod  # the image pixel is at the object: the detector's (binned) pitch is M times larger
        geometry.update(type="cone", source_origin_mm=sod, origin_detector_mm=sdd - sod,
                        pixel_pitch_mm=(voxel_mm * mag, voxel_mm * mag))
    if optical_axis is not None:
        geometry["center_row"] = optical_axis
    # No peer reader states SkyScan's direction of rotation: the file's angles are taken as ctflow's
    # (ccw, no flip); give geometry.rotation or flip_cols in the workflow where a scan shows otherwise.
    scanner = {"maker": "Bruker", "log": str(path), "use_360_rotation": full_turn, "depth_bits": depth,
               "flat_field_corrected": corrected}
    flats = darks = None
    if corrected:
        top = float(np.iinfo(proj.dtype).max) if proj.dtype.kind in "ui" else 1.0
        flats = constant(f"{path}: flat {top:g}", top, proj.dtype, proj.shape[1:])
        darks = constant(f"{path}: dark 0", 0, proj.dtype, proj.shape[1:])
        scanner["flats"] = (f"synthesised: {top:g} everywhere, the largest {proj.dtype.name} (the projections "
                            "are flat-corrected)")
        scanner["darks"] = "synthesised: 0 everywhere (the projections are flat-corrected)"
    angles = step * np.arange(n, dtype=np.float64)
    return Scan(proj, flats, darks, angles, "deg", geometry, scanner)
