"""The ``surface`` stage: one closed, checked triangle mesh per label.

Labels (uint32 ``(z, y, x)``, from a ``zarr/labels`` artifact) become one
triangle surface per label:

1. **marching cubes** (scikit-image's Lewiner variant) on each label's mask,
   chunk-parallel: one task per block of whole stored chunks (at least
   :data:`~ctflow.tasks.kernels.surface.marching.MIN_BLOCK` voxels a side), which reads
   its block and a one-voxel overlap on its low side straight from the store,
   welded at the seams into the surface that a single-volume extraction gives
   (the same vertices and faces, up to order; see
   :mod:`ctflow.tasks.kernels.surface.marching`). The volume counts as padded with
   background, so objects that touch its faces are capped and closed;
2. **smoothing**: ``taubin`` (keeps the volume; default, 20 steps),
   ``laplacian`` (shrinks; for comparison), ``feature-preserving`` (two-step
   normal smoothing: keeps edges sharper than ``feature_angle`` and flat faces
   flat) or ``none``;
3. **cleaning** (duplicate vertices, zero-area faces) and **decimation** by
   quadric edge collapse to remove ``decimate`` of the vertices, keeping the
   topology;
4. **checks** after every step: watertight, manifold, consistently oriented and
   outward, and the Euler characteristic and genus of each component, which
   must equal the voxel object's (6-connected) Euler number and must not change
   from step to step; a label may also be given an expected genus. A failed
   check is a :class:`SurfaceCheckError` naming the label.

``method = "contours"`` (for thick slices) replaces step 1: each slice's
contours are linked into a surface by shape-based interpolation (per-slice
signed distances, interpolated along z onto near-isotropic fine slices, whose
zero crossing is triangulated), so that the surface passes through every
slice's contours instead of stepping half a slice between them; see
:mod:`~ctflow.tasks.kernels.surface.contours`. ``interpolate_slices = true`` first
interpolates the labels themselves to near-isotropic voxels
(:func:`~ctflow.tasks.kernels.surface.slice_interpolation.interpolate_labels`), for
either method. Both run on the whole volume in one task, and both give the
same artifact (and steps 2-4). Where linking the slices changed a label's
Euler number from the input voxels', the sidecar and the metrics carry a
warning.

Coordinate convention (the ``hexmesh`` stage relies on it)
    Mesh points are in millimetres, in ``(x, y, z)`` order. Voxel
    ``labels[iz, iy, ix]`` is centred at::

        (x, y, z) = (origin_x + sx * ix, origin_y + sy * iy, origin_z + sz * iz)

    where ``spacing_mm = [sz, sy, sx]`` and ``origin_mm = [oz, oy, ox]`` are
    the labels group's attributes (array-axis order). Face normals (right-hand
    rule) point out of the label. A surface lies half a voxel outside the
    centres of its label's boundary voxels.

``labels = "all"``
    every label ``>= 1`` present, the soft-tissue envelope (label 1) included:
    its surface is the skin plus one inner surface around each object it holds.
    ``"objects"`` takes every label ``>= 2`` (label 1 alone when it is the only
    one); a list takes those labels, each of which must be present.

Sidecar (``meshes.json``), per label: vertex and face counts (raw and final),
volume (mm³), area (mm²), Euler characteristic and genus per component,
watertight/manifold/oriented flags, the Hausdorff distance (mean, max; mm)
between the final and the raw surface, and, when the label's analytic shape is
known (``truth`` here, or an upstream artifact's ``analytic_truth`` attribute,
in the form of :mod:`ctflow.tasks.kernels.surface.shapes`), the distance to the true
surface and the volume and area errors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from pydantic import ConfigDict, Field, field_validator

from ctflow import Params, StageContext, Task, artifacts
from ctflow.errors import StageError

from ._lazy import lazy_module
from .kernels.surface import shapes as shapes
from .kernels.surface import smoothing as meshlab
from .kernels.surface.surfacing import SurfaceCheckError, finish_surface

marching = lazy_module("ctflow.tasks.kernels.surface.marching")
contours = lazy_module("ctflow.tasks.kernels.surface.contours")

METHODS = ("taubin", "laplacian", "feature-preserving", "none")


class Smoothing(Params):
    """How the raw marching-cubes surface is smoothed."""

    model_config = ConfigDict(populate_by_name=True)

    method: Literal["taubin", "laplacian", "feature-preserving", "none"] = Field(
        "taubin", description="taubin (keeps the volume), laplacian (shrinks), feature-preserving "
                              "(keeps edges sharper than feature_angle) or none")
    iterations: int = Field(20, ge=0, le=1000, description="smoothing steps")
    lambda_: float = Field(0.5, alias="lambda", gt=0, lt=1, description="Taubin's shrink factor")
    mu: float = Field(-0.51, lt=0, gt=-1, description="Taubin's inflate factor; |mu| > lambda")


class SurfaceParams(Params):
    labels: Literal["all", "objects"] | list[int] = Field(
        "all", description='"all" (every label >= 1), "objects" (>= 2) or a list of label ids')
    method: Literal["marching-cubes", "contours"] = Field(
        "marching-cubes", description='"marching-cubes" (chunked, on the voxels) or "contours" (each '
                                      "slice's contours linked by shape-based interpolation; for thick slices)")
    interpolate_slices: bool = Field(
        False, description="shape-based interpolation of the labels to near-isotropic voxels (per-slice "
                           "signed distances along z) before either method; for slices thicker than the pixels")
    smoothing: Smoothing = Field(default_factory=Smoothing,
                                 description="how the raw surface is smoothed: a method name or a table")
    feature_angle: float = Field(60.0, gt=0, lt=180, description="degrees; feature-preserving only")
    decimate: float = Field(0.7, ge=0, lt=1, description="fraction of the vertices removed")
    genus: dict[int, int] = Field(default_factory=dict, description="expected genus per label")
    truth: dict[int, dict[str, Any]] = Field(default_factory=dict,
                                             description="analytic shape per label, in mm")

    @field_validator("smoothing", mode="before")
    @classmethod
    def _method_name(cls, v):
        return {"method": v} if isinstance(v, str) else v

    @field_validator("labels")
    @classmethod
    def _ids(cls, v):
        if isinstance(v, list) and (not v or min(v) < 1):
            raise ValueError("a list of labels must name ids >= 1 (0 is the background)")
        return v

    @field_validator("truth")
    @classmethod
    def _shapes(cls, v):
        for lab, shape in v.items():
            if shape.get("shape") not in shapes.SHAPES:
                raise ValueError(f"truth.{lab}.shape = {shape.get('shape')!r}: pick one of "
                                 f"{', '.join(shapes.SHAPES)}")
        return v


# ---------------------------------------------------------------- the API


def _select(present: Sequence[int], wanted) -> list[int]:
    present = sorted(int(p) for p in present)
    if wanted == "all":
        return present
    if wanted == "objects":
        objs = [p for p in present if p >= 2]
        return objs or present
    return sorted(int(w) for w in wanted)


def _chunks(shape: Sequence[int], chunks: Sequence[int] | None) -> tuple[tuple[int, ...], ...]:
    if chunks is None:
        return tuple((int(s),) for s in shape)
    out = []
    for s, c in zip(shape, chunks, strict=True):
        c = max(1, min(int(c), int(s)))
        out.append(tuple([c] * (s // c) + ([s % c] if s % c else [])))
    return tuple(out)


def extract_surfaces(
    labels: np.ndarray,
    *,
    spacing: Sequence[float] = (1.0, 1.0, 1.0),
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    smoothing: str | Mapping[str, Any] | Smoothing = "taubin",
    decimate: float = 0.7,
    feature_angle: float = 60.0,
    ids: Literal["all", "objects"] | Sequence[int] = "all",
    method: Literal["marching-cubes", "contours"] = "marching-cubes",
    interpolate_slices: bool = False,
    chunks: Sequence[int] | None = None,
    genus: Mapping[int, int] | None = None,
    truth: Mapping[int, Mapping[str, Any]] | None = None,
    report: dict | None = None,
) -> dict[int, Any]:
    """One checked triangle surface per label of an in-memory labels volume.

    Parameters
    ----------
    labels : (Z, Y, X) ndarray of int
        0 is background.
    spacing, origin : (3,) floats
        Voxel size and the first voxel's centre, mm, array-axis order ``(z, y, x)``.
    smoothing : str or mapping
        A method name (``taubin``, ``laplacian``, ``feature-preserving``,
        ``none``) or ``{"method": ..., "iterations": ..., "lambda": ..., "mu": ...}``.
    decimate : float
        Fraction of the vertices to remove, in ``[0, 1)``.
    feature_angle : float
        Degrees, for ``feature-preserving``.
    ids : "all", "objects" or sequence of int
        Which labels (see the module docstring).
    method : "marching-cubes" or "contours"
        See the module docstring and :mod:`ctflow.tasks.kernels.surface.contours`.
    interpolate_slices : bool
        Shape-based interpolation to near-isotropic voxels first
        (:func:`ctflow.tasks.kernels.surface.slice_interpolation.interpolate_labels`).
    chunks : (3,) ints, optional
        Extract chunk by chunk with this chunk shape (the result is the same).
    genus : mapping, optional
        Expected genus per label.
    truth : mapping, optional
        Analytic shape per label (see :mod:`ctflow.tasks.kernels.surface.shapes`), in mm.
    report : dict, optional
        Filled with the sidecar entry of each label, keyed by label.

    Returns
    -------
    dict
        ``{label: meshio.Mesh}``: points ``(V, 3)`` float64 in mm, ``(x, y, z)``
        (see the module docstring); one ``"triangle"`` cell block.

    Raises
    ------
    SurfaceCheckError
        A surface failed a check; the message names the label and the step.
    """
    import meshio

    meshlab.require_pymeshlab()
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"labels must be a (Z, Y, X) array; got shape {labels.shape}")
    params = SurfaceParams(labels=ids if isinstance(ids, str) else list(ids), smoothing=smoothing,
                           feature_angle=feature_angle, decimate=decimate, genus=dict(genus or {}),
                           truth={int(k): dict(v) for k, v in (truth or {}).items()}, method=method,
                           interpolate_slices=interpolate_slices)
    wanted = None if isinstance(params.labels, str) else params.labels
    welded, spacing, origin, input_euler = contours.raw_surfaces(
        labels, spacing=spacing, origin=origin, method=params.method,
        interpolate_slices=params.interpolate_slices, ids=wanted, chunks=_chunks(labels.shape, chunks))
    selected = _check_selection(params, welded, "extract_surfaces")
    out = {}
    for lab in selected:
        v, f, n, e = welded[lab]
        pts, tri, rep = finish_surface(lab, v, f, n, e, spacing=spacing, origin=origin,
                                       smoothing=params.smoothing, feature_angle=params.feature_angle,
                                       decimate=params.decimate, expect_genus=params.genus.get(lab),
                                       truth=params.truth.get(lab))
        out[lab] = meshio.Mesh(pts, [("triangle", tri)])
        if report is not None:
            report[lab] = _topology_note(rep, input_euler.get(lab))
    return out


def _topology_note(rep: dict[str, Any], input_euler: int | None) -> dict[str, Any]:
    """Record the input voxels' Euler number and warn when linking slices changed it."""
    if input_euler is None:
        return rep
    rep["input_voxel_euler"] = int(input_euler)
    if int(input_euler) != rep["voxel_euler"]:
        rep.setdefault("warnings", []).append(
            f"linking the slices changed the object's Euler number from {input_euler} (the input voxels, "
            f"6-connected) to {rep['voxel_euler']}: contours in consecutive slices joined or parted")
    return rep


