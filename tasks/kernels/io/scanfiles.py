"""The load stage's projection files: their format, their stacks per format, their angles, their geometry.

Functions of paths and plain values (the stage passes its parameters in);
the readers themselves are imported on first use, so that importing this
module imports no heavy library.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..._lazy import lazy_module

readers = lazy_module("ctflow.tasks.kernels.io.readers")
nxtomo = lazy_module("ctflow.tasks.kernels.io.readers_nxtomo")
nikon = lazy_module("ctflow.tasks.kernels.io.readers_nikon")
zeiss = lazy_module("ctflow.tasks.kernels.io.readers_zeiss")
bruker = lazy_module("ctflow.tasks.kernels.io.readers_bruker")

#: the reader module of each scanner format, whose ``open_scan(path)`` gives a Scan
SCANNER_READERS = {"nxtomo": nxtomo, "nikon": nikon, "zeiss": zeiss, "bruker": bruker}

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


def companion_folder(fmt: str, path: Path) -> Path:
    """The folder of the TIFF projections that a Nikon .xtekct or a Bruker .log describes."""
    if fmt == "bruker":
        return path.parent
    try:
        folder = readers.ini_value(readers.read_ini(path, what="Nikon .xtekct"), path, "InputFolderName", str,
                                   default="")
    except ValueError:
        folder = ""
    return path.parent / folder


def read_angles(spec, unit: str, endpoint: bool, base: Path, n: int, label: str, from_data: np.ndarray | None,
                data_unit: str = "deg") -> np.ndarray:
    """The ``n`` projections' angles in radians, increasing, from ``spec`` (the workflow's ``angles``) or the data.

    ``spec`` is None (the data's, in ``data_unit``), a file, ``[start, stop]`` or one angle per projection,
    in ``unit``; ``endpoint`` says whether ``[start, stop]`` includes stop.
    """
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
        values = np.linspace(start, stop, n, endpoint=endpoint)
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


def geometry_attrs(g, n_angles: int, n_rows: int, n_cols: int, theta: np.ndarray, *,
                   center_col: float, center_row: float) -> dict:
    """The scan's ``geometry`` attribute from the merged geometry ``g`` (its fields complete) and the data."""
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


def out_dtype(dtype: np.dtype) -> np.dtype:
    """uint16 for unsigned integers of at most 16 bits, else float32."""
    return np.dtype(np.uint16) if dtype.kind == "u" and dtype.itemsize <= 2 else np.dtype(np.float32)


def normalise(projections, flats: np.ndarray, darks: np.ndarray, theta: np.ndarray, g, *,
              n_rows: int, n_cols: int):
    """Projections, flats, darks and angles turned into ctflow's convention (ccw, no flip).

    Parameters
    ----------
    projections : (n_angles, n_rows, n_cols) dask array
        read lazily; reversed by slicing only.
    flats, darks : (n, n_rows, n_cols) ndarray
    theta : (n_angles,) ndarray
        radians, increasing, in the file's sense of rotation.
    g : the load stage's GeometryParams (or any object with its fields)
        ``rotation``, ``flip_cols`` and ``flip_rows`` say what the file holds;
        ``center_col`` and ``center_row`` are in its pixel order.

    Returns
    -------
    projections, flats, darks, theta, center_col, center_row
        ``theta`` increasing and counter-clockwise; the centres in the stored pixel order.

    Examples
    --------
    >>> import dask.array as da
    >>> from types import SimpleNamespace
    >>> p = da.arange(6).reshape(2, 1, 3)
    >>> g = SimpleNamespace(rotation="cw", flip_cols=True, flip_rows=False, center_col=0.5, center_row=None)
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


def _stack(spec: str, base: Path, what: str):
    """Flats or darks given beside a scanner's file: .npy, zarr, or TIFF (a file, folder or glob)."""
    full = readers.resolve(spec, base, what=what)
    fmt = "npy" if full[0].suffix.lower() == ".npy" else ("zarr" if full[0].is_dir() else "tiff")
    return readers.open_stack(fmt, spec, base, what)


def open_scan(fmt: str, path: str, flats: str | None, darks: str | None, base: Path, *, angles_given: bool):
    """The format's :class:`~ctflow.tasks.kernels.io.readers.Scan`, the workflow's ``flats`` and ``darks`` put over it.

    ``path``, ``flats`` and ``darks`` are the workflow's specs (relative to ``base``); ``angles_given``
    says whether the workflow gives the angles (then the data's are not read).
    """
    if fmt in SCANNER_READERS:
        file = readers.resolve(path, base, what=f"{fmt} file")[0]
        scan = SCANNER_READERS[fmt].open_scan(file)
        scan.projections.check("projections")
        for slot, spec in (("flats", flats), ("darks", darks)):
            if spec is not None:
                setattr(scan, slot, _stack(spec, base, slot))
            elif getattr(scan, slot) is None:
                raise ValueError(f"{file}: the file holds no {slot}; give {slot} = a .npy, TIFF or zarr path")
            getattr(scan, slot).check(slot)
        return scan
    proj, flat_src, dark_src, theta, unit = projection_sources(fmt, path, flats, darks, base,
                                                               angles_given=angles_given)
    return readers.Scan(proj, flat_src, dark_src, theta, unit)


def projection_sources(fmt: str, path: str, flats: str | None, darks: str | None, base: Path, *,
                       angles_given: bool):
    """(projections, flats, darks, angles or None, the angles' unit) of a ``tiff``, ``npy``, ``dxchange`` or
    ``zarr`` scan."""
    if fmt == "dxchange":
        files = readers.resolve(path, base, what="DXchange file")
        file = files[0]
        proj = readers.open_h5(file, "/exchange/data")
        flat_src = (readers.open_h5(file, "/exchange/data_white") if flats is None
                    else readers.open_stack("npy", flats, base, "flats"))
        dark_src = (readers.open_h5(file, "/exchange/data_dark") if darks is None
                    else readers.open_stack("npy", darks, base, "darks"))
        for s, what in ((proj, "projections"), (flat_src, "flats"), (dark_src, "darks")):
            s.check(what)
        theta = None
        if not angles_given:
            import h5py

            with h5py.File(file, "r") as f:
                if "/exchange/theta" not in f:
                    raise ValueError(f"{file}: no /exchange/theta; give angles in the workflow")
                theta = np.asarray(f["/exchange/theta"][...])
        return proj, flat_src, dark_src, theta, "deg"
    if fmt == "zarr":
        import zarr

        root = readers.resolve(path, base, what="zarr store")[0]
        try:
            node = zarr.open(str(root), mode="r")
        except Exception as e:
            raise ValueError(f"{root}: not a readable zarr store ({type(e).__name__})") from e
        if hasattr(node, "array_keys"):
            names = set(node.array_keys())
            for need in ("projections",) + (() if flats else ("flats",)) + (() if darks else ("darks",)):
                if need not in names:
                    raise ValueError(f"{root}: the zarr group has no {need!r} array; it has "
                                     f"{', '.join(sorted(names)) or 'none'}")
            proj = readers.open_zarr_array(root, "projections", "projections")
            flat_src = (readers.open_zarr_array(root, "flats", "flats") if not flats
                        else readers.open_stack("zarr", flats, base, "flats"))
            dark_src = (readers.open_zarr_array(root, "darks", "darks") if not darks
                        else readers.open_stack("zarr", darks, base, "darks"))
            theta = np.asarray(node["angles"][...]) if "angles" in names and not angles_given else None
        else:
            if not (flats and darks):
                raise ValueError(f"{root}: a bare zarr array needs flats and darks given as paths")
            proj = readers.open_zarr_array(root, "", "projections")
            flat_src = readers.open_stack("zarr", flats, base, "flats")
            dark_src, theta = readers.open_stack("zarr", darks, base, "darks"), None
        for s, what in ((proj, "projections"), (flat_src, "flats"), (dark_src, "darks")):
            s.check(what)
        return proj, flat_src, dark_src, theta, "rad"
    proj = readers.open_stack(fmt, path, base, "projections")
    flat_src = readers.open_stack(fmt, flats, base, "flats")
    dark_src = readers.open_stack(fmt, darks, base, "darks")
    return proj, flat_src, dark_src, None, "deg"
