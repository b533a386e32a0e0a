"""NXtomo (NeXus HDF5 for tomography) read through h5py, projections a block at a time.

The layout (the NeXus NXtomo application definition; ``nxtomo`` and
``tomoscan`` on PyPI write and read it):

* ``entry/instrument/detector/data``: every frame, ``(n_frames, rows, cols)``;
* ``entry/instrument/detector/image_key``: 0 projection, 1 flat, 2 dark,
  3 invalid; ``image_key_control`` where present says the same with -1 for
  alignment frames (which ``image_key`` files as projections), and wins;
* ``entry/sample/rotation_angle``: one angle per frame (``units``, degrees by default);
* ``entry/instrument/detector/x_pixel_size``, ``y_pixel_size`` and
  ``distance`` (sample to detector), ``entry/instrument/source/distance``
  (negative: the source lies upstream): lengths with a ``units`` attribute,
  metres by default;
* ``x_rotation_axis_pixel_position`` (NXtomo 1.4 on) and ``field_of_view``
  (``"Half"`` for a half acquisition) or ``half_acquisition`` in the detector.

Flats at the start and the end of a scan, interleaved with the projections,
are common: frames are picked by their key, never by their place.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .readers import PARALLEL_BEYOND_MM, Scan, Source

__all__ = ["is_nxtomo", "open_scan", "read_frames"]

#: a length's ``units`` attribute and its factor to millimetres
LENGTH_UNITS = {"m": 1e3, "meter": 1e3, "metre": 1e3, "cm": 10.0, "mm": 1.0, "millimeter": 1.0, "um": 1e-3,
                "µm": 1e-3, "micron": 1e-3, "micrometer": 1e-3, "nm": 1e-6, "nanometer": 1e-6}
ANGLE_UNITS = {"deg": "deg", "degree": "deg", "degrees": "deg", "rad": "rad", "radian": "rad", "radians": "rad"}


def _text(value) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        return _text(value.ravel()[0]) if value.size else ""
    return str(value)


def _entry(f, path: Path) -> str:
    """The first NXentry whose ``definition`` is NXtomo; else the first group holding detector frames."""
    fallback = None
    for name, node in f.items():
        if not hasattr(node, "keys"):
            continue
        if "definition" in node and _text(node["definition"][()]).strip() == "NXtomo":
            return name
        if fallback is None and "instrument/detector/data" in node:
            fallback = name
    if fallback is None:
        raise ValueError(f"{path}: no NXtomo entry; NXtomo needs an entry (definition = 'NXtomo') holding "
                         "instrument/detector/data, instrument/detector/image_key and sample/rotation_angle")
    return fallback


def is_nxtomo(path: Path) -> bool:
    """Whether ``path`` is an HDF5 file with an NXtomo entry (DXchange files have ``/exchange`` instead)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            _entry(f, path)
            return True
    except (OSError, ValueError):
        return False


def _length_mm(ds, path: Path, name: str) -> float | None:
    value = float(np.asarray(ds[()]).ravel()[0])
    if not math.isfinite(value):
        return None
    unit = _text(ds.attrs.get("units", "m")).strip() or "m"
    if unit not in LENGTH_UNITS:
        raise ValueError(f"{path}: {name} has units {unit!r}; accepted: {', '.join(LENGTH_UNITS)}")
    return value * LENGTH_UNITS[unit]


def read_frames(path: str, key: str, frames: tuple[int, ...], a0: int, a1: int) -> np.ndarray:
    """Frames ``frames[a0:a1]`` (increasing indices) of dataset ``key``; one contiguous read where they run on."""
    import h5py

    pick = frames[a0:a1]
    with h5py.File(path, "r") as f:
        ds = f[key]
        if pick[-1] - pick[0] == len(pick) - 1:
            return np.asarray(ds[pick[0]:pick[-1] + 1])
        return np.asarray(ds[list(pick)])


