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

Angles (projections only) come from ``angles = [a0, a1, ...]`` (one per
projection), ``angles = [start, stop]`` (the count taken from the data, stop
excluded unless ``angles_endpoint = true``), a text or ``.npy`` file, or the
data itself (DXchange, zarr); ``angles_unit`` is ``"deg"`` (default) or
``"rad"``. They are stored in radians and must increase. The geometry is given
in the workflow (``geometry = {type = "parallel", pixel_pitch_mm = [..], ...}``)
and stored in the group's ``geometry`` attribute with the same fields as the
``simulate`` stage's.

Projections are stored as uint16 when the source holds unsigned integers of
at most 16 bits, else as float32. Bad input fails with one line that names the
file, says what is wrong and what would be accepted.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ctflow import Params, StageContext, Task

from ._lazy import lazy_module

readers = lazy_module("ctflow.tasks.kernels.readers")

VERSION = "1"
PROJECTION_FORMATS = ("tiff", "dxchange", "npy", "zarr")
VOLUME_FORMATS = ("dicom", "tiff-volume")


class GeometryParams(BaseModel):
    """The scan geometry of loaded projections (lengths in mm)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    type: Literal["parallel", "fan", "cone"] = "parallel"
    pixel_pitch_mm: tuple[float, float] = Field((1.0, 1.0), description="detector [row, col] pitch")
    source_origin_mm: float | None = Field(None, gt=0)
    origin_detector_mm: float | None = Field(None, ge=0)
    center_col: float | None = Field(None, description="default (n_cols - 1) / 2")
    center_row: float | None = Field(None, description="default (n_rows - 1) / 2")
    voxel_size_mm: float | None = Field(None, gt=0, description="default: column pitch / magnification")
    volume_shape: tuple[int, int, int] | None = None

    @model_validator(mode="after")
    def _distances(self):
        if self.type != "parallel" and (self.source_origin_mm is None or self.origin_detector_mm is None):
            raise ValueError(f"a {self.type}-beam geometry needs source_origin_mm and origin_detector_mm")
        return self


class LoadParams(Params):
    """Where the data are and how to read them; paths are relative to the workflow file."""

    format: Literal["tiff", "dxchange", "npy", "zarr", "dicom", "tiff-volume"]
    path: str = Field(min_length=1, description="a file, a folder or a glob pattern")
    flats: str | None = Field(None, description="flat fields: a file, folder or glob")
    darks: str | None = Field(None, description="dark fields: a file, folder or glob")
    angles: list[float] | str | None = Field(None, description="a list, [start, stop], or a file")
    angles_unit: Literal["deg", "rad"] = "deg"
    angles_endpoint: bool = False
    geometry: GeometryParams = GeometryParams()
    spacing_mm: tuple[float, float, float] | None = Field(None, description="tiff-volume: voxel [z, y, x] in mm")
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
    return out


# ---------------------------------------------------------------- angles


def _angles(params: LoadParams, base: Path, n: int, label: str, from_data: np.ndarray | None,
            data_unit: str = "deg") -> np.ndarray:
    spec = params.angles
    unit = params.angles_unit
    source = "angles"
    if spec is None:
        if from_data is None:
            raise ValueError(f"{label}: no angles; give angles = [start, stop], a list, or a file")
        values, unit, source = np.asarray(from_data, dtype=np.float64).ravel(), data_unit, label
    elif isinstance(spec, str):
        path = readers.resolve(spec, base, what="angles")[0]
        source = str(path)
        try:
            values = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, ndmin=1)
        except (ValueError, OSError) as e:
            raise ValueError(f"{path}: not a readable angles file ({e}); accepted: numbers, one a line, or .npy") from e
        values = np.asarray(values, dtype=np.float64).ravel()
    elif len(spec) == 2 and n != 2:
        start, stop = spec
        values = np.linspace(start, stop, n, endpoint=params.angles_endpoint)
    else:
        values = np.asarray(spec, dtype=np.float64)
    if values.size != n:
        raise ValueError(f"{source}: {values.size} angles for the {n} projections in {label}; "
                         "give one angle per projection, or angles = [start, stop]")
    steps = np.diff(values)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        raise ValueError(f"{source}: angles must increase; angle {i + 1} ({values[i + 1]:g}) is not above "
                         f"angle {i} ({values[i]:g})")
    return np.deg2rad(values) if unit == "deg" else values


# ---------------------------------------------------------------- the stage


def _geometry(params: LoadParams, n_angles: int, n_rows: int, n_cols: int, theta: np.ndarray) -> dict:
    g = params.geometry
    mag = 1.0 if g.type == "parallel" else (g.source_origin_mm + g.origin_detector_mm) / g.source_origin_mm
    voxel = g.voxel_size_mm or g.pixel_pitch_mm[1] / mag
    step = float(np.median(np.diff(theta))) if n_angles > 1 else 0.0
    arc = math.degrees(theta[-1] - theta[0] + step)
    out = {"type": g.type, "n_angles": n_angles, "n_rows": n_rows, "n_cols": n_cols,
           "pixel_pitch_mm": list(g.pixel_pitch_mm), "source_origin_mm": g.source_origin_mm,
           "origin_detector_mm": g.origin_detector_mm, "magnification": mag,
           "center_col": g.center_col if g.center_col is not None else (n_cols - 1) / 2,
           "center_row": g.center_row if g.center_row is not None else (n_rows - 1) / 2,
           "voxel_size_mm": voxel,
           "volume_shape": list(g.volume_shape) if g.volume_shape else [n_rows, n_cols, n_cols],
           "arc_deg": 360.0 if abs(arc - 360) < 2 else (180.0 if abs(arc - 180) < 2 else arc)}
    if g.type == "cone":
        out["half_cone_deg"] = math.degrees(math.atan(0.5 * n_rows * g.pixel_pitch_mm[0] /
                                                      (g.source_origin_mm + g.origin_detector_mm)))
    return out


def _projection_sources(p: LoadParams, base: Path):
    if p.format == "dxchange":
        files = readers.resolve(p.path, base, what="DXchange file")
        path = files[0]
        proj = readers.open_h5(path, "/exchange/data")
        flats = (readers.open_h5(path, "/exchange/data_white") if p.flats is None
                 else readers.open_stack("npy", p.flats, base, "flats"))
        darks = (readers.open_h5(path, "/exchange/data_dark") if p.darks is None
                 else readers.open_stack("npy", p.darks, base, "darks"))
        for s, what in ((proj, "projections"), (flats, "flats"), (darks, "darks")):
            s.check(what)
        theta = None
        if p.angles is None:
            import h5py

            with h5py.File(path, "r") as f:
                if "/exchange/theta" not in f:
                    raise ValueError(f"{path}: no /exchange/theta; give angles in the workflow")
                theta = np.asarray(f["/exchange/theta"][...])
        return proj, flats, darks, theta, "deg"
    if p.format == "zarr":
        import zarr

        root = readers.resolve(p.path, base, what="zarr store")[0]
        try:
            node = zarr.open(str(root), mode="r")
        except Exception as e:
            raise ValueError(f"{root}: not a readable zarr store ({type(e).__name__})") from e
        if hasattr(node, "array_keys"):
            names = set(node.array_keys())
            for need in ("projections",) + (() if p.flats else ("flats",)) + (() if p.darks else ("darks",)):
                if need not in names:
                    raise ValueError(f"{root}: the zarr group has no {need!r} array; it has "
                                     f"{', '.join(sorted(names)) or 'none'}")
            proj = readers.open_zarr_array(root, "projections", "projections")
            flats = (readers.open_zarr_array(root, "flats", "flats") if not p.flats
                     else readers.open_stack("zarr", p.flats, base, "flats"))
            darks = (readers.open_zarr_array(root, "darks", "darks") if not p.darks
                     else readers.open_stack("zarr", p.darks, base, "darks"))
            theta = np.asarray(node["angles"][...]) if "angles" in names and p.angles is None else None
        else:
            if not (p.flats and p.darks):
                raise ValueError(f"{root}: a bare zarr array needs flats and darks given as paths")
            proj = readers.open_zarr_array(root, "", "projections")
            flats = readers.open_stack("zarr", p.flats, base, "flats")
            darks, theta = readers.open_stack("zarr", p.darks, base, "darks"), None
        for s, what in ((proj, "projections"), (flats, "flats"), (darks, "darks")):
            s.check(what)
        return proj, flats, darks, theta, "rad"
    proj = readers.open_stack(p.format, p.path, base, "projections")
    flats = readers.open_stack(p.format, p.flats, base, "flats")
    darks = readers.open_stack(p.format, p.darks, base, "darks")
    return proj, flats, darks, None, "deg"


def _out_dtype(dtype: np.dtype) -> np.dtype:
    return np.dtype(np.uint16) if dtype.kind == "u" and dtype.itemsize <= 2 else np.dtype(np.float32)


def load_projections(ctx: StageContext) -> dict:
    p: LoadParams = ctx.params
    base = Path(ctx.workflow_dir)
    proj, flats, darks, theta_data, data_unit = _projection_sources(p, base)
    n_angles, n_rows, n_cols = proj.shape
    for s, what in ((flats, "flats"), (darks, "darks")):
        if s.shape[1:] != proj.shape[1:]:
            raise ValueError(f"{s.label}: {what} are {s.shape[1]}x{s.shape[2]} pixels but the projections "
                             f"({proj.label}) are {n_rows}x{n_cols}; {what} must match the projections' rows and columns")
    theta = _angles(p, base, n_angles, proj.label, theta_data, data_unit)
    row_chunk = max(1, min(ctx.chunks[0], n_rows))
    dtype = _out_dtype(proj.dtype)
    block = max(1, min(n_angles, (64 << 20) // max(1, n_rows * n_cols * proj.dtype.itemsize)))
    ctx.write_array("flats", flats.read().astype(_out_dtype(flats.dtype)), chunks=(flats.shape[0], row_chunk, n_cols))
    ctx.write_array("darks", darks.read().astype(_out_dtype(darks.dtype)), chunks=(darks.shape[0], row_chunk, n_cols))
    ctx.write_array("angles", theta, chunks=(n_angles,), attrs={"units": "rad"})
    ctx.write_array("projections", proj.dask(block), dtype=dtype, chunks=(n_angles, row_chunk, n_cols), main=True,
                    attrs={"units": "counts", "axes": ["angle", "row", "col"]})
    group = ctx.group()
    group.attrs["geometry"] = _geometry(p, n_angles, n_rows, n_cols, theta)
    group.attrs["scanner"] = {"simulated": False, "source_format": p.format, "source": proj.label, **p.scanner}
    return {"n_angles": n_angles, "n_rows": n_rows, "n_cols": n_cols, "source_dtype": proj.dtype.name}


# ---------------------------------------------------------------- volumes


def load_dicom(ctx: StageContext) -> dict:
    p: LoadParams = ctx.params
    files = readers.resolve(p.path, Path(ctx.workflow_dir), what="DICOM series")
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
        steps = np.diff(pos)
        if np.any(steps <= 1e-6):
            i = int(np.argmax(steps <= 1e-6))
            raise ValueError(f"{files[i + 1]}: the slice at {pos[i + 1]:g} mm duplicates {files[i].name}; "
                             "a series has one slice per position")
        dz = float(np.median(steps))
        bad = np.abs(steps - dz) > 0.1 * dz
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(f"{files[i + 1]}: a gap in the series: {steps[i]:g} mm after {files[i].name} where "
                             f"the slices are {dz:g} mm apart; the series must be complete and evenly spaced")
    else:
        dz = float(getattr(heads[0], "SliceThickness", 1.0) or 1.0)
    dy, dx = (float(v) for v in heads[0].PixelSpacing)
    ny, nx = shapes.pop()
    src = readers.Source(str(files[0].parent), (len(files), ny, nx), np.float32, readers.read_dicom,
                         (tuple(map(str, files)),))
    zc = max(1, ctx.chunks[0])
    origin = np.asarray(heads[0].ImagePositionPatient, float)
    ctx.write_array("volume", src.dask(zc), dtype=np.float32, main=True,
                    image={"axes": ("z", "y", "x"), "scale": [dz, dy, dx], "translation": [float(pos[0]), origin[1], origin[0]]},
                    attrs={"units": p.units or "HU"})
    ctx.group().attrs["units"] = p.units or "HU"
    ctx.group().attrs["source"] = {"format": "dicom", "folder": str(files[0].parent), "n_files": len(files),
                                   "series_uid": next(iter(uids)),
                                   "modality": str(getattr(heads[0], "Modality", ""))}
    return {"shape": [len(files), ny, nx], "spacing_mm": [dz, dy, dx]}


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
    return load_projections(ctx)


task = Task(
    name="load",
    version=VERSION,
    params=LoadParams,
    output=output_kind,
    run=run,
    libraries=("numpy", "tifffile", "h5py", "pydicom"),
    fingerprint=fingerprint,
    description="projections or a reconstructed volume from TIFF, DXchange HDF5, .npy, zarr or DICOM",
)
