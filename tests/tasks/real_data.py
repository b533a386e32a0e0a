"""The bundled real data (data/real/, see its README.md) for the tests: where it is, and as arrays.

* ``real_scan_path(name="i13_24737", fmt="dxchange")``: a bundled real scan's file;
  ``fmt="nxtomo"`` gives the NXtomo copy of scan 24737 (the same counts).
* ``load_real_scan(name="i13_24737")``: projections, flats and darks as the file stores them
  (uint16 counts for 24737, float32 for the tooth), ``theta_deg``/``theta_rad``, ``pixel_mm``
  (None: neither source records a pixel size) and the provenance.
* ``load_real_nxtomo()``: the NXtomo copy read with h5py by image_key, for checking a reader.
* ``real_volume_path()``, ``load_real_volume()``: VTK's headsq head, 93 x 64 x 64 int16, spacing
  [1.5, 3.2, 3.2] mm (z, y, x).
* ``minus_log(...)``, ``real_sinogram(name)``: the flat/dark-corrected -log sinogram of the
  reference row, computed as the reference figures were.
* ``algotom_reference(sino, theta, center)``: algotom's FBP slice of a -log sinogram (a peer,
  imported only here); ``algotom_centre(sino, ...)``: algotom's Vo centre.
* ``reference()``: the figures in data/real/reference.json (algotom's centres by each method,
  ASTRA's agreement with algotom); ``reference_slices()``: the stored slices of scan 24737.

algotom, h5py and tifffile are imported when called; a test that needs algotom should use
``pytest.importorskip("algotom")``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[2] / "data" / "real"

SCANS = {
    "i13_24737": {"dxchange": "i13_24737_dxchange.h5", "nxtomo": "i13_24737_nxtomo.nxs",
                  "row": 8},
    "tomopy_tooth": {"dxchange": "tomopy_tooth.h5", "row": 0},
}


def real_dir() -> Path:
    """data/real/ in the checkout, else the installed package's copy."""
    if REAL.is_dir():
        return REAL
    from importlib.resources import files

    return Path(str(files("ctflow.data") / "real"))


def real_scan_path(name: str = "i13_24737", fmt: str = "dxchange") -> Path:
    """The bundled scan's file: ``fmt`` "dxchange" (both scans) or "nxtomo" (24737 only)."""
    try:
        return real_dir() / SCANS[name][fmt]
    except KeyError:
        raise ValueError(f"no bundled real scan {name!r} in format {fmt!r}; "
                         f"there are {', '.join(f'{n}/{f}' for n, s in SCANS.items() for f in s if f != 'row')}"
                         ) from None


def real_volume_path() -> Path:
    """VTK's headsq head as one multi-page int16 TIFF (z, y, x) = (93, 64, 64)."""
    return real_dir() / "headsq" / "headsq.tif"


REAL_VOLUME_SPACING_MM = (1.5, 3.2, 3.2)  # z, y, x (VTK's quarter.nhdr: 3.2 3.2 1.5 as x y z)


def load_real_volume() -> dict:
    import tifffile

    return {"volume": tifffile.imread(real_volume_path()), "spacing_mm": REAL_VOLUME_SPACING_MM,
            "path": real_volume_path()}


@lru_cache(maxsize=4)
def _read_dxchange(path: str) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        return {"projections": f["/exchange/data"][...], "flats": f["/exchange/data_white"][...],
                "darks": f["/exchange/data_dark"][...],
                "theta_deg": np.asarray(f["/exchange/theta"][...], dtype=np.float64),
                "attrs": {k: (v.decode() if isinstance(v, bytes) else str(v)) for k, v in f.attrs.items()}}


def load_real_scan(name: str = "i13_24737") -> dict:
    """The bundled scan as numpy arrays (fresh copies).

    Keys: ``projections`` (n_angles, rows, cols), ``flats``, ``darks`` (n, rows, cols), the file's
    own ``theta_deg`` and ``theta_rad``, ``pixel_mm`` (None: not recorded in the source),
    ``row`` (the reference row, the original detector's middle row for 24737), ``path``,
    ``provenance`` (the file's attributes) and ``notes``.
    """
    path = real_scan_path(name)
    d = _read_dxchange(str(path))
    notes = {
        "i13_24737": "Diamond I13-2 scan 24737 as Savu bundles it: rows 59-74 of 135 (16x binned "
                     "detector); one flat, one dark; 91 angles -88.2..91.7999 deg (180 deg, so frames "
                     "0 and 90 are a 0/180 pair); algotom's centre about 85.5-85.9, not the "
                     "geometric 79.5.",
        "tomopy_tooth": "TomoPy's tooth.h5 unchanged: 2 rows x 640 columns, float32 (quarter "
                        "counts), 10 flats, 10 darks; the file's theta is 0..179.0055 deg in steps "
                        "of 180/181 deg; algotom's centre about 295-295.6, not the geometric 319.5.",
    }[name]
    return {"projections": d["projections"].copy(), "flats": d["flats"].copy(),
            "darks": d["darks"].copy(), "theta_deg": d["theta_deg"].copy(),
            "theta_rad": np.deg2rad(d["theta_deg"]), "pixel_mm": None, "row": SCANS[name]["row"],
            "path": path, "provenance": dict(d["attrs"]), "notes": notes}


