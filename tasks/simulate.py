"""``simulate``: a simulated CT scanner with ground truth (artifact kind ``zarr/scan``).

A phantom (``hand``, ``industrial``, ``sphere``, ``cylinder``, ``tube``,
``torus``, ``shepp-logan``) is scanned in parallel, fan or cone beam with a
polychromatic tube spectrum (or a single energy) and a detector with Poisson
noise, gain variation, unstable (ring) pixels, dead and hot pixels, zingers,
and 14-bit counts. Analytic phantoms are projected exactly; the hand and the
industrial part are voxel phantoms projected with Joseph's method, chunk-
parallel over detector rows (and over angles in cone beam).

Geometry convention (see :mod:`ctflow.tasks.kernels.acquire.project`): the rotation
axis is the volume's z axis through its centre ``(n - 1) / 2``; detector rows
run along +z and columns along ``u = (cos t, sin t, 0)``; the rays of angle
``t`` run along ``d = (-sin t, cos t, 0)``; the source (fan, cone) sits at
``-R d`` and the flat detector at ``+D d``. Angles start at 0 and increase:
``t_k = k * arc / n_angles``, 180 degrees in parallel beam, 360 in fan and cone.

Output group
------------
``projections`` (n_angles, n_rows, n_cols) uint16, the main array, chunked
(n_angles, row chunk, n_cols); ``flats`` and ``darks`` (n, n_rows, n_cols)
uint16; ``angles`` (n_angles,) float64 radians; ``truth/labels`` (z, y, x)
uint8 (0 air, 1 soft tissue or the part, 2+ each bone or insert),
``truth/mu`` (z, y, x) float32 in 1/mm at the spectrum's effective energy,
``truth/materials`` (z, y, x) uint8 (index into ``scanner.materials``).
Attributes ``geometry`` and ``scanner`` describe the scan (see
:func:`scan_geometry` and :func:`scanner_attrs`).

The same seed gives the same bytes whatever the chunking: phantoms are
rasterised voxel by voxel and every random number is a function of its
(seed, stream, frame, row, column) counter.
"""

from __future__ import annotations

import math
import time
from typing import Literal

import numpy as np
from dask import delayed
from pydantic import Field, model_validator

from ctflow import Params, PlannedArray, StageContext, Task
from ctflow.artifacts import ngff_multiscale

from ._lazy import lazy_module
from .kernels.acquire import spectrum
from .kernels.acquire.counts import FULL_SCALE

da = lazy_module("dask.array")
detector = lazy_module("ctflow.tasks.kernels.acquire.detector")
phantoms = lazy_module("ctflow.tasks.kernels.acquire.phantoms")
raypaths = lazy_module("ctflow.tasks.kernels.acquire.raypaths")

VERSION = "1"
ANALYTIC = ("sphere", "cylinder", "tube", "torus", "shepp-logan")


