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
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ctflow import Params, StageContext, Task

from ._lazy import lazy_module

readers = lazy_module("ctflow.tasks.kernels.readers")

nxtomo = lazy_module("ctflow.tasks.kernels.readers_nxtomo")
nikon = lazy_module("ctflow.tasks.kernels.readers_nikon")
zeiss = lazy_module("ctflow.tasks.kernels.readers_zeiss")
bruker = lazy_module("ctflow.tasks.kernels.readers_bruker")
volumes = lazy_module("ctflow.tasks.kernels.readers_volume")
enhanced = lazy_module("ctflow.tasks.kernels.readers_dicom")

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
    source_origin_mm: float | None = Field(None, gt=0)
    origin_detector_mm: float | None = Field(None, ge=0)
    center_col: float | None = Field(None, description="default (n_cols - 1) / 2")
    center_row: float | None = Field(None, description="default (n_rows - 1) / 2")
    voxel_size_mm: float | None = Field(None, gt=0, description="default: column pitch / magnification")
    volume_shape: tuple[int, int, int] | None = None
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

    format: Format
    path: str = Field(min_length=1, description="a file, a folder or a glob pattern")
    flats: str | None = Field(None, description="flat fields: a file, folder or glob")
    darks: str | None = Field(None, description="dark fields: a file, folder or glob")
    angles: list[float] | str | None = Field(None, description="a list, [start, stop], or a file")
    angles_unit: Literal["deg", "rad"] = "deg"
    angles_endpoint: bool = False
    geometry: GeometryParams = GeometryParams()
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
        folder = _companion_folder(params.format, Path(out["path"][0][0]))
        out["projections"] = ([[str(q), q.stat().st_size, q.stat().st_mtime_ns]
                               for q in sorted(folder.iterdir()) if q.is_file()] if folder.is_dir()
                              else ["missing", str(folder)])
    return out


def _companion_folder(fmt: str, path: Path) -> Path:
    """The folder of the TIFF projections that a Nikon .xtekct or a Bruker .log describes."""
    if fmt == "bruker":
        return path.parent
    try:
        folder = readers.ini_value(readers.read_ini(path, what="Nikon .xtekct"), path, "InputFolderName", str,
                                   default="")
    except ValueError:
        folder = ""
    return path.parent / folder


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


def _geometry(g: GeometryParams, n_angles: int, n_rows: int, n_cols: int, theta: np.ndarray, *,
              center_col: float, center_row: float) -> dict:
    mag = 1.0 if g.type == "parallel" else (g.source_origin_mm + g.origin_detector_mm) / g.source_origin_mm
    voxel = g.voxel_size_mm or g.pixel_pitch_mm[1] / mag
    step = float(np.median(np.diff(theta))) if n_angles > 1 else 0.0
    arc = math.degrees(theta[-1] - theta[0] + step)
    out = {"type": g.type, "n_angles": n_angles, "n_rows": n_rows, "n_cols": n_cols,
           "pixel_pitch_mm": list(g.pixel_pitch_mm), "source_origin_mm": g.source_origin_mm,
           "origin_detector_mm": g.origin_detector_mm, "magnification": mag,
           "center_col": center_col, "center_row": center_row, "voxel_size_mm": voxel,
           "volume_shape": list(g.volume_shape) if g.volume_shape else [n_rows, n_cols, n_cols],
           "arc_deg": 360.0 if abs(arc - 360) < 2 else (180.0 if abs(arc - 180) < 2 else arc)}
    if g.type == "cone":
        out["half_cone_deg"] = math.degrees(math.atan(0.5 * n_rows * g.pixel_pitch_mm[0] /
                                                      (g.source_origin_mm + g.origin_detector_mm)))
    if g.half_acquisition is not None:
        out["half_acquisition"] = g.half_acquisition
    return out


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


def _stack(spec: str, base: Path, what: str):
    """Flats or darks given beside a scanner's file: .npy, zarr, or TIFF (a file, folder or glob)."""
    full = readers.resolve(spec, base, what=what)
    fmt = "npy" if full[0].suffix.lower() == ".npy" else ("zarr" if full[0].is_dir() else "tiff")
    return readers.open_stack(fmt, spec, base, what)


def _scan(p: LoadParams, base: Path):
    """The format's :class:`~ctflow.tasks.kernels.readers.Scan`, the workflow's flats and darks put over it."""
    if p.format in SCANNER_FORMATS:
        module = {"nxtomo": nxtomo, "nikon": nikon, "zeiss": zeiss, "bruker": bruker}[p.format]
        path = readers.resolve(p.path, base, what=f"{p.format} file")[0]
        scan = module.open_scan(path)
        scan.projections.check("projections")
        for slot in ("flats", "darks"):
            spec = getattr(p, slot)
            if spec is not None:
                setattr(scan, slot, _stack(spec, base, slot))
            elif getattr(scan, slot) is None:
                raise ValueError(f"{path}: the file holds no {slot}; give {slot} = a .npy, TIFF or zarr path")
            getattr(scan, slot).check(slot)
        return scan
    proj, flats, darks, theta, unit = _projection_sources(p, base)
    return readers.Scan(proj, flats, darks, theta, unit)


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


