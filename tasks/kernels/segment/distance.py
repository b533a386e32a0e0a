"""Markers from the 3D distance transform: one object per distance peak, touching objects cut at their necks.

The objects' mask ``O`` (after thresholds and hole filling) is turned into
labels in four steps, each a plain function here; the chunked stage runs the
same functions per chunk (:mod:`ctflow.tasks.chunked.distance`):

1. :func:`distance_map`: the Euclidean distance of every voxel of ``O`` to the
   background, in units of the finest voxel spacing (anisotropic voxels are
   honoured), **capped** at ``cap``. The cap makes the transform local: a
   voxel whose distance is at most ``cap`` has its nearest background voxel
   within ``cap`` of it, so a chunk grown by :func:`halo` computes it exactly.
   Inside an object wider than ``2 cap`` the map is a plateau at ``cap``: the
   object still gets one marker, but two such objects are only told apart
   where the neck between them is below ``cap - h``.
2. :func:`peak_markers`: the h-maxima of the map (Soille 2003, §6.3.4). A peak
   seeds a region when it stands at least ``h`` voxels above the saddle
   towards any higher peak; each marker is the peak's dome above
   ``peak - h``. ``h`` is a floor, not the test of an object: a small
   grain pressed against a larger one can stand as little as 0.2 voxel
   above its saddle (at ``h`` = 0.5, 6 of 1,200 grains of radius 4-7 found
   no peak and were merged into a neighbour), and a lower floor finds more
   peaks along a pair of textured tubes (75 at 0.02 against 57 at 0.5),
   which step 4 joins again (the pairs come out the same from 0.05 to
   0.5). Step 4 decides which peaks are objects.
3. :func:`flood`: the marker-controlled watershed of ``-distance`` inside ``O``;
   boundaries fall on the necks.
4. :func:`merge_lut`: a peak region is not always an object. Two summits of
   one blob (a rough surface gives several) lie within each other's
   inscribed ball, or stand less than ``relative_h`` of their height above
   their saddle (SNOW trims such "nearby peaks" to the same end). The
   regions are joined from the highest saddle down, as a merge tree (the
   persistence of the peaks, relative to their height): at each saddle the
   group whose top is no peak of its own beside the other's joins it, so a
   low region touching several objects joins the one across its highest
   saddle, not all of them, and a summit stands against the group it meets,
   not only against its direct neighbours. A summit is no peak of its own
   either where the saddle lies within ``ridge_tolerance`` voxels (of the
   coarsest axis) of the *higher* group's top: the ridge of a thin object
   that bends (a ring, an arch, a shell, a branching tube) keeps its
   thickness, but the distance to the nearest background voxel centre
   takes the lattice's discrete values along it (2.24, 2.83 and 3 voxels on
   a tube of radius 3; 4.47 and 5 on part_like's ring insert), a ripple of
   up to one voxel that stands 10-33 % above its saddles between equal
   peaks. A neck that touching objects make is deeper than that below the
   larger of the two: of 458 contacts between grains of radius 4-10 in
   six packings, the shallowest stood 1.16 voxels below the larger
   grain's peak, the median 3.9. With
   ``markers = "auto"``: A bone whose ends flare has a distance peak in each end and a
   saddle along its shaft; two grains in contact have a peak each and a
   saddle at their contact. What tells them apart is where the peaks lie: two
   convex objects in contact have their peaks about their two radii apart
   (``|c_a - c_b| ~ p_a + p_b``), while the bulges of one elongated object lie
   further apart than that, joined by a neck not much narrower than
   themselves. Two neighbouring groups (a peak with the regions it took in) are one object when both
   hold: the highest saddle between them is at least ``neck_ratio`` of the lower peak, and
   their peaks' markers lie at least ``separation`` times the sum of their
   peaks apart.

Units: distances and ``h`` are in voxels of the finest spacing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba
import numpy as np
from scipy import ndimage as ndi

from . import morphology

#: dome heights within this of ``h`` count as a peak's top (the map is float32)
TOLERANCE = 1e-3
FULL_3D = np.ones((3, 3, 3), dtype=bool)


def sampling(spacing: Sequence[float] | None) -> tuple[float, float, float]:
    """Voxel spacing relative to the finest axis: ``spacing / min(spacing)`` ((1, 1, 1) for None)."""
    if spacing is None:
        return (1.0, 1.0, 1.0)
    s = np.asarray(spacing, dtype=np.float64)
    if s.shape != (3,) or not np.all(s > 0):
        raise ValueError(f"spacing = {list(spacing)}: needs three positive numbers (z, y, x)")
    return tuple(float(x) for x in s / s.min())


def halo(cap: float, spacing: Sequence[float] | None = None) -> tuple[int, int, int]:
    """Voxels of halo per axis (z, y, x) that make :func:`distance_map` with ``cap`` exact in a chunk.

    >>> halo(16)
    (16, 16, 16)
    >>> halo(16, (2.0, 1.0, 1.0))
    (8, 16, 16)
    """
    return tuple(int(math.ceil(cap / s - 1e-9)) for s in sampling(spacing))


def distance_map(mask: np.ndarray, *, cap: float, spacing: Sequence[float] | None = None) -> np.ndarray:
    """Distance of each voxel of ``mask`` to the nearest background voxel, capped at ``cap``.

    Parameters
    ----------
    mask : (Z, Y, X) bool ndarray
    cap : float, voxels of the finest spacing
    spacing : (3,) voxel size per axis (any unit), or None for cubic voxels

    Returns
    -------
    (Z, Y, X) float32 ndarray, 0 outside ``mask``. Nothing outside the array
    counts as background (a chunk's box is cut the same way). Computed by
    one pass per axis of the lower envelope of parabolas (Felzenszwalb &
    Huttenlocher), in numba: scipy's ``distance_transform_edt`` gives the
    same distances about six times slower (0.61 s against 0.09 s on a 128³
    packing), for it finds every voxel's nearest background voxel too.

    >>> m = np.zeros((1, 1, 7), dtype=bool); m[0, 0, 1:6] = True
    >>> distance_map(m, cap=2).ravel().tolist()
    [0.0, 1.0, 2.0, 2.0, 2.0, 1.0, 0.0]
    """
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return np.zeros(m.shape, dtype=np.float32)
    if m.all():
        return np.full(m.shape, cap, dtype=np.float32)
    if m.ndim != 3:
        d = ndi.distance_transform_edt(m, sampling=sampling(spacing))
        return np.minimum(d, cap).astype(np.float32)
    d = np.where(m, np.inf, 0.0)
    for axis, step in enumerate(sampling(spacing)):  # one pass of squared distances along each axis
        _pass_along_last(np.moveaxis(d, axis, -1), step * step)
    return np.sqrt(np.minimum(d, float(cap) ** 2)).astype(np.float32)


@numba.njit(cache=True)
def _envelope(f, s2, out, v, z):  # pragma: no cover - compiled
    """One pass of the squared distance (Felzenszwalb & Huttenlocher 2012): ``out[p] = min_q s2 (p - q)^2 +
    f[q]`` over the finite ``f[q]``, by the lower envelope of their parabolas (``inf`` when none is finite)."""
    n = f.shape[0]
    k = -1
    for q in range(n):
        fq = f[q]
        if fq == np.inf:
            continue
        while k >= 0:
            r = v[k]
            cross = ((fq + s2 * q * q) - (f[r] + s2 * r * r)) / (2.0 * s2 * (q - r))
            if cross <= z[k]:
                k -= 1
            else:
                break
        k += 1
        v[k] = q
        z[k] = -np.inf if k == 0 else ((fq + s2 * q * q) - (f[v[k - 1]] + s2 * v[k - 1] * v[k - 1])) / (
            2.0 * s2 * (q - v[k - 1]))
        z[k + 1] = np.inf
    if k < 0:
        for p in range(n):
            out[p] = np.inf
        return
    j = 0
    for p in range(n):
        while z[j + 1] < p:
            j += 1
        out[p] = s2 * (p - v[j]) * (p - v[j]) + f[v[j]]


@numba.njit(cache=True)
def _pass_along_last(d, s2):  # pragma: no cover - compiled
    """:func:`_envelope` along the last axis of the 3-D ``d``, in place (``d`` may be a strided view)."""
    na, nb, n = d.shape
    f = np.empty(n, dtype=np.float64)
    out = np.empty(n, dtype=np.float64)
    v = np.empty(n, dtype=np.int64)
    z = np.empty(n + 1, dtype=np.float64)
    for a in range(na):
        for b in range(nb):
            for k in range(n):
                f[k] = d[a, b, k]
            _envelope(f, s2, out, v, z)
            for k in range(n):
                d[a, b, k] = out[k]


def lowered(dist: np.ndarray, *, h: float) -> np.ndarray:
    """``-R(dist - h)``: minus the reconstruction by dilation of ``dist - h`` under ``dist`` (float32).

    Computed as the reconstruction by erosion of ``h - dist`` over ``-dist``,
    so the chunked reconstruction (exact) gives the same array. ``dist +
    lowered`` is the h-dome: ``h`` on the top of every peak that stands ``h``
    above its saddle, less elsewhere.
    """
    d = np.asarray(dist, dtype=np.float32)
    return morphology.reconstruct_by_erosion((np.float32(h) - d).astype(np.float32), -d, mode="3d")


def dome_tops(dist: np.ndarray, low: np.ndarray) -> np.ndarray:
    """Voxels where the h-dome ``dist + low`` is above zero (bool)."""
    return (np.asarray(dist) + np.asarray(low)) > TOLERANCE


def dome_max(tops_labels: np.ndarray, dist: np.ndarray, low: np.ndarray, *, n: int) -> np.ndarray:
    """(n + 1,) the highest h-dome of each component 1..n of the dome tops (0 for 0)."""
    out = np.zeros(n + 1, dtype=np.float64)
    lab = np.asarray(tops_labels).ravel()
    inside = lab > 0
    np.maximum.at(out, lab[inside], (np.asarray(dist) + np.asarray(low)).ravel()[inside])
    return out


def peak_markers(dist: np.ndarray, *, h: float) -> tuple[np.ndarray, int]:
    """The h-maxima of ``dist``: markers 1..n (int64) and n.

    A component of the dome tops (26-connected) is a marker when its dome
    reaches ``h``: a peak at least ``h`` above its saddle. Lower bumps (a
    rough, noisy surface's) are no markers.
    """
    low = lowered(dist, h=h)
    tops, n = ndi.label(dome_tops(dist, low), structure=FULL_3D)
    keep = dome_max(tops, dist, low, n=n) >= h - TOLERANCE
    keep[0] = False
    lut = np.zeros(n + 1, dtype=np.int64)
    lut[keep] = np.arange(1, int(keep.sum()) + 1)
    return lut[tops], int(keep.sum())


def flood(dist: np.ndarray, markers: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Marker-controlled watershed of ``-dist`` inside ``mask`` (6-connected): int64 regions."""
    from skimage.segmentation import watershed as sk_watershed

    if not np.asarray(markers).any():
        return np.zeros(np.shape(markers), dtype=np.int64)
    return sk_watershed(-np.asarray(dist), markers, mask=mask).astype(np.int64)


# ------------------------------------------------------------------ tables that the merge reads


def peak_table(regions: np.ndarray, dist: np.ndarray, markers: np.ndarray, *, n: int,
               origin: Sequence[int] = (0, 0, 0)) -> np.ndarray:
    """(n + 1, 5) float64 per region: its peak (max distance), its marker's voxels and coordinate sums (z, y, x).

    Per-chunk tables combine by :func:`combine_peaks` (max of column 0, sum of the rest).
    """
    out = np.zeros((n + 1, 5), dtype=np.float64)
    r = np.asarray(regions).ravel()
    inside = r > 0
    np.maximum.at(out[:, 0], r[inside], np.asarray(dist, dtype=np.float64).ravel()[inside])
    m = np.asarray(markers)
    where = np.nonzero(m > 0)
    lab = m[where].astype(np.int64)
    out[:, 1] += np.bincount(lab, minlength=n + 1)[: n + 1]
    for a in range(3):
        out[:, 2 + a] += np.bincount(lab, weights=where[a] + float(origin[a]), minlength=n + 1)[: n + 1]
    return out


def combine_peaks(parts: Sequence[np.ndarray]) -> np.ndarray:
    """Combine :func:`peak_table` of chunks (max of the peaks, sums of the rest)."""
    parts = list(parts)
    out = parts[0].copy()
    for p in parts[1:]:
        out[:, 0] = np.maximum(out[:, 0], p[:, 0])
        out[:, 1:] += p[:, 1:]
    return out


def saddle_table(regions: np.ndarray, dist: np.ndarray, *, within: Sequence[int] | None = None) -> np.ndarray:
    """The saddle between each pair of face-adjacent regions: (P, 3) float64 rows (a, b, saddle), a < b.

    The saddle of a pair is the highest ``min(dist[u], dist[v])`` over the
    faces (u, v) between them. With ``within = (nz, ny, nx)`` only faces whose
    lower voxel lies in the box's first ``within`` voxels count (a chunk read
    with one more voxel on its upper sides counts each face once).
    """
    r = np.asarray(regions)
    d = np.asarray(dist, dtype=np.float64)
    limit = r.shape if within is None else tuple(within)
    keys, vals = [], []
    for ax in range(3):
        if r.shape[ax] < 2:
            continue
        lo = [slice(0, n) for n in limit]
        hi = [slice(0, n) for n in limit]
        stop = min(limit[ax], r.shape[ax] - 1)
        lo[ax], hi[ax] = slice(0, stop), slice(1, stop + 1)
        ra, rb = r[tuple(lo)].ravel(), r[tuple(hi)].ravel()
        pick = (ra > 0) & (rb > 0) & (ra != rb)
        if not pick.any():
            continue
        a, b = ra[pick].astype(np.int64), rb[pick].astype(np.int64)
        keys.append((np.minimum(a, b) << 32) | np.maximum(a, b))
        vals.append(np.minimum(d[tuple(lo)].ravel()[pick], d[tuple(hi)].ravel()[pick]))
    if not keys:
        return np.zeros((0, 3), dtype=np.float64)
    return _max_by_key(np.concatenate(keys), np.concatenate(vals))


def _max_by_key(key: np.ndarray, val: np.ndarray) -> np.ndarray:
    order = np.lexsort((val, key))
    key, val = key[order], val[order]
    last = np.append(key[1:] != key[:-1], True)
    key, val = key[last], val[last]
    return np.stack([(key >> 32).astype(np.float64), (key & 0xFFFFFFFF).astype(np.float64), val], axis=1)


def combine_saddles(parts: Sequence[np.ndarray]) -> np.ndarray:
    """Combine :func:`saddle_table` of chunks: the highest saddle of each pair."""
    allp = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in parts]) if parts else \
        np.zeros((0, 3))
    if not len(allp):
        return allp
    key = (allp[:, 0].astype(np.int64) << 32) | allp[:, 1].astype(np.int64)
    return _max_by_key(key, allp[:, 2])


