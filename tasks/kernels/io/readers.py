"""Readers of projection stacks and volumes on disk: TIFF, ``.npy``, zarr, HDF5 (DXchange), DICOM.

Each ``open_*`` looks at a file's header only and gives a :class:`Source`: a
``(n, rows, cols)`` stack read lazily, a block of images at a time, by its
``read_*`` function (plain functions of file names and an index range, so that
dask can ship them to workers). Errors are :class:`ValueError` or
:class:`FileNotFoundError` whose message starts with the file's name and says
what would be accepted.

The scanners' own files (NXtomo, Nikon ``.xtekct``, Zeiss ``.txrm``, Bruker
``.log``) are read by the ``readers_*`` modules beside this one into a
:class:`Scan`: the stacks, the angles and the geometry that the file states.
"""

from __future__ import annotations

import configparser
import glob as globlib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from dask import delayed

ACCEPTED_DTYPES = ("uint8", "uint16", "uint32", "int16", "int32", "float32", "float64")
TIFF_SUFFIXES = (".tif", ".tiff")

__all__ = ["ACCEPTED_DTYPES", "TIFF_SUFFIXES", "Scan", "Source", "constant", "dicom_headers", "has_magic", "ini_value",
           "open_h5", "open_npy", "open_stack", "open_tiff", "open_zarr_array", "read_dicom", "read_ini", "resolve"]


def has_magic(p: str) -> bool:
    return any(ch in p for ch in "*?[")


