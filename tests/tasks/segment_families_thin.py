"""Thin and curved phantom families for the segment stage's generality, made without ctflow's simulator.

The conventions are those of :mod:`segment_families` (whose ``_render`` blurs
and noises the attenuation map, the blur drawn in ``BLUR``): each generator is
seeded and returns ``(volume, truth, info)``, ``volume`` (n, n, n) float32 in
1/mm, ``truth`` (n, n, n) uint32 (0 air, 1 the soft-tissue envelope where the
family has one, objects 2, 3, ...), ``info`` a dict of the drawn parameters.
Truth is the voxel-centre test of the analytic shapes. Thicknesses are in
voxels and do not grow with ``n`` (the thin objects are as thin at 96 as at
64); lengths, ring, coil and shell radii are fractions of ``n``. Every shape,
its envelope included, stays ``MARGIN`` voxels inside the volume.

* :func:`thin_ring`: two or three thin tori (tube radius 2-3.5 voxels, ring
  radius 3.5 times that or more) at random orientations, 2.5-6 voxels apart;
  in air or in a tissue envelope, drawn per seed.
* :func:`u_tube`: a U-shaped tube (two straight legs joined by a half-circle
  bend, tube radius 2.5-5 voxels), as a lower jaw or a rib arch; in tissue.
* :func:`helix`: a helical tube of 2-3 turns (tube radius 2-4 voxels), its
  turns 4-7 voxels apart; in air or in tissue, drawn per seed.
* :func:`shell`: a spherical shell 2.5-4 voxels thick with one to three
  round holes through it, as a skull with its foramina; in tissue (inside and
  out).
* :func:`y_branch`: a tube (radius 2.5-5 voxels) splitting into two slightly
  thinner branches; in tissue.
* :func:`shell_blob`: a spherical cap (a shell 2.5-4 voxels thick) and an
  ellipsoid that touches it, on its convex or its concave side, over a small
  contact patch: two objects to be split at their contact; in tissue.

The materials: in air the objects' grey value is the contrast (0.03-0.06
1/mm), noise 0.04-0.12 of it; in tissue (0.020 1/mm, a sleeve 3-6 voxels
thick round the objects) the objects are brighter by the contrast
(0.012-0.035 1/mm), noise 0.04-0.10 of it, as for :func:`segment_families.textured_tubes`.
Each object's contrast lies within +-8 % of the volume's. The objects are
uniformly dense (no marrow: at these thicknesses the blur leaves none).

:data:`THIN_FAMILIES` maps a family's name to ``make(n, seed)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from segment_families import _longest, _render, _unit

MARGIN = 2.5  # voxels between every shape (its tissue included) and the volume's border
STEP = 0.05  # voxels between the samples of a tube's centre line
TISSUE = 0.020  # 1/mm, the envelope's attenuation
SOFT = (3.0, 6.0)  # voxels, the tissue's thickness round the objects


# ------------------------------------------------------------------ shared


def _grid(n: int) -> np.ndarray:
    """(n^3, 3) float32: the voxel centres (z, y, x), in voxels."""
    return np.indices((n, n, n), dtype=np.float32).reshape(3, -1).T


def _polyline(*points, step: float = STEP) -> np.ndarray:
    """(m, 3): the straight segments through ``points`` (each (3,)), sampled every ``step`` voxels or less."""
    out = []
    for a, b in zip(points[:-1], points[1:], strict=True):
        a, b = np.asarray(a, float), np.asarray(b, float)
        k = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out.append(a + np.linspace(0, 1, k + 1)[:, None] * (b - a))
    return np.concatenate(out)


def _tube_mask(curve: np.ndarray, radius: float, n: int) -> np.ndarray:
    """(n, n, n) bool: the voxel centres within ``radius`` of the sampled curve ``curve`` (m, 3).

    With samples :data:`STEP` apart the distance to the samples exceeds the
    distance to the curve by under ``STEP**2 / (8 radius)`` (a thousandth of a voxel).
    """
    lo = np.clip(np.floor(curve.min(0) - radius - 1).astype(int), 0, n)
    hi = np.clip(np.ceil(curve.max(0) + radius + 2).astype(int), 0, n)
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    pts = np.indices(hi - lo, dtype=np.float64).reshape(3, -1).T + lo
    d, _ = cKDTree(curve).query(pts, distance_upper_bound=radius + 1e-6)
    mask = np.zeros((n, n, n), bool)
    mask[box] = (d <= radius).reshape(hi - lo)
    return mask


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m,) the distance from each point of ``p`` (m, 3) to the segment from ``a`` to ``b`` (voxels)."""
    ab = b - a
    t = np.clip((p - a) @ ab / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - a - t[:, None] * ab, axis=1)