def merge_lut(peaks: np.ndarray, saddles: np.ndarray, *, neck_ratio: float, separation: float,
              merge_bulges: bool = True, relative_h: float = 0.1, ridge_tolerance: float = 1.0,
              spacing: Sequence[float] | None = None) -> np.ndarray:
    """Join neighbouring peak regions that are one object (see the module docstring).

    In two steps:

    1. The saddles are taken from the highest down (ties: the higher peaks,
       then the markers' centroids in (z, y, x) order, never the numbering,
       which differs between chunkings). At each, of the two groups it
       joins (a group's top is its highest peak), the one with the lower top
       joins the other when its top is no peak of its own there: the top's
       marker lies within the inscribed ball of a peak at least as high
       across the saddle (the region there or the other group's top: two
       summits of one blob), or it stands less than ``relative_h`` of its
       height above the saddle (a rough surface's bump, a shaft's ripple). A
       region between several objects (the tissue that a closing lifts
       between three tubes in a bundle) thus joins the one across its highest
       saddle instead of chaining them all, and a summit between two higher
       ones along a shaft no longer leaves them apart. The lower group joins
       too where the saddle lies within ``ridge_tolerance`` voxels of the
       coarsest axis below the higher group's top: along a ridge of constant
       thickness the lattice's ripple is no neck.
    2. With ``merge_bulges``, the groups are joined where they are the bulges
       of one elongated object: the highest saddle between their members is
       at least ``neck_ratio`` of the lower of their peaks, and their peaks'
       markers lie at least ``separation`` times the sum of the two peaks apart.

    Parameters
    ----------
    peaks : (n + 1, 5) :func:`peak_table` (combined)
    saddles : (P, 3) :func:`saddle_table` (combined)
    neck_ratio : the saddle must be at least this fraction of the lower peak (bulges)
    relative_h : a peak less than this fraction of its height above the saddle is no peak of its own
    ridge_tolerance : voxels of the coarsest axis: a saddle at most this far below the higher group's top is
        the lattice's ripple along a ridge, no neck (0: off)
    separation : the markers' centroids must lie this many times the sum of the two peaks apart
    spacing : voxel spacing, for the centroids' distance in the distance map's unit

    Returns
    -------
    (n + 1,) int64 look-up table to objects numbered 1..k by their smallest region (0 stays 0)
    """
    n = len(peaks) - 1
    s = np.asarray(sampling(spacing))
    lattice = float(ridge_tolerance) * float(s.max())  # voxels of the coarsest axis, in the map's unit
    count = np.maximum(peaks[:, 1], 1)
    centre = peaks[:, 2:5] / count[:, None] * s
    pairs = [(int(a), int(b), float(sd)) for a, b, sd in np.asarray(saddles).reshape(-1, 3)
             if peaks[int(a), 1] > 0 and peaks[int(b), 1] > 0]
    # 1. from the highest saddle down, a group whose top is no peak of its own beside the other joins it

    # the higher peak; between equal peaks, the marker further along z, y, x (not the numbering, which
    # differs between chunkings): an integer rank per region
    order = np.lexsort((centre[:, 2], centre[:, 1], centre[:, 0], peaks[:, 0]))
    rank = np.empty(n + 1, dtype=np.int64)
    rank[order] = np.arange(n + 1)

    group = np.arange(n + 1)
    top = np.arange(n + 1)

    for a, b, saddle in sorted(pairs, key=lambda p: (p[2], max(rank[p[0]], rank[p[1]]),
                                                     min(rank[p[0]], rank[p[1]])), reverse=True):
        ga, gb = _root(group, a), _root(group, b)
        if ga == gb:
            continue
        (lo, across), hi = ((ga, b), gb) if rank[top[ga]] < rank[top[gb]] else ((gb, a), ga)
        p_lo = top[lo]  # the lower top, within the ball of a higher peak across the saddle, or low above it:
        inside = any(np.linalg.norm(centre[p_lo] - centre[c]) < peaks[c, 0]
                     for c in (across, top[hi]) if peaks[c, 0] >= peaks[p_lo, 0])
        ridge = peaks[top[hi], 0] - saddle <= lattice + TOLERANCE  # within the lattice's ripple of both tops
        if inside or ridge or saddle >= (1.0 - relative_h) * peaks[p_lo, 0]:
            group[lo] = hi
    top = np.array([top[_root(group, i)] for i in range(n + 1)])
    parent = top.copy()

    # 2. bulges of one object: between the groups' tops, across their members' highest saddle
    if merge_bulges:
        between: dict[tuple[int, int], float] = {}
        for a, b, saddle in pairs:
            ta, tb = int(top[a]), int(top[b])
            if ta != tb:
                key2 = (min(ta, tb), max(ta, tb))
                between[key2] = max(between.get(key2, -np.inf), saddle)
        for (ta, tb), saddle in sorted(between.items()):
            pa, pb = peaks[ta, 0], peaks[tb, 0]
            gap = np.linalg.norm(centre[ta] - centre[tb])
            if saddle >= neck_ratio * min(pa, pb) and gap >= separation * (pa + pb):
                ra, rb = _root(parent, ta), _root(parent, tb)
                parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([_root(parent, i) for i in range(n + 1)])
    lut = np.zeros(n + 1, dtype=np.int64)
    seen: dict[int, int] = {}
    for i in range(1, n + 1):
        lut[i] = seen.setdefault(int(roots[i]), len(seen) + 1)
    return lut


