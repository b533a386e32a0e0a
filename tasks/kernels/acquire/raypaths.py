"""Path lengths of X-rays through a phantom, per material channel, for a block of detector rows.

The scanner geometry ``g`` is the ``simulate`` stage's (``type`` parallel, fan
or cone; pitches, centres and distances in mm). Analytic phantoms are
projected exactly (:func:`project.project_bodies`); voxel phantoms are
rasterised a slab at a time and projected with Joseph's method.
"""

from __future__ import annotations

import math

import numpy as np

from . import phantoms, project

__all__ = ["ROW_TILE", "path_lengths"]

ROW_TILE = 32  # detector rows per Joseph kernel call (wide rows vectorise best)


def _kind(g: dict) -> int:
    return {"parallel": project.PARALLEL, "fan": project.FAN, "cone": project.CONE}[g["type"]]


def path_lengths(ph: phantoms.Phantom, g: dict, theta: np.ndarray, r0: int, r1: int) -> np.ndarray:
    """(n_angles, r1 - r0, n_cols, n_channels) float32 path lengths (mm) of detector rows ``[r0, r1)``."""
    kind = _kind(g)
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    pr, pc = g["pixel_pitch_mm"]
    r_src = g["source_origin_mm"] or 0.0
    r_det = g["origin_detector_mm"] or 0.0
    n_cols, k = g["n_cols"], len(ph.channels)
    rows = np.arange(r0, r1, dtype=np.int64)
    if ph.analytic:
        return project.project_bodies(ph.bodies, k, kind, cos_t, sin_t, rows, n_cols, g["center_row"],
                                      g["center_col"], pr, pc, r_src, r_det).astype(np.float32)
    nz = ph.shape[0]
    if kind == project.CONE:
        radius = 0.5 * math.hypot(ph.shape[1], ph.shape[2]) * ph.voxel
        z0, z1 = project.cone_slab_range(r0, r1, nz=nz, center_row=g["center_row"], pitch_row=pr, r_src=r_src,
                                         r_det=r_det, voxel=ph.voxel, radius_mm=radius)
        out = np.zeros((theta.size, r1 - r0, n_cols, k), dtype=np.float32)
        if z1 <= z0:
            return out
        frac = ph.rasterise(z0, z1)[0]
        slab = np.ascontiguousarray(frac.transpose(1, 2, 0, 3))
        return project.joseph_cone(slab, z0, nz, cos_t, sin_t, rows, n_cols, g["center_row"], g["center_col"],
                                   pr, pc, r_src, r_det, ph.voxel, out)
    # parallel and fan: detector row r is slice r
    frac = ph.rasterise(r0, r1)[0]  # (rows, ny, nx, k)
    out = np.empty((theta.size, r1 - r0, n_cols, k), dtype=np.float32)
    for t0 in range(0, r1 - r0, ROW_TILE):
        t1 = min(r1 - r0, t0 + ROW_TILE)
        slab = np.ascontiguousarray(frac[t0:t1].transpose(1, 2, 0, 3)).reshape(ph.shape[1], ph.shape[2], -1)
        res = np.empty((theta.size, n_cols, slab.shape[2]), dtype=np.float32)
        project.joseph_slices(slab, kind, cos_t, sin_t, n_cols, g["center_col"], pc, r_src, r_det, ph.voxel, res)
        out[:, t0:t1] = res.reshape(theta.size, n_cols, t1 - t0, k).transpose(0, 2, 1, 3)
    return out
