"""Object-level scores of a label volume against truth objects: matches, merges, splits.

Everything is computed from one contingency table (voxel counts of each
(truth id, label id) pair, :func:`ctflow.tasks.kernels.segment.labels.contingency_block`),
so a chunked caller sums the blocks' tables and calls :func:`match_table`
once; :func:`match_objects` is the in-memory shortcut.

Definitions
-----------
Let ``|t|`` be the voxels of truth object ``t`` (its whole row of the table,
the voxels given to the background or the envelope included), ``|s|`` the
voxels of label ``s`` (its whole column) and ``|t & s|`` their overlap.

* **Objects:** which ids count is a parameter. ``truth_ids`` / ``label_ids``
  is an int (the smallest object id: 1 when 0 is the only background, 2 for
  ctflow's stage labels, where 1 is the envelope) or an explicit collection
  of ids. Only ids with voxels count.
* **Match:** a truth object and an object label with
  ``IoU = |t & s| / (|t| + |s| - |t & s|) >= iou``. With ``iou > 0.5`` each
  object has at most one such partner, so the matching is unique. At
  ``iou = 0.5`` a tie is possible (a label that is exactly half of two truth
  objects, or a truth object cut exactly in two halves); pairs are then taken
  greedily by decreasing IoU, then by increasing truth id and label id, each
  object at most once. ``iou < 0.5`` is refused: the pairs are then no longer
  one-to-one by construction.
* **Majority label** of a truth object: the object label holding strictly
  more than half of its voxels (so there is at most one).
* **Merge:** an object label that is the majority label of two or more truth
  objects.
* **Split:** a truth object that has no majority label but two or more
  object labels that each hold at least ``piece`` (default 10 %) of its voxels.
  A truth object that is mostly lost to the background or the envelope, with
  at most one piece, is *missed*, not split.
* **Dice** of a matched pair: ``2 |t & s| / (|t| + |s|)``.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np

from .labels import contingency_block

Ids = int | Collection[int] | None


def _object_ids(sizes: np.ndarray, ids: Ids, *, name: str) -> np.ndarray:
    """The ids (indices of ``sizes``) that count as objects and have voxels."""
    present = np.flatnonzero(np.asarray(sizes) > 0)
    if ids is None:
        ids = 1
    if isinstance(ids, (int, np.integer)) and not isinstance(ids, bool):
        if ids < 0:
            raise ValueError(f"{name} = {ids}: the smallest object id must be >= 0")
        return present[present >= ids]
    try:
        wanted = np.unique(np.asarray(list(ids), dtype=np.int64))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} = {ids!r}: expected an int (the smallest object id) "
                         f"or a collection of ids") from e
    return np.intersect1d(present, wanted)


def match_table(table: np.ndarray, *, iou: float = 0.5, piece: float = 0.1,
                truth_ids: Ids = None, label_ids: Ids = None) -> dict:
    """Match truth objects to labels from a contingency table.

    Parameters
    ----------
    table : (T+1, S+1) int ndarray
        Voxel counts: ``table[t, s]`` voxels have truth id ``t`` and label
        ``s`` (as :func:`~ctflow.tasks.kernels.segment.labels.contingency_block`
        returns; summed over blocks for a chunked volume).
    iou : float in [0.5, 1]
        The intersection over union that a match needs.
    piece : float in (0, 0.5]
        The fraction of a truth object that a label must hold to count as a
        piece of it (for splits).
    truth_ids, label_ids : int or collection of int, optional
        Which ids are objects: the smallest object id (default 1) or the ids
        themselves. ctflow's stage labels and the test families: 2.

    Returns
    -------
    dict with
        ``n_truth``, ``n_found``: the truth objects and object labels with voxels;
        ``matched``: [(truth id, label id), ...] one-to-one, by truth id;
        ``matched_fraction``: ``len(matched) / n_truth`` (1.0 when there are no
        truth objects); ``iou`` and ``dice``: {truth id: value} of the matched
        pairs; ``min_dice``, ``median_dice``: over the matched pairs (None if none);
        ``merges``: the number of merged labels, ``merged``: {label id: [truth ids]};
        ``splits``: the number of split truth objects, ``split``: {truth id: [label ids]};
        ``unmatched_truth``: [truth ids]; ``unmatched_labels``: the number of object
        labels without a match.

    Examples
    --------
    Truth objects 1 and 2 both in label 1 (a merge), truth object 3 shared by
    labels 2 and 3 (a split), truth object 4 found as label 4:

    >>> table = np.array([[9, 2, 0, 0, 0],
    ...                   [0, 6, 0, 0, 0],
    ...                   [0, 6, 0, 0, 0],
    ...                   [2, 0, 4, 4, 0],
    ...                   [0, 0, 0, 0, 7]])
    >>> r = match_table(table)
    >>> r["n_truth"], r["n_found"], r["matched"], r["merged"], r["split"]
    (4, 4, [(4, 4)], {1: [1, 2]}, {3: [2, 3]})
    """
    table = np.asarray(table)
    if table.ndim != 2:
        raise ValueError(f"table: expected a (T+1, S+1) contingency table, got shape {table.shape}")
    if not 0.5 <= iou <= 1:
        raise ValueError(f"iou = {iou}: must be in [0.5, 1] (below 0.5 a match is not one-to-one)")
    if not 0 < piece <= 0.5:
        raise ValueError(f"piece = {piece}: must be in (0, 0.5], a fraction of a truth object")
    table = table.astype(np.int64)
    t_size, s_size = table.sum(axis=1), table.sum(axis=0)
    t_obj = _object_ids(t_size, truth_ids, name="truth_ids")
    s_obj = _object_ids(s_size, label_ids, name="label_ids")
    sub = table[np.ix_(t_obj, s_obj)]  # objects x object labels
    union = t_size[t_obj, None] + s_size[None, s_obj] - sub
    with np.errstate(invalid="ignore", divide="ignore"):
        iou_m = np.where(sub > 0, sub / np.maximum(union, 1), 0.0)

    # one-to-one pairs, greedy by IoU (unique for iou > 0.5; ties at 0.5 by ids)
    ti, si = np.nonzero(iou_m >= iou)
    order = np.lexsort((s_obj[si], t_obj[ti], -iou_m[ti, si]))
    used_t, used_s, pairs = set(), set(), []
    for k in order:
        a, b = int(ti[k]), int(si[k])
        if a not in used_t and b not in used_s:
            used_t.add(a)
            used_s.add(b)
            pairs.append((a, b))
    pairs.sort(key=lambda p: t_obj[p[0]])
    matched = [(int(t_obj[a]), int(s_obj[b])) for a, b in pairs]
    iou_d = {int(t_obj[a]): round(float(iou_m[a, b]), 5) for a, b in pairs}
    dice = {int(t_obj[a]): round(float(2 * sub[a, b] / (t_size[t_obj[a]] + s_size[s_obj[b]])), 5)
            for a, b in pairs}

    # majority labels, merges and splits
    merged: dict[int, list[int]] = {}
    split: dict[int, list[int]] = {}
    for a, t in enumerate(t_obj):
        row = sub[a]
        big = np.flatnonzero(2 * row > t_size[t])
        if big.size:
            merged.setdefault(int(s_obj[big[0]]), []).append(int(t))
            continue
        pieces = np.flatnonzero((row > 0) & (row >= piece * t_size[t]))
        if pieces.size >= 2:
            split[int(t)] = [int(s) for s in s_obj[pieces]]
    merged = {s: ts for s, ts in sorted(merged.items()) if len(ts) >= 2}

    values = list(dice.values())
    n_truth = int(t_obj.size)
    return {
        "n_truth": n_truth,
        "n_found": int(s_obj.size),
        "matched": matched,
        "matched_fraction": len(matched) / n_truth if n_truth else 1.0,
        "iou": iou_d,
        "dice": dice,
        "min_dice": min(values) if values else None,
        "median_dice": float(np.median(values)) if values else None,
        "merges": len(merged),
        "merged": merged,
        "splits": len(split),
        "split": split,
        "unmatched_truth": [int(t) for a, t in enumerate(t_obj) if a not in used_t],
        "unmatched_labels": int(s_obj.size - len(pairs)),
    }


def match_objects(truth: np.ndarray, labels: np.ndarray, *, iou: float = 0.5, piece: float = 0.1,
                  truth_ids: Ids = None, label_ids: Ids = None) -> dict:
    """Match the objects of a label volume to truth objects (see the module's definitions).

    Parameters
    ----------
    truth : (Z, Y, X) non-negative int ndarray
        The truth ids.
    labels : (Z, Y, X) non-negative int ndarray
        The labels to score, of the same shape.
    iou, piece, truth_ids, label_ids :
        As in :func:`match_table`.

    Returns
    -------
    dict, as :func:`match_table`.

    Examples
    --------
    A truth object of 4 voxels found as 3 of them (IoU 0.75, Dice 6/7):

    >>> truth = np.array([[0, 1, 1, 1, 1, 0]])
    >>> labels = np.array([[0, 0, 5, 5, 5, 0]])
    >>> r = match_objects(truth, labels)
    >>> r["matched"], r["iou"], r["dice"]
    ([(1, 5)], {1: 0.75}, {1: 0.85714})
    """
    truth, labels = np.asarray(truth), np.asarray(labels)
    if truth.shape != labels.shape:
        raise ValueError(f"truth {truth.shape} and labels {labels.shape} must have the same shape")
    for name, a in (("truth", truth), ("labels", labels)):
        if a.size and (not np.issubdtype(a.dtype, np.integer) and a.dtype != bool):
            raise ValueError(f"{name}: expected an integer label array, got dtype {a.dtype}")
        if a.size and a.min() < 0:
            raise ValueError(f"{name}: ids must be >= 0, got {int(a.min())}")
    n_truth = int(truth.max()) if truth.size else 0
    n_labels = int(labels.max()) if labels.size else 0
    table = contingency_block(truth, labels, n_truth=n_truth, n_labels=n_labels)
    return match_table(table, iou=iou, piece=piece, truth_ids=truth_ids, label_ids=label_ids)
