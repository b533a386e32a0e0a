"""Chunked reductions: histograms and label sizes as per-chunk counts summed (exact); block look-ups."""

from __future__ import annotations

from collections.abc import Sequence

import dask.array as da
import numpy as np

from ..kernels.segment import thresholds
from .executor import Executor


def _hist_block(values, where, *, edges):
    w = None if where is None else where
    return thresholds.histogram(values, edges, where=w)[None, None, None, :]


def _histogram_sum(values: da.Array, edges: np.ndarray, where: da.Array | None) -> da.Array:
    nb = len(edges) - 1
    return da.map_blocks(_hist_block, values, where, edges=edges, dtype=np.int64, new_axis=3,
                         chunks=(1, 1, 1, nb)).sum(axis=(0, 1, 2))


def histograms(values: da.Array, edges: np.ndarray, ex: Executor,
               wheres: Sequence[da.Array | None] = (None,)) -> list[np.ndarray]:
    """Counts of ``values`` (where each of ``wheres``, None: everywhere) in the bins ``edges``, summed over
    chunks, in one compute (``values`` is read once): a (B,) int64 array each."""
    out = ex.compute([_histogram_sum(values, edges, w) for w in wheres])
    return [np.asarray(h, dtype=np.int64) for h in out]


def histogram(values: da.Array, edges: np.ndarray, ex: Executor, where: da.Array | None = None) -> np.ndarray:
    """Counts of ``values`` (where ``where``) in the bins ``edges``, summed over chunks: (B,) int64."""
    return histograms(values, edges, ex, [where])[0]


def _lookup(labels, *, table):
    return table[labels]


def _bincount(labels, *, n):
    return np.bincount(np.asarray(labels).ravel(), minlength=n + 1)[: n + 1]


def _bincount_block(labels, *, n):
    return _bincount(labels, n=n)[None, None, None, :]


def sizes(labels: da.Array, n: int, ex: Executor) -> np.ndarray:
    """Voxels per label 0..n, summed over chunks: (n + 1,) int64."""
    parts = da.map_blocks(_bincount_block, labels, n=n, dtype=np.int64, new_axis=3, chunks=(1, 1, 1, n + 1))
    (s,) = ex.compute([parts.sum(axis=(0, 1, 2))])
    return np.asarray(s, dtype=np.int64)
