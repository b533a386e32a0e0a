"""The ``segment`` stage: the study's morphological watershed, chunk-parallel, with corrections as data.

::

    [stages.seg]
    task = "segment"
    input = "recon"
    mode = "3d"                 # "2d": slice by slice, as in the study; "3d": 3D neighbourhoods
    method = "morphological"    # or "threshold", the plain baseline
    texture_radius = 3          # voxels
    threshold = "multi-otsu"    # "multi-otsu" (upper of three classes) | "otsu" | "valley" | a number in 1/mm
    min_size = 100              # voxels
    fill_holes = true           # the objects' cavities that the closing lifted (marrow); "all": every one; false: none
    phases = "auto"             # 3: air, an envelope (tissue, a part), objects; 2: grains in air; "auto": read it
    markers = "auto"            # 3d: "auto" (3D distance peaks, an elongated object's bulges joined) | "distance" | "study"
    marker_h = 0.1              # voxels ("distance", "auto"): a peak this high above its saddle seeds a region
    ridge_tolerance = 1.0       # voxels of the coarsest axis: a saddle this close to both peaks is no neck
    units = "auto"              # "HU": thresholds checked against the Hounsfield scale; "auto": the input's units
    neck_depth = 1.0            # voxels ("study"): a neck this much narrower than both sides splits two objects
    in_memory_mib = 32          # a volume up to this size is one task (the in-memory pipeline); 0: always chunked

    [stages.seg.corrections]
    drop = [7]
    merge = [[3, 4]]
    split = [{ label = 2, seeds = [[10, 40, 40], [12, 80, 82]] }]
    keep_largest = 5

The pipeline is described in :mod:`ctflow.tasks.kernels.segment.watershed`; its
chunk-parallel form in :mod:`ctflow.tasks.chunked`; the corrections in
:mod:`ctflow.tasks.kernels.segment.labels`. The output
(``zarr/labels``) holds ``labels`` (uint32, 0 air, 1 envelope, 2+ objects by
decreasing size), ``histograms/{before,after,edges}`` and the group attributes
``spacing_mm``, ``origin_mm``, ``thresholds`` and ``label_table``. When the
upstream scan has ``truth/labels``, the metrics hold the Dice score of each
truth label against its best match and the merged and split counts.

Corrections refer to the automatic segmentation's labels and are applied in
the order split, merge, drop, keep_largest; labels keep their numbers (a split
adds new numbers after the largest).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import Field

from ctflow import Params, StageContext, Task

if TYPE_CHECKING:  # annotations only: imported where the work is done
    from .kernels.segment import watershed as ws

VERSION = "3"


class SplitParams(Params):
    label: int = Field(..., ge=1, description="the label to cut")
    seeds: tuple[tuple[int, int, int], ...] = Field(
        ..., min_length=2, description="two or more (z, y, x) voxels inside the label, one per piece")


class Corrections(Params):
    drop: tuple[int, ...] = Field((), description="labels to remove (objects become envelope, or air without one)")
    merge: tuple[tuple[int, ...], ...] = Field((), description="groups of labels that become the group's smallest")
    split: tuple[SplitParams, ...] = Field((), description="seeded watershed cuts inside one label each")
    keep_largest: int | None = Field(None, ge=1, description="keep this many objects (labels >= 2), the largest")

    def any(self) -> bool:
        return bool(self.drop or self.merge or self.split or self.keep_largest)


class SegmentParams(Params):
    mode: Literal["3d", "2d"] = Field("3d", description="'3d': 3D neighbourhoods; '2d': slice by slice")
    method: Literal["morphological", "threshold"] = Field(
        "morphological", description="'morphological' (dilation, reconstruction, watershed) or 'threshold'")
    texture_radius: int = Field(3, ge=0, le=32, description="voxels: the grey-scale dilation's radius")
    threshold: Literal["multi-otsu", "otsu", "valley"] | float = Field(
        "multi-otsu", description="objects' threshold on the reconstructed volume inside the envelope: "
        "'multi-otsu' (the upper of three classes), 'otsu', 'valley' or a number in 1/mm")
    extent_threshold: Literal["multi-otsu", "otsu", "valley", "none"] | float = Field(
        "multi-otsu", description="3d watershed: the reconstructed volume above this (at most 'threshold') is "
        "the objects' extent, cavities filled by the reconstruction included; within 2 voxels of the envelope, "
        "voxels below 'threshold' are then peeled off: 'multi-otsu' (the lower of three classes), 'otsu', "
        "'valley', a number in 1/mm, or 'none' (the extent is the objects' threshold)")
    peel_level: Literal["auto", "objects", "local"] = Field(
        "auto", description="3d watershed: the level under which surface voxels are peeled: 'objects' (the "
        "objects' threshold, the half height between tissue and bone), 'local' (per object, half way between "
        "its plateau and the envelope's material: for dense, thick objects such as a metal insert) or 'auto' "
        "(per object: 'local' for a solid object, at least a third of whose voxels lie beyond the peel's reach "
        "with their median near their plateau, 'objects' for the rest, such as a bone's cortex round its "
        "marrow)")
    phases: Literal["auto", 2, 3] = Field(
        "auto", description="materials in the volume: 3 (air, an envelope such as tissue or a part, the dense "
        "objects), 2 (grains in air: no envelope; 'multi-otsu' thresholds become the objects' Otsu threshold) "
        "or 'auto' (3 when the middle class of the closed volume's histogram has a peak of its own)")
    envelope_threshold: Literal["multi-otsu", "otsu", "valley", "none"] | float = Field(
        "multi-otsu", description="air against material: 'multi-otsu', 'otsu', 'valley', 'none' or a number in 1/mm")
    min_size: int = Field(100, ge=1, description="voxels: smaller components are dropped")
    fill_holes: bool | Literal["all"] = Field(
        True, description="fill enclosed cavities of the envelope and of the objects: true keeps those of the "
        "objects' holes that the closing by reconstruction lifted (marrow round trabeculae; a cavity of plain tissue, "
        "a brain in a skull, stays envelope), 'all' fills every enclosed cavity, false none")
    marker_erosion: int = Field(1, ge=0, le=8, description="voxels: erosion of the objects' mask for markers")
    marker_min_size: int = Field(8, ge=1, description="voxels: smaller markers are dropped")
    markers: Literal["auto", "distance", "study"] = Field(
        "auto", description="3d watershed markers: 'distance' (peaks of the 3D distance transform, flooded on "
        "the distance: touching blobs), 'auto' (the same, with the bulges of one elongated object joined: "
        "blobs and tubes along any axis) or 'study' (in-plane distance domes linked along z, gradient watershed)")
    marker_h: float = Field(0.1, ge=0.01, le=16, description="voxels ('distance', 'auto'): a distance peak must "
                            "stand this high above its saddle to seed a region (whether the region is an "
                            "object of its own, relative_h decides)")
    relative_h: float = Field(0.1, ge=0, lt=1, description="('distance', 'auto'): ... and this fraction of its "
                              "own height (a bump on a thick object is no object of its own)")
    ridge_tolerance: float = Field(1.0, ge=0, le=4, description="voxels of the coarsest axis ('distance', "
                                   "'auto'): a saddle at most this far below the higher of the two peaks is "
                                   "the voxel lattice's ripple along the ridge of a thin object (a ring, an arch, "
                                   "a shell), no neck: a neck must be deeper than that below both sides")
    distance_halo: float = Field(16.0, ge=2, le=64, description="voxels ('distance', 'auto'): the distance "
                                 "transform is capped here, which is its chunk halo; objects wider than twice "
                                 "this are told apart only where their neck is below it")
    neck_ratio: float = Field(0.7, gt=0, le=1, description="'auto': two peak regions are bulges of one object "
                              "only where the saddle between them is at least this fraction of the lower peak")
    bulge_separation: float = Field(2.0, gt=0, le=16, description="'auto': ... and their peaks lie at least "
                                    "this many times the sum of the two peak distances apart (about 1 for two "
                                    "convex objects in contact)")
    neck_depth: float = Field(1.0, gt=0, le=16, description="voxels ('study'): a neck at least this much narrower "
                              "than both sides splits two objects (h of the in-plane distance's h-maxima)")
    fragment_fraction: float = Field(0.2, ge=0, lt=1, description="3d: linked pieces under this fraction of the "
                                     "largest object join the object they touch most")
    watershed_halo: int = Field(8, ge=1, le=64, description="voxels of chunk overlap for the 3D watershed")
    in_memory_mib: float = Field(32.0, ge=0, description="MiB: a volume (float32) up to this size is segmented "
                                 "as one task by the in-memory pipeline, which the chunked one equals; below "
                                 "it the chunks' passes cost more than their parallelism gains. 0: always chunked")
    units: Literal["auto", "HU", "none"] = Field(
        "auto", description="the volume's grey scale: 'HU' (Hounsfield units: thresholds left to the histogram "
        "are checked against the physical scale, air about -1000, soft tissue 0 to 100, bone from about +300, "
        "and placed on it where they fall outside), 'none' (any monotone scale), or 'auto' (the input's "
        "'units' attribute: 'HU' from a DICOM series)")
    corrections: Corrections = Field(default_factory=Corrections, description="drop, merge, split, keep_largest")

    def options(self, units: str | None = None) -> ws.SegmentOptions:
        from .kernels.segment import watershed as ws

        env = None if self.envelope_threshold == "none" else self.envelope_threshold
        return ws.SegmentOptions(mode=self.mode, method=self.method, texture_radius=self.texture_radius,
                                 threshold=self.threshold, envelope_threshold=env, min_size=self.min_size,
                                 fill_holes=self.fill_holes, marker_erosion=self.marker_erosion,
                                 marker_min_size=self.marker_min_size, neck_depth=self.neck_depth,
                                 fragment_fraction=self.fragment_fraction,
                                 extent_threshold=None if self.extent_threshold == "none" else self.extent_threshold,
                                 peel_level=self.peel_level, markers=self.markers, marker_h=self.marker_h,
                                 distance_halo=self.distance_halo, neck_ratio=self.neck_ratio, relative_h=self.relative_h,
                                 ridge_tolerance=self.ridge_tolerance,
                                 bulge_separation=self.bulge_separation, phases=self.phases,
                                 units={"auto": units, "HU": "HU", "none": None}[self.units])


# ------------------------------------------------------------------ checks shared by the API and the stage


def _check_found(info: ws.SegmentInfo, p: SegmentParams, n_labels: int) -> None:
    if info.extra.get("objects_voxels", 1) == 0:
        raise ValueError(f"threshold = {p.threshold!r} ({info.t_objects:.6g} 1/mm): leaves no object voxels "
                         f"inside the envelope; try a lower number or 'otsu'")
    if n_labels == 0:
        raise ValueError(f"min_size = {p.min_size}: no object of at least {p.min_size} voxels remains; "
                         f"the segmentation would be empty")


# ------------------------------------------------------------------ the Python API


def segment_volume(volume: np.ndarray, *, spacing: tuple[float, float, float] | None = None,
                   corrections: dict | None = None, **params) -> np.ndarray:
    """Segment an in-memory CT volume with the study's morphological watershed.

    Parameters
    ----------
    volume : (Z, Y, X) float ndarray
        Linear attenuation in 1/mm (any monotone grey scale works: the
        thresholds come from its histograms).
    spacing : (3,) voxel size (z, y, x), for the distance transform (cubic voxels by default)
    **params : the stage's parameters (:class:`SegmentParams`), by name: ``mode``,
        ``method``, ``markers``, ``threshold``, ``min_size``, ...
    corrections : ``{"drop": [...], "merge": [[...]], "split": [{"label": 2,
        "seeds": [[z, y, x], ...]}], "keep_largest": n}``

    Returns
    -------
    (Z, Y, X) uint32 ndarray: 0 air, 1 envelope (soft tissue, a part), 2+ objects

    Raises
    ------
    ValueError
        with one line naming the key, for parameters that the data rule out.

    Examples
    --------
    >>> z, y, x = np.indices((24, 24, 24))
    >>> vol = np.where((z - 11.5)**2 + (y - 11.5)**2 + (x - 11.5)**2 < 64, 0.05, 0.0).astype(np.float32)
    >>> labels = segment_volume(vol, envelope_threshold="none", min_size=10)
    >>> sorted(np.unique(labels).tolist())
    [0, 2]
    """
    from .kernels.segment import labels as labelling
    from .kernels.segment import morphology
    from .kernels.segment import watershed as ws

    p = SegmentParams(**params, corrections=corrections or {})
    v = np.asarray(volume, dtype=np.float32)
    labels, info = ws.segment_array(v, dataclasses.replace(p.options(), spacing=spacing))
    _check_found(info, p, int((labels >= 2).any()))
    if not p.corrections.any():
        return labels
    n = int(labels.max())
    stats = labelling.block_stats(labels, v, n=n)
    grey = morphology.reconstruct_by_erosion(
        morphology.grey_dilation(v, radius=p.texture_radius, mode=p.mode), v, mode=p.mode) \
        if p.method == "morphological" else v
    grad = morphology.morphological_gradient(grey, mode=p.mode)

    def read_patch(start, stop):
        box = tuple(slice(a, b) for a, b in zip(start, stop, strict=True))
        return labels[box].astype(np.int64), grad[box]

    lut, patches = labelling.plan_corrections(p.corrections, stats, read_patch)
    return labelling.apply_corrections(labels, lut=lut, patches=patches)


# ------------------------------------------------------------------ the stage


def _scores(ctx: StageContext, labels_da, n_labels: int) -> dict:
    from .chunked import tables

    scan = ctx.input().find_upstream("zarr/scan")
    if scan is None:
        return {"scored": False, "why": "no upstream scan"}
    group = scan.group()
    try:
        truth_arr = group["truth/labels"]
    except KeyError:
        return {"scored": False, "why": "the upstream scan has no truth/labels"}
    import dask.array as da

    return tables.scores(da.from_zarr(truth_arr), labels_da, n_labels=n_labels, compute=ctx.compute)


def _segment_whole(volume: np.ndarray, opts: ws.SegmentOptions, corrected: bool):
    from .kernels.segment import watershed as ws

    labels, info = ws.segment_array(volume, opts)
    info.extra["n_labels"] = max(int(labels.max()), 1)
    if not corrected:  # only corrections read the reconstructed volume: it need not come back
        info.extra.pop("grey", None)
    return labels, info


def _in_one_task(volume, opts: ws.SegmentOptions, ctx: StageContext, *, corrected: bool):
    """The in-memory pipeline as one task on a worker: ``(labels, info)`` as :func:`chunked.segment` gives them.
    Without corrections no ``grey`` comes back (only they read it)."""
    import dask
    import dask.array as da

    (labels, info), = ctx.compute([dask.delayed(_segment_whole)(volume, opts, corrected)], label="segment")
    if corrected:
        info.extra["grey"] = da.from_array(info.extra["grey"], chunks=volume.chunks)
    info.extra["pipeline"] = "one task"
    return da.from_array(labels, chunks=volume.chunks), info


def run(ctx: StageContext):
    import dask.array as da

    from . import chunked
    from .chunked import tables
    from .kernels.segment import labels as labelling
    from .kernels.segment import thresholds
    from .kernels.segment import watershed as ws

    p: SegmentParams = ctx.params
    art = ctx.input()
    group = art.group()
    volume = art.array()
    if volume.ndim != 3:
        raise ValueError(f"input: the volume has shape {volume.shape}; segment needs (z, y, x)")
    spacing, origin = tables.geometry(group, volume.shape)
    volume = volume.astype(np.float32).rechunk(ctx.default_chunks(volume.shape))
    ex = chunked.Executor(ctx.path / "scratch", compute=ctx.compute)
    opts = dataclasses.replace(p.options(units=group.attrs.get("units") or None), spacing=tuple(spacing))
    try:
        if volume.nbytes <= p.in_memory_mib * 2**20:
            auto, info = _in_one_task(volume, opts, ctx, corrected=p.corrections.any())
        else:
            auto, info = chunked.segment(volume, ex, opts, watershed_halo=p.watershed_halo)
        n_auto = int(info.extra["n_labels"])
        _check_found(info, p, n_auto - 1)
        final = auto
        n = n_auto
        if p.corrections.any():
            auto = ex.persist("auto", auto.rechunk(volume.chunks))
            stats = tables.label_stats(auto, volume, n=n_auto, compute=ctx.compute)
            grad = chunked.gradient(info.extra["grey"].rechunk(volume.chunks), mode=p.mode)

            def read_patch(start, stop):
                box = tuple(slice(a, b) for a, b in zip(start, stop, strict=True))
                lab, g = ctx.compute([auto[box], grad[box]], label="split")
                return np.asarray(lab, dtype=np.int64), np.asarray(g)

            lut, patches = labelling.plan_corrections(p.corrections, stats, read_patch)
            final = auto.map_blocks(labelling.apply_corrections, lut=lut, patches=patches, dtype=np.uint32)
            n = int(lut.max())
        chunks = ctx.default_chunks(volume.shape)
        ctx.write_array("labels", final.rechunk(chunks), dtype=np.uint32, main=True,
                        image={"axes": ("z", "y", "x"), "scale": spacing, "translation": origin})
    finally:
        ex.cleanup()
    written = da.from_zarr(ctx.group()["labels"])
    stats = tables.label_stats(written, volume.rechunk(written.chunks), n=n, compute=ctx.compute)
    rows = labelling.label_table(stats, spacing=spacing, origin_mm=origin)
    objects = [r for r in rows if r["label"] >= 2]
    if not objects:
        raise ValueError("corrections: they leave no object (label >= 2); the segmentation would be empty")
    ctx.write_array("histograms/before", info.before)
    ctx.write_array("histograms/after", info.after)
    ctx.write_array("histograms/edges", info.edges.astype(np.float64))
    g = ctx.group()
    g.attrs["spacing_mm"] = spacing
    g.attrs["origin_mm"] = origin
    g.attrs["label_table"] = rows
    g.attrs["thresholds"] = {"envelope": info.t_envelope, "objects": info.t_objects, "unit": "1/mm"}
    metrics = {
        "labels": len(rows),
        "objects": len(objects),
        "markers": info.n_markers,
        "threshold_envelope": info.t_envelope,
        "threshold_objects": info.t_objects,
        "pipeline": info.extra.get("pipeline", "chunked"),
        "reconstruction_rounds": info.extra.get("rounds", 0),
        "mode": p.mode,
        "method": p.method,
        "corrected": p.corrections.any(),
    }
    metrics["thresholds_from"] = sources = ws.threshold_sources(opts, info)
    placed = [k for k, v in sources.items() if v == "HU scale"]
    if placed:
        values = {"envelope": info.t_envelope, "objects": info.t_objects, "extent": info.extra.get("t_extent")}
        bands = thresholds.HU_BANDS
        metrics["warnings"] = [f"{k} threshold: the histogram's lay outside {bands[k][0]:.0f} to {bands[k][1]:.0f} "
                               f"HU; placed at {values[k]:.0f} HU on the Hounsfield scale (give a number to "
                               f"override)" for k in placed]
    for key, name in (("t_extent", "threshold_extent"), ("t_core", "threshold_core"), ("peel_levels", "peel_levels")):
        if info.extra.get(key) is not None:
            metrics[name] = info.extra[key]
    metrics["score"] = _scores(ctx, written, int(max(r["label"] for r in rows)))
    return metrics


task = Task(
    name="segment",
    version=VERSION,
    params=SegmentParams,
    inputs={"input": "zarr/volume"},
    output="zarr/labels",
    run=run,
    labels_of="input",
    libraries=("numpy", "scipy", "scikit-image", "numba"),
    edits={"corrections.drop": "labels", "corrections.merge": "label-groups"},
    headline=("score.min_object_dice", "score.merged", "score.split", "objects"),
    description="morphological watershed (2D or 3D) with corrections as data, scored against the truth",
)
