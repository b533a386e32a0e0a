"""``load``: real projection data (kind ``zarr/scan``) or reconstructed volumes (``zarr/volume``).

Formats (``format =``):

``tiff``
    a projection stack: a multi-page TIFF file, a folder of TIFF files, or a
    glob pattern (files in natural order), read through tifffile's zarr
    interface a block of angles at a time, never whole in memory. ``flats``
    and ``darks`` are given the same way.
``dxchange``
    HDF5 in the DXchange layout of beamlines and TomoBank: ``/exchange/data``,
    ``/exchange/data_white``, ``/exchange/data_dark``, ``/exchange/theta``
    (degrees).
``npy``
    ``.npy`` files (memory-mapped) for projections, flats and darks.
``zarr``
    a zarr group with ``projections``, ``flats``, ``darks`` and (optionally)
    ``angles`` in radians, such as an exported ctflow scan; or a zarr array
    for the projections with ``flats`` and ``darks`` given as paths.
``dicom``
    a reconstructed DICOM series (a folder or glob), sorted by
    ``ImagePositionPatient`` along the slice normal, spacing from
    ``PixelSpacing`` and the slice positions, rescale slope and intercept
    applied (Hounsfield units).
``tiff-volume``
    a reconstructed volume as TIFF slices (a folder, glob or multi-page file),
    with ``spacing_mm = [z, y, x]`` given.
``nxtomo``
    NeXus NXtomo HDF5: the frames picked by ``image_key`` (flats and darks
    interleaved anywhere, alignment frames skipped), angles, pixel sizes,
    distances, the axis' position and half acquisition from the file.
``nikon``
    a Nikon ``.xtekct`` file and its TIFF projections (cone beam); the flat is
    its ``WhiteLevel``, the dark 0.
``zeiss``
    a Zeiss Xradia ``.txrm`` (olefile): images, angles, pixel size, distances
    and the reference image as the flat; the dark is 0.
``bruker``
    a Bruker SkyScan ``.log`` and its TIFF projections; flat-corrected
    projections get the dtype's largest value as the flat and 0 as the dark.
``volume``
    a reconstructed volume in NRRD/NHDR, MetaImage (MHA/MHD) or NIfTI
    (SimpleITK), read a slab at a time, with its spacing and origin (mm); its
    direction matrix is recorded, not applied.

``dicom`` also reads one enhanced (multi-frame) CT file. For the scanners'
formats the file gives the geometry, and what ``geometry`` gives in the
workflow overrides it, field by field.

Conventions. ctflow's projections turn counter-clockwise (``rotation =
"ccw"``, ASTRA's and algotom's convention: a point at (x, y) projects to
column ``x cos θ + y sin θ + center_col``, image row 0 at the largest y) on a
detector stored unmirrored. A scan whose angles turn the other way
(``rotation = "cw"``) or whose detector is stored mirrored (``flip_cols``,
``flip_rows``) is normalised on load: the columns or rows of projections,
flats and darks are reversed (``center_col`` becomes ``n_cols - 1 -
center_col``, and so for rows), and a clockwise scan's angles θ become -θ in
reverse order, with its projections (read lazily), so that they still
increase. Centres are given in the file's own pixel order. The geometry
attribute's ``as_loaded`` says what was done.

Angles (projections only): ``angles = [a0, a1, ...]`` (one per projection),
``[start, stop]`` (count from the data, stop excluded unless ``angles_endpoint``),
a text or ``.npy`` file, or the data itself (DXchange, zarr), in ``angles_unit``
``"deg"`` or ``"rad"``; stored in radians, increasing. The ``geometry`` table has
the ``simulate`` stage's fields. Projections are stored as uint16 when the source
holds unsigned integers of at most 16 bits, else float32. Bad input fails with one
line that names the file, says what is wrong and what would be accepted.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ctflow import Params, StageContext, Task

from ._lazy import lazy_module
from .kernels.io import dicomseries, scanfiles
from .kernels.io.scanfiles import (
    SUFFIX_FORMATS,
    detect_format,
    geometry_attrs,
    normalise,
    out_dtype,
)

readers = lazy_module("ctflow.tasks.kernels.io.readers")
volumes = lazy_module("ctflow.tasks.kernels.io.readers_volume")
enhanced = lazy_module("ctflow.tasks.kernels.io.readers_dicom")

__all__ = ["GEOMETRY_DEFAULTS", "PROJECTION_FORMATS", "SCANNER_FORMATS", "SUFFIX_FORMATS", "VOLUME_FORMATS",
           "GeometryParams", "LoadParams", "describe_file", "detect_format", "fingerprint", "load_dicom",
           "load_enhanced_dicom", "load_projections", "load_tiff_volume", "load_volume", "merged_geometry",
           "normalise", "output_kind", "run", "task"]

VERSION = "2"
#: formats whose file states the scan's geometry (the workflow's ``geometry`` overrides it field by field)
SCANNER_FORMATS = ("nxtomo", "nikon", "zeiss", "bruker")
PROJECTION_FORMATS = ("tiff", "dxchange", "npy", "zarr", *SCANNER_FORMATS)
VOLUME_FORMATS = ("dicom", "tiff-volume", "volume")
Format = Literal["tiff", "dxchange", "npy", "zarr", "nxtomo", "nikon", "zeiss", "bruker", "dicom", "tiff-volume",
                 "volume"]


class GeometryParams(BaseModel):
    """The scan geometry of loaded projections (lengths in mm).

    A field left out (None) takes the scanner file's value where the format's
    file gives one, else the default that its description names.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    type: Literal["parallel", "fan", "cone"] | None = Field(None, description="default parallel")
    pixel_pitch_mm: tuple[float, float] | None = Field(None, description="detector [row, col] pitch; default [1, 1]")
    source_origin_mm: float | None = Field(None, gt=0, description="fan, cone: source to rotation axis, mm")
    origin_detector_mm: float | None = Field(None, ge=0, description="fan, cone: rotation axis to detector, mm")
    center_col: float | None = Field(None, description="default (n_cols - 1) / 2")
    center_row: float | None = Field(None, description="default (n_rows - 1) / 2")
    voxel_size_mm: float | None = Field(None, gt=0, description="default: column pitch / magnification")
    volume_shape: tuple[int, int, int] | None = Field(None, description="the volume [z, y, x] that the reconstruct "
                                                      "stage makes when it is given no shape; default "
                                                      "[n_rows, n_cols, n_cols]")
    rotation: Literal["ccw", "cw"] | None = Field(None, description="the way increasing angles turn the sample, "
                                                  "seen from the detector's top: ccw (ctflow's, ASTRA's; default) "
                                                  "or cw")
    flip_cols: bool | None = Field(None, description="the detector's columns are stored mirrored; default false")
    flip_rows: bool | None = Field(None, description="the detector's rows are stored mirrored; default false")
    half_acquisition: bool | None = Field(None, description="a 360-degree scan with the axis near one edge")

    def missing_distances(self) -> str | None:
        """Why a fan- or cone-beam geometry is incomplete, or None."""
        if self.type not in (None, "parallel") and (self.source_origin_mm is None or self.origin_detector_mm is None):
            return f"a {self.type}-beam geometry needs source_origin_mm and origin_detector_mm"
        return None