def _fit(points_of: Callable[[float], np.ndarray], lo: float, hi: float, reach: float, n: int,
         rng: np.random.Generator, *, tries: int = 16) -> tuple[float, np.ndarray, np.ndarray]:
    """A size, a random rotation and a shift that keep a shape inside the volume.

    Parameters
    ----------
    points_of : size -> (m, 3) points of the shape in its own frame (voxels);
        its extent grows with the size
    lo, hi : the size's range; the wanted size is drawn uniformly in it
    reach : voxels that the shape extends beyond its points (a tube's radius,
        its tissue)
    n : the volume's edge, voxels
    rng : the random generator
    tries : random rotations drawn

    Returns
    -------
    size : the wanted size where a rotation keeps it inside, else the largest
        size (>= lo) that one of the rotations keeps inside
    rotation : (3, 3), the shape's frame to the volume's (z, y, x)
    shift : (3,) voxels added to the turned points (random within the room left)

    Raises
    ------
    ValueError
        where even ``lo`` fits no rotation.
    """
    want = float(rng.uniform(lo, hi))
    rotations = [Rotation.random(random_state=rng).as_matrix() for _ in range(tries)]
    half = (n - 1) / 2 - MARGIN

    def extent(size, rot):
        p = points_of(size) @ rot.T
        return float((p.max(0) - p.min(0)).max()) / 2 + reach

    best = None
    for rot in rotations:
        size = want if extent(want, rot) <= half else _longest(lambda s, r=rot: extent(s, r), half, lo, want)
        if size is not None and (best is None or size > best[0] + 1e-9):
            best = (size, rot)
        if size == want:
            break
    if best is None:
        raise ValueError(f"the shape does not fit a volume of {n} voxels (size {lo}, reach {reach})")
    size, rot = best
    p = points_of(size) @ rot.T
    shift = rng.uniform(MARGIN + reach - p.min(0), n - 1 - MARGIN - reach - p.max(0))
    return float(size), rot, shift


def _sleeve(objects: np.ndarray, soft: float) -> np.ndarray:
    """(n, n, n) bool: the tissue, the voxels within ``soft`` voxels of ``objects`` (bool) that are no object."""
    return (ndi.distance_transform_edt(~objects) <= soft) & ~objects


def _finish(truth: np.ndarray, tissue: np.ndarray | None, rng: np.random.Generator, *,
            noise: float | None) -> tuple[np.ndarray, dict]:
    """Write the envelope into ``truth`` (label 1), draw the materials and render: (volume, info).

    In air the objects are the contrast (0.03-0.06 1/mm), in tissue
    :data:`TISSUE` plus the contrast (0.012-0.035 1/mm); each object within
    +-8 % of it. ``info`` holds ``envelope``, ``blur``, ``noise``, ``contrast``.
    """
    k = int(truth.max()) - 1
    if tissue is not None:
        truth[tissue & (truth == 0)] = 1
        contrast = float(rng.uniform(0.012, 0.035))
        base, noise_range = TISSUE, (0.04, 0.10)
    else:
        contrast = float(rng.uniform(0.03, 0.06))
        base, noise_range = 0.0, (0.04, 0.12)
    table = np.zeros(k + 2, np.float32)
    table[1] = base
    table[2:] = base + contrast * rng.uniform(0.92, 1.08, k)
    vol, blur, sd = _render(table[truth], rng, contrast=contrast, noise=noise_range, relative=noise)
    return vol, {"envelope": tissue is not None, "blur": blur, "noise": sd, "contrast": contrast}


def _with_envelope(envelope: bool | None, rng: np.random.Generator) -> bool:
    """``envelope``, or where None a fair coin's draw."""
    drawn = bool(rng.random() < 0.5)
    return drawn if envelope is None else bool(envelope)


# ------------------------------------------------------------------ rings