def _check_selection(params: SurfaceParams, welded: Mapping[int, Any], where: str) -> list[int]:
    present = [lab for lab, (v, f, n, e) in welded.items() if len(f)]
    if not present:
        raise StageError(f"{where}: the labels volume has no label >= 1 (an empty segmentation)")
    selected = _select(present, params.labels)
    missing = [s for s in selected if s not in present]
    if missing:
        raise StageError(f"{where}: labels = {params.labels}: {missing} not in the volume; "
                         f"it has {sorted(present)}")
    return selected


# ---------------------------------------------------------------- the stage


def _geometry(group) -> tuple[list[float], list[float]]:
    attrs = dict(group.attrs)
    spacing = attrs.get("spacing_mm")
    origin = attrs.get("origin_mm")
    if spacing is None or origin is None:
        for ms in attrs.get("ome", {}).get("multiscales", []):
            for t in ms["datasets"][0].get("coordinateTransformations", []):
                if t["type"] == "scale" and spacing is None:
                    spacing = t["scale"][-3:]
                if t["type"] == "translation" and origin is None:
                    origin = t["translation"][-3:]
            break
    return [float(s) for s in (spacing or (1.0, 1.0, 1.0))], [float(o) for o in (origin or (0.0, 0.0, 0.0))]


def _upstream_truth(inp) -> dict[int, dict[str, Any]]:
    """Analytic shapes recorded upstream as a zarr group's ``analytic_truth`` attribute."""
    for art in inp.ancestors():
        if art.storage != "zarr":
            continue
        try:
            found = dict(art.group().attrs).get("analytic_truth")
        except Exception:  # an unreadable ancestor carries no truth
            continue
        if found:
            return {int(k): dict(v) for k, v in found.items()}
    return {}


