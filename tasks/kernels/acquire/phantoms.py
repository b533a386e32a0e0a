"""Phantoms: analytic bodies, the 3D Shepp-Logan head, a hand and an industrial part.

A phantom is described by a small, seeded set of geometric primitives. Any
slab of slices ``[z0, z1)`` is rasterised on its own, voxel by voxel, so the
voxels of a slab do not depend on how the volume is split into slabs.

Rasterised phantoms give, per voxel:

* ``fractions`` (n_slices, ny, nx, n_channels) float32: density-weighted
  volume fraction of each attenuation channel (a channel is one attenuation
  table; 1 means the channel's material at its nominal density). Partial
  volume comes from the signed distance ``d`` (voxels) of each surface:
  ``clip(0.5 - d, 0, 1)``.
* ``labels`` (n_slices, ny, nx) uint8: 0 air, 1 soft tissue or the part,
  2 and up each bone or insert (the voxel centre decides).
* ``materials`` (n_slices, ny, nx) uint8: index into the phantom's material
  list (0 is air), the largest fraction at the voxel.

Coordinates inside the kernels are voxel indices relative to the volume
centre ``(n - 1) / 2``; ``scale`` is the half-width ``min(ny, nx) / 2`` in
voxels, so phantoms keep their proportions at every shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from .project import BODY_FIELDS, CYLINDER, ELLIPSOID, TORUS, inside


@dataclass
class Phantom:
    """A rasterisable phantom.

    ``materials`` names each material (index 0 is air and is not listed);
    ``channel_of[m]`` and ``density_of[m]`` map material ``m`` (1-based) to an
    attenuation channel and its density relative to the channel's table.
    """

    name: str
    shape: tuple[int, int, int]
    voxel: float
    materials: list[str]
    channels: list[str]
    label_names: dict[int, str]
    bodies: np.ndarray | None = None  # analytic phantoms
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # voxel phantoms' primitives
    main_material: str = "soft_tissue"

    @property
    def analytic(self) -> bool:
        return self.bodies is not None

    def rasterise(self, z0: int, z1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``fractions, labels, materials`` of slices ``[z0, z1)`` (see the module docstring)."""
        nz, ny, nx = self.shape
        if self.analytic:
            return _rasterise_bodies(self.bodies, z0, z1, nz, ny, nx, self.voxel, len(self.channels), 3)
        if self.name == "hand":
            a = self.arrays
            return _rasterise_hand(z0, z1, nz, ny, nx, a["envelope"], a["bones"], a["rods"], a["plates"],
                                   a["waves"])
        if self.name == "industrial":
            return _rasterise_industrial(z0, z1, nz, ny, nx, self.arrays["part"])
        raise ValueError(f"unknown phantom {self.name!r}")


def _rotation(axis: str) -> np.ndarray:
    """Rows: the body's local x, y, z axes in world coordinates; local z is ``axis``."""
    if axis == "z":
        return np.eye(3)
    if axis == "x":
        return np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    if axis == "y":
        return np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    raise ValueError(f"axis = {axis!r}: must be 'x', 'y' or 'z'")


def body(kind: int, *, centre, sizes, rotation=None, channel=0, weight=1.0, label=1) -> np.ndarray:
    """One row of a body table (world mm; ``centre`` is (x, y, z))."""
    row = np.zeros(BODY_FIELDS)
    row[0], row[1], row[2], row[3] = kind, channel, weight, label
    row[4:7] = centre
    row[7:10] = sizes
    row[10:19] = (np.eye(3) if rotation is None else np.asarray(rotation, float)).ravel()
    return row


def _euler_zxz(phi: float, theta: float, psi: float) -> np.ndarray:
    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])

    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1.0, 0, 0], [0, c, s], [0, -s, c]])

    return rz(psi) @ rx(theta) @ rz(phi)