class SimulateParams(Params):
    """Parameters of the simulated scan. Lengths in mm, angles in degrees."""

    phantom: Literal["hand", "industrial", "sphere", "cylinder", "tube", "torus", "shepp-logan"] = Field(
        "hand", description="the object scanned: the study's hand, the industrial part, or an analytic phantom")
    shape: tuple[int, int, int] = Field((64, 64, 64), description="the phantom volume [z, y, x] in voxels")
    voxel_size: float = Field(0.15, gt=0, description="mm (the study's PCAT scanner: 0.15)")
    seed: int = Field(0, ge=0, description="the random seed of the phantom's texture and of every detector effect")
    # phantom options
    n_bones: int = Field(5, ge=4, le=5, description="hand: the number of finger bones")
    gap_voxels: float = Field(1.5, gt=0, le=10, description="hand: closest surface gap of two bones, voxels")
    wall_voxels: float = Field(1.5, gt=0, le=10, description="industrial: the thin wall, voxels")
    material: str = Field("aluminium", description="analytic phantoms' material")
    radius_mm: float | None = Field(None, gt=0, description="analytic phantoms: the (outer) radius, mm; "
                                    "default 0.6 of the volume's half-width (torus: 0.5)")
    inner_radius_mm: float | None = Field(None, gt=0, description="tube: the bore's radius, mm; default 0.4 of "
                                          "the volume's half-width")
    minor_radius_mm: float | None = Field(None, gt=0, description="torus: the tube's radius, mm; default 0.2 of "
                                          "the volume's half-width")
    length_mm: float | None = Field(None, gt=0, description="cylinder, tube: the length, mm; default 1.4 times "
                                    "the volume's half-width")
    axis: Literal["x", "y", "z"] = Field("z", description="cylinder, tube, torus: the body's axis")
    center_mm: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="analytic phantoms' centre [z, y, x]")
    # geometry
    geometry: Literal["parallel", "fan", "cone"] = Field("parallel", description="the beam")
    angles: int = Field(720, ge=1, le=100000, description="the number of projections")
    arc_deg: float | None = Field(None, gt=0, le=360, description="default 180 (parallel) or 360 (fan, cone)")
    source_origin_mm: float | None = Field(None, gt=0, description="fan, cone: source to rotation axis, mm; "
                                           "default from half_fan_deg or half_cone_deg")
    origin_detector_mm: float | None = Field(None, ge=0, description="fan, cone: rotation axis to detector, mm; "
                                             "default source_origin_mm")
    half_fan_deg: float = Field(10.0, gt=0, lt=60, description="fan: sets the source distance when it is not given")
    half_cone_deg: float = Field(2.0, gt=0, lt=30, description="cone: sets the source distance when it is not given")
    n_cols: int | None = Field(None, ge=1, description="detector columns; default: the volume's width "
                               "(parallel), or what covers the phantom (fan, cone)")
    n_rows: int | None = Field(None, ge=1, description="cone only; parallel and fan have one row per slice")
    pixel_pitch_mm: tuple[float, float] | None = Field(None, description="[row, col]; default: voxel x magnification")
    center_offset_px: float = Field(0.0, description="rotation-axis offset from the detector centre, columns")
    # spectrum
    spectrum: Literal["kramers", "mono"] = Field("kramers", description="'kramers': a polychromatic tube "
                                                 "spectrum (beam hardening included); 'mono': one energy")
    kvp: float = Field(60.0, ge=12, le=150, description="kramers: the tube voltage, kV")
    filter_al_mm: float = Field(2.5, ge=0, description="kramers: aluminium filtration, mm")
    filter_cu_mm: float = Field(0.0, ge=0, description="kramers: copper filtration, mm")
    energy_kev: float = Field(40.0, ge=10, le=150, description="mono: the beam energy")
    energy_bin_kev: float = Field(2.0, gt=0, le=20, description="kramers: the width of the spectrum's energy "
                                  "bins, keV")
    # detector
    photons_per_pixel: float = Field(10000.0, gt=0, description="mean detected photons per open-beam pixel")
    counts_per_photon: float = Field(1.0, gt=0, description="detector counts per detected photon")
    noise: bool = Field(True, description="Poisson photon noise and read noise; false: the expected counts")
    dark_level: float = Field(100.0, ge=0, description="counts")
    read_noise: float = Field(2.0, ge=0, description="counts, standard deviation")
    gain_sigma: float = Field(0.01, ge=0, le=0.5, description="relative standard deviation of the pixels' gain")
    ring_fraction: float = Field(0.002, ge=0, le=1, description="fraction of pixels whose gain differs between "
                                 "the flats and the projections (rings)")
    ring_strength: float = Field(0.03, ge=0, le=0.5, description="relative gain change of those pixels, up or down")
    dead_fraction: float = Field(1e-4, ge=0, le=1, description="fraction of dead pixels (no counts)")
    hot_fraction: float = Field(1e-4, ge=0, le=1, description="fraction of hot (saturated) pixels")
    zinger_fraction: float = Field(1e-4, ge=0, le=1, description="fraction of pixels per frame hit by a zinger")
    zinger_strength: float = Field(0.5, ge=0, le=1, description="a zinger adds up to this fraction of full scale")
    n_flats: int = Field(10, ge=1, description="flat (open-beam) frames")
    n_darks: int = Field(10, ge=1, description="dark (beam-off) frames")

    @model_validator(mode="after")
    def _check(self):
        if min(self.shape) < 2:
            raise ValueError(f"shape = {list(self.shape)}: every side must be at least 2 voxels")
        if self.material not in spectrum.material_names():
            raise ValueError(f"material = {self.material!r}: must be one of {', '.join(spectrum.material_names())}")
        top = self.dark_level + self.photons_per_pixel * self.counts_per_photon * (1 + 4 * self.gain_sigma)
        if top > FULL_SCALE:
            raise ValueError(
                f"photons_per_pixel = {self.photons_per_pixel:g}: the open beam would reach {top:.0f} counts, "
                f"above the 14-bit full scale {FULL_SCALE}; lower photons_per_pixel or counts_per_photon"
            )
        if self.dead_fraction + self.hot_fraction > 1:
            raise ValueError("dead_fraction + hot_fraction must not exceed 1")
        if self.geometry != "cone" and self.n_rows is not None:
            raise ValueError("n_rows: only cone beam takes it; parallel and fan have one detector row per slice")
        return self


