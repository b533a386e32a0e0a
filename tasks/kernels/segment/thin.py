"""Thin objects kept whole: where the distance transform cannot resolve a neck, the bone's components decide.

The distance markers (:mod:`.distance`) cut an object where its ridge has a
saddle that stands more than the lattice's ripple (``ridge_tolerance``, one
voxel of the coarsest axis) below its tops. In an object whose dense part is
nowhere more than two such ripples from its background (a skull's vault or a
lower jaw at 3 mm voxels, a cortical plate, a thin casting wall), no saddle can
stand that far below a top: the shallowest saddle of any object is one voxel,
and the ripple alone spans the rest. Its distance peaks are the lattice's, not
the object's, and a cut between them is no contact. Such an object is one
piece as far as its threshold says: the connected components (26) of the
objects' threshold, ``volume > t_objects`` inside the extent, are the
authority there, as they are for a user who thresholds a thin bone and labels
it.

So, after the merge: each component of the dense mask whose distance map
tops out at most :data:`THIN` ripples (:func:`thin_limit`) is *thin*. Every
region whose dense voxels lie mostly in a thin component joins the region
that holds most of that component (its *owner*, provided the owner's own
dense voxels lie mostly there too). Thick components, and regions of the
extent that hold no dense voxel, keep their regions: two grains pressed
together (a top of four voxels or more) still split at their contact, and a
thin cap pressed against a thick blob is one component with a thick top, left
to the markers.

The tables combine over chunks (maxima and sums), so the chunked stage
(:mod:`ctflow.tasks.chunked.thin`) gives the same look-up table.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import ndimage as ndi

from .distance import FULL_3D, TOLERANCE, distance_map, sampling

#: ripples (``ridge_tolerance``) of the coarsest axis: a dense component whose distance map stays within this
#: many is thin
THIN = 2.0


def thin_limit(ridge_tolerance: float, spacing: Sequence[float] | None = None) -> float:
    """The highest distance (voxels of the finest axis) of a thin component: ``THIN * ridge_tolerance`` voxels of
    the coarsest axis (0: the rule is off).

    >>> thin_limit(1.0), thin_limit(1.0, (1.5, 3.2, 3.2))
    (2.0, 4.266666666666667)
    """
    return THIN * float(ridge_tolerance) * max(sampling(spacing))


def part_table(regions: np.ndarray, parts: np.ndarray, dist: np.ndarray, *, k: int) -> tuple[np.ndarray, np.ndarray]:
    """One block's tables: each dense component's highest distance, and the regions' dense voxels per component.

    Parameters
    ----------
    regions : (Z, Y, X) int regions (0: none)
    parts : (Z, Y, X) int dense components 1..k (0: not dense)
    dist : (Z, Y, X) float :func:`.distance.distance_map` of the dense mask
    k : the number of components

    Returns
    -------
    tops : (k + 1,) float64, the highest distance per component (0 for 0)
    pairs : (P, 3) int64 rows (region, component, voxels), regions > 0 and components > 0
    """
    p = np.asarray(parts).ravel()
    r = np.asarray(regions).ravel()
    dense = p > 0
    tops = np.zeros(k + 1, dtype=np.float64)
    np.maximum.at(tops, p[dense], np.asarray(dist, dtype=np.float64).ravel()[dense])
    both = dense & (r > 0)
    key = (r[both].astype(np.int64) << 32) | p[both].astype(np.int64)
    uniq, counts = np.unique(key, return_counts=True)
    return tops, np.stack([uniq >> 32, uniq & 0xFFFFFFFF, counts], axis=1).astype(np.int64)


def combine_part_tables(tables: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Combine :func:`part_table` of blocks: the maxima of the tops, the sums of the voxels per pair."""
    tops = np.max(np.stack([t for t, _ in tables]), axis=0)
    pairs = np.concatenate([np.asarray(q, dtype=np.int64).reshape(-1, 3) for _, q in tables])
    if not len(pairs):
        return tops, pairs
    key = (pairs[:, 0] << 32) | pairs[:, 1]
    uniq, inverse = np.unique(key, return_inverse=True)
    counts = np.bincount(inverse, weights=pairs[:, 2]).astype(np.int64)
    return tops, np.stack([uniq >> 32, uniq & 0xFFFFFFFF, counts], axis=1)


def _majority(rows: np.ndarray, by: int, of: int) -> dict[int, int]:
    """For each value of column ``by``, the value of column ``of`` with the most voxels (ties: the smallest)."""
    best: dict[int, tuple[int, int]] = {}
    for row in rows:
        key, val, n = int(row[by]), int(row[of]), int(row[2])
        held = best.get(key)
        if held is None or n > held[1] or (n == held[1] and val < held[0]):
            best[key] = (val, n)
    return {key: val for key, (val, _) in best.items()}


def thin_lut(tops: np.ndarray, pairs: np.ndarray, *, n: int, limit: float) -> np.ndarray:
    """(n + 1,) int64: each region 0..n to the region it joins (itself where it joins none; see the module docstring).

    Parameters
    ----------
    tops, pairs : :func:`combine_part_tables`
    n : the highest region number
    limit : :func:`thin_limit`
    """
    lut = np.arange(n + 1, dtype=np.int64)
    if limit <= 0 or not len(pairs):
        return lut
    part_of = _majority(pairs, 0, 1)  # each region's component (most of its dense voxels)
    owner = _majority(pairs, 1, 0)  # each component's region (most of its voxels)
    for region, part in part_of.items():
        if tops[part] <= limit + TOLERANCE and part_of.get(owner[part]) == part:
            lut[region] = owner[part]
    return lut


def join_thin(regions: np.ndarray, dense: np.ndarray, *, ridge_tolerance: float,
              spacing: Sequence[float] | None = None) -> np.ndarray:
    """``regions`` with the regions of each thin component of ``dense`` joined (the module docstring).

    Parameters
    ----------
    regions : (Z, Y, X) int regions 1..n of the extent (0: none)
    dense : (Z, Y, X) bool, the objects' threshold inside the extent
    ridge_tolerance : voxels of the coarsest axis (:func:`.distance.merge_lut`); 0 turns the rule off
    spacing : voxel spacing

    >>> r = np.zeros((1, 1, 6), dtype=np.int64); r[0, 0, 1:3] = 1; r[0, 0, 3:5] = 2
    >>> join_thin(r, r > 0, ridge_tolerance=1.0).ravel().tolist()
    [0, 1, 1, 1, 1, 0]
    """
    limit = thin_limit(ridge_tolerance, spacing)
    r = np.asarray(regions)
    if limit <= 0 or r.max(initial=0) < 2:
        return r
    parts, k = ndi.label(np.asarray(dense, dtype=bool), structure=FULL_3D)
    dist = distance_map(parts > 0, cap=limit + 1.0, spacing=spacing)
    tops, pairs = part_table(r, parts, dist, k=k)
    return thin_lut(tops, pairs, n=int(r.max()), limit=limit)[r]