def thin_ring(n: int = 96, *, count: int | None = None, radius: tuple[float, float] = (2.0, 3.5),
              ratio: float = 3.5, gap: tuple[float, float] = (2.5, 6.0), envelope: bool | None = None,
              noise: float | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """Thin rings (tori) at random orientations and places that do not touch.

    Parameters
    ----------
    n : the volume's edge, voxels
    count : the rings wanted, 1 to 3; default: 2 or 3, drawn. Fewer where no
        more fit (``info["count"]``)
    radius : (low, high) of the tube's radius (the torus' minor radius), voxels
    ratio : the smallest ring radius (major radius, of the centre circle)
        over the tube's radius; the ring radius is drawn in
        [max(ratio r, 0.12 n), max(ratio r, 0.2 n)]
    gap : (low, high), voxels between the surfaces of any two rings (drawn per ring)
    envelope : a tissue envelope round the rings; default: drawn (a fair coin)
    noise : the noise's sd over the contrast; default: drawn
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32, 1/mm
    truth : (n, n, n) uint32: 0 air, 1 tissue (with an envelope), rings 2 .. count + 1
    info : dict with ``count``, ``centres`` (k, 3) voxels (z, y, x), ``normals``
        (k, 3) unit, ``ring_radii`` (k,) and ``tube_radii`` (k,) voxels,
        ``gaps`` (k,) the drawn clearances, ``envelope``, ``tissue`` (the
        sleeve's thickness, 0 without), ``blur``, ``noise``, ``contrast``

    Notes
    -----
    Each ring draws its radii, a random normal and a centre where the ring
    (and its tissue) stays inside; a place is kept where the ring's surface
    is at least its drawn gap from every ring placed before (the distance
    between the centre circles, sampled at 0.1-voxel steps, minus the two
    tube radii); 400 places that fail end the placing.
    """
    rng = np.random.default_rng(seed)
    with_tissue = _with_envelope(envelope, rng)
    wanted = int(rng.integers(2, 4)) if count is None else int(count)
    if not 1 <= wanted <= 3:
        raise ValueError(f"count = {count}: must be 1, 2 or 3 rings")
    soft = float(rng.uniform(*SOFT)) if with_tissue else 0.0
    rings: list[tuple[np.ndarray, np.ndarray, float, float, float, np.ndarray]] = []
    fails = 0
    while len(rings) < wanted and fails < 400:
        r = float(rng.uniform(*radius))
        big = float(rng.uniform(max(ratio * r, 0.12 * n), max(ratio * r, 0.2 * n)))
        normal = _unit(rng.normal(size=3))
        g = float(rng.uniform(*gap))
        ext = big * np.sqrt(np.clip(1 - normal ** 2, 0, 1)) + r + soft
        lo, hi = MARGIN + ext, n - 1 - MARGIN - ext
        if np.any(lo > hi):
            fails += 1
            continue
        centre = rng.uniform(lo, hi)
        e1 = _unit(np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0]))
        e2 = np.cross(normal, e1)
        th = np.linspace(0, 2 * np.pi, max(int(2 * np.pi * big / 0.1), 64), endpoint=False)
        circle = centre + big * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)
        if all(cKDTree(other[5]).query(circle, k=1)[0].min() - r - other[3] >= max(g, other[4]) for other in rings):
            rings.append((centre, normal, big, r, g, circle))
        else:
            fails += 1
    if not rings:
        raise ValueError(f"thin_ring: no ring of tube radius {radius} fits a volume of {n} voxels")

    idx = _grid(n).astype(np.float64)
    truth = np.zeros(n ** 3, np.uint32)
    for i, (c, m, big, r, _, _) in enumerate(rings):
        p = idx - c
        w = p @ m
        rho = np.sqrt(np.maximum((p * p).sum(1) - w * w, 0.0))
        truth[(rho - big) ** 2 + w * w <= r * r] = i + 2
    truth = truth.reshape(n, n, n)
    tissue = _sleeve(truth > 0, soft) if with_tissue else None
    vol, rendered = _finish(truth, tissue, rng, noise=noise)
    info = {"family": "rings", "seed": seed, "count": len(rings),
            "centres": np.array([x[0] for x in rings]), "normals": np.array([x[1] for x in rings]),
            "ring_radii": np.array([x[2] for x in rings]), "tube_radii": np.array([x[3] for x in rings]),
            "gaps": np.array([x[4] for x in rings]), "tissue": soft, **rendered}
    return vol, truth, info


# ------------------------------------------------------------------ U


