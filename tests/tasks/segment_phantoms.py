"""Small synthetic phantoms with known labels for the segmentation tests.

``hand_like``: a soft-tissue envelope holding tubular bones (capsules) with a
dense cortical shell and a trabecular interior whose marrow attenuates within
a few percent of the flesh; two bones come within ``gap`` voxels of each other
over the middle of their length and diverge towards the ends.
``part_like``: an aluminium block with a through bore, a thin wall and a steel insert.
Labels follow the simulator's truth: 0 air, 1 tissue or part, 2+ bones or inserts.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

MU_TISSUE, MU_MARROW, MU_CORTEX, MU_TRAB = 0.020, 0.0205, 0.050, 0.045


def _capsule(shape, p0, p1, radius):
    zz, yy, xx = np.indices(shape, dtype=np.float32)
    p = np.stack([zz, yy, xx], -1)
    a, b = np.asarray(p0, np.float32), np.asarray(p1, np.float32)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1)
    d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
    return d


def hand_like(n: int = 48, *, gap: float = 1.0, noise: float = 0.0015, seed: int = 0):
    """(volume float32 1/mm, truth uint32) of shape (n, n, n)."""
    rng = np.random.default_rng(seed)
    shape = (n, n, n)
    c = (n - 1) / 2
    zz, yy, xx = np.indices(shape, dtype=np.float32)
    tissue = ((yy - c) / (0.30 * n)) ** 2 + ((xx - c) / (0.44 * n)) ** 2 <= 1
    tissue &= (zz > 1) & (zz < n - 2)
    mu = np.where(tissue, MU_TISSUE, 0.0).astype(np.float32)
    truth = tissue.astype(np.uint32)
    r = 0.11 * n
    # two bones nearly touching in the middle: their axes are 2r + gap apart at z = c
    half = 2 * r + gap
    z0, z1 = 0.12 * n, 0.88 * n
    spread = 0.10 * n
    bones = [
        ((z0, c, c - half / 2 - spread), (c, c, c - half / 2), (z1, c, c - half / 2 - spread)),
        ((z0, c, c + half / 2 + spread), (c, c, c + half / 2), (z1, c, c + half / 2 + spread)),
        ((z0 + 3, c + 0.2 * n, c), None, (z1 - 3, c + 0.2 * n, c)),
    ]
    radii = [r, r, 0.07 * n]
    trab = ndi.gaussian_filter(rng.standard_normal(shape), 1.0)
    trab = trab > np.quantile(trab, 0.72)
    for i, ((a, m, b), r) in enumerate(zip(bones, radii, strict=True)):
        if m is None:
            d = _capsule(shape, a, b, r)
        else:
            d = np.minimum(_capsule(shape, a, m, r), _capsule(shape, m, b, r))
        inside = d <= r
        cortex = inside & (d > r - 1.5)
        marrow = inside & ~cortex
        mu[marrow] = np.where(trab[marrow], MU_TRAB, MU_MARROW)
        mu[cortex] = MU_CORTEX
        truth[inside] = 2 + i
    vol = ndi.gaussian_filter(mu, 0.6) + rng.normal(0, noise, shape)
    return vol.astype(np.float32), truth


def part_like(n: int = 48, *, noise: float = 0.002, seed: int = 1):
    """An aluminium part with a bore, a 1.5-voxel wall and a steel insert: (volume, truth)."""
    rng = np.random.default_rng(seed)
    shape = (n, n, n)
    zz, yy, xx = np.indices(shape, dtype=np.float32)
    c = (n - 1) / 2
    block = (np.abs(zz - c) < 0.35 * n) & (np.abs(yy - c) < 0.3 * n) & (np.abs(xx - c) < 0.3 * n)
    bore = ((yy - c) ** 2 + (xx - (c - 0.12 * n)) ** 2) <= (0.08 * n) ** 2
    # a pocket open at the top leaves a thin wall of 1.5 voxels on the +x side
    pocket = (zz > c - 0.2 * n) & (np.abs(yy - c) < 0.15 * n) & (xx > c + 0.05 * n) & (xx < c + 0.3 * n - 1.5)
    part = block & ~bore & ~pocket
    insert = ((zz - c) ** 2 + (yy - c) ** 2 + (xx - (c - 0.12 * n)) ** 2 <= (0.18 * n) ** 2) & ~bore & block
    insert &= np.abs(xx - (c - 0.12 * n)) > 0.08 * n - 100  # a ring around the bore
    mu = np.where(part, 0.060, 0.0).astype(np.float32)
    mu[insert & part] = 0.30
    truth = part.astype(np.uint32)
    truth[insert & part] = 2
    vol = ndi.gaussian_filter(mu, 0.5) + rng.normal(0, noise, shape)
    return vol.astype(np.float32), truth


def bone_tube(n: int = 48, *, blur: float = 1.2, noise: float = 0.002, seed: int = 0):
    """A hollow bone in tissue whose end caps are one voxel thick: (volume, truth).

    Blurred, the caps stay below the objects' threshold, so the cortex at
    that threshold is an open tube and binary hole filling leaves the marrow
    (as dark as the tissue) out, as in the simulator's hands at 256^3.
    """
    z, y, x = np.indices((n, n, n), dtype=np.float32)
    c = (n - 1) / 2
    r = np.hypot(y - c, x - c)
    bone = (r <= 0.19 * n) & (np.abs(z - c) <= n / 3)
    marrow = (r <= 0.19 * n - 1.5) & (np.abs(z - c) <= n / 3 - 1)
    tissue = (np.abs(y - c) < 0.42 * n) & (np.abs(x - c) < 0.42 * n) & (np.abs(z - c) < 0.44 * n)
    mu = np.where(tissue, 0.04, 0.0)
    mu = np.where(bone & ~marrow, 0.20, mu).astype(np.float32)
    vol = ndi.gaussian_filter(mu, blur) + np.random.default_rng(seed).normal(0, noise, mu.shape)
    truth = np.where(bone, 2, np.where(tissue, 1, 0)).astype(np.uint32)
    return vol.astype(np.float32), truth