class LoadParams(Params):
    """Where the data are and how to read them; paths are relative to the workflow file."""

    format: Format = Field(description="what the files are: projections (tiff, dxchange, npy, zarr, nxtomo, nikon, "
                           "zeiss, bruker) or a reconstructed volume (dicom, tiff-volume, volume: NRRD, MetaImage, "
                           "NIfTI)")
    path: str = Field(min_length=1, description="a file, a folder or a glob pattern")
    flats: str | None = Field(None, description="flat fields: a file, folder or glob")
    darks: str | None = Field(None, description="dark fields: a file, folder or glob")
    angles: list[float] | str | None = Field(None, description="a list, [start, stop], or a file")
    angles_unit: Literal["deg", "rad"] = Field("deg", description="the unit of angles given in the workflow or "
                                               "in an angles file")
    angles_endpoint: bool = Field(False, description="angles = [start, stop]: the last projection is at stop")
    geometry: GeometryParams = Field(GeometryParams(), description="the scan geometry; what is left out comes from "
                                     "the scanner's file where it has one")
    spacing_mm: tuple[float, float, float] | None = Field(None, description="voxel [z, y, x] in mm (tiff-volume; "
                                                          "volume: overrides the file's)")
    units: str | None = Field(None, description="the volume's units (DICOM: HU)")
    scanner: dict[str, Any] = Field(default_factory=dict, description="facts about the scanner, stored as given")

    @field_validator("path", "flats", "darks")
    @classmethod
    def _absolute_paths_exist(cls, v: str | None) -> str | None:
        # relative paths are checked when the stage runs, against the workflow's folder
        if v is not None and os.path.isabs(v) and not readers.has_magic(v) and not os.path.exists(v):
            raise ValueError(f"{v}: no such file or folder")
        return v

    @model_validator(mode="after")
    def _fits_the_format(self):
        if self.format in VOLUME_FORMATS:
            if self.flats or self.darks or self.angles is not None:
                raise ValueError(f"format {self.format!r} loads a reconstructed volume; it takes no flats, darks or angles")
            if self.format == "tiff-volume" and self.spacing_mm is None:
                raise ValueError("format 'tiff-volume' needs spacing_mm = [z, y, x] in mm")
        elif self.format in ("tiff", "npy") and (self.flats is None or self.darks is None):
            raise ValueError(f"format {self.format!r} needs flats and darks (files, folders or glob patterns)")
        if self.format not in SCANNER_FORMATS and (why := self.geometry.missing_distances()):
            raise ValueError(why)
        if isinstance(self.angles, list) and len(self.angles) < 2:
            raise ValueError("angles: give one angle per projection, or [start, stop]")
        return self


