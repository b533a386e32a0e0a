"""The ``preprocess`` stage: raw counts to float32 attenuation sinograms.

Steps, each optional and in this order, chunk-parallel over blocks of
detector rows (with a halo of rows for the 2-D detector filters):

1. ``normalize``: ``(P - D) / (F - D)`` with the mean flat and dark (over
   their finite frames). Bad values are clipped or replaced and counted
   (:func:`~ctflow.tasks.kernels.recon.correct.normalize`): NaN or infinite values,
   pixels whose flat is at or below the dark (or saturated), saturated values
   (at ``saturation``, the detector's maximum count) and values at or below
   the dark; after the bad pixels and zingers, transmissions above one by
   more than the flats' noise explains
   (:func:`~ctflow.tasks.kernels.recon.correct.clip_transmission`).
   The metrics give the counts under ``bad_data`` and, when any is not zero,
   one ``warning`` line that the run's summary shows. Without ``normalize``
   the sinograms are taken as given, NaN and infinite values interpolated and
   counted. No NaN or infinite value reaches the output.
2. ``bad_pixels``: a dead/hot pixel map from the flats and darks
   (:func:`~ctflow.tasks.kernels.recon.correct.bad_pixel_map`), in-painted with the
   median of the good neighbours.
3. ``zingers``: selective median; a value is replaced by its local median when
   it exceeds it by more than ``threshold`` times the median (relative).
4. ``deconvolve``: Wiener deconvolution by a Gaussian detector PSF.
5. ``-log``.
6. ``rings``: stripe removal on each sinogram ("vo-all", "sorting",
   "wavelet-fft" or "none").
7. ``beam_hardening``: the polynomial ``p(x) = x + a2 x^2 + ...``; its
   coefficients are given, fitted to a step-wedge calibration, fitted to the
   scan's spectrum and a material, or fitted automatically so that a uniform
   object's reconstruction is flat. The metrics say which.

The output group holds ``sinograms`` (n_angles, n_rows, n_cols) float32,
chunked by detector rows, ``angles``, per-row counts under ``qc/`` (the
kinds of bad values, ``zingers`` and ``bad_pixels``), and the
scan's ``geometry`` and ``scanner`` attributes with a ``preprocess`` record.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ctflow import Params, PlannedArray, StageContext, Task
from ctflow.artifacts import ZARR_DIR

from .kernels.recon.prepare import count_names, prepare_block

VERSION = "1"


#: bytes of projections (float32) in one block of detector rows, at most; with
#: 720 angles that is 32 rows up to 273 columns (a 256² scan), and fewer on wider detectors
BLOCK_BYTES = 24 << 20

class _Step(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BadPixels(_Step):
    size: int = Field(3, ge=3, le=15, description="neighbourhood width in pixels (odd)")
    threshold: float = Field(0.3, gt=0, description="relative gain deviation from the local median")
    hot_sigma: float = Field(10.0, gt=0, description="robust standard deviations above the dark median")


class Zingers(_Step):
    threshold: float = Field(0.1, gt=0, description="relative excess over the local median")
    size: int = Field(3, ge=3, le=15, description="neighbourhood width in pixels")


class Rings(_Step):
    method: Literal["vo-all", "sorting", "wavelet-fft", "none"] = Field(
        "vo-all", description="'vo-all': Vo et al. 2018's combined method (large, small and dead stripes); "
                              "'sorting': its sorting step alone; 'wavelet-fft': Münch's wavelet-Fourier filter")
    snr: float = Field(3.0, gt=0, description="stripe-to-noise detection ratio")
    large_size: int = Field(51, ge=3, description="median window for large stripes, columns")
    small_size: int = Field(21, ge=3, description="median window for small stripes, columns")
    levels: int = Field(4, ge=1, le=10, description="wavelet levels (wavelet-fft)")
    sigma: float = Field(2.0, gt=0, description="Fourier damping width (wavelet-fft)")


class Calibration(_Step):
    path_mm: list[float] = Field(description="step-wedge path lengths in mm")
    attenuation: list[float] = Field(description="the measured line integrals -ln(I/I0) through them")


class BeamHardening(_Step):
    method: Literal["polynomial", "none"] = Field("none", description="'polynomial': a water-type "
                                                  "linearisation of the line integrals")
    order: int = Field(3, ge=2, le=6, description="the polynomial's order")
    source: Literal["spectrum", "calibration", "auto", "coefficients"] | None = Field(
        None, description="where the coefficients come from; by default the scan's spectrum when it "
                          "is polychromatic, else auto")
    material: str = Field("water", description="the material of the spectrum fit")
    coefficients: list[float] | None = Field(None, description="[a2, a3, ...] when source = 'coefficients'")
    calibration: Calibration | None = Field(None, description="the step wedge, when source = 'calibration'")
    auto_rows: int = Field(4, ge=1, description="detector rows the automatic fit uses")


class Deconvolve(_Step):
    method: Literal["wiener", "none"] = Field("none", description="'wiener': Wiener deconvolution of each "
                                              "projection by a Gaussian PSF")
    sigma: float = Field(1.0, gt=0, description="the Gaussian detector PSF's sigma in pixels")
    noise: float = Field(0.01, gt=0, description="noise-to-signal power ratio")


class PreprocessParams(Params):
    normalize: bool = Field(True, description="flat/dark correction and -log")
    saturation: float | None = Field(
        None, gt=0, description="the detector's maximum count: values at or above it are saturated; by default "
                                "the scan's scanner.full_scale, else the largest value of the projections' integer "
                                "type (65535 for uint16; give it for 12- or 14-bit data), else none")
    bad_pixels: BadPixels | None = Field(None, description="find dead, hot and unstable pixels from the flats "
                                         "and darks, and in-paint them with the median of the good ones around; "
                                         "none: off")
    zingers: Zingers | None = Field(None, description="replace bright outliers with their local median "
                                    "(a selective median); none: off")
    rings: Rings = Field(Rings(method="none"), description="ring (stripe) removal on the sinograms")
    beam_hardening: BeamHardening = Field(BeamHardening(), description="beam-hardening correction of the line "
                                          "integrals")
    deconvolve: Deconvolve = Field(Deconvolve(), description="detector blur removal, on the transmission "
                                   "before -log")
    rows_per_chunk: int | None = Field(None, ge=1, description="detector rows per chunk")


# ---------------------------------------------------------------- the block kernel

def _block_task(proj, flat, dark, bad, ceiling, params, halo, coefficients, saturation, qc_path, r0):
    import zarr

    out, counts = prepare_block(np.asarray(proj), flat, dark, bad, params=params, halo=halo,
                                coefficients=coefficients, saturation=saturation, ceiling=ceiling)
    if qc_path is not None:
        for name, c in counts.items():
            zarr.open_array(f"{qc_path}/{name}", mode="r+")[r0:r0 + c.size] = c
    return out


# ---------------------------------------------------------------- beam hardening

def _beam_hardening_fit(ctx, bh: BeamHardening, attrs, sample, theta, geometry):
    """(coefficients, record) for the polynomial; ``sample`` makes pre-BH rows on demand."""
    from .kernels.recon import correct

    source = bh.source
    scanner = attrs.get("scanner", {}) or {}
    if source is None:
        source = "spectrum" if scanner.get("polychromatic") and scanner.get("spectrum") else "auto"
    record = {"method": "polynomial", "order": bh.order, "source": source}
    if source == "coefficients":
        if not bh.coefficients or len(bh.coefficients) != bh.order - 1:
            raise ctx.fail(f"must list {bh.order - 1} values [a2 .. a{bh.order}]", key="beam_hardening.coefficients")
        coef = np.asarray(bh.coefficients, float)
    elif source == "calibration":
        if bh.calibration is None or len(bh.calibration.path_mm) < bh.order:
            raise ctx.fail(f"needs at least {bh.order} (path_mm, attenuation) pairs", key="beam_hardening.calibration")
        coef, mu0 = correct.fit_polynomial_from_paths(bh.calibration.attenuation, bh.calibration.path_mm,
                                                      order=bh.order)
        record["mu0_per_mm"] = mu0
    elif source == "spectrum":
        spec = np.asarray(scanner.get("spectrum") or [], dtype=float)
        if spec.ndim != 2 or spec.shape[0] < 2:
            raise ctx.fail("needs a polychromatic 'spectrum' in the scan's scanner attributes; use "
                           "'calibration', 'auto' or 'coefficients'", key="beam_hardening.source")
        from .kernels.acquire import spectrum as spectrum_tables

        try:
            mu_e = spectrum_tables.mu(bh.material, spec[:, 0])
            e_eff = float(scanner.get("effective_energy_kev") or np.sum(spec[:, 0] * spec[:, 1]) / spec[:, 1].sum())
            mu_ref = float(spectrum_tables.mu(bh.material, np.array([e_eff]))[0])
        except ValueError as e:
            raise ctx.fail(str(e), key="beam_hardening.material") from e
        longest = float(np.hypot(*geometry["volume_shape"][1:]) * geometry["voxel_size_mm"])
        measured, ideal = correct.spectrum_curve(spec[:, 0], spec[:, 1], mu_e, mu_reference=mu_ref,
                                                 max_path_mm=longest)
        coef = correct.fit_polynomial(measured, ideal, order=bh.order)
        record.update({"material": bh.material, "effective_energy_kev": e_eff, "mu_reference_per_mm": mu_ref})
    else:  # auto
        coef, mu0 = _auto_fit(ctx, bh, sample, theta, geometry)
        record["mu0_per_mm"] = mu0
    record["coefficients"] = [float(c) for c in coef]
    return coef, record


def _auto_fit(ctx, bh, sample, theta, geometry):
    """Fit so that a single-material object's reconstruction is flat (parallel beam).

    A few central rows are reconstructed, the object is segmented (Otsu) and
    forward projected to path lengths, and ``p(m) = mu0 L`` is fitted to the
    measured line integrals through it.
    """
    from skimage.filters import threshold_otsu

    from .kernels.recon import correct
    from .kernels.recon.backproject import project_parallel
    from .kernels.recon.fbp import fbp_parallel

    if geometry["type"] != "parallel":
        raise ctx.fail("'auto' needs a parallel-beam scan; use 'spectrum' or 'calibration'",
                       key="beam_hardening.source")
    sino = sample()  # (K, rows, n_det)
    col_pitch = float(geometry["pixel_pitch_mm"][1])
    center = float(geometry.get("center_col", (sino.shape[2] - 1) / 2))
    recon = fbp_parallel(sino, theta, center=center)
    measured, paths = [], []
    for r in range(sino.shape[1]):
        mask = (recon[r] > threshold_otsu(recon[r])).astype(np.float32)
        L = project_parallel(mask, np.cos(theta), np.sin(theta), center, sino.shape[2], 1.0) * col_pitch
        through = L > 2 * col_pitch
        measured.append(sino[:, r][through])
        paths.append(L[through])
    return correct.fit_polynomial_from_paths(np.concatenate(measured), np.concatenate(paths), order=bh.order)


# ---------------------------------------------------------------- the stage

def _saturation(p: PreprocessParams, attrs: dict, dtype) -> float | None:
    """The detector's maximum count: the parameter, the scan's ``scanner.full_scale``, or the integer type's."""
    if p.saturation is not None:
        return float(p.saturation)
    full_scale = (attrs.get("scanner") or {}).get("full_scale")
    if full_scale:
        return float(full_scale)
    dtype = np.dtype(dtype)
    return float(np.iinfo(dtype).max) if dtype.kind in "ui" else None


