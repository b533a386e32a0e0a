"""Phantom families for the segment stage's generality, made without ctflow's simulator.

Each generator is seeded and returns ``(volume, truth, info)``:

* ``volume`` : (n, n, n) float32, an attenuation-like grey value (1/mm), blurred
  by a Gaussian of ``info["blur"]`` voxels (drawn in [0.6, 1.2]) and with white
  Gaussian noise of ``info["noise"]`` (a fraction of the contrast, drawn too);
* ``truth`` : (n, n, n) uint32 in ctflow's segment convention: 0 air,
  1 the envelope material (soft tissue, the part's matrix) where the family
  has one, else no voxel is 1, and the objects numbered 2, 3, ...;
* ``info`` : dict of the drawn parameters (the family, the blur, the noise,
  the contrast, and the family's geometry).

Truth is the voxel-centre test of the analytic shapes (a voxel belongs to a
shape when its centre lies inside). The volume is the truth's attenuation
map, blurred (the blur stands for the partial-volume effect and the system's
resolution), then noised. The families:

* :func:`sphere_packing`: a compact cluster of a few dozen spheres that touch
  or overlap slightly, as grains in a sand or powder micro-CT; no envelope.
* :func:`textured_tubes`: two to four bone-like tubes (cortical shell,
  trabecular rods in a tissue-like marrow) in a soft-tissue envelope, their
  gap narrowing to ``gap`` voxels over the middle third of their length.
* :func:`industrial_part`: an aluminium-like block with a through bore, a thin
  wall and a pressed-in steel-like pin, turned and shifted at random.

The thin and curved families live in :mod:`segment_families_thin` and are
importable from here too (``from segment_families import u_tube``), with its
registry ``THIN_FAMILIES`` (a family's name -> ``make(n, seed)``):

* :func:`thin_ring` (``"rings"``): two or three thin tori that do not touch,
  in air or in tissue (drawn per seed).
* :func:`u_tube` (``"u"``): a U-shaped tube (a jaw, a rib arch), in tissue.
* :func:`helix` (``"helix"``): a helical tube of two to three turns, in air
  or in tissue (drawn per seed).
* :func:`shell` (``"shell"``): a thin spherical shell with one to three round
  holes (a skull), in tissue.
* :func:`y_branch` (``"y"``): a tube splitting into two thinner branches, in tissue.
* :func:`shell_blob` (``"shell_blob"``): a spherical cap and an ellipsoid that
  touches it, two objects, in tissue.

All of them are independent of :mod:`ctflow.tasks.kernels.acquire.phantoms` and of
the simulate stage, so the segment stage is measured on input that its own
simulator did not make.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial.transform import Rotation

BLUR = (0.6, 1.2)  # Gaussian sigma, voxels


def _render(mu: np.ndarray, rng: np.random.Generator, *, contrast: float, noise: tuple[float, float],
            relative: float | None = None) -> tuple[np.ndarray, float, float]:
    """Blur and noise an attenuation map: (volume float32, blur sigma, noise std).

    The noise's sd is ``contrast`` times ``relative``, or a fraction drawn in ``noise``.
    """
    blur = float(rng.uniform(*BLUR))
    drawn = rng.uniform(*noise)
    sd = float(contrast * (drawn if relative is None else relative))
    vol = ndi.gaussian_filter(mu.astype(np.float32), blur)
    vol += rng.normal(0.0, sd, mu.shape).astype(np.float32)
    return vol, blur, sd


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# ------------------------------------------------------------------ spheres


def sphere_packing(n: int = 96, *, radii: tuple[float, float] = (6, 10), count: int = 40,
                   margin: float = 2.0, noise: float | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """A compact cluster of touching or slightly overlapping spheres (grains) in air.

    Parameters
    ----------
    n : the volume's edge, voxels
    radii : (low, high), voxels; each radius is drawn uniformly in it
    count : the number of spheres wanted (a few dozen); fewer when no more fit
    margin : voxels between every sphere and the volume's border (the
        spheres are kept whole inside the volume)
    noise : the noise's sd over the contrast; default: drawn in [0.04, 0.12]
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32, the grains bright (0.03-0.06 1/mm, each grain
        within +-8 % of the sample's mean), the pores air (0)
    truth : (n, n, n) uint32, 0 pores, grains 2 .. count + 1 (no envelope)
    info : dict with ``centres`` (k, 3) and ``radii`` (k,) in voxels,
        ``contacts`` [(i, j), ...] (truth ids of the pairs whose centre
        distance is at most 1.02 x the sum of their radii), ``blur``,
        ``noise``, ``contrast``

    Notes
    -----
    Random sequential addition growing from the volume's centre: each new
    sphere's radius is drawn first, then it is placed against a randomly chosen sphere of the cluster, its
    centre at 0.90 to 1.02 times the sum of the two radii from that sphere's,
    provided it keeps at least 0.90 times the sum of radii from every other
    sphere; of 48 such places the one nearest the centre is taken, so the
    cluster is compact and most grains touch several others (20 radii in a
    row that find no place end the packing). Where two
    spheres overlap, a voxel goes to the sphere of the smaller power distance
    ``|x - c|^2 - r^2``, which cuts the lens by the plane through the
    intersection circle.
    """
    lo, hi = float(radii[0]), float(radii[1])
    if not 0 < lo <= hi:
        raise ValueError(f"radii = {radii}: expected 0 < low <= high voxels")
    if 2 * (hi + margin) >= n:
        raise ValueError(f"radii = {radii}: a sphere of radius {hi} does not fit a volume of {n} voxels")
    rng = np.random.default_rng(seed)
    mid = np.full(3, (n - 1) / 2)
    centres = [mid + rng.uniform(-2, 2, 3)]
    rads = [rng.uniform(lo, hi)]
    fails = 0
    while len(rads) < count and fails < 20:
        k = 48
        host = rng.integers(0, len(rads), k)
        r = np.full(k, rng.uniform(lo, hi))  # one radius, 48 places for it
        d = rng.normal(size=(k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c_all, r_all = np.asarray(centres), np.asarray(rads)
        cand = c_all[host] + d * ((r_all[host] + r) * rng.uniform(0.90, 1.02, k))[:, None]
        inside = np.all((cand - r[:, None] >= margin) & (cand + r[:, None] <= n - 1 - margin), axis=1)
        dist = np.linalg.norm(cand[:, None, :] - c_all[None], axis=2)
        apart = np.all(dist >= 0.90 * (r[:, None] + r_all[None]) - 1e-9, axis=1)
        ok = np.flatnonzero(inside & apart)
        if ok.size == 0:
            fails += 1
            continue
        best = ok[np.argmin(np.linalg.norm(cand[ok] - mid, axis=1))]
        centres.append(cand[best])
        rads.append(float(r[best]))
    centres, rads = np.asarray(centres), np.asarray(rads)

    truth = np.zeros((n, n, n), np.uint32)
    power = np.full((n, n, n), np.inf, np.float32)
    for i, (c, r) in enumerate(zip(centres, rads, strict=True)):
        a = np.maximum(np.floor(c - r).astype(int), 0)
        b = np.minimum(np.ceil(c + r).astype(int) + 1, n)
        zz, yy, xx = np.ogrid[a[0]:b[0], a[1]:b[1], a[2]:b[2]]
        d2 = ((zz - c[0]) ** 2 + (yy - c[1]) ** 2 + (xx - c[2]) ** 2).astype(np.float32)
        p = d2 - np.float32(r * r)
        box = (slice(a[0], b[0]), slice(a[1], b[1]), slice(a[2], b[2]))
        take = (p <= 0) & (p < power[box])
        power[box][take] = p[take]
        truth[box][take] = i + 2

    contrast = float(rng.uniform(0.03, 0.06))
    grain_mu = contrast * rng.uniform(0.92, 1.08, len(rads) + 2)
    grain_mu[:2] = 0.0
    mu = grain_mu[truth].astype(np.float32)
    vol, blur, sd = _render(mu, rng, contrast=contrast, noise=(0.04, 0.12), relative=noise)
    sums = rads[:, None] + rads[None]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    contacts = [(i + 2, j + 2) for i, j in zip(*np.nonzero(np.triu(dist <= 1.02 * sums, 1)), strict=True)]
    info = {"family": "spheres", "seed": seed, "radii_range": (lo, hi), "centres": centres, "radii": rads,
            "contacts": contacts, "blur": blur, "noise": sd, "contrast": contrast}
    return vol, truth, info


# ------------------------------------------------------------------ tubes


def _frame(tilt_deg: float, phi: float, psi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, e1, e2) in (z, y, x): z turned by ``tilt_deg`` about the horizontal
    direction at angle ``phi``; e1 that direction turned by ``psi`` about a."""
    h = np.array([0.0, np.cos(phi), np.sin(phi)])
    z = np.array([1.0, 0.0, 0.0])
    tilt = np.deg2rad(tilt_deg)
    a = _unit(np.cos(tilt) * z + np.sin(tilt) * np.cross(h, z))
    e1, e2 = h, np.cross(a, h)
    return a, np.cos(psi) * e1 + np.sin(psi) * e2, -np.sin(psi) * e1 + np.cos(psi) * e2


def _narrowest_gap(points: np.ndarray, inside: np.ndarray) -> float:
    """min over pairs of objects of the closest voxel centres' distance, minus 1 (voxels).

    ``points`` (m, 3) voxel positions, ``inside`` (k, m) which of them each object holds.
    """
    from scipy.spatial import cKDTree

    best = np.inf
    for i in range(len(inside)):
        for j in range(i + 1, len(inside)):
            pa, pb = points[inside[i]], points[inside[j]]
            if len(pa) and len(pb):
                best = min(best, float(cKDTree(pa).query(pb, k=1)[0].min()) - 1)
    return best


def _longest(extent, half: float, lo: float, hi: float) -> float | None:
    """The largest length in [lo, hi] with extent(length) <= half (extent grows with it), or None."""
    if extent(lo) > half:
        return None
    if extent(hi) <= half:
        return hi
    for _ in range(24):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if extent(mid) <= half else (lo, mid)
    return lo


def textured_tubes(n: int = 96, *, count: int = 2, gap: float = 1.5, tilt_deg: float = 0.0,
                   flare: float = 1.3, radius: tuple[float, float] = (8, 12),
                   noise: float | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """Bone-like tubes in soft tissue, neighbours ``gap`` voxels apart over the middle third.

    Parameters
    ----------
    n : the volume's edge, voxels
    count : 2 (a pair, side by side) or 3, 4 (a bundle: the axes on the
        corners of a triangle or a square whose sides are the neighbours)
    gap : voxels between neighbouring tubes over the middle third of their
        length, in the voxel truth: the distance between the closest voxel
        centres of two tubes, minus 1 (the background voxels between them
        along a grid axis; 0 is face contact, 0.41 edge contact). It widens
        smoothly towards the ends (by 0.6 of the shaft radius at the ends).
    tilt_deg : the axis' angle to z, degrees, about a random horizontal direction
    flare : the end radius over the shaft radius (bone shafts flare towards
        their ends; 1 gives straight cylinders). The middle third keeps the
        shaft radius; the radius grows quadratically over the outer thirds.
    radius : (low, high) of the shaft radius, voxels (one radius per tube of
        a pair, one for all the tubes of a bundle)
    noise : the noise's sd over the contrast; default: drawn in [0.04, 0.10]
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32 in 1/mm: air 0, tissue about 0.020, the marrow
        within 3 % of the tissue, the cortical shell (1.5-2 voxels, closed at
        both ends) brighter by the drawn contrast, trabecular rods in between
    truth : (n, n, n) uint32, 0 air, 1 soft tissue, tubes 2 .. count + 1
        (each tube whole: shell, rods and marrow)
    info : dict with ``axis`` (3,) the unit axis (z, y, x), ``centre`` (3,)
        the point of the axes' middle (voxels, within half a voxel of the
        volume's centre), ``length``,
        ``radii``, ``shell``, ``gap``, ``gap_voxels`` (the truth's narrowest
        gap, as defined above), ``gap_shapes`` (the analytic shapes' gap across
        the axis), ``tilt_deg``, ``flare``, ``blur``, ``noise``, ``contrast``

    Notes
    -----
    Voxelizing two surfaces ``g`` apart leaves their closest voxel centres
    ``g`` to ``g + 2`` apart, by the lattice's phase along the contact; the
    closest pair along a long contact sits near ``g``, so the truth's
    narrowest gap would be up to one voxel below ``g``. The shapes' gap is
    therefore ``gap`` plus the offset in [-0.6, 1] (0.1 steps, the smallest
    first) that brings the truth's narrowest gap nearest ``gap`` (only the values ``sqrt(k) - 1``
    occur: 0, 0.41, 0.73, 1, 1.24, 1.45, 1.65, 1.83, 2, ...). The volume is
    rendered from the voxel truth, so it shows that gap too.

    The length is the longest (up to 0.8 n) for which the tissue, 4-7 voxels
    thick around every tube, stays 2 voxels inside the volume. Where that is
    under n / 2 (a bundle tilted in a small volume), the radii are reduced
    until the tubes fit (``info["radii"]`` holds the radii used).
    """
    if count not in (2, 3, 4):
        raise ValueError(f"count = {count}: must be 2 (a pair), 3 or 4 (a bundle)")
    if gap <= 0:
        raise ValueError(f"gap = {gap}: must be > 0 voxels")
    if flare < 1:
        raise ValueError(f"flare = {flare}: must be >= 1 (the ends' radius over the shaft's)")
    rng = np.random.default_rng(seed)
    if count == 2:
        r0 = rng.uniform(*radius, 2)
    else:
        r0 = np.full(count, rng.uniform(*radius))
    shell = float(rng.uniform(1.5, 2.0))
    soft = float(rng.uniform(4.0, 7.0))

    def profile(w, length, g):
        """(radii (count, m), centres (count, m, 2) in (e1, e2)) at axial positions w, gap g."""
        t = np.clip((np.abs(w) - length / 6) / (length / 3), 0, 1) ** 2
        rw = r0[:, None] * (1 + (flare - 1) * t)[None]
        gw = g + widen * t
        if count == 2:
            u = np.stack([-(rw[0] + gw / 2), rw[1] + gw / 2])
            cen = np.stack([u, np.zeros_like(u)], -1)
        else:
            rho = (2 * rw[0] + gw) / (2 * np.sin(np.pi / count))
            ang = 2 * np.pi * np.arange(count) / count
            cen = rho[None, :, None] * np.stack([np.cos(ang), np.sin(ang)], -1)[:, None, :]
        return rw, cen

    def extent(length, a, e1, e2):
        w = np.linspace(-length / 2 - soft, length / 2 + soft, 61)
        rw, cen = profile(w, length, gap + 1)
        th = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        ring = (rw[..., None] + soft)[..., None] * np.stack([np.cos(th), np.sin(th)], -1)[None, None]
        p2 = cen[:, :, None, :] + ring  # (count, m, 48, 2)
        pts = p2[..., :1] * e1 + p2[..., 1:] * e2 + w[None, :, None, None] * a
        return np.abs(pts).max()

    # the axis a: z turned by tilt_deg about a random horizontal direction h; (e1, e2) across it,
    # e1 turned from h by psi. Of 8 random (h, psi), the one that leaves the tubes the longest;
    # where that is under n / 2 (bundles tilted in small volumes), the radii shrink by 7 % steps.
    half = (n - 1) / 2 - 2.5
    # Along z (tilt 0) the arrangement is turned to within 10 degrees of a grid axis: with the
    # same cross-section in every slice, a contact along a lattice diagonal would leave no voxel
    # gap between edge contact (0.41) and 1.83.
    if tilt_deg:
        frames = [_frame(tilt_deg, *rng.uniform(0, 2 * np.pi, 2)) for _ in range(8)]
    else:
        frames = [_frame(0.0, rng.integers(4) * np.pi / 2 + rng.uniform(-1, 1) * np.pi / 18, 0.0)]
    while True:
        widen = 0.6 * float(r0.mean())
        best = None
        for frame in frames:
            length = _longest(lambda length, f=frame: extent(length, *f), half, 0.5 * n, 0.8 * n)
            if length is not None and (best is None or length > best[0] + 1e-6):
                best = (length, frame)
        if best is not None:
            break
        if r0.max() < 3:
            raise ValueError(f"textured_tubes: {count} tubes do not fit a volume of {n} voxels "
                             f"at tilt {tilt_deg} degrees")
        r0 = 0.93 * r0
    length, (a, e1, e2) = best

    # a sub-voxel shift of the centre: about a voxel boundary (the volume's centre for even n), a
    # symmetric pair would leave only an even number of voxels between the tubes
    centre = (n - 1) / 2 + rng.uniform(-0.5, 0.5, 3)
    shape = (n, n, n)
    idx = np.indices(shape, dtype=np.float32).reshape(3, -1).T - centre.astype(np.float32)
    w = idx @ a.astype(np.float32)
    u = idx @ e1.astype(np.float32)
    v = idx @ e2.astype(np.float32)

    def radial_of(g, sel=slice(None)):
        """(count, m) distance across the axis from each tube's surface (< 0 inside), gap g."""
        rw, cen = profile(w[sel], length, g)
        return np.stack([np.hypot(u[sel] - cen[i, :, 0], v[sel] - cen[i, :, 1]) - rw[i]
                         for i in range(count)]).astype(np.float32)

    # the gap in the voxels: the voxel truth's narrowest gap (centre distance - 1 between the
    # closest voxels of two tubes) lies up to 1 voxel from the shapes' gap, by the lattice's phase;
    # the shapes' gap is moved by the offset (-0.6 to 1 voxel, 0.1 steps, the smallest first)
    # that brings it nearest `gap`
    radial = radial_of(gap + 0.2)
    along = np.abs(w) <= length / 2
    near = (radial >= -2.0) & (radial <= 2.0) & along
    close = radial <= gap + 4
    cand = np.flatnonzero(np.any(near & (close.sum(axis=0) >= 2), axis=0))
    best = (np.inf, 0.0, np.inf)
    for offset in sorted(np.round(np.arange(-0.6, 1.05, 0.1), 1), key=lambda o: (abs(o), -o)):
        inside = (radial_of(gap + offset, cand) <= 0) & along[cand]
        voxel_gap = _narrowest_gap(idx[cand], inside)
        if abs(voxel_gap - gap) < best[0] - 1e-9:
            best = (abs(voxel_gap - gap), float(offset), voxel_gap)
    _, offset, voxel_gap = best
    radial = radial_of(gap + offset)
    truth = np.zeros(w.size, np.uint32)
    mu = np.zeros(w.size, np.float32)
    tissue = np.zeros(w.size, bool)
    for i in range(count):
        tissue |= (radial[i] <= soft) & (np.abs(w) <= length / 2 + soft)
    mu_tissue = 0.020
    contrast = float(rng.uniform(0.012, 0.035))
    mu_marrow = mu_tissue * (1 + rng.uniform(-0.03, 0.03))
    truth[tissue] = 1
    mu[tissue] = mu_tissue

    # trabecular rods: where two smooth random fields are both near zero
    g = [ndi.gaussian_filter(rng.standard_normal(shape).astype(np.float32), 2.0).ravel() for _ in range(2)]
    band = [np.abs(x) < 0.5 * x.std() for x in g]  # rods 1-2 voxels thick, 15 % of the marrow
    rods = band[0] & band[1]
    for i in range(count):
        inside = (radial[i] <= 0) & (np.abs(w) <= length / 2)
        cortex = inside & ((radial[i] > -shell) | (np.abs(w) > length / 2 - shell))
        marrow = inside & ~cortex
        truth[inside] = i + 2
        mu[marrow] = np.where(rods[marrow], mu_marrow + 0.7 * contrast, mu_marrow)
        mu[cortex] = mu_tissue + contrast
    truth, mu = truth.reshape(shape), mu.reshape(shape)
    vol, blur, sd = _render(mu, rng, contrast=contrast, noise=(0.04, 0.10), relative=noise)
    info = {"family": "tubes", "seed": seed, "count": count, "axis": a, "length": float(length),
            "centre": centre, "radii": r0, "shell": shell, "tissue": soft, "gap": float(gap), "gap_shapes": float(gap + offset),
            "gap_voxels": float(voxel_gap), "tilt_deg": float(tilt_deg),
            "flare": float(flare), "blur": blur, "noise": sd, "contrast": contrast}
    return vol, truth, info


# ------------------------------------------------------------------ industrial


def industrial_part(n: int = 96, *, wall: float = 1.5, cupping: bool = True,
                    noise: float | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """An aluminium-like block with a through bore, a thin wall and a steel-like pin.

    Parameters
    ----------
    n : the volume's edge, voxels
    wall : voxels, the thin wall between a pocket (open at the top) and the
        block's +x face, in the block's own frame
    cupping : multiply the volume by a beam-hardening-like cupping
        ``1 - c (1 - (r / r_max)^2)``, ``r`` the in-plane distance from the z
        axis through the part's centre and ``c`` drawn in [0.03, 0.10]
    noise : the noise's sd over the aluminium's contrast; default: drawn in [0.03, 0.08]
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32 in 1/mm: air 0, aluminium 0.045-0.07, the
        pin 3.5-5.5 times the aluminium
    truth : (n, n, n) uint32, 0 air (the bore and the pocket too), 1 the
        block, 2 the pin (pressed into a blind hole from the top face)
    info : dict with ``rotation`` (3, 3) (the block's frame to the world's, both (x, y, z)),
        ``shift`` (z, y, x voxels from the volume's centre), ``half_sizes``
        (z, y, x voxels), ``wall``, ``pocket_floor`` (block-frame z), ``cupping``,
        ``blur``, ``noise``, ``contrast``

    Notes
    -----
    In the block's frame (x its long axis, z its height) the bore runs along
    z at x = -0.14 n, the pin stands at x = 0.025 n with its top 0-2 voxels
    above the top face, and the pocket spans x from 0.125 n to the thin wall
    (the webs between them are about 3 voxels at n = 96).
    The block is turned by a random rotation and shifted by up to 0.03 n.
    """
    rng = np.random.default_rng(seed)
    hz, hy, hx = n * rng.uniform([0.17, 0.14, 0.26], [0.22, 0.18, 0.31])
    rot = Rotation.random(random_state=rng)
    shift = rng.uniform(-0.03, 0.03, 3) * n
    shape = (n, n, n)
    idx = np.indices(shape, dtype=np.float32).reshape(3, -1).T - np.float32((n - 1) / 2) - shift.astype(np.float32)
    # (z, y, x) world -> the block's (x, y, z) frame via scipy's (x, y, z) rotation
    loc = rot.inv().apply(idx[:, ::-1].astype(np.float64)).astype(np.float32)
    bx, by, bz = loc[:, 0], loc[:, 1], loc[:, 2]
    block = (np.abs(bz) <= hz) & (np.abs(by) <= hy) & (np.abs(bx) <= hx)
    rb = n * rng.uniform(0.06, 0.075)
    bore = np.hypot(bx + 0.14 * n, by) <= rb
    pocket_floor = -hz + n * rng.uniform(0.08, 0.12)
    pocket = (bz > pocket_floor) & (np.abs(by) < 0.6 * hy) & (bx > 0.125 * n) & (bx < hx - wall)
    rp = n * rng.uniform(0.05, 0.06)
    depth = n * rng.uniform(0.15, 0.25)
    top = hz + rng.uniform(0, 2)
    pin = (np.hypot(bx - 0.025 * n, by) <= rp) & (bz >= hz - depth) & (bz <= top)
    part = block & ~bore & ~pocket & ~pin
    truth = np.zeros(bx.size, np.uint32)
    truth[part] = 1
    truth[pin] = 2
    contrast = float(rng.uniform(0.045, 0.07))
    mu = np.array([0.0, contrast, contrast * rng.uniform(3.5, 5.5)], np.float32)[truth]
    cup = float(rng.uniform(0.03, 0.10)) if cupping else 0.0
    if cup:
        r = np.hypot(idx[:, 1], idx[:, 2])
        r_max = max(float(r[truth > 0].max()), 1.0)
        mu *= (1 - cup * (1 - (r / r_max) ** 2)).astype(np.float32)
    truth, mu = truth.reshape(shape), mu.reshape(shape)
    vol, blur, sd = _render(mu, rng, contrast=contrast, noise=(0.03, 0.08), relative=noise)
    info = {"family": "industrial", "seed": seed, "rotation": rot.as_matrix(),
            "shift": shift, "half_sizes": (hz, hy, hx), "wall": float(wall), "pocket_floor": float(pocket_floor),
            "cupping": cup,
            "blur": blur, "noise": sd, "contrast": contrast}
    return vol, truth, info


# ------------------------------------------------------------------ the thin families

#: the names that :mod:`segment_families_thin` defines, served from here on first use (PEP 562); a
#: trailing import would make the two modules' import order matter (each imports the other)
THIN_NAMES = ("THIN_FAMILIES", "helix", "shell", "shell_blob", "thin_ring", "u_tube", "y_branch")


def __getattr__(name: str):
    if name in THIN_NAMES:
        import segment_families_thin

        return getattr(segment_families_thin, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