def open_scan(path: Path) -> Scan:
    """The projections, flats, darks, angles and geometry of an NXtomo file (headers only).

    Raises
    ------
    ValueError
        One line naming the file and the missing or malformed field.
    """
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e}); format 'nxtomo' reads NeXus NXtomo files") from e
    with f:
        entry = _entry(f, path)
        det_path = f"{entry}/instrument/detector"
        det = f[det_path]
        for need in ("data", "image_key"):
            if need not in det and not (need == "image_key" and "image_key_control" in det):
                raise ValueError(f"{path}: no {det_path}/{need}; NXtomo needs detector data and image_key "
                                 "(0 projection, 1 flat, 2 dark)")
        data = det["data"]
        if data.ndim != 3:
            raise ValueError(f"{path}: {det_path}/data has shape {list(data.shape)}; NXtomo frames are "
                             "(n_frames, rows, cols)")
        key_name = "image_key_control" if "image_key_control" in det else "image_key"
        keys = np.asarray(det[key_name][()]).astype(int).ravel()
        if keys.size != data.shape[0]:
            raise ValueError(f"{path}: {det_path}/{key_name} has {keys.size} keys for {data.shape[0]} frames; "
                             "one key per frame")
        bad = ~np.isin(keys, (-1, 0, 1, 2, 3))
        if bad.any():
            raise ValueError(f"{path}: {det_path}/{key_name}[{int(np.argmax(bad))}] = {keys[bad][0]}; accepted: "
                             "-1 alignment, 0 projection, 1 flat, 2 dark, 3 invalid")
        angle_path = f"{entry}/sample/rotation_angle"
        if angle_path not in f:
            raise ValueError(f"{path}: no {angle_path}; NXtomo gives one rotation angle per frame")
        angle_ds = f[angle_path]
        angles = np.asarray(angle_ds[()], dtype=np.float64).ravel()
        if angles.size != keys.size:
            raise ValueError(f"{path}: {angle_path} has {angles.size} angles for {keys.size} frames; one per frame")
        unit = _text(angle_ds.attrs.get("units", "degree")).strip().lower() or "degree"
        if unit not in ANGLE_UNITS:
            raise ValueError(f"{path}: {angle_path} has units {unit!r}; accepted: {', '.join(ANGLE_UNITS)}")
        proj = np.flatnonzero(keys == 0)
        if proj.size == 0:
            raise ValueError(f"{path}: {det_path}/{key_name} marks no projection (key 0)")
        shape = tuple(int(v) for v in data.shape[1:])
        dtype = data.dtype
        data_key = f"/{det_path}/data"
        stacks = {}
        for name, code in (("flats", 1), ("darks", 2)):
            idx = np.flatnonzero(keys == code)
            stacks[name] = (Source(f"{path}:{data_key}[image_key={code}]", (idx.size, *shape), dtype, read_frames,
                                   (str(path), data_key, tuple(int(i) for i in idx)))
                            if idx.size else None)
        projections = Source(f"{path}:{data_key}", (proj.size, *shape), dtype, read_frames,
                             (str(path), data_key, tuple(int(i) for i in proj)))

        geometry: dict = {}
        sizes = []
        for name in ("y_pixel_size", "x_pixel_size"):  # [row, col]
            sizes.append(_length_mm(det[name], path, f"{det_path}/{name}") if name in det else None)
        if all(s is not None and s > 0 for s in sizes):
            geometry["pixel_pitch_mm"] = (sizes[0], sizes[1])
        elif any(s is not None for s in sizes):
            raise ValueError(f"{path}: {det_path}/x_pixel_size and y_pixel_size must both be positive lengths; "
                             f"found {sizes[1]} and {sizes[0]} mm")
        detector_mm = _length_mm(det["distance"], path, f"{det_path}/distance") if "distance" in det else None
        source_path = f"{entry}/instrument/source/distance"
        source_mm = _length_mm(f[source_path], path, source_path) if source_path in f else None
        # NXtomo's source distance is negative (the source lies upstream of the sample: tomoscan's
        # source_sample_distance, "Expected to be negative (NXtomo convention)"): its size counts
        if source_mm is not None and 0 < abs(source_mm) < PARALLEL_BEYOND_MM and detector_mm is not None:
            geometry.update(type="cone", source_origin_mm=abs(source_mm), origin_detector_mm=abs(detector_mm))
        if "x_rotation_axis_pixel_position" in det:
            # The axis' offset in pixels from the detector's centre, not a column: tomoscan documents it
            # "In [-frame_width, +frame_width]", nxtomomill writes it as the sample stage's y translation
            # divided by the pixel size, and tomwer takes it as its relative centre estimate. Positive
            # offsets run towards higher columns.
            offset = float(np.asarray(det["x_rotation_axis_pixel_position"][()], dtype=float).ravel()[0])
            if math.isfinite(offset):
                geometry["center_col"] = (shape[1] - 1) / 2 + offset
        half = None
        if "field_of_view" in det:
            half = _text(det["field_of_view"][()]).strip().lower() == "half"
        if "half_acquisition" in det:
            half = bool(np.asarray(det["half_acquisition"][()]).ravel()[0])
        if half is not None:
            geometry["half_acquisition"] = half
        scanner = {"nxtomo_entry": entry, "image_key": key_name,
                   "frames": {"projections": int(proj.size), "flats": int((keys == 1).sum()),
                              "darks": int((keys == 2).sum()), "alignment": int((keys == -1).sum()),
                              "invalid": int((keys == 3).sum())},
                   "source_distance_mm": source_mm, "detector_distance_mm": detector_mm}
    return Scan(projections, stacks["flats"], stacks["darks"], angles[proj], ANGLE_UNITS[unit], geometry, scanner)
