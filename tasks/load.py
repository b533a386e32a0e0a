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

import glob as globlib
import math
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ctflow import Params, StageContext, Task

if TYPE_CHECKING:  # annotations only: imported where the work is done
    import dask.array as da

VERSION = "1"
PROJECTION_FORMATS = ("tiff", "dxchange", "npy", "zarr")
VOLUME_FORMATS = ("dicom", "tiff-volume")
ACCEPTED_DTYPES = ("uint8", "uint16", "uint32", "int16", "int32", "float32", "float64")
TIFF_SUFFIXES = (".tif", ".tiff")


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
        if v is not None and os.path.isabs(v) and not _has_magic(v) and not os.path.exists(v):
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


def _has_magic(p: str) -> bool:
    return any(ch in p for ch in "*?[")


def _natural(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def resolve(spec: str, base: Path, *, what: str, suffixes: tuple[str, ...] | None = None) -> list[Path]:
    """The files that ``spec`` (a file, a folder or a glob) names, in natural order."""
    full = spec if os.path.isabs(spec) else str(base / spec)
    if _has_magic(full):
        files = sorted((Path(f) for f in globlib.glob(full)), key=_natural)
        if not files:
            raise FileNotFoundError(f"{full}: no file matches this {what} pattern")
        return files
    p = Path(full)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder ({what})")
    if p.is_dir() and not (p / "zarr.json").exists() and not (p / ".zarray").exists() and not (p / ".zgroup").exists():
        files = sorted((f for f in p.iterdir() if f.is_file() and (suffixes is None or f.suffix.lower() in suffixes)),
                       key=_natural)
        if not files:
            accepted = " or ".join(suffixes) if suffixes else "any"
            raise FileNotFoundError(f"{p}: the {what} folder holds no {accepted} files")
        return files
    return [p]


def fingerprint(params: LoadParams, workflow_dir) -> dict:
    """Path, size and mtime of every input file (stat only, never content)."""
    base = Path(workflow_dir)
    out = {}
    for slot in ("path", "flats", "darks") + (("angles",) if isinstance(params.angles, str) else ()):
        spec = getattr(params, slot)
        if spec is None:
            continue
        try:
            files = resolve(spec, base, what=slot)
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


# ---------------------------------------------------------------- opening arrays


class Source:
    """A lazily read (n, rows, cols) stack and the file it came from."""

    def __init__(self, label: str, shape: tuple[int, ...], dtype: np.dtype, reader, args: tuple):
        self.label, self.shape, self.dtype = label, tuple(int(s) for s in shape), np.dtype(dtype)
        self.reader, self.args = reader, args

    def check(self, what: str) -> None:
        if len(self.shape) == 2:  # one image: every reader returns it as a stack of one
            self.shape = (1, *self.shape)
        if len(self.shape) != 3:
            raise ValueError(f"{self.label}: {what} must be a stack of 2D images; found shape {list(self.shape)}")
        if self.dtype.name not in ACCEPTED_DTYPES:
            raise ValueError(f"{self.label}: {what} have dtype {self.dtype.name}, which is not supported; "
                             f"accepted: {', '.join(ACCEPTED_DTYPES)}")

    def dask(self, block: int) -> da.Array:
        import dask.array as da
        from dask import delayed

        n = self.shape[0]
        parts = []
        for a0 in range(0, n, block):
            a1 = min(n, a0 + block)
            d = delayed(self.reader, pure=True)(*self.args, a0, a1)
            parts.append(da.from_delayed(d, shape=(a1 - a0, *self.shape[1:]), dtype=self.dtype))
        return da.concatenate(parts, axis=0)

    def read(self) -> np.ndarray:
        return np.asarray(self.reader(*self.args, 0, self.shape[0]))


def _read_tiff(files: tuple[str, ...], a0: int, a1: int) -> np.ndarray:
    import tifffile
    import zarr

    store = tifffile.imread(list(files) if len(files) > 1 else files[0], aszarr=True)
    try:
        arr = zarr.open(store, mode="r")
        if hasattr(arr, "array_keys"):  # a pyramid: its level 0
            arr = arr[sorted(arr.array_keys())[0]]
        return np.asarray(arr[a0:a1]) if arr.ndim == 3 else np.asarray(arr[...])[None]
    finally:
        store.close()


def _open_tiff(files: list[Path], label: str) -> Source:
    import tifffile

    try:
        if len(files) == 1:
            with tifffile.TiffFile(files[0]) as tf:
                series = tf.series[0]
                shape, dtype = series.shape, series.dtype
        else:
            with tifffile.TiffFile(files[0]) as tf:
                page = tf.series[0]
                if len(page.shape) != 2:
                    raise ValueError(f"{files[0]}: a TIFF in a folder of projections must hold one 2D image; "
                                     f"it holds shape {list(page.shape)}")
                shape, dtype = (len(files), *page.shape), page.dtype
    except (tifffile.TiffFileError, OSError) as e:
        raise ValueError(f"{files[0]}: not a readable TIFF file ({e})") from e
    return Source(label, shape, dtype, _read_tiff, (tuple(str(f) for f in files),))


def _read_npy(path: str, a0: int, a1: int) -> np.ndarray:
    arr = np.load(path, mmap_mode="r")
    return np.array(arr[a0:a1]) if arr.ndim == 3 else np.array(arr)[None]


def _open_npy(files: list[Path], label: str) -> Source:
    if len(files) != 1 or files[0].suffix.lower() != ".npy":
        raise ValueError(f"{files[0]}: format 'npy' takes one .npy file per array")
    try:
        arr = np.load(files[0], mmap_mode="r")
    except (ValueError, OSError) as e:
        raise ValueError(f"{files[0]}: not a readable .npy file ({e})") from e
    return Source(str(files[0]), arr.shape, arr.dtype, _read_npy, (str(files[0]),))


def _read_zarr(path: str, name: str, a0: int, a1: int) -> np.ndarray:
    import zarr

    arr = zarr.open_array(path if not name else f"{path}/{name}", mode="r")
    return np.asarray(arr[a0:a1]) if arr.ndim == 3 else np.asarray(arr[...])[None]


def _open_zarr_array(path: Path, name: str, label: str) -> Source:
    import zarr

    try:
        arr = zarr.open_array(str(path) if not name else f"{path}/{name}", mode="r")
    except Exception as e:  # zarr raises several kinds
        raise ValueError(f"{path}{'/' + name if name else ''}: not a readable zarr array ({type(e).__name__})") from e
    return Source(f"{path}{'/' + name if name else ''}", arr.shape, arr.dtype, _read_zarr, (str(path), name))


def _read_h5(path: str, key: str, a0: int, a1: int) -> np.ndarray:
    import h5py

    with h5py.File(path, "r") as f:
        ds = f[key]
        return np.asarray(ds[a0:a1]) if ds.ndim == 3 else np.asarray(ds[...])[None]


def _open_h5(path: Path, key: str) -> Source:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if key not in f:
                raise ValueError(f"{path}: no dataset {key} (DXchange needs /exchange/data, /exchange/data_white, "
                                 "/exchange/data_dark and /exchange/theta)")
            ds = f[key]
            shape, dtype = ds.shape, ds.dtype
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from e
    return Source(f"{path}:{key}", shape, dtype, _read_h5, (str(path), key))


def _open(fmt: str, spec: str, base: Path, what: str) -> Source:
    if fmt == "tiff":
        files = resolve(spec, base, what=what, suffixes=TIFF_SUFFIXES)
        src = _open_tiff(files, str(files[0].parent if len(files) > 1 else files[0]))
    elif fmt == "npy":
        src = _open_npy(resolve(spec, base, what=what), what)
    else:  # zarr array paths
        p = resolve(spec, base, what=what)[0]
        src = _open_zarr_array(p, "", what)
    src.check(what)
    return src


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
        path = resolve(spec, base, what="angles")[0]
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
        files = resolve(p.path, base, what="DXchange file")
        path = files[0]
        proj = _open_h5(path, "/exchange/data")
        flats = _open_h5(path, "/exchange/data_white") if p.flats is None else _open("npy", p.flats, base, "flats")
        darks = _open_h5(path, "/exchange/data_dark") if p.darks is None else _open("npy", p.darks, base, "darks")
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

        root = resolve(p.path, base, what="zarr store")[0]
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
            proj = _open_zarr_array(root, "projections", "projections")
            flats = _open_zarr_array(root, "flats", "flats") if not p.flats else _open("zarr", p.flats, base, "flats")
            darks = _open_zarr_array(root, "darks", "darks") if not p.darks else _open("zarr", p.darks, base, "darks")
            theta = np.asarray(node["angles"][...]) if "angles" in names and p.angles is None else None
        else:
            if not (p.flats and p.darks):
                raise ValueError(f"{root}: a bare zarr array needs flats and darks given as paths")
            proj = _open_zarr_array(root, "", "projections")
            flats, darks, theta = _open("zarr", p.flats, base, "flats"), _open("zarr", p.darks, base, "darks"), None
        for s, what in ((proj, "projections"), (flats, "flats"), (darks, "darks")):
            s.check(what)
        return proj, flats, darks, theta, "rad"
    proj = _open(p.format, p.path, base, "projections")
    flats = _open(p.format, p.flats, base, "flats")
    darks = _open(p.format, p.darks, base, "darks")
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


def _dicom_headers(files: list[Path]):
    import pydicom

    heads = []
    for f in files:
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True)
        except Exception as e:  # pydicom raises several kinds
            raise ValueError(f"{f}: not a readable DICOM file ({type(e).__name__}: {e})") from e
        for tag in ("ImagePositionPatient", "PixelSpacing", "Rows", "Columns"):
            if tag not in ds:
                raise ValueError(f"{f}: the DICOM file has no {tag}; a CT series needs ImagePositionPatient, "
                                 "PixelSpacing, Rows and Columns")
        heads.append(ds)
    return heads


def _read_dicom(files: tuple[str, ...], a0: int, a1: int) -> np.ndarray:
    import pydicom

    out = []
    for f in files[a0:a1]:
        ds = pydicom.dcmread(f)
        slope = float(getattr(ds, "RescaleSlope", 1.0))
        intercept = float(getattr(ds, "RescaleIntercept", 0.0))
        out.append(ds.pixel_array.astype(np.float32) * slope + intercept)
    return np.stack(out)


def load_dicom(ctx: StageContext) -> dict:
    p: LoadParams = ctx.params
    files = resolve(p.path, Path(ctx.workflow_dir), what="DICOM series")
    heads = _dicom_headers(files)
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
    src = Source(str(files[0].parent), (len(files), ny, nx), np.float32, _read_dicom, (tuple(map(str, files)),))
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
    files = resolve(p.path, Path(ctx.workflow_dir), what="TIFF slices", suffixes=TIFF_SUFFIXES)
    src = _open_tiff(files, str(files[0].parent if len(files) > 1 else files[0]))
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