def normalise(projections, flats: np.ndarray, darks: np.ndarray, theta: np.ndarray, g: GeometryParams, *,
              n_rows: int, n_cols: int):
    """Projections, flats, darks and angles turned into ctflow's convention (ccw, no flip).

    Parameters
    ----------
    projections : (n_angles, n_rows, n_cols) dask array
        read lazily; reversed by slicing only.
    flats, darks : (n, n_rows, n_cols) ndarray
    theta : (n_angles,) ndarray
        radians, increasing, in the file's sense of rotation.
    g : GeometryParams
        ``rotation``, ``flip_cols`` and ``flip_rows`` say what the file holds;
        ``center_col`` and ``center_row`` are in its pixel order.

    Returns
    -------
    projections, flats, darks, theta, center_col, center_row
        ``theta`` increasing and counter-clockwise; the centres in the stored pixel order.

    Examples
    --------
    >>> import dask.array as da
    >>> p = da.arange(6).reshape(2, 1, 3)
    >>> g = GeometryParams(rotation="cw", flip_cols=True, flip_rows=False, center_col=0.5)
    >>> out = normalise(p, p[:1].compute(), p[:1].compute(), np.array([0.0, 1.0]), g, n_rows=1, n_cols=3)
    >>> out[0].compute()[:, 0].tolist(), out[3].tolist(), out[4]
    ([[5, 4, 3], [2, 1, 0]], [-1.0, -0.0], 1.5)
    """
    center_col = g.center_col if g.center_col is not None else (n_cols - 1) / 2
    center_row = g.center_row if g.center_row is not None else (n_rows - 1) / 2
    if g.flip_cols:
        projections, flats, darks = projections[:, :, ::-1], flats[:, :, ::-1], darks[:, :, ::-1]
        center_col = n_cols - 1 - center_col
    if g.flip_rows:
        projections, flats, darks = projections[:, ::-1, :], flats[:, ::-1, :], darks[:, ::-1, :]
        center_row = n_rows - 1 - center_row
    if g.rotation == "cw":  # -theta decreases: reverse the order so that the angles increase again
        projections, theta = projections[::-1], -theta[::-1]
    return projections, flats, darks, theta, float(center_col), float(center_row)


