"""Reconstruction peers in ctflow's geometry, for the tests and ``benchmarks/recon.py`` (never imported by ctflow)."""

from __future__ import annotations

import numpy as np


def astra_fbp(sino: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """ASTRA's CPU FBP (ramp filter, linear projector) of one (n_angles, n) parallel sinogram, as an (n, n) slice."""
    import astra

    n = sino.shape[1]
    vg = astra.create_vol_geom(n, n)
    pg = astra.create_proj_geom("parallel", 1.0, n, theta)
    sid = astra.data2d.create("-sino", pg, sino)
    rid = astra.data2d.create("-vol", vg)
    cfg = astra.astra_dict("FBP")
    cfg.update(ReconstructionDataId=rid, ProjectionDataId=sid, ProjectorId=astra.create_projector("linear", pg, vg))
    alg = astra.algorithm.create(cfg)
    astra.algorithm.run(alg)
    out = astra.data2d.get(rid)  # the same orientation as ctflow: row 0 at the largest y
    astra.algorithm.delete(alg)
    astra.data2d.delete([sid, rid])
    return out