def load_real_nxtomo() -> dict:
    """Scan 24737's NXtomo copy read plainly by image_key (0 projection, 1 flat, 2 dark)."""
    import h5py

    with h5py.File(real_scan_path("i13_24737", "nxtomo"), "r") as f:
        data = f["entry/instrument/detector/data"][...]
        key = f["entry/instrument/detector/image_key"][...]
        rot = np.asarray(f["entry/sample/rotation_angle"][...], dtype=np.float64)
    return {"projections": data[key == 0], "flats": data[key == 1], "darks": data[key == 2],
            "theta_deg": rot[key == 0], "theta_rad": np.deg2rad(rot[key == 0]), "image_key": key}


def minus_log(projections, flats, darks) -> np.ndarray:
    """-log((P - mean(darks)) / (mean(flats) - mean(darks))), float64, the transmission clipped at
    1e-6 (as data/real/make_real.py computes the reference figures)."""
    f = np.asarray(flats, dtype=np.float64).mean(0)
    d = np.asarray(darks, dtype=np.float64).mean(0)
    t = (np.asarray(projections, dtype=np.float64) - d) / np.clip(f - d, 1e-6, None)
    return -np.log(np.clip(t, 1e-6, None))


def real_sinogram(name: str = "i13_24737", row: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(sinogram (n_angles, cols), theta_rad) of the reference row (or ``row``)."""
    s = load_real_scan(name)
    r = s["row"] if row is None else row
    return minus_log(s["projections"][:, r], s["flats"][:, r], s["darks"][:, r]), s["theta_rad"]


def algotom_centre(sino: np.ndarray, start: float | None = None, stop: float | None = None) -> float:
    """algotom's ``find_center_vo`` (its default search is ncol/2 -+ ncol/16)."""
    import algotom.prep.calculation as calc

    return float(calc.find_center_vo(np.asarray(sino, dtype=np.float64), start=start, stop=stop))


def algotom_reference(sino: np.ndarray, theta: np.ndarray, center: float, *,
                      filter_name: str | None = None) -> np.ndarray:
    """algotom's CPU FBP of a -log sinogram (n_angles, n) at ``center`` (column, 0-based), angles
    ``theta`` in radians: an (n, n) float32 slice, no circle mask; ``filter_name`` None is the
    plain ramp (ASTRA's ram-lak matches it, correlation 0.998 on 24737, no flip), "hann" is
    algotom's default window."""
    import algotom.rec.reconstruction as rec

    return np.asarray(rec.fbp_reconstruction(np.asarray(sino, dtype=np.float32), float(center),
                                             angles=np.asarray(theta, dtype=np.float64),
                                             apply_log=False, gpu=False, ratio=None,
                                             filter_name=filter_name), dtype=np.float32)


def reference() -> dict:
    """data/real/reference.json: per scan, algotom's centres (``vo_default``,
    ``vo_whole_detector``, ``vo_middle_half``, ``pair_phase_correlation``,
    ``pair_least_squares``), the FBP centre used, and ASTRA's correlation with algotom's
    slice in five orientations (``as_is`` is the match)."""
    return json.loads((real_dir() / "reference.json").read_text())


def reference_slices() -> dict:
    """Scan 24737's stored slices at its FBP centre: ``algotom_ramp``, ``algotom_hann``,
    ``astra_ramlak`` (n x n float32) and ``centre``."""
    with np.load(real_dir() / "reference_i13_24737.npz") as z:
        return {k: z[k] for k in z.files}


def disk_corr(a: np.ndarray, b: np.ndarray, radius: float = 0.45) -> float:
    """Pearson correlation of two (n, n) slices inside the disk of radius ``radius`` n."""
    n = a.shape[0]
    y, x = np.mgrid[:n, :n] - (n - 1) / 2
    m = np.hypot(x, y) <= radius * n
    return float(np.corrcoef(np.asarray(a)[m], np.asarray(b)[m])[0, 1])
