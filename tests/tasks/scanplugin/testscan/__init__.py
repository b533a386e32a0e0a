"""A test-only scan source: a ``zarr/scan`` artifact from exact line integrals.

It writes the same layout as the ``simulate`` stage (projections, flats,
darks, angles, geometry and scanner attributes) for a parallel-beam stack of
identical disc (or ellipse-phantom) slices, with optional Poisson noise,
zingers, dead pixels, per-column gain errors (rings) and a polychromatic
spectrum (beam hardening), so the preprocess and reconstruct stages can be
tested end to end against analytic answers.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from pydantic import Field

from ctflow import Params, StageContext, Task

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from analytic import ELLIPSES, parallel_sinogram, scaled  # noqa: E402


class ScanParams(Params):
    n_cols: int = 64
    n_rows: int = 4
    n_angles: int = 90
    phantom: str = Field("disc", description="'disc' or 'ellipses'")
    mu_per_mm: float = 0.02
    radius_fraction: float = 0.8
    pixel_mm: float = 1.0
    photons: float = 0.0  # 0: no noise
    zinger_fraction: float = 0.0
    dead_pixels: list[tuple[int, int]] = []
    gain_error: float = 0.0  # relative per-column gain error in the projections (not the flats)
    spectrum: list[tuple[float, float, float]] = []  # (keV, weight, mu_per_mm) of a polychromatic beam
    seed: int = 0
    angles_deg: list[float] = []  # the projection angles as given (any order); n_angles over 180 deg by default


def run(ctx: StageContext):
    p = ctx.params
    rng = np.random.default_rng(p.seed)
    theta = np.radians(p.angles_deg) if p.angles_deg else np.linspace(0, np.pi, p.n_angles, endpoint=False)
    half = p.n_cols / 2 * p.radius_fraction
    if p.phantom == "disc":
        shapes = [(1.0, 0.0, 0.0, half, half, 0.0)]
    else:
        shapes = scaled(ELLIPSES, half)
    paths = parallel_sinogram(theta, p.n_cols, shapes) * p.pixel_mm  # mm of unit-mu material
    if p.spectrum:
        spec = np.asarray(p.spectrum, float)
        w = spec[:, 1] / spec[:, 1].sum()
        trans = np.exp(-np.multiply.outer(paths, spec[:, 2])) @ w
    else:
        trans = np.exp(-paths * p.mu_per_mm)
    i0 = p.photons or 10000.0
    proj = np.repeat(trans[:, None, :], p.n_rows, axis=1) * i0
    gain = 1.0 + p.gain_error * rng.standard_normal(p.n_cols)
    proj = proj * gain[None, None, :]
    if p.photons:
        proj = rng.poisson(proj).astype(float)
    dark_level = 100.0
    proj = proj + dark_level
    truth_zingers = np.zeros(proj.shape, bool)
    if p.zinger_fraction:
        truth_zingers = rng.random(proj.shape) < p.zinger_fraction
        proj[truth_zingers] *= 1.5 + rng.random(truth_zingers.sum())
    flats = np.full((4, p.n_rows, p.n_cols), i0 + dark_level)
    darks = np.full((4, p.n_rows, p.n_cols), dark_level)
    for r, c in p.dead_pixels:
        proj[:, r, c] = dark_level
        flats[:, r, c] = dark_level + 5
    ctx.write_array("projections", np.clip(proj, 0, 65535).astype(np.uint16), chunks=(theta.size, 1, p.n_cols))
    ctx.write_array("flats", flats.astype(np.uint16))
    ctx.write_array("darks", darks.astype(np.uint16))
    ctx.write_array("angles", theta)
    ctx.write_array("truth/zingers", truth_zingers)
    g = ctx.group()
    g.attrs["geometry"] = {"type": "parallel", "n_angles": theta.size, "n_rows": p.n_rows, "n_cols": p.n_cols,
                           "pixel_pitch_mm": [p.pixel_mm, p.pixel_mm], "source_origin_mm": None,
                           "origin_detector_mm": None, "center_col": (p.n_cols - 1) / 2,
                           "center_row": (p.n_rows - 1) / 2, "voxel_size_mm": p.pixel_mm,
                           "volume_shape": [p.n_rows, p.n_cols, p.n_cols], "arc_deg": 180.0,
                           "half_cone_deg": 0.0}
    g.attrs["scanner"] = {"kvp": 60, "photons_per_pixel": i0, "polychromatic": bool(p.spectrum)}
    return {}


task = Task(name="testscan", version="1", params=ScanParams, output="zarr/scan", run=run)