def _root(parent: np.ndarray, i: int) -> int:
    """The root of ``i`` in the union-find forest ``parent``, halving the path on the way."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


def distance_regions(objects: np.ndarray, *, h: float, cap: float, merge: bool, neck_ratio: float,
                     separation: float, relative_h: float = 0.1, ridge_tolerance: float = 1.0,
                     spacing: Sequence[float] | None = None,
                     core: np.ndarray | None = None) -> tuple[np.ndarray, int, int]:
    """Steps 1–4 on one array: (regions int64 1..k, the number of markers, k).

    Parameters
    ----------
    objects : (Z, Y, X) bool ndarray, the objects' mask
    h, cap : voxels (see the module docstring)
    merge : join the bulges of one object too (``markers = "auto"``)
    core : (Z, Y, X) bool ndarray within ``objects``: the distance map is taken on it instead (the flood
        still fills ``objects``), where the blur has filled the necks between touching objects
    """
    obj = np.asarray(objects, dtype=bool)
    dist = distance_map(obj if core is None else np.asarray(core, dtype=bool) & obj, cap=cap, spacing=spacing)
    markers, n = peak_markers(dist, h=h)
    regions = flood(dist, markers, obj)
    if n < 2:
        return regions, n, n
    lut = merge_lut(peak_table(regions, dist, markers, n=n), saddle_table(regions, dist),
                    neck_ratio=neck_ratio, separation=separation, merge_bulges=merge, relative_h=relative_h,
                    ridge_tolerance=ridge_tolerance,
                    spacing=spacing)
    return lut[regions], n, int(lut.max())