def u_tube(n: int = 96, *, radius: tuple[float, float] = (2.5, 5.0), envelope: bool = True,
           noise: float | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """A U-shaped tube: two straight legs joined by a half-circle bend (a lower jaw, a rib arch).

    Parameters
    ----------
    n : the volume's edge, voxels
    radius : (low, high) of the tube's radius, voxels
    envelope : a tissue envelope round the tube
    noise : the noise's sd over the contrast; default: drawn
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32, 1/mm
    truth : (n, n, n) uint32: 0 air, 1 tissue (with an envelope), 2 the tube
    info : dict with ``radius`` (the tube's), ``bend_radius`` (of the bend's
        centre line), ``legs`` (2,) the legs' lengths, voxels,
        ``rotation`` (3, 3) and ``shift`` (3,) (the tube's frame to the
        volume's (z, y, x), the frame's origin the bend's centre),
        ``envelope``, ``tissue``, ``blur``, ``noise``, ``contrast``

    Notes
    -----
    In the tube's frame the bend is the half circle of radius ``b`` (drawn in
    [max(r + 3, 0.12 n), max(r + 3, 0.2 n)]) through (0, +-b, 0) round the
    first axis' positive side; the legs run from its ends along -z (the
    first axis), the second ``0.8-1`` times the first, which is drawn in
    [0.2 n, 0.4 n] and shortened where no rotation keeps it inside. The legs'
    surfaces are ``2 (b - r)`` voxels apart. The ends are round (the tube is
    the voxels within ``r`` of the centre line).
    """
    rng = np.random.default_rng(seed)
    r = float(rng.uniform(*radius))
    bend = float(rng.uniform(max(r + 3, 0.12 * n), max(r + 3, 0.2 * n)))
    second = float(rng.uniform(0.8, 1.0))
    th = np.linspace(0, np.pi, max(int(np.pi * bend / STEP), 64))
    arc = np.stack([bend * np.sin(th), bend * np.cos(th), np.zeros_like(th)], 1)  # (z, y, x) in its frame

    def centre_line(leg):
        a = _polyline([-leg, bend, 0.0], [0.0, bend, 0.0])
        b = _polyline([0.0, -bend, 0.0], [-second * leg, -bend, 0.0])
        return np.concatenate([a, arc, b])

    soft = float(rng.uniform(*SOFT)) if envelope else 0.0
    leg, rot, shift = _fit(centre_line, 0.2 * n, 0.4 * n, r + soft, n, rng)
    curve = centre_line(leg) @ rot.T + shift
    truth = _tube_mask(curve, r, n).astype(np.uint32) * 2
    tissue = _sleeve(truth > 0, soft) if envelope else None
    vol, rendered = _finish(truth, tissue, rng, noise=noise)
    info = {"family": "u", "seed": seed, "radius": r, "bend_radius": bend, "legs": np.array([leg, second * leg]),
            "rotation": rot, "shift": shift, "tissue": soft, **rendered}
    return vol, truth, info


# ------------------------------------------------------------------ helix


def helix(n: int = 96, *, radius: tuple[float, float] = (2.0, 4.0), turns: tuple[float, float] = (2.0, 3.0),
          envelope: bool | None = None, noise: float | None = None,
          seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """A helical tube of two to three turns about a random axis.

    Parameters
    ----------
    n : the volume's edge, voxels
    radius : (low, high) of the tube's radius, voxels
    turns : (low, high) of the number of turns (fewer where no rotation keeps
        the helix inside, at least ``low``)
    envelope : a tissue envelope round the tube; default: drawn (a fair coin)
    noise : the noise's sd over the contrast; default: drawn
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32, 1/mm
    truth : (n, n, n) uint32: 0 air, 1 tissue (with an envelope), 2 the helix
    info : dict with ``radius`` (the tube's), ``coil_radius`` (of the centre
        line about the axis), ``pitch`` (the axial rise per turn), ``turns``,
        ``axis`` (3,) unit (z, y, x), ``rotation`` (3, 3) and ``shift`` (3,)
        (the helix' frame to the volume's, its axis the frame's first),
        ``envelope``, ``tissue``, ``blur``, ``noise``, ``contrast``

    Notes
    -----
    The pitch is ``2 r`` plus 4-7 voxels, so the surfaces of neighbouring
    turns are at least 4 voxels apart along the axis; the coil radius is drawn in
    [max(r + 3, 0.12 n), max(r + 3, 0.18 n)].
    """
    rng = np.random.default_rng(seed)
    with_tissue = _with_envelope(envelope, rng)
    r = float(rng.uniform(*radius))
    pitch = 2 * r + float(rng.uniform(4.0, 7.0))
    coil = float(rng.uniform(max(r + 3, 0.12 * n), max(r + 3, 0.18 * n)))
    phase = float(rng.uniform(0, 2 * np.pi))

    def centre_line(k):
        length = k * np.hypot(2 * np.pi * coil, pitch)
        s = np.linspace(0, k, max(int(length / STEP), 64))
        a = 2 * np.pi * s + phase
        return np.stack([pitch * (s - k / 2), coil * np.cos(a), coil * np.sin(a)], 1)

    soft = float(rng.uniform(*SOFT)) if with_tissue else 0.0
    k, rot, shift = _fit(centre_line, *turns, r + soft, n, rng)
    curve = centre_line(k) @ rot.T + shift
    truth = _tube_mask(curve, r, n).astype(np.uint32) * 2
    tissue = _sleeve(truth > 0, soft) if with_tissue else None
    vol, rendered = _finish(truth, tissue, rng, noise=noise)
    info = {"family": "helix", "seed": seed, "radius": r, "coil_radius": coil, "pitch": pitch, "turns": k,
            "axis": rot[:, 0], "rotation": rot, "shift": shift, "tissue": soft, **rendered}
    return vol, truth, info


# ------------------------------------------------------------------ shell with holes


def shell(n: int = 96, *, thickness: tuple[float, float] = (2.5, 4.0), holes: tuple[int, int] = (1, 3),
          hole_radius: tuple[float, float] = (3.0, 6.0), envelope: bool = True, noise: float | None = None,
          seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """A thin spherical shell with round holes through it (a skull with its foramina).

    Parameters
    ----------
    n : the volume's edge, voxels
    thickness : (low, high) of the shell's thickness, voxels
    holes : (low, high) of the number of holes, drawn uniformly (both ends included)
    hole_radius : (low, high) of the holes' radii, voxels
    envelope : a tissue envelope: the shell's inside (a brain) and a sleeve round it
    noise : the noise's sd over the contrast; default: drawn
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32, 1/mm
    truth : (n, n, n) uint32: 0 air, 1 tissue (with an envelope), 2 the shell
    info : dict with ``centre`` (3,) voxels (z, y, x), ``outer_radius``,
        ``thickness``, ``hole_axes`` (h, 3) unit, ``hole_radii`` (h,) voxels,
        ``envelope``, ``tissue``, ``blur``, ``noise``, ``contrast``

    Notes
    -----
    The shell is the voxels whose centre lies between the radii ``R - t`` and
    ``R`` (``R`` drawn in [0.22 n, 0.3 n], less where the tissue would not
    fit); a hole is a cylinder of its radius along its axis, on the axis'
    side of the centre, that removes the shell's voxels in it. The holes'
    axes are drawn so that their rims on the outer sphere stay at least 4
    voxels apart.
    """
    rng = np.random.default_rng(seed)
    t = float(rng.uniform(*thickness))
    k = int(rng.integers(holes[0], holes[1] + 1))
    rho = rng.uniform(*hole_radius, k)
    soft = float(rng.uniform(*SOFT)) if envelope else 0.0
    room = (n - 1) / 2 - MARGIN - soft
    big = min(float(rng.uniform(0.22 * n, 0.3 * n)), room)
    if rho.max() > 0.5 * big:
        raise ValueError(f"shell: a shell of radius {big:.1f} cannot hold holes of radius {rho.max():.1f}")
    centre = (n - 1) / 2 + rng.uniform(-1, 1, 3) * (room - big)
    half = np.arcsin(np.clip(rho / big, 0, 1))  # the holes' angular radii on the outer sphere
    axes: list[np.ndarray] = []
    for i in range(k):
        for _ in range(200):
            a = _unit(rng.normal(size=3))
            if all(np.arccos(np.clip(a @ b, -1, 1)) >= half[i] + half[j] + 4 / big for j, b in enumerate(axes)):
                axes.append(a)
                break
        else:
            raise ValueError(f"shell: {k} holes of radii {rho} do not fit a shell of radius {big:.1f}")
    p = _grid(n).astype(np.float64) - centre
    dist = np.linalg.norm(p, axis=1)
    solid = (dist <= big) & (dist >= big - t)
    for a, h in zip(axes, rho, strict=True):
        along = p @ a
        solid &= ~((along > 0) & (np.linalg.norm(p - along[:, None] * a, axis=1) <= h))
    truth = (solid.astype(np.uint32) * 2).reshape(n, n, n)
    tissue = (dist <= big + soft).reshape(n, n, n) & (truth == 0) if envelope else None
    vol, rendered = _finish(truth, tissue, rng, noise=noise)
    info = {"family": "shell", "seed": seed, "centre": centre, "outer_radius": big, "thickness": t,
            "hole_axes": np.array(axes), "hole_radii": rho, "tissue": soft, **rendered}
    return vol, truth, info


# ------------------------------------------------------------------ Y


def y_branch(n: int = 96, *, radius: tuple[float, float] = (2.5, 5.0), thinner: tuple[float, float] = (0.75, 0.95),
             envelope: bool = True, noise: float | None = None,
             seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """A tube that splits into two branches (a Y), at a random orientation.

    Parameters
    ----------
    n : the volume's edge, voxels
    radius : (low, high) of the trunk's radius, voxels
    thinner : (low, high) of each branch's radius over the trunk's (a branch
        keeps at least 2.5 voxels, or the trunk's radius where that is less)
    envelope : a tissue envelope round the tube
    noise : the noise's sd over the contrast; default: drawn
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32, 1/mm
    truth : (n, n, n) uint32: 0 air, 1 tissue (with an envelope), 2 the Y
    info : dict with ``radii`` (3,) (the trunk's, the branches'), ``lengths``
        (3,) of the centre lines, voxels, ``angles_deg`` (2,) the branches'
        angles to the trunk's direction, ``junction`` (3,) and ``ends`` (3, 3)
        (the trunk's foot, the branches' tips) voxels (z, y, x),
        ``envelope``, ``tissue``, ``blur``, ``noise``, ``contrast``

    Notes
    -----
    In the Y's frame the trunk runs from its foot up the first axis to the
    junction at the origin; the branches leave the junction at 20-40 degrees
    to the first axis, on opposite sides (their azimuths 180 +- 20 degrees
    apart), with lengths 0.7-1 times the trunk's. The trunk's length is drawn
    in [0.2 n, 0.35 n] and shortened where no rotation keeps the Y inside.
    The Y is the union of three capsules (the voxels within each segment's
    radius of it: round ends, the branches fused into the trunk at the junction).
    """
    rng = np.random.default_rng(seed)
    r0 = float(rng.uniform(*radius))
    rb = np.maximum(r0 * rng.uniform(*thinner, 2), min(2.5, r0))
    tilt = np.deg2rad(rng.uniform(20, 40, 2))
    az0 = float(rng.uniform(0, 2 * np.pi))
    az = np.array([az0, az0 + np.pi + np.deg2rad(rng.uniform(-20, 20))])
    dirs = np.stack([np.cos(tilt), np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az)], 1)
    rel = rng.uniform(0.7, 1.0, 2)

    def skeleton(length):
        return np.array([[-length, 0.0, 0.0], [0.0, 0.0, 0.0], *(dirs * (rel * length)[:, None])])

    soft = float(rng.uniform(*SOFT)) if envelope else 0.0
    length, rot, shift = _fit(skeleton, 0.2 * n, 0.35 * n, r0 + soft, n, rng)
    foot, junction, tip1, tip2 = skeleton(length) @ rot.T + shift
    p = _grid(n).astype(np.float64)
    inside = _segment_distance(p, foot, junction) <= r0
    for tip, r in zip((tip1, tip2), rb, strict=True):
        inside |= _segment_distance(p, junction, tip) <= r
    truth = (inside.astype(np.uint32) * 2).reshape(n, n, n)
    tissue = _sleeve(truth > 0, soft) if envelope else None
    vol, rendered = _finish(truth, tissue, rng, noise=noise)
    info = {"family": "y", "seed": seed, "radii": np.array([r0, *rb]), "lengths": np.array([length, *(rel * length)]),
            "angles_deg": np.rad2deg(tilt), "junction": junction, "ends": np.array([foot, tip1, tip2]),
            "tissue": soft, **rendered}
    return vol, truth, info


# ------------------------------------------------------------------ shell and blob


def _standoff(surface: np.ndarray, u: np.ndarray, sphere: float, depth: float, *, inside: bool) -> float:
    """The distance along ``u`` from a sphere's centre at which a body reaches ``depth`` into the sphere.

    Parameters
    ----------
    surface : (m, 3) points of the body's surface about its own centre, voxels
    u : (3,) unit, the direction from the sphere's centre to the body's
    sphere : the sphere's radius, voxels
    depth : voxels: outside, how far the body reaches in from the sphere
        (``sphere - min |x|``); inside, how far out through it (``max |x| - sphere``)
    inside : the body in the sphere (else outside it)

    Returns
    -------
    The centre's distance, voxels (bisection; the reach is monotone in it).
    """
    extent = float(np.linalg.norm(surface, axis=1).max())
    lo, hi = (0.0, sphere) if inside else (sphere - extent, sphere + 2 * extent)
    for _ in range(50):
        mid = (lo + hi) / 2
        r = np.linalg.norm(surface + mid * u, axis=1)
        reach = r.max() - sphere if inside else sphere - r.min()
        # the reach grows with the distance inside, falls with it outside
        if (reach > depth) == inside:
            hi = mid
        else:
            lo = mid
    return (lo + hi) / 2


def _shared_faces(truth: np.ndarray, a: int, b: int) -> int:
    """The voxel faces between an ``a`` voxel and a ``b`` voxel of ``truth``."""
    count = 0
    for axis in range(3):
        x = np.moveaxis(truth, axis, 0)
        lo, hi = x[:-1], x[1:]
        count += int(np.count_nonzero(((lo == a) & (hi == b)) | ((lo == b) & (hi == a))))
    return count


def shell_blob(n: int = 96, *, thickness: tuple[float, float] = (2.5, 4.0), depth: tuple[float, float] = (0.6, 1.5),
               side: str | None = None, envelope: bool = True, noise: float | None = None,
               seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """A spherical cap (a thin shell) and a solid ellipsoid that touches it: two objects to split at their contact.

    Parameters
    ----------
    n : the volume's edge, voxels
    thickness : (low, high) of the cap's thickness, voxels
    depth : (low, high) of how far the ellipsoid reaches into the cap's
        surface, voxels (less than the thickness; the cap keeps those voxels)
    side : "outside" (the ellipsoid on the cap's convex side) or "inside" (in
        its hollow, as a joint's head in its socket, touching it at one
        place); default: drawn (a fair coin)
    envelope : a tissue envelope: a sleeve round both, the cap's hollow filled (up to its rim's plane)
    noise : the noise's sd over the contrast; default: drawn
    seed : the random generator's seed

    Returns
    -------
    volume : (n, n, n) float32, 1/mm
    truth : (n, n, n) uint32: 0 air, 1 tissue (with an envelope), 2 the cap, 3 the ellipsoid
    info : dict with ``side``, ``centre`` (3,) the cap's sphere's centre,
        voxels (z, y, x), ``outer_radius``, ``thickness``, ``cap_axis``
        (3,) unit, ``cap_angle_deg`` (the cap's half angle), ``blob_centre`` (3,),
        ``blob_axes`` (3,) semi-axes, voxels, ``blob_rotation`` (3, 3) (its
        axes' frame to the volume's), ``depth`` (the drawn reach into the
        cap), ``contact`` (the voxel faces that the two objects share),
        ``envelope``, ``tissue``, ``blur``, ``noise``, ``contrast``

    Notes
    -----
    The cap is the voxels between the radii ``R - t`` and ``R`` of a sphere
    (``R`` drawn in [0.2 n, 0.28 n]) within its half angle (60-100 degrees;
    90 is a hemisphere) of its axis. The ellipsoid's mean semi-axis is drawn
    in [0.1 n, 0.15 n] (inside, at most 0.48 times the cap's inner radius),
    each semi-axis 0.8-1.25 times it, turned at random. It lies along a
    direction at most the half angle less 0.35 rad from the cap's axis, at
    the distance from the sphere's centre (:func:`_standoff`) where its
    surface reaches ``depth`` into the cap's outer sphere (outside) or, inside,
    ``depth (R - t - a) / (R - t + a)`` into its inner one (``a`` the mean
    semi-axis), so that the contact patch is about as wide on both sides. Where the volume has no room, the sphere and the
    ellipsoid shrink by 7 % steps (not the thickness). A draw whose objects
    share fewer than 4 voxel faces, whose ellipsoid comes near the cap's rim,
    or loses over a tenth of its voxels to the cap, is drawn again (up to 20 times).
    """
    rng = np.random.default_rng(seed)
    side = ("outside" if rng.random() < 0.5 else "inside") if side is None else side
    if side not in ("outside", "inside"):
        raise ValueError(f"side = {side!r}: must be 'outside' or 'inside'")
    inside = side == "inside"
    t = float(rng.uniform(*thickness))
    soft = float(rng.uniform(*SOFT)) if envelope else 0.0
    grid = _grid(n).astype(np.float64)
    for _ in range(20):
        big = float(rng.uniform(0.2 * n, 0.28 * n))
        cap_angle = float(np.deg2rad(rng.uniform(60, 100)))
        mean = float(rng.uniform(0.10 * n, 0.15 * n))
        if inside:
            mean = min(mean, 0.6 * (big - t) / 1.25)
        semi = mean * rng.uniform(0.8, 1.25, 3)
        brot = Rotation.random(random_state=rng).as_matrix()
        axis = _unit(rng.normal(size=3))
        e1 = _unit(np.cross(axis, _unit(rng.normal(size=3))))
        off = float(rng.uniform(0, max(cap_angle - 0.35, 0.0)))
        u = np.cos(off) * axis + np.sin(off) * e1
        dip = float(rng.uniform(*depth))
        if inside:  # the contact patch as wide as outside: radius^2 ~ 2 depth / (1 / blob -+ 1 / sphere)
            dip *= (big - t - mean) / (big - t + mean)
        g = rng.normal(size=(20000, 3))
        ball = g / np.linalg.norm(g, axis=1, keepdims=True)
        th = np.linspace(0, 2 * np.pi, 360, endpoint=False)
        rim = np.cos(cap_angle) * axis + np.sin(cap_angle) * (
            np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * np.cross(axis, e1))
        cap_dirs = np.concatenate([ball[ball @ axis >= np.cos(cap_angle)], rim])
        for _shrink in range(12):
            surf = (ball[:4000] * semi) @ brot.T
            d = _standoff(surf, u, big - t if inside else big, dip, inside=inside)
            pts = np.concatenate([big * cap_dirs, surf + d * u])
            lo_b, hi_b = pts.min(0) - soft - 0.5, pts.max(0) + soft + 0.5  # 0.5: the sampling's slack
            if np.all(hi_b - lo_b <= n - 1 - 2 * MARGIN):
                break
            big, semi = 0.93 * big, 0.93 * semi
        else:
            continue
        centre = rng.uniform(MARGIN - lo_b, n - 1 - MARGIN - hi_b)
        p = grid - centre
        r = np.linalg.norm(p, axis=1)
        cos_to_axis = (p @ axis) / np.maximum(r, 1e-9)
        cap = (r <= big) & (r >= big - t) & (cos_to_axis >= np.cos(cap_angle))
        blob = ((((p - d * u) @ brot) / semi) ** 2).sum(1) <= 1.0  # in the ellipsoid's own axes
        truth = np.zeros(n ** 3, np.uint32)
        truth[blob] = 3
        truth[cap] = 2
        truth = truth.reshape(n, n, n)
        contact = _shared_faces(truth, 2, 3)
        near_rim = blob & (r <= big + 1) & (r >= big - t - 1) & (cos_to_axis < np.cos(cap_angle) + 0.05)
        if contact >= 4 and not near_rim.any() and np.count_nonzero(blob & ~cap) >= 0.9 * np.count_nonzero(blob):
            break
    else:
        raise ValueError(f"shell_blob: no cap and ellipsoid that touch fit a volume of {n} voxels")
    tissue = None
    if envelope:
        hollow = (r <= big) & (p @ axis >= big * np.cos(cap_angle))  # the cap's side of its rim's plane
        tissue = _sleeve(truth > 0, soft) | (hollow.reshape(n, n, n) & (truth == 0))
    vol, rendered = _finish(truth, tissue, rng, noise=noise)
    info = {"family": "shell_blob", "seed": seed, "side": side, "centre": centre, "outer_radius": big,
            "thickness": t, "cap_axis": axis, "cap_angle_deg": float(np.rad2deg(cap_angle)),
            "blob_centre": centre + d * u, "blob_axes": semi, "blob_rotation": brot, "depth": dip,
            "contact": contact, "tissue": soft, **rendered}
    return vol, truth, info


#: a family's name -> make(n, seed) -> (volume, truth, info), each with its defaults
THIN_FAMILIES: dict[str, Callable[[int, int], tuple[np.ndarray, np.ndarray, dict]]] = {
    "rings": lambda n, seed: thin_ring(n, seed=seed),
    "u": lambda n, seed: u_tube(n, seed=seed),
    "helix": lambda n, seed: helix(n, seed=seed),
    "shell": lambda n, seed: shell(n, seed=seed),
    "y": lambda n, seed: y_branch(n, seed=seed),
    "shell_blob": lambda n, seed: shell_blob(n, seed=seed),
}