# Kak & Slaney's 3D Shepp-Logan head, with the "modified" contrasts of Toft (1996):
# value, semi-axes (a, b, c), centre (x, y, z), Euler angles (phi, theta, psi) in degrees.
SHEPP_LOGAN_3D = [
    (1.0, 0.6900, 0.920, 0.810, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (-0.8, 0.6624, 0.874, 0.780, 0.0, -0.0184, 0.0, 0.0, 0.0, 0.0),
    (-0.2, 0.1100, 0.310, 0.220, 0.22, 0.0, 0.0, -18.0, 0.0, 10.0),
    (-0.2, 0.1600, 0.410, 0.280, -0.22, 0.0, 0.0, 18.0, 0.0, 10.0),
    (0.1, 0.2100, 0.250, 0.410, 0.0, 0.35, -0.15, 0.0, 0.0, 0.0),
    (0.1, 0.0460, 0.046, 0.050, 0.0, 0.1, 0.25, 0.0, 0.0, 0.0),
    (0.1, 0.0460, 0.046, 0.050, 0.0, -0.1, 0.25, 0.0, 0.0, 0.0),
    (0.1, 0.0460, 0.023, 0.050, -0.08, -0.605, 0.0, 0.0, 0.0, 0.0),
    (0.1, 0.0230, 0.023, 0.020, 0.0, -0.606, 0.0, 0.0, 0.0, 0.0),
    (0.1, 0.0230, 0.046, 0.020, 0.06, -0.605, 0.0, 0.0, 0.0, 0.0),
]


def analytic(name: str, shape, voxel: float, *, material: str, radius_mm: float | None = None,
             inner_radius_mm: float | None = None, length_mm: float | None = None,
             minor_radius_mm: float | None = None, axis: str = "z", centre_mm=(0.0, 0.0, 0.0)) -> Phantom:
    """An analytic phantom: ``sphere``, ``cylinder``, ``tube``, ``torus`` or ``shepp-logan``.

    Sizes are in mm; each default is a fraction of the volume's half-width
    ``h = min(shape) * voxel / 2``: radius 0.6 h (torus: 0.5 h, minor radius
    0.2 h), inner radius 0.4 h, length 1.4 h. ``centre_mm`` is (z, y, x).
    """
    h = min(shape) * voxel / 2.0
    cz, cy, cx = (float(c) for c in centre_mm)
    centre = (cx, cy, cz)
    rot = _rotation(axis)
    label_names = {0: "air", 1: material}
    if name == "sphere":
        r = radius_mm or 0.6 * h
        bodies = [body(ELLIPSOID, centre=centre, sizes=(r, r, r))]
    elif name == "cylinder":
        r, length = radius_mm or 0.6 * h, length_mm or 1.4 * h
        bodies = [body(CYLINDER, centre=centre, sizes=(r, length / 2, 0), rotation=rot)]
    elif name == "tube":
        r, length = radius_mm or 0.6 * h, length_mm or 1.4 * h
        ri = inner_radius_mm or 0.4 * h
        if ri >= r:
            raise ValueError(f"inner_radius_mm = {ri}: must be below radius_mm = {r}")
        bodies = [body(CYLINDER, centre=centre, sizes=(r, length / 2, 0), rotation=rot),
                  body(CYLINDER, centre=centre, sizes=(ri, length / 2, 0), rotation=rot, weight=-1.0, label=0)]
    elif name == "torus":
        r, rm = radius_mm or 0.5 * h, minor_radius_mm or 0.2 * h
        if rm >= r:
            raise ValueError(f"minor_radius_mm = {rm}: must be below radius_mm = {r}")
        bodies = [body(TORUS, centre=centre, sizes=(r, rm, 0), rotation=rot)]
    elif name == "shepp-logan":
        bodies = []
        for i, (v, a, b, c, x0, y0, z0, phi, theta, psi) in enumerate(SHEPP_LOGAN_3D):
            R = _euler_zxz(math.radians(phi), math.radians(theta), math.radians(psi))
            bodies.append(body(ELLIPSOID, centre=(x0 * h + cx, y0 * h + cy, z0 * h + cz),
                               sizes=(a * h, b * h, c * h), rotation=R, weight=v,
                               label=1 if i < 2 else i))
        label_names = {0: "air", 1: "skull and brain"} | {i: f"ellipsoid {i}" for i in range(2, 10)}
    else:
        raise ValueError(f"unknown analytic phantom {name!r}")
    return Phantom(name=name, shape=tuple(shape), voxel=voxel, materials=[material], channels=[material],
                   label_names=label_names, bodies=np.array(bodies), main_material=material)


@numba.njit(cache=True, nogil=True)
def _rasterise_bodies(bodies, z0, z1, nz, ny, nx, voxel, n_channels, ss):
    """Supersampled (``ss``^3 per voxel) fractions; labels from the voxel centre."""
    ns = z1 - z0
    frac = np.zeros((ns, ny, nx, n_channels), dtype=np.float32)
    labels = np.zeros((ns, ny, nx), dtype=np.uint8)
    mats = np.zeros((ns, ny, nx), dtype=np.uint8)
    cx, cy, cz = 0.5 * (nx - 1), 0.5 * (ny - 1), 0.5 * (nz - 1)
    nb = bodies.shape[0]
    acc = np.zeros(n_channels)
    inv = 1.0 / (ss * ss * ss)
    for k in range(ns):
        z = (z0 + k - cz) * voxel
        for i in range(ny):
            y = (cy - i) * voxel  # row 0 at the largest y
            for j in range(nx):
                x = (j - cx) * voxel
                lab = 0
                for b in range(nb):
                    if inside(bodies[b], x, y, z) and bodies[b, 3] >= 0:
                        lab = int(bodies[b, 3])
                labels[k, i, j] = lab
                acc[:] = 0.0
                for sk in range(ss):
                    zs = z + ((sk + 0.5) / ss - 0.5) * voxel
                    for si in range(ss):
                        ys = y + ((si + 0.5) / ss - 0.5) * voxel
                        for sj in range(ss):
                            xs = x + ((sj + 0.5) / ss - 0.5) * voxel
                            for b in range(nb):
                                if inside(bodies[b], xs, ys, zs):
                                    acc[int(bodies[b, 1])] += bodies[b, 2]
                best = 0.5
                for m in range(n_channels):
                    frac[k, i, j, m] = acc[m] * inv
                    if acc[m] * inv > best:
                        best = acc[m] * inv
                        mats[k, i, j] = m + 1
    return frac, labels, mats


# ---------------------------------------------------------------- the hand

HAND_MATERIALS = ["soft_tissue", "marrow", "cortical_bone"]
HAND_CHANNELS = ["soft_tissue", "cortical_bone"]
MARROW_DENSITY = 1.03 / 1.06  # marrow is soft tissue's table at 1.03 g/cm^3 (data/attenuation/materials.csv)
N_WAVES = 8


def _smoothstep(x, lo, hi):
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def hand(shape, voxel: float, *, seed: int, n_bones: int = 5, gap_voxels: float = 1.5,
         flesh_variation: float = 0.02) -> Phantom:
    """The study's hand: a soft-tissue envelope holding finger bones along z.

    Each bone is a tube with a dense cortical shell (thick in the shaft, thin
    at the flared ends) around marrow holding a seeded trabecular network of
    rods and plates, densest near the ends. Marrow attenuates 2.8% less than
    flesh, and flesh varies smoothly by ``+-flesh_variation`` (a seeded sum of
    plane waves), so no single threshold separates them. Bones 1 and 2 run
    ``gap_voxels`` apart (surface to surface) over the middle third of their
    length and diverge toward the ends.

    Parameters
    ----------
    shape : (nz, ny, nx) ints
    voxel : float
        Voxel size in mm (enters only the metadata: the phantom is built in voxels).
    seed : int
    n_bones : 4 or 5
    gap_voxels : float
        The closest surface-to-surface distance of bones 1 and 2, voxels.
    """
    nz, ny, nx = (int(s) for s in shape)
    rng = np.random.default_rng([seed, 0x4A4D])
    S = min(ny, nx) / 2.0
    # envelope: ellipse semi-axes (voxels) and z extent
    ax, ay = 0.86 * S, 0.44 * S
    ez0, ez1 = 0.03 * nz, 0.97 * nz
    envelope = np.array([ax, ay, ez0, ez1, rng.uniform(0, 2 * np.pi)])
    # bones
    spacing = 1.55 * ax / n_bones * 2 / 2.0
    x_nominal = (np.arange(n_bones) - (n_bones - 1) / 2) * spacing
    radius = 0.30 * spacing * rng.uniform(0.92, 1.08, n_bones)
    zk = np.arange(nz, dtype=float)
    bones = np.zeros((n_bones, nz, 4))  # per slice: centre x, centre y, outer, inner radius (voxels)
    ends = np.zeros((n_bones, 2))
    for b in range(n_bones):
        za = (0.09 + rng.uniform(0, 0.04)) * nz
        zb = (0.91 - rng.uniform(0, 0.04)) * nz
        ends[b] = za, zb
        s = (zk - za) / (zb - za)
        end_bump = np.exp(-((s / 0.1) ** 2)) + np.exp(-(((1 - s) / 0.1) ** 2))
        r = radius[b] * (1.0 + 0.35 * end_bump)
        dist = np.minimum(zk - za, zb - zk)
        cap = r  # rounded ends: a half-ellipsoid of height r
        r = np.where(dist >= cap, r, r * np.sqrt(np.clip(1 - ((cap - dist) / cap) ** 2, 0, 1)))
        r = np.where((zk < za) | (zk > zb), 0.0, r)
        cort = np.maximum(1.0, r * (0.32 - 0.20 * np.clip(end_bump, 0, 1)))
        bones[b, :, 2] = r
        bones[b, :, 3] = np.maximum(0.0, r - cort)
        phase = rng.uniform(0, 2 * np.pi, 2)
        bones[b, :, 0] = x_nominal[b] + 0.04 * S * np.sin(2 * np.pi * 0.6 * s + phase[0])
        bones[b, :, 1] = 0.06 * ay * np.sin(np.pi * s + phase[1])
    # bones 1 and 2 converge over the middle third and diverge toward the ends
    if n_bones >= 3:
        b1, b2 = 1, 2
        mid = 0.5 * (x_nominal[b1] + x_nominal[b2])
        s = (zk - 0.5 * nz) / nz
        nominal_gap = spacing - radius[b1] - radius[b2]
        gap = gap_voxels + (max(nominal_gap, gap_voxels + 4) - gap_voxels) * _smoothstep(np.abs(s), 0.17, 0.40)
        r1, r2 = bones[b1, :, 2], bones[b2, :, 2]
        half = 0.5 * (np.maximum(r1, radius[b1]) + np.maximum(r2, radius[b2]) + gap)
        wiggle = 0.02 * S * np.sin(2 * np.pi * zk / nz * 0.8)
        bones[b1, :, 0] = mid + wiggle - half - 0.5 * (r1 - r2)
        bones[b2, :, 0] = mid + wiggle + half - 0.5 * (r1 - r2)
        bones[b2, :, 1] = bones[b1, :, 1]
    # trabecular network: nodes in each bone's marrow space, joined to their nearest neighbours
    rods, plates = [], []
    for b in range(n_bones):
        za, zb = ends[b]
        rin = bones[b, :, 3]
        t_spacing = max(2.5, 0.55 * radius[b])
        volume = float(np.sum(np.pi * rin**2))
        n_nodes = int(volume / t_spacing**3 * 1.3)
        if n_nodes < 4:
            continue
        # denser near the ends: 70% of the nodes in the end fifths
        u = rng.uniform(0, 1, n_nodes)
        near = rng.uniform(0, 1, n_nodes) < 0.7
        sz = np.where(near, np.where(u < 0.5, u * 0.4, 1 - (u - 0.5) * 0.4), rng.uniform(0, 1, n_nodes))
        z = za + sz * (zb - za)
        k = np.clip(np.round(z).astype(int), 0, nz - 1)
        rr = np.sqrt(rng.uniform(0, 1, n_nodes)) * 0.9 * rin[k]
        phi = rng.uniform(0, 2 * np.pi, n_nodes)
        pts = np.stack([bones[b, k, 0] + rr * np.cos(phi), bones[b, k, 1] + rr * np.sin(phi), z], axis=1)
        pts = pts[rin[k] > 1.0]
        if len(pts) < 4:
            continue
        d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
        np.fill_diagonal(d2, np.inf)
        rod_r = max(0.45, 0.08 * radius[b])
        for i in range(len(pts)):
            for j in np.argsort(d2[i])[:2]:
                if j > i and d2[i, j] < (2.4 * t_spacing) ** 2:
                    rods.append([*pts[i], *pts[j], rod_r * rng.uniform(0.8, 1.2), b])
            if rng.uniform() < 0.3:
                n = rng.normal(size=3)
                n /= np.linalg.norm(n)
                plates.append([*pts[i], *n, 0.6 * t_spacing, 0.7 * rod_r, b])
    rods_a = np.array(rods, dtype=float).reshape(-1, 8)
    plates_a = np.array(plates, dtype=float).reshape(-1, 9)
    # flesh density texture: plane waves with wavelengths 0.3 to 1 half-widths
    waves = np.zeros((N_WAVES, 5))
    for w in range(N_WAVES):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        wavelength = rng.uniform(0.3, 1.0) * S
        waves[w, :3] = d * 2 * np.pi / wavelength
        waves[w, 3] = rng.uniform(0, 2 * np.pi)
        waves[w, 4] = flesh_variation / math.sqrt(N_WAVES / 2)
    label_names = {0: "air", 1: "soft tissue"} | {2 + b: f"bone {b + 1}" for b in range(n_bones)}
    return Phantom(name="hand", shape=(nz, ny, nx), voxel=voxel, materials=HAND_MATERIALS, channels=HAND_CHANNELS,
                   label_names=label_names, main_material="soft_tissue",
                   arrays={"envelope": envelope, "bones": bones, "rods": rods_a, "plates": plates_a, "waves": waves})


@numba.njit(cache=True, nogil=True, inline="always")
def _ramp(d):
    v = 0.5 - d
    return 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)


