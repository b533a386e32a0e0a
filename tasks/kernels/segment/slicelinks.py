"""The study's 3D markers: in-plane distance domes cut into slice regions, linked along z.

Each slice's distance to its background has one dome per object; a dome that
stands ``depth`` voxels above its neck seeds an in-plane watershed of the
distance (:func:`slice_regions`). Regions of nearby slices are linked when each
is the other's largest overlap (:func:`link_lut`), and small linked pieces join
the object they touch most (:func:`absorb_lut`). The pair counts are sums of
per-chunk parts (:func:`count_pairs`, :func:`sum_pairs`), so that the chunked
stage computes the same links (see :mod:`ctflow.tasks.chunked.markers`).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from . import morphology

FULL_2D = np.ones((3, 3), dtype=bool)  # the 8-neighbourhood in a slice


def in_plane_distance(objects: np.ndarray) -> np.ndarray:
    """Each slice's Euclidean distance to its background, in voxels: (Z, Y, X) float64."""
    obj = np.asarray(objects, dtype=bool)
    dist = np.zeros(obj.shape, dtype=np.float64)
    for z in range(obj.shape[0]):
        if obj[z].any():
            dist[z] = ndi.distance_transform_edt(obj[z])
    return dist


def distance_domes(objects: np.ndarray, *, depth: float, dist: np.ndarray | None = None) -> np.ndarray:
    """The tops of the in-plane distance transform's domes of at least ``depth`` voxels.

    Each slice's Euclidean distance to the background (voxels) has one dome per
    object; where two objects touch, their domes meet at a neck. A dome is kept
    when its top stands ``depth`` voxels above the neck (the h-maxima of the
    distance, Soille 2003 §6.3.4); its top is the voxels within ``0.9 depth``
    of the summit. In-plane distances do not vary along an object's axis the way
    3D distances do (a bone's flared ends are maxima of a 3D distance), which is
    why the markers are found slice by slice and joined in 3D afterwards.

    Parameters
    ----------
    objects : (Z, Y, X) bool ndarray
    depth : voxels, > 0
    dist : :func:`in_plane_distance` of ``objects``, when the caller has it

    Returns
    -------
    (Z, Y, X) bool ndarray, inside ``objects``
    """
    obj = np.asarray(objects, dtype=bool)
    if dist is None:
        dist = in_plane_distance(obj)
    # h-dome: dist - reconstruction by dilation of (dist - depth) under dist, done by negation
    lowered = morphology.reconstruct_by_erosion(depth - dist, -dist, mode="2d")
    dome = dist + lowered
    return obj & (dome >= 0.1 * depth)


def slice_regions(objects: np.ndarray, *, depth: float) -> tuple[np.ndarray, int]:
    """Cut each slice of ``objects`` at its necks: an in-plane watershed of the distance from its domes.

    Returns
    -------
    (regions, n): (Z, Y, X) int64 regions 1..n, numbered slice after slice
    (a region lies in one slice), and n
    """
    from skimage.segmentation import watershed as sk_watershed

    obj = np.asarray(objects, dtype=bool)
    dist = in_plane_distance(obj)
    tops = distance_domes(obj, depth=depth, dist=dist)
    out = np.zeros(obj.shape, dtype=np.int64)
    n = 0
    for z in range(obj.shape[0]):
        if not tops[z].any():
            continue
        seeds, k = ndi.label(tops[z], structure=FULL_2D)
        reg = sk_watershed(-dist[z], seeds, mask=obj[z])
        out[z] = np.where(reg > 0, reg + n, 0)
        n += k
    return out, n