def surface_stage(ctx: StageContext) -> dict[str, Any]:
    from dask import delayed

    p: SurfaceParams = ctx.params
    try:
        meshlab.require_pymeshlab()
    except meshlab.MeshlabMissing as e:
        raise StageError(f"stage {ctx.stage!r}: {e}") from e
    inp = ctx.input()
    group = inp.group()
    spacing, origin = _geometry(group)
    name = artifacts.main_array_name(group)
    arr = group[name]
    if arr.ndim != 3:
        raise StageError(f"stage {ctx.stage!r}: labels must be (z, y, x); got shape {arr.shape}")
    wanted = None if isinstance(p.labels, str) else list(p.labels)
    # blocks of whole stored chunks, at least MIN_BLOCK a side; each task reads
    # its block from the store itself
    source = str(inp.path / artifacts.ZARR_DIR / name)
    input_euler: dict[int, int] = {}
    grid_spacing, grid_origin = spacing, origin  # the surfaces' grid: finer in z after interpolation
    if p.method == "marching-cubes" and not p.interpolate_slices:
        blocks = marching.surface_tasks(source, arr.shape, marching.block_chunks(arr.shape, arr.chunks),
                                        labels=wanted)
        welded = marching.merge_block_results(ctx.compute(blocks, label="chunks"), labels=wanted)
    else:  # the whole volume in one task: slices are linked along z
        job = delayed(contours.stored_raw_surfaces, pure=True)(
            source, spacing=spacing, origin=origin, method=p.method,
            interpolate_slices=p.interpolate_slices, ids="objects" if p.labels == "objects" else wanted)
        (welded, grid_spacing, grid_origin, input_euler), = ctx.compute([job], label=p.method)
    selected = _check_selection(p, welded, f"stage {ctx.stage!r}")
    truth = {**_upstream_truth(inp), **p.truth}
    jobs = []
    for lab in selected:
        v, f, n, e = welded[lab]
        jobs.append(delayed(finish_surface, pure=True)(
            lab, v, f, n, e, spacing=grid_spacing, origin=grid_origin, smoothing=p.smoothing,
            feature_angle=p.feature_angle, decimate=p.decimate, expect_genus=p.genus.get(lab),
            truth=truth.get(lab)))
    del welded
    try:
        finished = ctx.compute(jobs, label="labels")
    except SurfaceCheckError as e:
        raise SurfaceCheckError(f"stage {ctx.stage!r}: {e}") from e
    import meshio

    meshes, per_label = {}, {}
    for lab, (pts, tri, rep) in zip(selected, finished, strict=True):
        meshes[f"label-{lab}"] = meshio.Mesh(pts, [("triangle", tri)])
        per_label[str(lab)] = _topology_note(rep, input_euler.get(lab))
    warnings = [f"label {lab}: {w}" for lab, r in per_label.items() for w in r.get("warnings", [])]
    sidecar = {
        "convention": "points in mm, (x, y, z) = origin + spacing * (ix, iy, iz); outward normals",
        "spacing_mm": spacing, "origin_mm": origin,
        "smoothing": p.smoothing.model_dump(by_alias=True), "feature_angle": p.feature_angle,
        "decimate": p.decimate, "method": p.method, "interpolate_slices": p.interpolate_slices,
        "grid_spacing_mm": grid_spacing, "labels": per_label,
    }
    ctx.write_meshes(meshes, sidecar)
    return {
        "labels": [int(s) for s in selected],
        "vertices": int(sum(r["vertices"] for r in per_label.values())),
        "faces": int(sum(r["faces"] for r in per_label.values())),
        "vertices_raw": int(sum(r["vertices_raw"] for r in per_label.values())),
        **({"warnings": warnings} if warnings else {}),
    }


task = Task(
    name="surface",
    version="1",
    params=SurfaceParams,
    inputs={"input": "zarr/labels"},
    output="mesh/surface",
    run=surface_stage,
    libraries=("numpy", "scipy", "scikit-image", "numba", "meshio", "pymeshlab"),
    headline=("labels", "faces"),
    uses_chunks=False,
    description="one closed, checked triangle surface per label: chunked marching cubes (or "
                "slice contours linked by shape-based interpolation), smoothing, decimation",
)