@numba.njit(cache=True, nogil=True)
def _rasterise_hand(z0, z1, nz, ny, nx, envelope, bones, rods, plates, waves):
    ns = z1 - z0
    cx, cy = 0.5 * (nx - 1), 0.5 * (ny - 1)
    ax, ay, ez0, ez1, eph = envelope[0], envelope[1], envelope[2], envelope[3], envelope[4]
    n_bones = bones.shape[0]
    # trabeculae into their own buffer (max over primitives), bounding boxes only
    trab = np.zeros((ns, ny, nx), dtype=np.float32)
    for q in range(rods.shape[0]):
        x0, y0, zz0, x1, y1, zz1, rad = rods[q, 0], rods[q, 1], rods[q, 2], rods[q, 3], rods[q, 4], rods[q, 5], rods[q, 6]
        lo_z = int(math.floor(min(zz0, zz1) - rad - 1))
        hi_z = int(math.ceil(max(zz0, zz1) + rad + 1))
        if hi_z < z0 or lo_z >= z1:
            continue
        vx, vy, vz = x1 - x0, y1 - y0, zz1 - zz0
        ll = vx * vx + vy * vy + vz * vz
        for k in range(max(lo_z, z0), min(hi_z, z1 - 1) + 1):
            for i in range(max(0, int(math.floor(min(y0, y1) - rad - 1 + cy))), min(ny, int(math.ceil(max(y0, y1) + rad + 1 + cy)) + 1)):
                for j in range(max(0, int(math.floor(min(x0, x1) - rad - 1 + cx))), min(nx, int(math.ceil(max(x0, x1) + rad + 1 + cx)) + 1)):
                    px, py, pz = j - cx - x0, i - cy - y0, k - zz0
                    t = (px * vx + py * vy + pz * vz) / ll if ll > 0 else 0.0
                    t = min(1.0, max(0.0, t))
                    dx, dy, dz = px - t * vx, py - t * vy, pz - t * vz
                    v = _ramp(math.sqrt(dx * dx + dy * dy + dz * dz) - rad)
                    if v > trab[k - z0, i, j]:
                        trab[k - z0, i, j] = v
    for q in range(plates.shape[0]):
        px0, py0, pz0 = plates[q, 0], plates[q, 1], plates[q, 2]
        nvx, nvy, nvz = plates[q, 3], plates[q, 4], plates[q, 5]
        rad, half = plates[q, 6], plates[q, 7]
        ext = rad + half + 1
        if pz0 + ext < z0 or pz0 - ext >= z1:
            continue
        for k in range(max(z0, int(math.floor(pz0 - ext))), min(z1 - 1, int(math.ceil(pz0 + ext))) + 1):
            for i in range(max(0, int(math.floor(py0 - ext + cy))), min(ny, int(math.ceil(py0 + ext + cy)) + 1)):
                for j in range(max(0, int(math.floor(px0 - ext + cx))), min(nx, int(math.ceil(px0 + ext + cx)) + 1)):
                    dx, dy, dz = j - cx - px0, i - cy - py0, k - pz0
                    w = dx * nvx + dy * nvy + dz * nvz
                    qx, qy, qz = dx - w * nvx, dy - w * nvy, dz - w * nvz
                    d = max(math.sqrt(qx * qx + qy * qy + qz * qz) - rad, abs(w) - half)
                    v = _ramp(d)
                    if v > trab[k - z0, i, j]:
                        trab[k - z0, i, j] = v
    frac = np.zeros((ns, ny, nx, 2), dtype=np.float32)
    labels = np.zeros((ns, ny, nx), dtype=np.uint8)
    mats = np.zeros((ns, ny, nx), dtype=np.uint8)
    mind = min(ax, ay)
    for k in range(ns):
        z = z0 + k
        # the envelope narrows a little along z
        sx = ax * (1.0 + 0.04 * math.sin(2 * math.pi * z / nz * 1.3 + eph))
        dz_env = max(ez0 - z, z - ez1)
        for i in range(ny):
            y = i - cy
            for j in range(nx):
                x = j - cx
                qn = math.sqrt((x / sx) ** 2 + (y / ay) ** 2)
                d_env = max((qn - 1.0) * mind, dz_env)
                f_env = _ramp(d_env)
                lab = 1 if d_env < 0.0 else 0
                outer = 0.0
                inner = 0.0
                for b in range(n_bones):
                    ro = bones[b, z, 2]
                    if ro <= 0.0:
                        continue
                    rho = math.sqrt((x - bones[b, z, 0]) ** 2 + (y - bones[b, z, 1]) ** 2)
                    if rho > ro + 1.0:
                        continue
                    outer += _ramp(rho - ro)
                    inner += _ramp(rho - bones[b, z, 3])
                    if rho < ro:
                        lab = 2 + b
                outer = min(outer, 1.0)
                inner = min(inner, outer)
                tr = trab[k, i, j] * inner
                marrow = inner - tr
                bone = outer - inner + tr
                soft = max(0.0, f_env - outer)
                if soft > 0.0:
                    delta = 0.0
                    for w in range(waves.shape[0]):
                        delta += waves[w, 4] * math.sin(waves[w, 0] * x + waves[w, 1] * y + waves[w, 2] * z + waves[w, 3])
                    soft *= 1.0 + delta
                frac[k, i, j, 0] = soft + marrow * (1.03 / 1.06)
                frac[k, i, j, 1] = bone
                labels[k, i, j] = lab
                air = 1.0 - max(f_env, outer)
                m, best = 0, air
                if soft > best:
                    m, best = 1, soft
                if marrow > best:
                    m, best = 2, marrow
                if bone > best:
                    m = 3
                mats[k, i, j] = m
    return frac, labels, mats


