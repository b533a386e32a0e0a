"""Rebuild ctflow's bundled real data in data/real/ from its public sources.

    python data/real/make_real.py crop --savu-image-test DIR --tooth FILE --headsq DIR
    python data/real/make_real.py reference

``crop`` reads the originals from the paths given and writes:

* ``i13_24737_nxtomo.nxs`` and ``i13_24737_dxchange.h5``: Diamond Light Source
  I13-2 scan 24737 (proposal mt9396-1) as Savu bundles it in
  ``test_data/data/image_test/`` (github.com/DiamondLightSource/Savu,
  Apache-2.0): 91 uint16 projections of 135 x 160 pixels, one flat and one
  dark frame, and ``angles.txt`` (111 rotation angles in degrees, one per frame
  of the original NeXus file: 10 flat/dark frames, 91 projections, 10
  flat/dark frames). Detector rows 59-74 (16 rows around the middle row 67)
  are kept, all columns and all angles, the counts unchanged.
  ``--savu-image-test`` is that folder (``tiffs/raw_00000.tiff`` ...,
  ``flat_00001.tiff``, ``dark_00001.tiff``, ``angles.txt``).
* ``tomopy_tooth.h5``: TomoPy's ``source/tomopy/data/tooth.h5``
  (github.com/tomopy/tomopy, BSD-3-Clause, UChicago Argonne), copied unchanged
  (it is a DXchange file of 181 projections of 2 x 640 pixels, 10 flats,
  10 darks and its theta). ``--tooth`` is that file.
* ``headsq/headsq.tif``: VTK's ``Data/headsq/quarter.1`` ... ``quarter.93``
  (64 x 64 little-endian int16 slices, spacing 3.2 x 3.2 x 1.5 mm as its
  ``quarter.nhdr`` says; VTK's data, BSD-3-Clause, mirrored in
  github.com/pyvista/vtk-data) as one multi-page int16 TIFF, slices in file
  order, rows as stored. ``--headsq`` is the ``Data/headsq`` folder.

``reference`` computes algotom's and ASTRA's figures on the bundled scans
(algotom and astra-toolbox must be installed; both are peers, never imported by
ctflow) and writes ``reference.json`` and ``reference_i13_24737.npz``.
The sha256 of each source file read is checked against the one recorded here.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

SAVU = {"repository": "https://github.com/DiamondLightSource/Savu",
        "commit": "0dad8303fe51a5ea71b977ed664eafe10b540361",
        "path": "test_data/data/image_test/",
        "licence": "Apache-2.0 (Savu is dual-licensed Apache-2.0 / GPL-3.0; LICENCE.txt)",
        "acknowledgement": "Diamond Light Source, beamline I13-2, proposal mt9396-1 "
                           "(scan 24737)"}
TOMOPY = {"repository": "https://github.com/tomopy/tomopy",
          "commit": "2c94ed18a06f7908b018c6f8e43d320f8a8488f2",
          "path": "source/tomopy/data/tooth.h5",
          "licence": "BSD-3-Clause (TomoPy's LICENSE.txt, UChicago Argonne, LLC)",
          "acknowledgement": "Advanced Photon Source (DXchange layout of APS 2-BM/32-ID), "
                             "as bundled by TomoPy"}
VTK = {"repository": "https://github.com/pyvista/vtk-data",
       "commit": "126ee906165a8b2f984f08259a4a2d32cf3b3409",
       "path": "Data/headsq/quarter.1 ... quarter.93 (and quarter.nhdr)",
       "licence": "BSD-3-Clause (VTK's data, Copyright.txt: Ken Martin, Will Schroeder, "
                  "Bill Lorensen); the mirror repository is Apache-2.0",
       "acknowledgement": "Kitware's VTK data (VTKData), the headsq quarter-resolution head"}

# sha256 of the originals (for the 91 projections and the 93 slices: of their bytes
# concatenated in file order); crop refuses other inputs
EXPECTED_SHA256 = {
    "angles.txt": "c4b47e4bc56c58dd595038db7442366533711779ac0734776822e6ed21445444",
    "flat_00001.tiff": "aadd327726ffc3e8ea7624e4e8c59296c3b873b750ebac45c7da17cdb4df544a",
    "dark_00001.tiff": "d337e0c5282b6e3979426d9dac0fa0bffe6f758781b3e06ffcc25ae23fe42adf",
    "tiffs/raw_00000.tiff..raw_00090.tiff":
        "de55dcd765bc9b80589370b826e20833b904301f49d5736d79151d5138d21f9e",
    "tooth.h5": "ab1d9bd073b7fb1beae4defa991c2a2626605c5cf1f4be0d0203656bc47b6489",
    "quarter.1..quarter.93": "74011a3339b1a56ca85c8c6920a46c0f80bddcc660bd9f78512888e06c496ce3",
    "quarter.nhdr": "43430dd3b3db25bd535a2583be16110ca31c1dee4310e3c3e2134cc270739afb",
}

ROWS = (59, 75)  # detector rows kept from scan 24737 (original height 135; middle row 67)
N_DARK_FLAT = 10  # flat/dark frames before the projections in angles.txt


def sha256(*paths: Path) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()


def check(key: str, *paths: Path) -> str:
    got = sha256(*paths)
    if got != EXPECTED_SHA256[key]:
        sys.exit(f"{paths[0]}: sha256 {got} is not the recorded original's ({key})")
    return got


# ----------------------------------------------------------------------------- crop

def read_savu_image_test(folder: Path) -> dict:
    import tifffile

    folder = Path(folder)
    files = sorted((folder / "tiffs").glob("raw_*.tiff"))
    if len(files) != 91:
        sys.exit(f"{folder}/tiffs: expected 91 raw_*.tiff files, found {len(files)}")
    proj = np.stack([tifffile.imread(f) for f in files])
    flat = tifffile.imread(folder / "flat_00001.tiff")
    dark = tifffile.imread(folder / "dark_00001.tiff")
    angles = np.array([float(v) for v in (folder / "angles.txt").read_text().split()])
    if angles.size != N_DARK_FLAT + 91 + N_DARK_FLAT:
        sys.exit(f"{folder}/angles.txt: expected 111 angles, found {angles.size}")
    for name, a in (("flat", flat), ("dark", dark)):
        # stored as float32, but whole counts within uint16: converted without loss
        if not (np.all(a == np.round(a)) and a.min() >= 0 and a.max() <= 65535):
            sys.exit(f"{folder}: the {name} frame does not hold uint16 counts")
    return {"proj": proj, "flat": flat.astype(np.uint16), "dark": dark.astype(np.uint16),
            "angles_all": angles, "theta_deg": angles[N_DARK_FLAT:N_DARK_FLAT + 91],
            "sha256": {"angles.txt": check("angles.txt", folder / "angles.txt"),
                       "flat_00001.tiff": check("flat_00001.tiff", folder / "flat_00001.tiff"),
                       "dark_00001.tiff": check("dark_00001.tiff", folder / "dark_00001.tiff"),
                       "tiffs/raw_00000.tiff..raw_00090.tiff":
                           check("tiffs/raw_00000.tiff..raw_00090.tiff", *files)}}


def _gz(f, name, data, **attrs):
    ds = f.create_dataset(name, data=data, compression="gzip", compression_opts=9, shuffle=True,
                          chunks=data.shape if data.ndim < 3 else (1,) + data.shape[1:])
    for k, v in attrs.items():
        ds.attrs[k] = v
    return ds


def write_24737(src: dict, out: Path) -> dict:
    import h5py

    r0, r1 = ROWS
    proj = src["proj"][:, r0:r1]
    flat = src["flat"][None, r0:r1]
    dark = src["dark"][None, r0:r1]
    theta = src["theta_deg"]
    crop = (f"detector rows {r0}..{r1 - 1} of 135 kept (all 160 columns, all 91 projections); "
            "counts unchanged; flat and dark converted from float32 to uint16 without loss")
    prov = {"source_repository": SAVU["repository"], "source_commit": SAVU["commit"],
            "source_path": SAVU["path"], "licence": SAVU["licence"],
            "acknowledgement": SAVU["acknowledgement"], "crop": crop,
            "made_by": "data/real/make_real.py crop"}

    dx = out / "i13_24737_dxchange.h5"
    with h5py.File(dx, "w") as f:
        for k, v in prov.items():
            f.attrs[k] = v
        f.attrs["implements"] = "exchange:measurement"
        ex = f.create_group("exchange")
        _gz(ex, "data", proj, axes="theta:y:x", units="counts", description="transmission")
        _gz(ex, "data_white", flat, axes="theta_white:y:x", units="counts")
        _gz(ex, "data_dark", dark, axes="theta_dark:y:x", units="counts")
        ex.create_dataset("theta", data=theta).attrs["units"] = "degrees"
        src_g = f.create_group("measurement/instrument/source")
        src_g.create_dataset("name", data="Diamond Light Source")
        f.create_dataset("measurement/instrument/name", data="I13-2")

    # NXtomo: one dark, one flat, then the projections, as one detector stack with image_key
    nx = out / "i13_24737_nxtomo.nxs"
    data = np.concatenate([dark, flat, proj]).astype(np.uint16)
    key = np.array([2, 1] + [0] * proj.shape[0], dtype=np.int32)
    # the dark and flat frames take the first projection's angle, as the flat and dark frames of
    # the original file do (angles.txt: 10 frames at -88.2 before the projections)
    rot = np.concatenate([[theta[0], theta[0]], theta])
    with h5py.File(nx, "w") as f:
        f.attrs["NX_class"] = "NXroot"
        f.attrs["default"] = "entry"
        for k, v in prov.items():
            f.attrs[k] = v
        e = f.create_group("entry")
        e.attrs["NX_class"] = "NXentry"
        e.attrs["default"] = "data"
        e.create_dataset("definition", data="NXtomo")
        e.create_dataset("title", data="Diamond I13-2 scan 24737 (Savu test data), rows 59-74")
        inst = e.create_group("instrument")
        inst.attrs["NX_class"] = "NXinstrument"
        s = inst.create_group("source")
        s.attrs["NX_class"] = "NXsource"
        s.create_dataset("name", data="Diamond Light Source")
        s.create_dataset("type", data="Synchrotron X-ray Source")
        s.create_dataset("probe", data="x-ray")
        det = inst.create_group("detector")
        det.attrs["NX_class"] = "NXdetector"
        _gz(det, "data", data, units="counts", interpretation="image")
        det.create_dataset("image_key", data=key)
        # the source records no pixel size and no distances: none are written
        smp = e.create_group("sample")
        smp.attrs["NX_class"] = "NXsample"
        smp.create_dataset("rotation_angle", data=rot).attrs["units"] = "degree"
        d = e.create_group("data")
        d.attrs["NX_class"] = "NXdata"
        d.attrs["signal"] = "data"
        d["data"] = det["data"]
        d["image_key"] = det["image_key"]
        d["rotation_angle"] = smp["rotation_angle"]
    return {"dxchange": dx.name, "nxtomo": nx.name, "rows": [r0, r1 - 1],
            "projections": list(proj.shape), "theta_deg_first_last": [float(theta[0]),
                                                                     float(theta[-1])]}


def write_headsq(folder: Path, out: Path) -> dict:
    import tifffile

    folder = Path(folder)
    slices = [folder / f"quarter.{i}" for i in range(1, 94)]
    check("quarter.nhdr", folder / "quarter.nhdr")
    check("quarter.1..quarter.93", *slices)
    nhdr = (folder / "quarter.nhdr").read_text()
    for need in ("sizes: 64 64 93", "spacings: 3.2 3.2 1.5", "endian: little", "type: short"):
        if need not in nhdr:
            sys.exit(f"{folder}/quarter.nhdr: expected {need!r}")
    vol = np.stack([np.fromfile(f, dtype="<i2").reshape(64, 64) for f in slices])
    d = out / "headsq"
    d.mkdir(exist_ok=True)
    tifffile.imwrite(d / "headsq.tif", vol, metadata={
        "spacing_mm_zyx": [1.5, 3.2, 3.2], "source": VTK["repository"] + " " + VTK["path"],
        "licence": "BSD-3-Clause (VTK data)"})
    return {"path": "headsq/headsq.tif", "shape": list(vol.shape), "dtype": "int16",
            "spacing_mm_zyx": [1.5, 3.2, 3.2], "min": int(vol.min()), "max": int(vol.max())}


def crop(args) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = read_savu_image_test(Path(args.savu_image_test))
    info = {"i13_24737": write_24737(src, out) | {"source_sha256": src["sha256"]}}
    tooth = Path(args.tooth)
    check("tooth.h5", tooth)
    shutil.copyfile(tooth, out / "tomopy_tooth.h5")
    info["tomopy_tooth"] = {"path": "tomopy_tooth.h5", "sha256": sha256(tooth)}
    info["headsq"] = write_headsq(Path(args.headsq), out)
    (out / "sources.json").write_text(json.dumps(info, indent=1) + "\n")
    print(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "source_sha256"}
                      for k, v in info.items()}, indent=1))


# ------------------------------------------------------------------------ reference

def load_scan(name: str) -> dict:
    """The bundled scan as arrays (the same reading as tests/tasks/real_data.py)."""
    import h5py

    path = HERE / {"i13_24737": "i13_24737_dxchange.h5", "tomopy_tooth": "tomopy_tooth.h5"}[name]
    with h5py.File(path, "r") as f:
        return {"projections": f["/exchange/data"][...], "flats": f["/exchange/data_white"][...],
                "darks": f["/exchange/data_dark"][...],
                "theta_deg": np.asarray(f["/exchange/theta"][...], dtype=np.float64)}


def minus_log(proj, flats, darks) -> np.ndarray:
    """-log of the flat/dark-corrected projections (flats and darks averaged; transmission
    clipped to [1e-6, inf) before the log)."""
    f = flats.astype(np.float64).mean(0)
    d = darks.astype(np.float64).mean(0)
    t = (proj.astype(np.float64) - d) / np.clip(f - d, 1e-6, None)
    return -np.log(np.clip(t, 1e-6, None))


def ls_pair_center(p0: np.ndarray, p180: np.ndarray, step: float = 0.05) -> float:
    """Least squares: the c minimising mean (p0(x) - p180(2c - x))^2 over the overlap
    (p0, p180: (rows, n) -log projections at 0 and 180 degrees), c in [n/4, 3n/4]."""
    n = p0.shape[-1]
    x = np.arange(n, dtype=np.float64)
    best = (np.nan, np.inf)
    for c in np.arange(0.25 * n, 0.75 * n + step / 2, step):
        xs = 2 * c - x
        m = (xs >= 0) & (xs <= n - 1)
        r = np.mean([(a[m] - np.interp(xs[m], x, b)) ** 2 for a, b in zip(p0, p180, strict=True)])
        if r < best[1]:
            best = (float(c), r)
    return round(best[0], 3)


def astra_fbp_centred(sino: np.ndarray, theta_rad: np.ndarray, center: float) -> np.ndarray:
    """ASTRA's CPU FBP (ram-lak, linear projector) after shifting the sinogram so that the
    centre sits at (n - 1) / 2; ASTRA's output as it comes (no flip)."""
    import astra
    import scipy.ndimage as ndi

    n = sino.shape[1]
    s = ndi.shift(sino, (0, (n - 1) / 2 - center), order=3, mode="nearest")
    vg = astra.create_vol_geom(n, n)
    pg = astra.create_proj_geom("parallel", 1.0, n, np.asarray(theta_rad, dtype=np.float64))
    sid = astra.data2d.create("-sino", pg, s.astype(np.float32))
    rid = astra.data2d.create("-vol", vg)
    pid = astra.create_projector("linear", pg, vg)
    cfg = astra.astra_dict("FBP")
    cfg.update(ReconstructionDataId=rid, ProjectionDataId=sid, ProjectorId=pid)
    alg = astra.algorithm.create(cfg)
    astra.algorithm.run(alg)
    out = astra.data2d.get(rid)
    astra.algorithm.delete(alg)
    astra.data2d.delete([sid, rid])
    astra.projector.delete(pid)
    return out