def run(ctx: StageContext) -> dict:
    import dask.array as da
    from dask import delayed

    from .kernels.recon import correct

    p: PreprocessParams = ctx.params
    src = ctx.input()
    group = src.group()
    attrs = dict(group.attrs)
    geometry = attrs.get("geometry")
    if not geometry:
        raise ctx.fail("the scan has no 'geometry' attribute")
    proj = src.array("projections")
    n_angles, n_rows, n_cols = proj.shape
    theta = np.asarray(group["angles"][...], dtype=np.float64)
    flat = dark = ceiling = None
    frames = {"flats": 0, "darks": 0}
    saturation = _saturation(p, attrs, proj.dtype)
    if p.normalize:
        flats, darks = group["flats"][...], group["darks"][...]
        flat, frames["flats"] = correct.field_mean(flats)
        dark, frames["darks"] = correct.field_mean(darks)
        ceiling = correct.transmission_ceiling(flats, darks)
    bad = None
    if p.bad_pixels is not None:
        bad = correct.bad_pixel_map(group["flats"][...], group["darks"][...], size=p.bad_pixels.size,
                                    threshold=p.bad_pixels.threshold, hot_sigma=p.bad_pixels.hot_sigma)
    # the steps run one after another, so their halos add up
    h = (correct.halo_rows(median_size=p.bad_pixels.size if p.bad_pixels else 1)
         + correct.halo_rows(median_size=p.zingers.size if p.zingers else 1)
         + correct.halo_rows(psf_sigma=p.deconvolve.sigma if p.deconvolve.method == "wiener" else 0.0))
    # a block of rows spans every angle and column: bound its bytes, not only its rows,
    # so that a task's memory does not grow with the detector
    row_bytes = n_angles * n_cols * 4
    rows_per_chunk = int(p.rows_per_chunk or max(1, min(proj.chunksize[1], BLOCK_BYTES // row_bytes)))

    def block(r0, r1, coefficients, qc_path):
        a, b = max(0, r0 - h), min(n_rows, r1 + h)
        sl = slice(a, b)
        rows = [None if x is None else x[sl] for x in (flat, dark, bad, ceiling)]
        part = delayed(_block_task, pure=True)(proj[:, sl, :], *rows, p, (r0 - a, b - r1), coefficients,
                                               saturation, qc_path, r0)
        return da.from_delayed(part, shape=(n_angles, r1 - r0, n_cols), dtype=np.float32)

    steps = [s for s, on in [("normalize", p.normalize), ("bad_pixels", bad is not None),
                             ("zingers", p.zingers is not None),
                             ("deconvolve", p.deconvolve.method != "none"), ("rings", p.rings.method != "none"),
                             ("beam_hardening", p.beam_hardening.method != "none")] if on]
    record: dict = {"steps": steps}
    coefficients = None
    if p.beam_hardening.method == "polynomial":
        def sample():
            k = min(p.beam_hardening.auto_rows, n_rows)
            mid = n_rows // 2
            r0 = max(0, mid - k // 2)
            (arr,) = ctx.compute([block(r0, r0 + k, None, None)], label="beam-hardening fit")
            return arr

        coefficients, record["beam_hardening"] = _beam_hardening_fit(ctx, p.beam_hardening, attrs, sample,
                                                                     theta, geometry)
    qc_path = str(ctx.path / ZARR_DIR / "qc")
    for name in count_names():
        ctx.write_array(f"qc/{name}", np.zeros(n_rows, np.int64), chunks=(rows_per_chunk,))
    blocks = [block(r0, min(n_rows, r0 + rows_per_chunk), coefficients, qc_path)
              for r0 in range(0, n_rows, rows_per_chunk)]
    sinograms = da.concatenate(blocks, axis=1)
    ctx.write_array("sinograms", sinograms, chunks=(n_angles, rows_per_chunk, n_cols), dtype="float32",
                    main=True, attrs={"unit": "attenuation line integral (dimensionless)",
                                      "axes": ["angle", "row", "col"]})
    ctx.write_array("angles", theta)
    out = ctx.group()
    qc = {name: int(np.asarray(out[f"qc/{name}"][...]).sum()) for name in count_names()}
    bad_data = {k: qc[k] for k in correct.BAD_VALUES}
    n_bad_pixels = int(bad.sum()) if bad is not None else 0
    record.update({"clipped_values": sum(bad_data.values()), "zingers_replaced": qc["zingers"],
                   "bad_pixel_values_replaced": qc["bad_pixels"], "bad_pixels_in_map": n_bad_pixels,
                   "saturation_counts": saturation,
                   "bad_data": {**bad_data, "non_finite_flat_values": frames["flats"],
                                "non_finite_dark_values": frames["darks"],
                                "non_finite_after_corrections": qc["non_finite_output"]}})
    warning = correct.bad_data_warning(bad_data, saturation=saturation, frames=frames, bad_pixels=n_bad_pixels,
                                       after_corrections=qc["non_finite_output"])
    if warning:  # the run's summary says every stage's warnings, first
        record["warnings"] = [warning]
    if p.rings.method != "none":
        record["rings"] = p.rings.model_dump()
    out.attrs.update({"geometry": geometry, "preprocess": record,
                      **({"scanner": attrs["scanner"]} if "scanner" in attrs else {})})
    return record


def planned_arrays(p: PreprocessParams, inputs, chunks) -> dict[str, PlannedArray] | None:
    """The sinograms :func:`run` writes, from the scan's planned projections (for the pre-flight check)."""
    scan = inputs.get("input") or {}
    if "projections" not in scan:
        return None
    n_angles, n_rows, n_cols = scan["projections"].shape
    proj_rows = (scan["projections"].chunks or (n_angles, n_rows, n_cols))[1]
    rows = int(p.rows_per_chunk or max(1, min(proj_rows, BLOCK_BYTES // (n_angles * n_cols * 4))))
    return {"sinograms": PlannedArray((n_angles, n_rows, n_cols), "float32", (n_angles, rows, n_cols)),
            "angles": PlannedArray((n_angles,), "float64", (n_angles,))}


task = Task(
    name="preprocess",
    version=VERSION,
    params=PreprocessParams,
    inputs={"input": "zarr/scan"},
    output="zarr/sinograms",
    run=run,
    libraries=("numpy", "scipy", "scikit-image", "numba"),
    arrays=planned_arrays,
    headline=("clipped_values", "zingers_replaced", "bad_pixels_in_map"),
    description="flat/dark, bad pixels, zingers, deconvolution, -log, rings and beam hardening",
)
