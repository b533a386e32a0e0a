"""The industrial phantom's machined faces, to measure how flat a mesh keeps them.

The block is turned about z, so four of its six faces are staircases in the
voxel grid. For each face, the boundary nodes within 1.2 voxels of its plane,
at least ``margin`` voxels inside its edges and away from the bores and the
pocket, are fitted with a plane; flatness is their largest distance from it.
Coordinates are voxel indices ``(ix, iy, iz)``, as a mesh of spacing 1 has them.
"""

from __future__ import annotations

import math

import numpy as np
from ctflow.tasks.kernels.acquire import phantoms


def labels(n: int, *, seed: int = 0):
    """(phantom, labels uint32 of shape (n, n, n): 0 air, 2 the aluminium part, 3 the steel insert)."""
    ph = phantoms.industrial((n, n, n), 1.0, seed=seed)
    _, lab, _ = ph.rasterise(0, n)
    lab = lab.astype(np.uint32)
    lab[lab > 0] += 1
    return ph, lab


def flatness(ph, points: np.ndarray, nodes: np.ndarray, *, margin: float = 2.0) -> dict[str, dict]:
    """Per face (``"x+"`` ... ``"z-"`` in the block's frame): ``nodes``, ``flatness`` and ``offset`` (voxels).

    ``points`` (N, 3) are the mesh's nodes, ``nodes`` the ids of its outer surface.
    ``offset`` is the mean signed distance of the face's nodes from the true face, outward.
    """
    p = ph.arrays["part"]
    nz, ny, nx = ph.shape
    hx, hy, hz, turn = p[0], p[1], p[2], p[3]
    c, s = math.cos(turn), math.sin(turn)
    x = np.asarray(points, float)[nodes]
    xw, yw, z = x[:, 0] - (nx - 1) / 2, x[:, 1] - (ny - 1) / 2, x[:, 2] - (nz - 1) / 2
    bx, by = c * xw + s * yw, -s * xw + c * yw
    d_bore = np.hypot(bx - p[4], by - p[5]) - p[6]
    d_cross = np.hypot(z - p[7], by - p[8]) - p[9]
    pmx, pw = 0.5 * (p[10] + p[11]), 0.5 * (p[11] - p[10])
    in_pocket = (np.abs(bx - pmx) < pw + margin) & (by > p[12] - p[13] - margin) & (np.abs(z) < p[14] + margin)
    clear = (d_bore > margin) & (d_cross > margin) & ~in_pocket
    faces = {"x+": (bx, hx, by, hy, z, hz), "x-": (-bx, hx, by, hy, z, hz),
             "y+": (by, hy, bx, hx, z, hz), "y-": (-by, hy, bx, hx, z, hz),
             "z+": (z, hz, bx, hx, by, hy), "z-": (-z, hz, bx, hx, by, hy)}
    out = {}
    for name, (w, h, u, hu, v, hv) in faces.items():
        sel = clear & (np.abs(w - h) < 1.2) & (np.abs(u) < hu - margin) & (np.abs(v) < hv - margin)
        d = w[sel] - h
        a = np.stack([np.ones(sel.sum()), u[sel], v[sel]], axis=1)
        coef, *_ = np.linalg.lstsq(a, d, rcond=None)
        out[name] = {"nodes": int(sel.sum()), "flatness": float(np.abs(d - a @ coef).max()),
                     "offset": float(d.mean())}
    return out
