"""Joseph's voxel projector against exact line integrals of a voxelised sphere."""

from __future__ import annotations

import numpy as np
import pytest
from ctflow.tasks.kernels.acquire import phantoms, project


@pytest.mark.parametrize("kind", [project.PARALLEL, project.FAN, project.CONE])
def test_joseph_matches_analytic_sphere(kind):
    n, voxel = 40, 0.1
    ph = phantoms.analytic("sphere", (n, n, n), voxel, material="aluminium", radius_mm=1.2,
                           centre_mm=(0.1, -0.2, 0.3))
    frac = ph.rasterise(0, n)[0]  # (z, y, x, 1), supersampled partial volume
    theta = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    r_src = r_det = 20.0
    mag = 1.0 if kind == project.PARALLEL else (r_src + r_det) / r_src
    pitch = voxel * mag
    n_cols, rows = 48, np.arange(n, dtype=np.int64)
    exact = project.project_bodies(ph.bodies, 1, kind, cos_t, sin_t, rows, n_cols, (n - 1) / 2, (n_cols - 1) / 2,
                                   pitch, pitch, r_src, r_det)[..., 0]
    if kind == project.CONE:
        slab = np.ascontiguousarray(frac.transpose(1, 2, 0, 3))
        out = np.zeros((8, n, n_cols, 1), np.float32)
        got = project.joseph_cone(slab, 0, n, cos_t, sin_t, rows, n_cols, (n - 1) / 2, (n_cols - 1) / 2, pitch, pitch,
                                  r_src, r_det, voxel, out)[..., 0]
    else:
        slab = np.ascontiguousarray(frac[..., 0].transpose(1, 2, 0))
        out = np.empty((8, n_cols, n), np.float32)
        project.joseph_slices(slab, kind, cos_t, sin_t, n_cols, (n_cols - 1) / 2, pitch, r_src, r_det, voxel, out)
        got = out.transpose(0, 2, 1)
    inner = exact > 0.5 * exact.max()
    rel = np.abs(got[inner] / exact[inner] - 1)
    assert rel.max() < 0.04 and np.median(rel) < 0.005  # a 12-voxel sphere: partial volume at its rim
    assert abs(got.sum() / exact.sum() - 1) < 0.01  # the sphere's volume, integrated over the detector