# ---------------------------------------------------------------- geometry and spectrum


def scan_geometry(p: SimulateParams) -> dict:
    """The scan's ``geometry`` attribute (lengths in mm, angles in degrees)."""
    nz, ny, nx = p.shape
    v = p.voxel_size
    arc = p.arc_deg or (180.0 if p.geometry == "parallel" else 360.0)
    r_obj = 0.5 * max(nx, ny) * v  # the circle that holds the phantom's cylinder
    g: dict = {"type": p.geometry, "n_angles": p.angles, "arc_deg": arc, "voxel_size_mm": v,
               "volume_shape": [nz, ny, nx]}
    if p.geometry == "parallel":
        pitch = tuple(p.pixel_pitch_mm or (v, v))
        n_rows, n_cols = nz, p.n_cols or nx
        r_src = r_det = None
    else:
        if p.source_origin_mm is not None:
            r_src = p.source_origin_mm
        elif p.geometry == "fan":
            r_src = r_obj / math.sin(math.radians(p.half_fan_deg))
        else:
            r_src = nz * v / (2 * math.tan(math.radians(p.half_cone_deg)))
        r_src = max(r_src, 1.05 * r_obj * math.sqrt(2))
        r_det = p.origin_detector_mm if p.origin_detector_mm is not None else r_src
        mag = (r_src + r_det) / r_src
        pitch = tuple(p.pixel_pitch_mm or (v * mag, v * mag))
        n_rows = (p.n_rows or nz) if p.geometry == "cone" else nz
        half = (r_src + r_det) * math.tan(math.asin(min(0.999, r_obj / r_src))) / pitch[1]
        n_cols = p.n_cols or 2 * int(math.ceil(half + 1 + abs(p.center_offset_px)))
        g["source_origin_mm"], g["origin_detector_mm"] = r_src, r_det
        g["magnification"] = mag
        g["half_fan_deg"] = math.degrees(math.atan(0.5 * n_cols * pitch[1] / (r_src + r_det)))
        if p.geometry == "cone":
            g["half_cone_deg"] = math.degrees(math.atan(0.5 * n_rows * pitch[0] / (r_src + r_det)))
    if p.geometry == "parallel":
        g["source_origin_mm"] = g["origin_detector_mm"] = None
        g["magnification"] = 1.0
    if p.geometry == "fan" and pitch[0] != v * g["magnification"]:
        raise ValueError(f"pixel_pitch_mm = {list(pitch)}: in fan beam the row pitch must be voxel_size x "
                         f"magnification = {v * g['magnification']:g} mm (one detector row per slice)")
    if p.geometry == "parallel" and pitch[0] != v:
        raise ValueError(f"pixel_pitch_mm = {list(pitch)}: in parallel beam the row pitch must be voxel_size = {v:g} mm")
    g.update({"n_rows": n_rows, "n_cols": n_cols, "pixel_pitch_mm": [float(pitch[0]), float(pitch[1])],
              "center_col": (n_cols - 1) / 2 + p.center_offset_px, "center_row": (n_rows - 1) / 2})
    return g