def disk_corr(a: np.ndarray, b: np.ndarray, radius: float = 0.45) -> float:
    n = a.shape[0]
    y, x = np.mgrid[:n, :n] - (n - 1) / 2
    m = np.hypot(x, y) <= radius * n
    return float(np.corrcoef(a[m], b[m])[0, 1])


def reference_for(name: str, row: int) -> tuple[dict, dict]:
    import warnings

    import algotom.prep.calculation as calc
    import algotom.rec.reconstruction as rec

    s = load_scan(name)
    ml = minus_log(s["projections"], s["flats"], s["darks"])
    sino = ml[:, row]
    n = sino.shape[1]
    theta_rad = np.deg2rad(s["theta_deg"])
    out = {"row": row, "shape": list(sino.shape), "geometric_centre": (n - 1) / 2,
           "theta_deg_first_last_step": [float(s["theta_deg"][0]), float(s["theta_deg"][-1]),
                                         float(np.mean(np.diff(s["theta_deg"])))]}
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out["vo_default"] = float(calc.find_center_vo(sino))
        out["vo_default_range"] = [n // 2 - n // 16, n // 2 + n // 16]
        out["vo_whole_detector"] = float(calc.find_center_vo(sino, start=0, stop=n - 1))
        out["vo_whole_detector_warning"] = "; ".join(sorted({str(x.message) for x in w}))
    out["vo_middle_half"] = float(calc.find_center_vo(sino, start=n // 4, stop=3 * n // 4))
    # 0/180 pair: the last projection is the first one's 180-degree partner (see README)
    t = np.exp(-ml)
    out["pair_indices"] = [0, int(ml.shape[0] - 1)]
    out["pair_phase_correlation"] = float(
        calc.find_center_based_phase_correlation(t[0], t[-1]))
    out["pair_least_squares"] = ls_pair_center(ml[0], ml[-1])
    c = out["vo_default"]
    out["fbp_centre"] = c
    slices = {}
    slices["algotom_ramp"] = rec.fbp_reconstruction(sino, c, angles=theta_rad, apply_log=False,
                                                    gpu=False, filter_name=None, ratio=None)
    slices["algotom_hann"] = rec.fbp_reconstruction(sino, c, angles=theta_rad, apply_log=False,
                                                    gpu=False, ratio=None)
    a = astra_fbp_centred(sino, theta_rad, c)
    slices["astra_ramlak"] = a
    ref = slices["algotom_ramp"]
    orient = {"as_is": a, "flipud": a[::-1], "fliplr": a[:, ::-1], "rot180": a[::-1, ::-1],
              "transpose": a.T}
    out["astra_vs_algotom_ramp_corr"] = {k: round(disk_corr(ref, v), 5) for k, v in orient.items()}
    out["astra_vs_algotom_hann_corr_as_is"] = round(disk_corr(slices["algotom_hann"], a), 5)
    m = np.hypot(*(np.mgrid[:n, :n] - (n - 1) / 2)) <= 0.45 * n
    out["astra_over_algotom_ramp_scale"] = round(float(np.sum(a[m] * ref[m]) /
                                                       np.sum(ref[m] ** 2)), 5)
    return out, slices


def reference(args) -> None:
    from importlib.metadata import version

    import astra

    res = {"algotom": version("algotom"), "astra": astra.__version__,
           "sinogram": "-log((P - mean(D)) / (mean(F) - mean(D))), transmission clipped at 1e-6",
           "fbp": "algotom fbp_reconstruction(sino, centre, angles=theta_rad, apply_log=False, "
                  "gpu=False, ratio=None, filter_name=None | 'hann'); ASTRA FBP (ram-lak, "
                  "linear projector) of the sinogram shifted by (n-1)/2 - centre (cubic)",
           "correlation": "Pearson, inside the disk of radius 0.45 n about the slice centre"}
    r, slices = reference_for("i13_24737", row=8)
    res["i13_24737"] = r
    np.savez_compressed(HERE / "reference_i13_24737.npz",
                        **{k: v.astype(np.float32) for k, v in slices.items()},
                        centre=np.float64(r["fbp_centre"]))
    res["tomopy_tooth"], _ = reference_for("tomopy_tooth", row=0)
    (HERE / "reference.json").write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("crop", help="rebuild the bundled files from the originals")
    c.add_argument("--savu-image-test", required=True, help="Savu's test_data/data/image_test")
    c.add_argument("--tooth", required=True, help="TomoPy's source/tomopy/data/tooth.h5")
    c.add_argument("--headsq", required=True, help="VTK's Data/headsq folder")
    c.add_argument("--out", default=str(HERE))
    sub.add_parser("reference", help="algotom's and ASTRA's figures on the bundled scans")
    args = ap.parse_args(argv)
    crop(args) if args.cmd == "crop" else reference(args)


if __name__ == "__main__":
    main()