# ---------------------------------------------------------------- the industrial part

INDUSTRIAL_MATERIALS = ["aluminium", "iron"]


def industrial(shape, voxel: float, *, seed: int, wall_voxels: float = 1.5) -> Phantom:
    """An aluminium block with bores, sharp edges and corners, a thin wall and a steel insert.

    The block is turned by a seeded angle of 10 to 25 degrees about z so that
    its faces are not aligned with the voxel grid; a through bore runs along
    z, a cross bore along x, a closed pocket leaves a wall of ``wall_voxels``
    under one face, and an iron pin sits in a second z bore.
    """
    nz, ny, nx = (int(s) for s in shape)
    rng = np.random.default_rng([seed, 0x1D])
    S = min(ny, nx) / 2.0
    turn = math.radians(rng.uniform(10, 25))
    part = np.array([
        0.52 * S, 0.36 * S, 0.40 * nz,  # block half sizes (x, y, z)
        turn,
        -0.22 * S, 0.0, 0.12 * S,  # z bore: centre x, y, radius
        0.18 * nz, 0.10 * S, 0.08 * S,  # cross bore along x: z, y, radius
        0.10 * S, 0.42 * S, 0.36 * S - wall_voxels, 0.12 * S, 0.28 * nz,  # pocket: x0, x1, y_top, depth, half z
        0.26 * S, -0.14 * S, 0.075 * S, 0.30 * nz,  # iron pin: x, y, radius, half length
    ])
    return Phantom(name="industrial", shape=(nz, ny, nx), voxel=voxel, materials=INDUSTRIAL_MATERIALS,
                   channels=INDUSTRIAL_MATERIALS, label_names={0: "air", 1: "aluminium part", 2: "steel insert"},
                   arrays={"part": part}, main_material="aluminium")