def angles_rad(geometry: dict) -> np.ndarray:
    """(n_angles,) float64: ``k * arc / n``, radians."""
    n = geometry["n_angles"]
    return np.arange(n, dtype=np.float64) * math.radians(geometry["arc_deg"]) / n


def make_spectrum(p: SimulateParams) -> spectrum.Spectrum:
    if p.spectrum == "mono":
        return spectrum.monochromatic(p.energy_kev)
    return spectrum.kramers(p.kvp, filter_al_mm=p.filter_al_mm, filter_cu_mm=p.filter_cu_mm, bin_kev=p.energy_bin_kev)


def make_phantom(p: SimulateParams) -> phantoms.Phantom:
    if p.phantom == "hand":
        return phantoms.hand(p.shape, p.voxel_size, seed=p.seed, n_bones=p.n_bones, gap_voxels=p.gap_voxels)
    if p.phantom == "industrial":
        return phantoms.industrial(p.shape, p.voxel_size, seed=p.seed, wall_voxels=p.wall_voxels)
    return phantoms.analytic(p.phantom, p.shape, p.voxel_size, material=p.material, radius_mm=p.radius_mm,
                             inner_radius_mm=p.inner_radius_mm, length_mm=p.length_mm,
                             minor_radius_mm=p.minor_radius_mm, axis=p.axis, centre_mm=p.center_mm)


# ---------------------------------------------------------------- chunk functions


def _projection_block(ph, g, mu_table, weight, table, a0, a1, r0, r1, det, gain, state):
    theta = angles_rad(g)[a0:a1]
    paths = raypaths.path_lengths(ph, g, theta, r0, r1)
    trans = spectrum.transmission_from_paths(paths, mu_table, weight, table)
    out = np.empty(trans.shape, dtype=np.uint16)
    return detector.expose(trans, a0, r0, detector.STREAM_PROJECTION, det["seed"], det["photons"], gain[r0:r1],
                           state[r0:r1], det["dark"], det["read"], det["cpp"], det["zf"], det["zs"], det["noise"], out)


def _truth_block(ph, mu_eff, z0, z1, paths):
    import zarr

    frac, labels, mats = ph.rasterise(z0, z1)
    mu_vol = (frac.astype(np.float64) @ mu_eff).astype(np.float32)
    zarr.open_array(paths["labels"], mode="r+")[z0:z1] = labels
    zarr.open_array(paths["mu"], mode="r+")[z0:z1] = mu_vol
    zarr.open_array(paths["materials"], mode="r+")[z0:z1] = mats
    return int(labels.size)


# ---------------------------------------------------------------- the stage


def scanner_attrs(p: SimulateParams, spec: spectrum.Spectrum, ph: phantoms.Phantom, e_eff: float) -> dict:
    """The scan's ``scanner`` attribute."""
    mats = {m: float(spectrum.mu(m, np.array([e_eff]))[0]) for m in ph.materials}
    return {
        "spectrum_model": "kramers" if spec.polychromatic else "mono",
        "kvp": spec.kvp, "filter_al_mm": p.filter_al_mm, "filter_cu_mm": p.filter_cu_mm,
        "spectrum": [[float(e), float(w)] for e, w in zip(spec.energy_kev, spec.weight, strict=True)],
        "polychromatic": spec.polychromatic,
        "mean_energy_kev": spec.mean_energy(),
        "effective_energy_kev": e_eff,
        "effective_energy_definition": f"mono-energy with the spectrum's attenuation after "
                                       f"{_ref_thickness(p):g} mm of {ph.main_material}",
        "mu_water_per_mm": float(spectrum.mu("water", np.array([e_eff]))[0]),
        "mu_per_mm": mats,
        "materials": {str(i + 1): m for i, m in enumerate(ph.materials)} | {"0": "air"},
        "labels": {str(k): v for k, v in ph.label_names.items()},
        "phantom": p.phantom, "seed": p.seed,
        "photons_per_pixel": p.photons_per_pixel, "counts_per_photon": p.counts_per_photon,
        "detector": "photon counting, 14-bit", "full_scale": FULL_SCALE, "noise": p.noise,
        "dark_level": p.dark_level, "read_noise": p.read_noise, "gain_sigma": p.gain_sigma,
        "ring_fraction": p.ring_fraction, "ring_strength": p.ring_strength,
        "dead_fraction": p.dead_fraction, "hot_fraction": p.hot_fraction,
        "zinger_fraction": p.zinger_fraction, "zinger_strength": p.zinger_strength,
        "attenuation_tables": "NIST XCOM / Hubbell & Seltzer (NIST SRD 126); see data/README.md",
        "simulated": True,
    }