def load_projections(ctx: StageContext) -> dict:
    p: LoadParams = ctx.params
    base = Path(ctx.workflow_dir)
    scan = _scan(p, base)
    proj, flats, darks = scan.projections, scan.flats, scan.darks
    n_angles, n_rows, n_cols = proj.shape
    for s, what in ((flats, "flats"), (darks, "darks")):
        if s.shape[1:] != proj.shape[1:]:
            raise ValueError(f"{s.label}: {what} are {s.shape[1]}x{s.shape[2]} pixels but the projections "
                             f"({proj.label}) are {n_rows}x{n_cols}; {what} must match the projections' rows and columns")
    g = merged_geometry(p, scan.geometry, proj.label)
    theta = _angles(p, base, n_angles, proj.label, scan.angles, scan.angles_unit)
    row_chunk = max(1, min(ctx.chunks[0], n_rows))
    dtype = _out_dtype(proj.dtype)
    block = max(1, min(n_angles, (64 << 20) // max(1, n_rows * n_cols * proj.dtype.itemsize)))
    stack, flat_images, dark_images, theta, center_col, center_row = normalise(
        proj.dask(block), flats.read(), darks.read(), theta, g, n_rows=n_rows, n_cols=n_cols)
    ctx.write_array("flats", flat_images.astype(_out_dtype(flats.dtype)), chunks=(flats.shape[0], row_chunk, n_cols))
    ctx.write_array("darks", dark_images.astype(_out_dtype(darks.dtype)), chunks=(darks.shape[0], row_chunk, n_cols))
    ctx.write_array("angles", theta, chunks=(n_angles,), attrs={"units": "rad"})
    ctx.write_array("projections", stack, dtype=dtype, chunks=(n_angles, row_chunk, n_cols), main=True,
                    attrs={"units": "counts", "axes": ["angle", "row", "col"]})
    group = ctx.group()
    geometry = _geometry(g, n_angles, n_rows, n_cols, theta, center_col=center_col, center_row=center_row)
    geometry["as_loaded"] = {"rotation": g.rotation, "flip_cols": g.flip_cols, "flip_rows": g.flip_rows,
                             "center_col": g.center_col, "center_row": g.center_row}
    group.attrs["geometry"] = geometry
    group.attrs["scanner"] = {"simulated": False, "source_format": p.format, "source": proj.label, **scan.scanner,
                              **p.scanner}
    return {"n_angles": n_angles, "n_rows": n_rows, "n_cols": n_cols, "source_dtype": proj.dtype.name,
            "as_loaded": geometry["as_loaded"]}


# ---------------------------------------------------------------- volumes


def _slice_spacing(pos: np.ndarray, names: list[str], where: str) -> float:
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


def load_dicom(ctx: StageContext) -> dict:
    p: LoadParams = ctx.params
    files = readers.resolve(p.path, Path(ctx.workflow_dir), what="DICOM series")
    first = enhanced.read_header(files[0])
    if enhanced.is_enhanced(first):
        if len(files) > 1:
            raise ValueError(f"{files[0]}: an enhanced (multi-frame) DICOM file among {len(files)} files; "
                             "point path at the one file")
        return load_enhanced_dicom(ctx, files[0], first)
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
        dz = _slice_spacing(pos, [f.name for f in files], f"{files[0].parent}/")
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


def load_enhanced_dicom(ctx: StageContext, path: Path, header) -> dict:
    """One enhanced CT file: frames sorted along the slice normal, rescaled to HU, a slab at a time."""
    p: LoadParams = ctx.params
    info = enhanced.enhanced_frames(path, header)
    orient = info["orientation"]
    normal = np.cross(orient[:3], orient[3:])
    pos = info["positions"] @ normal
    order = np.argsort(pos, kind="stable")
    pos = pos[order]
    n = len(order)
    if n > 1:
        dz = _slice_spacing(pos, [f"frame {i}" for i in order], f"{path}: ")
    else:
        dz = info["thickness"] or 1.0
    dy, dx = info["pixel_spacing"]
    ny, nx = info["shape"]
    src = readers.Source(str(path), (n, ny, nx), np.float32, enhanced.read_frames,
                         (str(path), tuple(int(i) for i in order), tuple(float(v) for v in info["slopes"][order]),
                          tuple(float(v) for v in info["intercepts"][order])))
    origin = info["positions"][order[0]]
    ctx.write_array("volume", src.dask(max(1, ctx.chunks[0])), dtype=np.float32, main=True,
                    image={"axes": ("z", "y", "x"), "scale": [dz, dy, dx],
                           "translation": [float(pos[0]), float(origin[1]), float(origin[0])]},
                    attrs={"units": p.units or "HU"})
    ctx.group().attrs["units"] = p.units or "HU"
    ctx.group().attrs["source"] = {"format": "dicom", "file": str(path), "enhanced": True, "n_frames": n,
                                   "series_uid": str(getattr(header, "SeriesInstanceUID", "")),
                                   "modality": str(getattr(header, "Modality", ""))}
    return {"shape": [n, ny, nx], "spacing_mm": [dz, dy, dx]}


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

#: file name endings and the formats they may hold (HDF5: NXtomo or DXchange, told apart by content)
SUFFIX_FORMATS = {".xtekct": "nikon", ".txrm": "zeiss", ".txm": "zeiss", ".log": "bruker", ".dcm": "dicom",
                  ".nrrd": "volume", ".nhdr": "volume", ".mha": "volume", ".mhd": "volume", ".nii": "volume",
                  ".nii.gz": "volume", ".nxs": "hdf5", ".nx5": "hdf5", ".h5": "hdf5", ".hdf5": "hdf5", ".hdf": "hdf5"}


def detect_format(path: Path) -> str | None:
    """The load format of the file at ``path``, by its name and content; None where none fits."""
    path = Path(path)
    if path.is_dir():  # a folder of DICOM slices
        return "dicom" if any(f.suffix.lower() == ".dcm" for f in path.iterdir()) else None
    name = path.name.lower()
    fmt = SUFFIX_FORMATS.get(".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower())
    if fmt == "hdf5":
        if nxtomo.is_nxtomo(path):
            return "nxtomo"
        import h5py

        try:
            with h5py.File(path, "r") as f:
                return "dxchange" if "/exchange/data" in f else None
        except OSError:
            return None
    if fmt == "bruker":  # a .log is a SkyScan log only when it says so
        head = path.read_text(encoding="latin-1", errors="replace")[:20000].lower()
        return fmt if "object to source" in head and "filename prefix" in head else None
    return fmt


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
        found = {"nxtomo": nxtomo, "nikon": nikon, "zeiss": zeiss, "bruker": bruker}[fmt].open_scan(path)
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
