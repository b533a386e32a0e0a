"""A label image's records, computed chunk by chunk: its geometry in mm, its label table, its scores.

The per-block statistics and contingency counts are the plain kernels of
:mod:`..kernels.segment.labels`, combined over the chunks, so the table and the scores
equal those of one array. ``compute`` is ``compute(collections, label=...) ->
results``, one result each (the stage passes ``ctx.compute``).
"""

from __future__ import annotations

from collections.abc import Callable

import dask.array as da
import numpy as np

from ..kernels.segment import labels as labelling


def geometry(group, shape) -> tuple[list[float], list[float]]:
    """The spacing and origin (mm, one per axis of ``shape``) from a zarr group's attributes.

    ``spacing_mm`` and ``origin_mm`` when it has them, else the NGFF
    multiscales' scale and translation, else 1 mm and 0 mm.
    """
    attrs = dict(group.attrs)
    spacing = attrs.get("spacing_mm")
    origin = attrs.get("origin_mm")
    for ms in attrs.get("ome", {}).get("multiscales", []):
        for t in ms["datasets"][0].get("coordinateTransformations", []):
            if t["type"] == "scale" and spacing is None:
                spacing = t["scale"]
            if t["type"] == "translation" and origin is None:
                origin = t["translation"]
    spacing = [float(s) for s in (spacing or [1.0, 1.0, 1.0])][-len(shape):]
    origin = [float(s) for s in (origin or [0.0, 0.0, 0.0])][-len(shape):]
    return spacing, origin


def _stats_block(labels, volume, *, n, block_info=None):
    origin = [a for a, _ in block_info[0]["array-location"]]
    return np.array([[[labelling.block_stats(labels, volume, n=n, origin=origin)]]], dtype=object)


def label_stats(labels_da: da.Array, volume: da.Array, *, n: int, compute: Callable[..., list]) -> dict:
    """:func:`.kernels.segment.labels.block_stats` of the labels 0..n (over ``volume``, 1/mm), combined over the chunks."""
    parts = labels_da.map_blocks(_stats_block, volume, n=n, dtype=object, chunks=(1, 1, 1))
    (arr,) = compute([parts], label="label table")
    return labelling.combine_stats(list(np.asarray(arr).ravel()))


def _contingency_block(truth, labels, *, n_truth, n_labels):
    return labelling.contingency_block(truth, labels, n_truth=n_truth, n_labels=n_labels)[None, None, None]


def scores(truth: da.Array, labels_da: da.Array, *, n_labels: int, compute: Callable[..., list]) -> dict:
    """:func:`.kernels.segment.labels.score` of the labels 0..n_labels against the ``truth`` labels (a contingency
    table summed over chunks), with ``scored``: True; or ``scored``: False and ``why`` when the shapes differ."""
    if truth.shape != labels_da.shape:
        return {"scored": False, "why": f"truth/labels {truth.shape} and labels {labels_da.shape} differ in shape"}
    truth = truth.rechunk(labels_da.chunks)
    (n_truth,) = compute([truth.max()], label="truth")
    n_truth = int(n_truth)
    parts = da.map_blocks(_contingency_block, truth, labels_da, n_truth=n_truth, n_labels=n_labels,
                          dtype=np.int64, new_axis=(3, 4), chunks=(1, 1, 1, n_truth + 1, n_labels + 1))
    (table,) = compute([parts.sum(axis=(0, 1, 2))], label="scores")
    return {"scored": True, **labelling.score(np.asarray(table))}