def _ref_thickness(p: SimulateParams) -> float:
    return 0.5 * min(p.shape[1], p.shape[2]) * p.voxel_size


def run(ctx: StageContext) -> dict:
    p: SimulateParams = ctx.params
    t_start = time.perf_counter()
    g = scan_geometry(p)
    spec = make_spectrum(p)
    ph = make_phantom(p)
    e_eff = spec.effective_energy(ph.main_material, _ref_thickness(p))
    mu_table = spec.mu_table(ph.channels)  # (channels, energies) 1/mm
    mu_eff = spec.mu_table(ph.channels) if not spec.polychromatic else np.stack(
        [spectrum.mu(c, np.array([e_eff])) for c in ph.channels])
    mu_eff = mu_eff[:, 0]
    group = ctx.group()
    nz, ny, nx = p.shape

    # ground truth, slab by slab
    truth = group.require_group("truth")
    vchunks = ctx.default_chunks((nz, ny, nx))
    paths = {}
    for name, dtype in (("labels", "uint8"), ("mu", "float32"), ("materials", "uint8")):
        truth.create_array(name, shape=(nz, ny, nx), chunks=vchunks, dtype=dtype, fill_value=0, overwrite=True,
                           dimension_names=("z", "y", "x"))
        paths[name] = str(ctx.path / "data.zarr" / "truth" / name)
    zc = vchunks[0]
    writes = [delayed(_truth_block, pure=False)(ph, mu_eff, z0, min(nz, z0 + zc), paths) for z0 in range(0, nz, zc)]
    ctx.compute(writes, label="truth")
    scale = [p.voxel_size] * 3
    # one multiscale per group (NGFF): the truth's image is mu; labels and materials lie beside it, on its grid
    truth.attrs["ome"] = {"version": "0.5", "multiscales": [ngff_multiscale("mu", axes=("z", "y", "x"), scale=scale)]}
    truth["mu"].attrs.update({"units": "1/mm", "energy_kev": e_eff})
    truth["labels"].attrs.update({"labels": {str(k): v for k, v in ph.label_names.items()}})
    t_truth = time.perf_counter()

    # detector maps, flats and darks
    n_rows, n_cols, n_angles = g["n_rows"], g["n_cols"], g["n_angles"]
    gain, ring, state = detector.pixel_maps(n_rows, n_cols, p.seed, p.gain_sigma, p.dead_fraction, p.hot_fraction,
                                            p.ring_fraction, p.ring_strength)
    det = {"seed": p.seed, "photons": p.photons_per_pixel, "dark": p.dark_level, "read": p.read_noise,
           "cpp": p.counts_per_photon, "zf": p.zinger_fraction, "zs": p.zinger_strength, "noise": p.noise}
    flats = detector.expose(np.ones((p.n_flats, n_rows, n_cols)), 0, 0, detector.STREAM_FLAT, p.seed,
                            p.photons_per_pixel, gain, state, p.dark_level, p.read_noise, p.counts_per_photon,
                            p.zinger_fraction, p.zinger_strength, p.noise,
                            np.empty((p.n_flats, n_rows, n_cols), np.uint16))
    darks = detector.expose(np.zeros((p.n_darks, n_rows, n_cols)), 0, 0, detector.STREAM_DARK, p.seed,
                            p.photons_per_pixel, gain, state, p.dark_level, p.read_noise, p.counts_per_photon,
                            p.zinger_fraction, p.zinger_strength, p.noise,
                            np.empty((p.n_darks, n_rows, n_cols), np.uint16))
    row_chunk = max(1, min(ctx.chunks[0], n_rows))
    ctx.write_array("flats", flats, chunks=(p.n_flats, row_chunk, n_cols))
    ctx.write_array("darks", darks, chunks=(p.n_darks, row_chunk, n_cols))
    ctx.write_array("angles", angles_rad(g), chunks=(n_angles,), attrs={"units": "rad"})

    # projections: row blocks (and angle blocks in cone beam)
    proj_gain = gain * ring
    table = None
    if spec.polychromatic and len(ph.channels) <= 2:
        longest = 1.1 * math.sqrt(nz * nz + ny * ny + nx * nx) * p.voxel_size
        table = spectrum.transmission_table(mu_table, spec.weight, longest)
    a_step = n_angles if g["type"] != "cone" else max(1, math.ceil(n_angles / 4))
    blocks = []
    for r0 in range(0, n_rows, row_chunk):
        r1 = min(n_rows, r0 + row_chunk)
        line = []
        for a0 in range(0, n_angles, a_step):
            a1 = min(n_angles, a0 + a_step)
            d = delayed(_projection_block, pure=False)(ph, g, mu_table, spec.weight, table, a0, a1, r0, r1, det,
                                                       proj_gain, state)
            line.append(da.from_delayed(d, shape=(a1 - a0, r1 - r0, n_cols), dtype=np.uint16))
        blocks.append(da.concatenate(line, axis=0))
    proj = da.concatenate(blocks, axis=1)
    ctx.write_array("projections", proj, chunks=(n_angles, row_chunk, n_cols), main=True,
                    attrs={"units": "counts", "axes": ["angle", "row", "col"]}, label="projections")
    t_proj = time.perf_counter()

    group.attrs["geometry"] = g
    group.attrs["scanner"] = scanner_attrs(p, spec, ph, e_eff)
    samples = _samples(ph, g)
    return {
        "n_rays": n_angles * n_rows * n_cols,
        "ray_samples": samples,
        "seconds_truth": round(t_truth - t_start, 3),
        "seconds_projections": round(t_proj - t_truth, 3),
        "effective_energy_kev": round(e_eff, 3),
        "open_beam_counts": float(np.mean(flats)),
    }