def _natural(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def resolve(spec: str, base: Path, *, what: str, suffixes: tuple[str, ...] | None = None) -> list[Path]:
    """The files that ``spec`` (a file, a folder or a glob) names, in natural order."""
    full = spec if os.path.isabs(spec) else str(base / spec)
    if has_magic(full):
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

    def dask(self, block: int):
        """The stack as a dask array of blocks of ``block`` images."""
        import dask.array as da

        n = self.shape[0]
        parts = []
        for a0 in range(0, n, block):
            a1 = min(n, a0 + block)
            d = delayed(self.reader, pure=True)(*self.args, a0, a1)
            parts.append(da.from_delayed(d, shape=(a1 - a0, *self.shape[1:]), dtype=self.dtype))
        return da.concatenate(parts, axis=0)

    def read(self) -> np.ndarray:
        return np.asarray(self.reader(*self.args, 0, self.shape[0]))


def read_constant(value: float, dtype: str, shape: tuple[int, int], a0: int, a1: int) -> np.ndarray:
    return np.full((a1 - a0, *shape), value, dtype=np.dtype(dtype))


def constant(label: str, value: float, dtype, shape: tuple[int, int]) -> Source:
    """One ``(rows, cols)`` image of ``value``: a flat or dark that a scanner's file implies."""
    return Source(label, (1, *shape), dtype, read_constant, (float(value), np.dtype(dtype).str, tuple(shape)))


@dataclass
class Scan:
    """What a scanner's file says about its scan.

    ``angles`` are in ``angles_unit`` (``"deg"`` or ``"rad"``), one per
    projection in file order; ``geometry`` holds the fields of the load stage's
    ``GeometryParams`` that the file gives (lengths in mm, centres in the
    file's own pixel order); ``scanner`` the facts worth keeping beside them.
    ``flats`` or ``darks`` are None where the file holds none.
    """

    projections: Source
    flats: Source | None
    darks: Source | None
    angles: np.ndarray | None
    angles_unit: str = "deg"
    geometry: dict[str, Any] = field(default_factory=dict)
    scanner: dict[str, Any] = field(default_factory=dict)


#: beyond this source distance (mm) a scanner's file describes a parallel beam: the Bruker
#: log's own rule ("Object to Source (mm)": "If the distance is > 10m" the beam is parallel)
PARALLEL_BEYOND_MM = 10_000.0


def read_ini(path: Path, *, what: str) -> configparser.ConfigParser:
    """An INI-like text file (Nikon ``.xtekct``, Bruker ``.log``): keys are matched case-insensitively."""
    cfg = configparser.ConfigParser(delimiters=("=",), comment_prefixes=(";", "#"), inline_comment_prefixes=None,
                                    strict=False, interpolation=None, allow_no_value=True)
    try:
        cfg.read_string(Path(path).read_text(encoding="latin-1"), source=str(path))
    except (configparser.Error, OSError) as e:
        raise ValueError(f"{path}: not a readable {what} file ({type(e).__name__}: {str(e).splitlines()[0]})") from e
    if not cfg.sections():
        raise ValueError(f"{path}: not a {what} file: no [section] with KEY=VALUE lines")
    return cfg


def ini_value(cfg: configparser.ConfigParser, path: Path, key: str, kind=float, *, default: Any = ...,
              accepted: str = "") -> Any:
    """``key``'s value in any section of ``cfg`` as ``kind``; a missing or malformed key is one ValueError line."""
    for section in cfg.sections():
        raw = cfg[section].get(key)
        if raw is None or raw.strip() == "":
            continue
        try:
            return kind(raw.strip())
        except ValueError as e:
            raise ValueError(f"{path}: {key} = {raw.strip()!r} is not {accepted or 'a ' + kind.__name__}") from e
    if default is ...:
        raise ValueError(f"{path}: no {key}; the file must give {key} = {accepted or 'a ' + kind.__name__}")
    return default


def read_tiff(files: tuple[str, ...], a0: int, a1: int) -> np.ndarray:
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


def open_tiff(files: list[Path], label: str) -> Source:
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
    return Source(label, shape, dtype, read_tiff, (tuple(str(f) for f in files),))


def read_npy(path: str, a0: int, a1: int) -> np.ndarray:
    arr = np.load(path, mmap_mode="r")
    return np.array(arr[a0:a1]) if arr.ndim == 3 else np.array(arr)[None]


def open_npy(files: list[Path], label: str) -> Source:
    if len(files) != 1 or files[0].suffix.lower() != ".npy":
        raise ValueError(f"{files[0]}: format 'npy' takes one .npy file per array")
    try:
        arr = np.load(files[0], mmap_mode="r")
    except (ValueError, OSError) as e:
        raise ValueError(f"{files[0]}: not a readable .npy file ({e})") from e
    return Source(str(files[0]), arr.shape, arr.dtype, read_npy, (str(files[0]),))


def read_zarr(path: str, name: str, a0: int, a1: int) -> np.ndarray:
    import zarr

    arr = zarr.open_array(path if not name else f"{path}/{name}", mode="r")
    return np.asarray(arr[a0:a1]) if arr.ndim == 3 else np.asarray(arr[...])[None]


def open_zarr_array(path: Path, name: str, label: str) -> Source:
    import zarr

    try:
        arr = zarr.open_array(str(path) if not name else f"{path}/{name}", mode="r")
    except Exception as e:  # zarr raises several kinds
        raise ValueError(f"{path}{'/' + name if name else ''}: not a readable zarr array ({type(e).__name__})") from e
    return Source(f"{path}{'/' + name if name else ''}", arr.shape, arr.dtype, read_zarr, (str(path), name))


def read_h5(path: str, key: str, a0: int, a1: int) -> np.ndarray:
    import h5py

    with h5py.File(path, "r") as f:
        ds = f[key]
        return np.asarray(ds[a0:a1]) if ds.ndim == 3 else np.asarray(ds[...])[None]


def open_h5(path: Path, key: str) -> Source:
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
    return Source(f"{path}:{key}", shape, dtype, read_h5, (str(path), key))


def open_stack(fmt: str, spec: str, base: Path, what: str) -> Source:
    if fmt == "tiff":
        files = resolve(spec, base, what=what, suffixes=TIFF_SUFFIXES)
        src = open_tiff(files, str(files[0].parent if len(files) > 1 else files[0]))
    elif fmt == "npy":
        src = open_npy(resolve(spec, base, what=what), what)
    else:  # zarr array paths
        p = resolve(spec, base, what=what)[0]
        src = open_zarr_array(p, "", what)
    src.check(what)
    return src


def dicom_headers(files: list[Path]):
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


def read_dicom(files: tuple[str, ...], a0: int, a1: int) -> np.ndarray:
    import pydicom

    out = []
    for f in files[a0:a1]:
        ds = pydicom.dcmread(f)
        slope = float(getattr(ds, "RescaleSlope", 1.0))
        intercept = float(getattr(ds, "RescaleIntercept", 0.0))
        out.append(ds.pixel_array.astype(np.float32) * slope + intercept)
    return np.stack(out)
