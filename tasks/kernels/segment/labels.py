"""Label images: per-label tables, scores against a truth, and corrections as data.

Everything here works on one block at a time: per-block statistics are
combined by summing (counts, coordinate and intensity sums) or by min/max
(bounding boxes), so a chunked caller gets the same table as a single-array one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# ------------------------------------------------------------------ tables


def block_stats(labels: np.ndarray, volume: np.ndarray, *, n: int, origin: Sequence[int] = (0, 0, 0)) -> dict:
    """Per-label sums over one block of labels 0..n.

    Parameters
    ----------
    labels : (Z, Y, X) int ndarray
    volume : (Z, Y, X) float ndarray, the intensity (1/mm)
    n : the largest label
    origin : the block's first voxel in the whole array (z, y, x)

    Returns
    -------
    dict of ``count`` (n+1,), ``sum`` (n+1, 3) of voxel coordinates,
    ``intensity`` (n+1,), ``lo`` and ``hi`` (n+1, 3) bounding-box corners
    (inclusive; ``lo`` is large and ``hi`` -1 where a label is absent)
    """
    lab = np.asarray(labels).astype(np.int64)
    m = n + 1
    if lab.size and (lab.min() < 0 or lab.max() > n):
        raise ValueError(f"labels {int(lab.min())}..{int(lab.max())}: block_stats counts labels 0..{n}")
    sums = np.zeros((m, 3), dtype=np.float64)
    lo = np.full((m, 3), np.iinfo(np.int64).max, dtype=np.int64)
    hi = np.full((m, 3), -1, dtype=np.int64)
    count = np.bincount(lab.ravel(), minlength=m)[:m]
    if lab.size and max(lab.shape) * m <= lab.size:  # voxels per (coordinate along a, label): one bincount
        for a in range(3):
            shape = [1, 1, 1]
            shape[a] = lab.shape[a]
            key = lab + (np.arange(lab.shape[a], dtype=np.int64) * m).reshape(shape)
            per = np.bincount(key.ravel(), minlength=lab.shape[a] * m)[: lab.shape[a] * m].reshape(lab.shape[a], m)
            coord = np.arange(lab.shape[a], dtype=np.int64) + int(origin[a])
            sums[:, a] = coord.astype(np.float64) @ per
            seen = per > 0
            present = seen.any(axis=0)
            lo[present, a] = coord[np.argmax(seen, axis=0)[present]]
            hi[present, a] = coord[lab.shape[a] - 1 - np.argmax(seen[::-1], axis=0)[present]]
    elif lab.size:  # more labels than that table would hold voxels: per voxel
        flat = lab.ravel()
        idx = np.indices(lab.shape).reshape(3, -1) + np.asarray(origin, dtype=np.int64)[:, None]
        for a in range(3):
            sums[:, a] = np.bincount(flat, weights=idx[a], minlength=m)[:m]
            np.minimum.at(lo[:, a], flat, idx[a])
            np.maximum.at(hi[:, a], flat, idx[a])
    intensity = np.bincount(lab.ravel(), weights=np.asarray(volume, dtype=np.float64).ravel(), minlength=m)[:m]
    return {"count": count, "sum": sums, "intensity": intensity, "lo": lo, "hi": hi}


def combine_stats(parts: Sequence[dict]) -> dict:
    """Combine :func:`block_stats` of several blocks."""
    out = {k: np.array(v, copy=True) for k, v in parts[0].items()}
    for p in parts[1:]:
        for k in ("count", "sum", "intensity"):
            out[k] = out[k] + p[k]
        out["lo"] = np.minimum(out["lo"], p["lo"])
        out["hi"] = np.maximum(out["hi"], p["hi"])
    return out


def label_table(stats: dict, *, spacing: Sequence[float], origin_mm: Sequence[float] = (0, 0, 0)) -> list[dict]:
    """One row per present label ≥ 1: voxels, volume_mm3, bbox, centroid, mean_intensity.

    ``bbox`` is ``[[z0, y0, x0], [z1, y1, x1]]`` in voxels (inclusive);
    ``centroid_voxels`` is (z, y, x) in voxels, ``centroid_mm`` in mm
    (``origin_mm + spacing * voxel``); ``mean_intensity`` in the volume's unit (1/mm).
    """
    sp = np.asarray(spacing, dtype=float)
    org = np.asarray(origin_mm, dtype=float)
    rows = []
    for lab in np.flatnonzero(stats["count"]):
        if lab == 0:
            continue
        c = int(stats["count"][lab])
        cen = stats["sum"][lab] / c
        rows.append({
            "label": int(lab),
            "voxels": c,
            "volume_mm3": float(c * sp.prod()),
            "bbox": [stats["lo"][lab].tolist(), stats["hi"][lab].tolist()],
            "centroid_voxels": [round(float(x), 4) for x in cen],
            "centroid_mm": [round(float(x), 6) for x in org + sp * cen],
            "mean_intensity": float(stats["intensity"][lab] / c),
        })
    return rows


# ------------------------------------------------------------------ scores


def contingency_block(truth: np.ndarray, labels: np.ndarray, *, n_truth: int, n_labels: int) -> np.ndarray:
    """(n_truth+1, n_labels+1) voxel counts of each (truth, label) pair in one block."""
    t = np.asarray(truth).astype(np.int64).ravel()
    s = np.asarray(labels).astype(np.int64).ravel()
    flat = np.bincount(t * (n_labels + 1) + s, minlength=(n_truth + 1) * (n_labels + 1))
    return flat.reshape(n_truth + 1, n_labels + 1)


def score(table: np.ndarray, *, fraction: float = 0.1) -> dict:
    """Dice of each truth label against its best-matching label, merged and split counts.

    Parameters
    ----------
    table : (T+1, S+1) contingency counts (truth rows, segmentation columns)
    fraction : a label counts as a piece of a truth object when it holds at
        least this fraction of the object and lies mostly (> 50 %) inside it

    Returns
    -------
    dict: ``dice`` {truth label: Dice}, ``best_match`` {truth label: label},
    ``merged``: the truth objects (labels ≥ 2) whose majority label is also the
    majority label of another truth object; ``split``: the truth objects with
    two or more pieces; ``min_object_dice``
    """
    table = np.asarray(table, dtype=np.float64)
    t_size = table.sum(axis=1)
    s_size = table.sum(axis=0)
    dice, best = {}, {}
    for t in range(1, table.shape[0]):
        if t_size[t] == 0:
            continue
        d = 2 * table[t] / (t_size[t] + s_size)
        d[0] = 0.0 if t != 0 else d[0]
        j = int(np.argmax(d))
        dice[str(t)], best[str(t)] = round(float(d[j]), 5), j
    objects = [t for t in range(2, table.shape[0]) if t_size[t] > 0]
    majority = {}
    for t in objects:
        row = table[t].copy()
        row[:2] = 0
        majority[t] = int(np.argmax(row)) if row.max() > 0 else 0
    merged = sum(1 for t in objects if majority[t] and sum(majority[u] == majority[t] for u in objects) > 1)
    split = 0
    for t in objects:
        pieces = [s for s in range(2, table.shape[1])
                  if table[t, s] >= fraction * t_size[t] and table[t, s] > 0.5 * s_size[s]]
        split += len(pieces) >= 2
    obj_dice = [dice[str(t)] for t in objects]
    return {"dice": dice, "best_match": best, "merged": int(merged), "split": int(split),
            "truth_objects": len(objects), "min_object_dice": min(obj_dice) if obj_dice else None}


# ------------------------------------------------------------------ corrections


@dataclass(frozen=True)
class Split:
    """One split: ``label`` is cut by a seeded watershed from ``seeds`` (z, y, x voxels)."""

    label: int
    seeds: tuple[tuple[int, int, int], ...]


def split_patch(labels: np.ndarray, gradient: np.ndarray, split: Split, *, origin: Sequence[int],
                first_new: int, key: str = "corrections.split[0]") -> np.ndarray:
    """Cut one label inside a patch by a watershed of ``gradient`` from ``split.seeds``.

    Parameters
    ----------
    labels, gradient : (Z, Y, X) patches of the label image and the gradient
    origin : the patch's first voxel in the whole array
    first_new : the number of the second seed's piece (the first keeps ``label``)
    key : the parameter's name for error messages

    Returns
    -------
    (Z, Y, X) int64: the patch with the label's voxels renumbered
    """
    from skimage.segmentation import watershed as sk_watershed

    inside = labels == split.label
    markers = np.zeros(labels.shape, dtype=np.int64)
    for j, seed in enumerate(split.seeds):
        loc = tuple(int(s) - int(o) for s, o in zip(seed, origin, strict=True))
        ok = all(0 <= loc[a] < labels.shape[a] for a in range(3)) and inside[loc]
        if not ok:
            where = int(labels[loc]) if all(0 <= loc[a] < labels.shape[a] for a in range(3)) else None
            was = f" (it is in label {where})" if where is not None else ""
            raise ValueError(f"{key}.seeds[{j}] = {list(seed)}: not inside label {split.label}{was}")
        markers[loc] = split.label if j == 0 else first_new + j - 1
    pieces = sk_watershed(gradient, markers, mask=inside)
    # parts of the label that no seed reaches (not connected to one inside the patch) keep the label
    pieces = np.where(pieces > 0, pieces, split.label)
    return np.where(inside, pieces, labels).astype(np.int64)


def correction_lut(sizes: np.ndarray, *, drop: Sequence[int] = (), merge: Sequence[Sequence[int]] = (),
                   keep_largest: int | None = None, existing: Sequence[int] | None = None) -> np.ndarray:
    """Look-up table for merges, drops and keep-largest, applied in that order.

    Parameters
    ----------
    sizes : (N+1,) voxels per label after splits
    drop : labels to remove: an object (≥ 2) becomes the envelope (1) when the
        image has one, else air (0); the envelope becomes air
    merge : groups of labels that become the group's smallest label
    keep_largest : keep this many objects (labels ≥ 2), the largest, and drop the rest
    existing : the labels that the keys may name (default: those with voxels);
        naming another is a ValueError that names the key

    Returns
    -------
    (N+1,) int64 look-up table
    """
    sizes = np.asarray(sizes)
    present = set(int(i) for i in np.flatnonzero(sizes)) - {0} if existing is None else set(existing)
    listing = ", ".join(map(str, sorted(present))) or "none"
    lut = np.arange(len(sizes), dtype=np.int64)
    for i, group in enumerate(merge):
        missing = [g for g in group if g not in present]
        if missing:
            raise ValueError(f"corrections.merge[{i}] = {list(group)}: label {missing[0]} does not exist; "
                             f"the labels are {listing}")
        target = min(lut[g] for g in group)
        for g in group:
            lut[lut == lut[g]] = target
    envelope = 1 in present
    for i, lab in enumerate(drop):
        if lab not in present:
            raise ValueError(f"corrections.drop[{i}] = {lab}: label {lab} does not exist; the labels are {listing}")
        gone = lut == lut[lab]
        lut[gone] = 1 if (lab >= 2 and envelope) else 0
    if keep_largest is not None:
        merged = np.bincount(lut, weights=sizes, minlength=len(sizes))
        objs = [o for o in np.unique(lut) if o >= 2]
        objs.sort(key=lambda o: (-merged[o], o))
        for o in objs[keep_largest:]:
            lut[lut == o] = 1 if envelope else 0
    return lut


def plan_corrections(corr, stats: dict, read_patch) -> tuple[np.ndarray, list]:
    """Splits (as patches) then the LUT of merges, drops and keep_largest.

    ``corr`` holds ``split`` (each with ``label`` and ``seeds``), ``drop``,
    ``merge`` and ``keep_largest``, as the segment stage's ``Corrections`` do;
    ``stats`` is :func:`block_stats` of the automatic labels.
    ``read_patch(start, stop) -> (labels, gradient)`` reads a box of the
    automatic labels and of the gradient.

    Returns
    -------
    (lut, patches): the (N+1,) int64 look-up table of :func:`correction_lut`
    and the split patches, ``((z, y, x) start, (Z, Y, X) int64 labels)`` each
    """
    present = [int(i) for i in np.flatnonzero(stats["count"]) if i > 0]
    sizes = np.asarray(stats["count"], dtype=np.int64)
    patches = []
    next_new = len(sizes)
    for i, sp in enumerate(corr.split):
        key = f"corrections.split[{i}]"
        if sp.label not in present:
            raise ValueError(f"{key}.label = {sp.label}: label {sp.label} does not exist; "
                             f"the labels are {', '.join(map(str, present))}")
        start = np.maximum(stats["lo"][sp.label] - 1, 0)
        stop = stats["hi"][sp.label] + 2
        lab, grad = read_patch(tuple(start), tuple(stop))
        for j, seed in enumerate(sp.seeds):
            if any(not (0 <= s < n) for s, n in zip(seed, stop, strict=True)) or any(
                    s < a for s, a in zip(seed, start, strict=True)):
                raise ValueError(f"{key}.seeds[{j}] = {list(seed)}: not inside label {sp.label}")
        cut = split_patch(lab, grad, Split(sp.label, tuple(sp.seeds)), origin=tuple(start),
                          first_new=next_new, key=key)
        patches.append((tuple(int(s) for s in start), cut))
        next_new += len(sp.seeds) - 1
    new_sizes = np.zeros(next_new, dtype=np.int64)
    new_sizes[: len(sizes)] = sizes
    for _, cut in patches:
        counts = np.bincount(cut.ravel(), minlength=next_new)
        for lab in np.flatnonzero(counts):
            if lab >= len(sizes):
                new_sizes[lab] += counts[lab]
        for sp in corr.split:
            new_sizes[sp.label] = 0
    for sp, (_, cut) in zip(corr.split, patches, strict=True):
        new_sizes[sp.label] += int((cut == sp.label).sum())
    existing = present + list(range(len(sizes), next_new))
    lut = correction_lut(new_sizes, drop=corr.drop, merge=corr.merge, keep_largest=corr.keep_largest,
                         existing=existing)
    return lut, patches


def apply_corrections(block, *, lut, patches, block_info=None):
    """One block of labels corrected: the split ``patches`` of :func:`plan_corrections` pasted where they
    overlap it, then ``lut``: (Z, Y, X) uint32. ``block_info`` is ``map_blocks``'s (where the block lies;
    None: the block is the whole array)."""
    out = np.asarray(block, dtype=np.int64)
    if patches:
        out = out.copy()
        loc = block_info[0]["array-location"] if block_info else [(0, s) for s in out.shape]
        for (start, patch) in patches:
            lo = [max(a, s) for (a, _), s in zip(loc, start, strict=True)]
            hi = [min(b, s + n) for (_, b), s, n in zip(loc, start, patch.shape, strict=True)]
            if any(h <= lo_ for lo_, h in zip(lo, hi, strict=True)):
                continue
            dst = tuple(slice(l_ - a, h - a) for l_, h, (a, _) in zip(lo, hi, loc, strict=True))
            src = tuple(slice(l_ - s, h - s) for l_, h, s in zip(lo, hi, start, strict=True))
            out[dst] = patch[src]
    return lut[out].astype(np.uint32)