def _samples(ph: phantoms.Phantom, g: dict) -> int:
    """About how many interpolation samples the voxel projector takes (0 for analytic phantoms)."""
    if ph.analytic:
        return 0
    nz, ny, nx = ph.shape
    chord = math.pi / 4 * max(nx, ny)  # mean chord of the circle the projector samples
    return int(g["n_angles"] * g["n_rows"] * g["n_cols"] * chord * len(ph.channels))


def fingerprint(params: SimulateParams, workflow_dir) -> dict:
    """The attenuation tables enter the key (they are data, not code)."""
    return {"attenuation_tables": spectrum.tables_digest()}


def planned_arrays(p: SimulateParams, inputs, chunks) -> dict[str, PlannedArray]:
    """The arrays :func:`run` writes, from the parameters alone (for the pre-flight check)."""
    g = scan_geometry(p)
    n_rows, n_cols, n_angles = g["n_rows"], g["n_cols"], g["n_angles"]
    row_chunk = max(1, min(chunks[0], n_rows))
    out = {f"truth/{name}": PlannedArray(tuple(p.shape), dtype)
           for name, dtype in (("labels", "uint8"), ("mu", "float32"), ("materials", "uint8"))}
    out["flats"] = PlannedArray((p.n_flats, n_rows, n_cols), "uint16", (p.n_flats, row_chunk, n_cols))
    out["darks"] = PlannedArray((p.n_darks, n_rows, n_cols), "uint16", (p.n_darks, row_chunk, n_cols))
    out["angles"] = PlannedArray((n_angles,), "float64", (n_angles,))
    out["projections"] = PlannedArray((n_angles, n_rows, n_cols), "uint16", (n_angles, row_chunk, n_cols))
    return out


task = Task(
    name="simulate",
    version=VERSION,
    params=SimulateParams,
    output="zarr/scan",
    run=run,
    libraries=("numpy", "numba"),
    arrays=planned_arrays,
    fingerprint=fingerprint,
    description="a simulated CT scan with ground truth",
)