def count_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Voxel counts of the label pairs facing each other in ``a`` and ``b`` (both > 0): (P, 3) int64 (a, b, count).

    The pairs come in runs along the rows (regions are spatially coherent), so
    the runs are counted first and only their keys are sorted.
    """
    a = np.asarray(a).ravel()
    b = np.asarray(b).ravel()
    both = (a > 0) & (b > 0) & (a != b)
    if not both.any():
        return np.zeros((0, 3), dtype=np.int64)
    pa = a[both].astype(np.int64)
    pb = b[both].astype(np.int64)
    if max(int(pa.max()), int(pb.max())) >= 2**31:
        pairs, counts = np.unique(np.stack([pa, pb], axis=1), axis=0, return_counts=True)
        return np.concatenate([pairs, counts[:, None]], axis=1).astype(np.int64)
    key = (pa << 32) | pb
    starts = np.flatnonzero(np.concatenate(([True], key[1:] != key[:-1])))
    runs = np.diff(np.append(starts, key.size))
    keys, inv = np.unique(key[starts], return_inverse=True)
    counts = np.bincount(inv.ravel(), weights=runs).astype(np.int64)
    return np.stack([keys >> 32, keys & 0xFFFFFFFF, counts], axis=1)


def sum_pairs(parts) -> np.ndarray:
    """Concatenate (P, 3) pair tables and add the counts of equal pairs."""
    return sum_rows(parts, 3)


#: regions are linked to the regions 1, 2 and 3 slices away, so that a chain survives slices where
#: its region straddles two objects (such a region is left out, see :func:`link_lut`)
LINK_STEPS = (1, 2, 3)


def slice_overlaps(regions: np.ndarray, *, start: int = 0) -> np.ndarray:
    """Overlaps of regions in slices ``i < j <= i + 3`` (both in this block).

    Returns
    -------
    (P, 4) int64 rows (step j - i, region in i, region in j, voxels)
    """
    r = np.asarray(regions)
    parts = []
    for step in LINK_STEPS:
        if r.shape[0] > step:
            p = count_pairs(r[:-step], r[step:])
            parts.append(np.concatenate([np.full((len(p), 1), step, dtype=np.int64), p], axis=1))
    return sum_rows(parts, 4)


def sum_rows(parts, width: int) -> np.ndarray:
    """Concatenate tables whose last column is a count and add the counts of equal keys."""
    parts = [np.asarray(p, dtype=np.int64).reshape(-1, width) for p in parts]
    allp = np.concatenate(parts) if parts else np.zeros((0, width), dtype=np.int64)
    if not len(allp):
        return allp
    keys, inv = np.unique(allp[:, :-1], axis=0, return_inverse=True)
    counts = np.bincount(inv.ravel(), weights=allp[:, -1]).astype(np.int64)
    return np.concatenate([keys, counts[:, None]], axis=1)


def contacts(labels: np.ndarray) -> np.ndarray:
    """Faces between different labels (6-neighbours, both > 0), each pair once as (min, max): (P, 3) int64."""
    lab = np.asarray(labels)
    parts = []
    for ax in range(3):
        if lab.shape[ax] < 2:
            continue
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax] = slice(0, -1)
        hi[ax] = slice(1, None)
        parts.append(count_pairs(lab[tuple(lo)], lab[tuple(hi)]))
    return sum_pairs([ordered_pairs(p) for p in parts])


def ordered_pairs(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.int64).reshape(-1, 3).copy()
    p[:, :2] = np.sort(p[:, :2], axis=1)
    return p


def link_lut(overlaps: np.ndarray, n: int, sizes: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Join slice regions into 3D objects.

    A region that is the largest overlap of two or more regions of the next or
    the previous slice, each overlapping it with at least half its own area
    (``sizes``), straddles two objects: it is left out (0). Of the rest,
    a region and the region it overlaps most 1, 2 or 3 slices on are joined
    when each is the other's largest overlap at that step (mutual best).

    Parameters
    ----------
    overlaps : (P, 4) rows (step, a, b, voxels) from :func:`slice_overlaps`
    n : the number of regions

    Returns
    -------
    (lut, k): (n + 1,) int64 from regions to objects 1..k (0: none), and k
    """
    ov = np.asarray(overlaps, dtype=np.int64).reshape(-1, 4)
    straddles = np.zeros(n + 1, dtype=bool)
    one = ov[ov[:, 0] == 1]
    if len(one):
        for a_col, b_col in ((1, 2), (2, 1)):
            best = np.zeros(n + 1, dtype=np.int64)
            np.maximum.at(best, one[:, a_col], one[:, 3])
            is_best = one[:, 3] == best[one[:, a_col]]
            if sizes is not None:
                is_best &= 2 * one[:, 3] >= np.asarray(sizes)[one[:, a_col]]
            # regions chosen as best by each region on the other side; ties count once
            src, dst = one[is_best, a_col], one[is_best, b_col]
            _, first = np.unique(src, return_index=True)
            votes = np.bincount(dst[first], minlength=n + 1)
            straddles |= votes >= 2
    straddles[0] = False
    ov = ov[~straddles[ov[:, 1]] & ~straddles[ov[:, 2]]]
    links = []
    for step in LINK_STEPS:
        o = ov[ov[:, 0] == step]
        if not len(o):
            continue
        best_up = np.zeros(n + 1, dtype=np.int64)
        best_down = np.zeros(n + 1, dtype=np.int64)
        np.maximum.at(best_up, o[:, 1], o[:, 3])
        np.maximum.at(best_down, o[:, 2], o[:, 3])
        links.append(o[(o[:, 3] == best_up[o[:, 1]]) & (o[:, 3] == best_down[o[:, 2]])][:, 1:3])
    links = np.concatenate(links) if links else np.zeros((0, 2), dtype=np.int64)
    graph = coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(n + 1, n + 1))
    _, comp = connected_components(graph, directed=False)
    lut = np.zeros(n + 1, dtype=np.int64)
    seen: dict[int, int] = {}
    for r in range(1, n + 1):
        if not straddles[r]:
            lut[r] = seen.setdefault(int(comp[r]), len(seen) + 1)
    return lut, len(seen)


def absorb_lut(sizes: np.ndarray, touching: np.ndarray, *, fraction: float) -> np.ndarray:
    """Fragments (objects under ``fraction`` of the largest) join the larger object that they touch most.

    Parameters
    ----------
    sizes : (k + 1,) voxels of objects 0..k
    touching : (P, 3) contacts (a, b, faces) between objects
    fraction : of the largest object's size

    Returns
    -------
    (k + 1,) int64 look-up table (objects keep their numbers or take their host's)
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    k = len(sizes) - 1
    lut = np.arange(k + 1, dtype=np.int64)
    if k < 2:
        return lut
    small = sizes < fraction * sizes[1:].max()
    small[0] = False
    best = np.zeros(k + 1, dtype=np.int64)
    host = np.zeros(k + 1, dtype=np.int64)
    for a, b, c in np.asarray(touching, dtype=np.int64).reshape(-1, 3):
        for frag, other in ((a, b), (b, a)):
            if small[frag] and not small[other] and c > best[frag]:
                best[frag], host[frag] = c, other
    lut[host > 0] = host[host > 0]
    return lut