def output_kind(params: LoadParams) -> str:
    return "zarr/volume" if params.format in VOLUME_FORMATS else "zarr/scan"



# ---------------------------------------------------------------- files


def fingerprint(params: LoadParams, workflow_dir) -> dict:
    """Path, size and mtime of every input file (stat only, never content)."""
    base = Path(workflow_dir)
    out = {}
    for slot in ("path", "flats", "darks") + (("angles",) if isinstance(params.angles, str) else ()):
        spec = getattr(params, slot)
        if spec is None:
            continue
        try:
            files = readers.resolve(spec, base, what=slot)
        except (FileNotFoundError, OSError):
            out[slot] = ["missing", spec]
            continue
        stats = []
        for f in files:
            walk = [f] if f.is_file() else sorted(q for q in f.rglob("*") if q.is_file())
            for q in walk:
                st = q.stat()
                stats.append([str(q), st.st_size, st.st_mtime_ns])
        out[slot] = stats
    if params.format in ("nikon", "bruker") and "path" in out and out["path"][0] != "missing":
        folder = scanfiles.companion_folder(params.format, Path(out["path"][0][0]))
        out["projections"] = ([[str(q), q.stat().st_size, q.stat().st_mtime_ns]
                               for q in sorted(folder.iterdir()) if q.is_file()] if folder.is_dir()
                              else ["missing", str(folder)])
    return out


# ---------------------------------------------------------------- the stage

#: what a geometry field is where neither the workflow nor the file says
GEOMETRY_DEFAULTS = {"type": "parallel", "pixel_pitch_mm": (1.0, 1.0), "rotation": "ccw", "flip_cols": False,
                     "flip_rows": False}


def merged_geometry(params: LoadParams, from_file: dict, label: str) -> GeometryParams:
    """The file's geometry with the fields that the workflow gives put over it.

    Raises
    ------
    ValueError
        Naming ``label`` (the file) where the result is incomplete or invalid.
    """
    given = params.geometry.model_dump(exclude_none=True)
    stated = {k: v for k, v in from_file.items() if v is not None}
    try:
        g = GeometryParams(**{**GEOMETRY_DEFAULTS, **stated, **given})
    except ValidationError as e:
        err = e.errors()[0]
        raise ValueError(f"{label}: geometry.{'.'.join(map(str, err['loc']))}: {err['msg']}") from e
    if why := g.missing_distances():
        raise ValueError(f"{label}: {why}; give them in geometry (mm)")
    return g