@numba.njit(cache=True, nogil=True, inline="always")
def _box_sdf(x, y, z, hx, hy, hz):
    qx, qy, qz = abs(x) - hx, abs(y) - hy, abs(z) - hz
    ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
    return math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, max(qy, qz)), 0.0)


@numba.njit(cache=True, nogil=True)
def _rasterise_industrial(z0, z1, nz, ny, nx, p):
    ns = z1 - z0
    cx, cy, cz = 0.5 * (nx - 1), 0.5 * (ny - 1), 0.5 * (nz - 1)
    frac = np.zeros((ns, ny, nx, 2), dtype=np.float32)
    labels = np.zeros((ns, ny, nx), dtype=np.uint8)
    mats = np.zeros((ns, ny, nx), dtype=np.uint8)
    c, s = math.cos(p[3]), math.sin(p[3])
    for k in range(ns):
        z = z0 + k - cz
        for i in range(ny):
            yw = i - cy
            for j in range(nx):
                xw = j - cx
                x = c * xw + s * yw  # block frame
                y = -s * xw + c * yw
                d = _box_sdf(x, y, z, p[0], p[1], p[2])
                if d > 2.0:
                    continue
                d_bore = math.sqrt((x - p[4]) ** 2 + (y - p[5]) ** 2) - p[6]
                d_cross = math.sqrt((z - p[7]) ** 2 + (y - p[8]) ** 2) - p[9]
                pmx, pw = 0.5 * (p[10] + p[11]), 0.5 * (p[11] - p[10])
                d_pocket = _box_sdf(x - pmx, y - (p[12] - 0.5 * p[13]), z, pw, 0.5 * p[13], p[14])
                d_pin = max(math.sqrt((x - p[15]) ** 2 + (y - p[16]) ** 2) - p[17], abs(z) - p[18])
                d_part = max(d, max(-d_bore, max(-d_cross, max(-d_pocket, -d_pin))))
                al = _ramp(d_part)
                fe = _ramp(max(d_pin, d))
                frac[k, i, j, 0] = al
                frac[k, i, j, 1] = fe
                if d_pin < 0.0 and d < 0.0:
                    labels[k, i, j] = 2
                    mats[k, i, j] = 2
                elif d_part < 0.0:
                    labels[k, i, j] = 1
                    mats[k, i, j] = 1
    return frac, labels, mats