def load_projections(ctx: StageContext) -> dict:
    p: LoadParams = ctx.params
    base = Path(ctx.workflow_dir)
    scan = scanfiles.open_scan(p.format, p.path, p.flats, p.darks, base, angles_given=p.angles is not None)
    proj, flats, darks = scan.projections, scan.flats, scan.darks
    n_angles, n_rows, n_cols = proj.shape
    for s, what in ((flats, "flats"), (darks, "darks")):
        if s.shape[1:] != proj.shape[1:]:
            raise ValueError(f"{s.label}: {what} are {s.shape[1]}x{s.shape[2]} pixels but the projections "
                             f"({proj.label}) are {n_rows}x{n_cols}; {what} must match the projections' rows and columns")
    g = merged_geometry(p, scan.geometry, proj.label)
    theta = scanfiles.read_angles(p.angles, p.angles_unit, p.angles_endpoint, base, n_angles, proj.label,
                                  scan.angles, scan.angles_unit)
    row_chunk = max(1, min(ctx.chunks[0], n_rows))
    dtype = out_dtype(proj.dtype)
    block = max(1, min(n_angles, (64 << 20) // max(1, n_rows * n_cols * proj.dtype.itemsize)))
    stack, flat_images, dark_images, theta, center_col, center_row = normalise(
        proj.dask(block), flats.read(), darks.read(), theta, g, n_rows=n_rows, n_cols=n_cols)
    ctx.write_array("flats", flat_images.astype(out_dtype(flats.dtype)), chunks=(flats.shape[0], row_chunk, n_cols))
    ctx.write_array("darks", dark_images.astype(out_dtype(darks.dtype)), chunks=(darks.shape[0], row_chunk, n_cols))
    ctx.write_array("angles", theta, chunks=(n_angles,), attrs={"units": "rad"})
    ctx.write_array("projections", stack, dtype=dtype, chunks=(n_angles, row_chunk, n_cols), main=True,
                    attrs={"units": "counts", "axes": ["angle", "row", "col"]})
    group = ctx.group()
    geometry = geometry_attrs(g, n_angles, n_rows, n_cols, theta, center_col=center_col, center_row=center_row)
    geometry["as_loaded"] = {"rotation": g.rotation, "flip_cols": g.flip_cols, "flip_rows": g.flip_rows,
                             "center_col": g.center_col, "center_row": g.center_row}
    group.attrs["geometry"] = geometry
    group.attrs["scanner"] = {"simulated": False, "source_format": p.format, "source": proj.label, **scan.scanner,
                              **p.scanner}
    return {"n_angles": n_angles, "n_rows": n_rows, "n_cols": n_cols, "source_dtype": proj.dtype.name,
            "as_loaded": geometry["as_loaded"]}


# ---------------------------------------------------------------- volumes


def load_dicom(ctx: StageContext) -> dict:
    p: LoadParams = ctx.params
    files = readers.resolve(p.path, Path(ctx.workflow_dir), what="DICOM series")
    return _write_dicom(ctx, *dicomseries.open_dicom(files))


def load_enhanced_dicom(ctx: StageContext, path: Path, header) -> dict:
    """One enhanced CT file: frames sorted along the slice normal, rescaled to HU, a slab at a time."""
    return _write_dicom(ctx, *dicomseries.open_enhanced(path, header))


def _write_dicom(ctx: StageContext, src, scale: list, translation: list, source: dict, summary: dict) -> dict:
    units = ctx.params.units or "HU"
    ctx.write_array("volume", src.dask(max(1, ctx.chunks[0])), dtype=np.float32, main=True,
                    image={"axes": ("z", "y", "x"), "scale": scale, "translation": translation},
                    attrs={"units": units})
    ctx.group().attrs["units"] = units
    ctx.group().attrs["source"] = source
    return summary


def load_volume(ctx: StageContext) -> dict:
    """NRRD, MetaImage or NIfTI through SimpleITK: spacing and origin into the image metadata."""
    p: LoadParams = ctx.params
    path = readers.resolve(p.path, Path(ctx.workflow_dir), what="volume file")[0]
    src, geo = volumes.open_volume(path)
    spacing = list(p.spacing_mm) if p.spacing_mm else geo["spacing_mm"]
    ctx.write_array("volume", src.dask(max(1, ctx.chunks[0])), dtype=np.float32, main=True,
                    image={"axes": ("z", "y", "x"), "scale": spacing, "translation": geo["origin_mm"]},
                    attrs={"units": p.units or "", "direction": geo["direction"]})
    group = ctx.group()
    group.attrs["units"] = p.units or ""
    group.attrs["source"] = {"format": "volume", "path": str(path), "dtype": src.dtype.name,
                             "direction": geo["direction"], "direction_applied": False}
    out = {"shape": list(src.shape), "spacing_mm": spacing, "origin_mm": geo["origin_mm"]}
    if not geo["identity"]:
        out["direction"] = ("not the identity: recorded in the volume's attributes, not applied (the array "
                            "keeps the file's index order)")
    return out


def load_tiff_volume(ctx: StageContext) -> dict:
    p: LoadParams = ctx.params
    files = readers.resolve(p.path, Path(ctx.workflow_dir), what="TIFF slices", suffixes=readers.TIFF_SUFFIXES)
    src = readers.open_tiff(files, str(files[0].parent if len(files) > 1 else files[0]))
    src.check("slices")
    ctx.write_array("volume", src.dask(max(1, ctx.chunks[0])), dtype=np.float32, main=True,
                    image={"axes": ("z", "y", "x"), "scale": list(p.spacing_mm)}, attrs={"units": p.units or ""})
    ctx.group().attrs["units"] = p.units or ""
    ctx.group().attrs["source"] = {"format": "tiff-volume", "path": src.label, "dtype": src.dtype.name}
    return {"shape": list(src.shape)}


def run(ctx: StageContext) -> dict:
    fmt = ctx.params.format
    if fmt == "dicom":
        return load_dicom(ctx)
    if fmt == "tiff-volume":
        return load_tiff_volume(ctx)
    if fmt == "volume":
        return load_volume(ctx)
    return load_projections(ctx)


# ---------------------------------------------------------------- ctflow init --from FILE


def describe_file(path, folder) -> dict | None:
    """A workflow's stages for the scan or volume at ``path``: the load, with the geometry the file gives,
    then (for projections) ``preprocess`` and ``reconstruct``, with ``center = "auto"`` (the reconstruct stage
    finds the axis of every beam; the file's centre is written in the geometry to compare).

    Paths are written relative to ``folder``, where the workflow file goes. Returns None for a file that
    no load format reads; raises ValueError (one line) for a file of a known format that is bad.
    """
    path, folder = Path(path).resolve(), Path(folder).resolve()
    fmt = detect_format(path)
    if fmt is None:
        return None
    rel = os.path.relpath(path, folder)
    scan: dict[str, Any] = {"task": "load", "format": fmt, "path": rel}
    if fmt in VOLUME_FORMATS:
        if fmt == "volume":
            volumes.open_volume(path)  # the header must read
        elif path.is_file() and not enhanced.is_enhanced(enhanced.read_header(path)):
            scan["path"] = os.path.relpath(path.parent, folder)  # one slice of a series: the series' folder
        return {"description": f"{path.name}: a reconstructed volume ({fmt})", "stages": {"volume": scan}}
    geometry: dict[str, Any] = {"type": "parallel"}
    if fmt in SCANNER_FORMATS:
        found = scanfiles.SCANNER_READERS[fmt].open_scan(path)
        geometry = {k: (list(v) if isinstance(v, tuple) else v) for k, v in found.geometry.items() if v is not None}
        geometry = GeometryParams(**geometry).model_dump(exclude_none=True, mode="json")
    scan["geometry"] = geometry
    beam = geometry.get("type", "parallel")
    recon: dict[str, Any] = {"task": "reconstruct", "input": "prep", "algorithm": "fdk" if beam == "cone" else "fbp",
                             "center": "auto"}
    maker = {"nxtomo": "an NXtomo", "nikon": "a Nikon", "zeiss": "a Zeiss", "bruker": "a Bruker SkyScan",
             "dxchange": "a DXchange"}[fmt]
    return {"description": f"{path.name}: {maker} scan",
            "stages": {"scan": scan, "prep": {"task": "preprocess", "input": "scan"}, "recon": recon}}


task = Task(
    name="load",
    version=VERSION,
    params=LoadParams,
    output=output_kind,
    run=run,
    libraries=("numpy", "tifffile", "h5py", "pydicom", "SimpleITK", "olefile"),
    fingerprint=fingerprint,
    describe_file=describe_file,
    description="projections or a reconstructed volume from TIFF, DXchange HDF5, .npy, zarr, NXtomo, Nikon, "
                "Zeiss, Bruker, DICOM, NRRD, MetaImage or NIfTI",
)
