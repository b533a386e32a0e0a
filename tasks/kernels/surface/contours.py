"""Surfaces from slice contours: each slice's contours linked through shape-based interpolation.

The ``contours`` method of the ``surface`` stage. Per label:

1. each slice's contours are the marching-squares polygons of the label's
   mask (:func:`~.slice_interpolation.slice_signed_distance`), and each
   slice becomes the signed distance to them (mm, negative inside), with the
   ends of components capped (:func:`~.slice_interpolation.signed_distance_stack`);
2. the distances are interpolated along z (monotone cubic, scipy's PCHIP)
   onto near-isotropic fine slices
   (:func:`~.slice_interpolation.refine_factor`): where one contour becomes
   two, or two one, the zero crossing of the interpolated distance splits or
   merges them, as the Delaunay tiling of Nuages (Geiger 1993) does, with no
   correspondence to choose;
3. the surface is the zero level set, triangulated by the project's binary
   marching cubes on the fine mask ``distance < 0``
   (:mod:`~.marching`: watertight, manifold, outward, with the 6-connected
   voxel Euler number computed in the same pass) with every vertex then
   moved along its grid edge to the zero crossing of the distance (linear
   between the edge's two corners). The connectivity is that of the fine
   mask and the geometry that of the contours: at the input slices the
   surface passes through each slice's contours.

The result, ``{label: (verts, faces, normals, voxel_euler)}`` in fine-grid
index space with the fine grid's spacing and origin, goes through the same
smoothing, decimation and checks as marching cubes'
(:func:`~.surfacing.finish_surface`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import marching
from . import slice_interpolation as slices

__all__ = ["EDGE_CLAMP", "contour_surfaces", "move_to_crossings", "raw_surfaces", "stored_raw_surfaces"]

#: fine slices per input slice at least: the monotone cubic between slices then
#: follows the profile where the surface is nearly flat in z (a linear crossing
#: there cuts the chord of a convex profile, inside it). At 1 mm isotropic
#: voxels 2 against 1 took a torus's volume error from -1.18% to -0.01% and
#: its mean distance from 0.065 to 0.070 mm (benchmarks/surface.py --anisotropic)
MIN_FACTOR = 2

#: a moved vertex stays this fraction of its grid edge away from either corner,
#: so that no two vertices meet (a zero-area face would open a hole in decimation)
EDGE_CLAMP = 0.02


def move_to_crossings(verts: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Move marching-cubes vertices from grid-edge midpoints to the zero crossing of ``phi``.

    Parameters
    ----------
    verts : (V, 3) float
        Index space ``(iz, iy, ix)``; each vertex is the midpoint of a grid edge
        (one coordinate a half-integer), as :mod:`.marching` places them, with
        the inside (``phi < 0``) at one corner and the outside at the other.
        Corners outside the array (the background padding) mirror the inside
        corner's value, so the vertex stays half a voxel out, as marching
        cubes puts it.
    phi : (Z, Y, X) float
        Signed distance, negative inside.

    Returns
    -------
    (V, 3) float64
    """
    v = np.asarray(verts, dtype=np.float64).copy()
    frac = np.abs(v - np.round(v))
    axis = np.argmax(frac, axis=1)
    rows = np.arange(len(v))
    lo = np.floor(v).astype(np.int64)
    hi = lo.copy()
    hi[rows, axis] += 1
    shape = np.asarray(phi.shape)

    def value(idx):
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.full(len(idx), np.nan)
        c = np.clip(idx, 0, shape - 1)
        out[ok] = phi[c[ok, 0], c[ok, 1], c[ok, 2]]
        return out

    a, b = value(lo), value(hi)
    a = np.where(np.isnan(a), -b, a)
    b = np.where(np.isnan(b), -a, b)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = a / (a - b)
    t = np.where(np.isfinite(t), t, 0.5)
    v[rows, axis] = lo[rows, axis] + np.clip(t, EDGE_CLAMP, 1 - EDGE_CLAMP)
    return v


def contour_surfaces(
    labels: np.ndarray, *, spacing: Sequence[float], origin: Sequence[float] = (0.0, 0.0, 0.0),
    ids: Sequence[int] | None = None,
) -> tuple[dict[int, tuple], tuple[float, float, float], tuple[float, float, float]]:
    """Raw contour-method surfaces of each label (see the module docstring).

    Parameters
    ----------
    labels : (Z, Y, X) int
    spacing, origin : (3,) floats, mm, ``(z, y, x)``
    ids : labels to surface (default every label >= 1)

    Returns
    -------
    surfaces : dict
        ``{label: (verts (V, 3) float64, faces (F, 3) int64, normals (V, 3), voxel_euler)}``,
        verts in the fine grid's index space ``(iz, iy, ix)``, faces outward.
    spacing, origin : (3,) floats
        The fine grid's: ``(sz / n, sy, sx)`` and ``(oz - sz, oy, ox)``.
    """
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"labels must be a (Z, Y, X) array; got shape {labels.shape}")
    n = max(slices.refine_factor(spacing), MIN_FACTOR)
    wanted = [int(v) for v in np.unique(labels) if v >= 1] if ids is None else [int(i) for i in ids]
    out = {}
    for lab in wanted:
        mask = labels == lab
        if not mask.any():
            continue
        box = _box(mask)
        sub = mask[box]
        phi = slices.interpolate_stack(slices.signed_distance_stack(sub, spacing=spacing), n,
                                       kind="pchip").astype(np.float32)
        fine = (phi < 0).astype(np.uint8)
        res = marching.extract_block(fine, pad=((1, 1),) * 3, offset=(-1, -1, -1), labels=[1])
        welded = marching.merge_block_results([res], labels=[1])
        if 1 not in welded:
            continue
        v, f, nrm, e = welded[1]
        v = move_to_crossings(v, phi)
        # back to the whole volume's fine grid: the box starts at slice box[0].start
        v += (box[0].start * n, box[1].start, box[2].start)
        out[lab] = (v, np.asarray(f, np.int64), nrm, int(e))
    sz, sy, sx = (float(s) for s in spacing)
    return out, (sz / n, sy, sx), (float(origin[0]) - sz, float(origin[1]), float(origin[2]))


def _box(mask: np.ndarray) -> tuple[slice, ...]:
    """The mask's bounding box, one voxel of margin in-plane (clipped to the volume)."""
    idx = np.nonzero(mask)
    return tuple(slice(max(0, int(i.min()) - (a > 0)), min(s, int(i.max()) + 1 + (a > 0)))
                 for a, (i, s) in enumerate(zip(idx, mask.shape, strict=True)))


def raw_surfaces(
    labels: np.ndarray, *, spacing: Sequence[float], origin: Sequence[float],
    method: str = "contours", interpolate_slices: bool = False,
    ids: Sequence[int] | str | None = None, chunks: Sequence[Sequence[int]] | None = None,
) -> tuple[dict[int, tuple], list[float], list[float], dict[int, int]]:
    """Raw surfaces of an in-memory labels volume by either method, with or without slice interpolation.

    ``ids``: the labels to surface (default every label >= 1), or ``"objects"``
    (every label >= 2; label 1 when it is the only one). ``chunks`` (block
    sizes per axis, as :func:`.marching.block_regions` takes them) applies to
    marching cubes on the input grid only.

    Returns
    -------
    surfaces : ``{label: (verts, faces, normals, voxel_euler)}`` in index space of the grid below
    spacing, origin : that grid's, mm ``(z, y, x)``
    input_euler : ``{label: 6-connected voxel Euler number}`` of the input labels, to compare
        with the surface's (interpolation between slices may link or part objects)
    """
    labels = np.asarray(labels)
    input_euler = {}
    if isinstance(ids, str):  # "objects"
        present = [int(v) for v in np.unique(labels) if v >= 1]
        ids = [v for v in present if v >= 2] or present
    if method == "contours" or interpolate_slices:
        present = [int(v) for v in np.unique(labels) if v >= 1]
        for lab in (present if ids is None else ids):
            input_euler[int(lab)] = marching.voxel_euler8(np.pad(labels == lab, 1)) // 8
    if interpolate_slices:
        labels, spacing, origin = slices.interpolate_labels(labels, spacing=spacing, origin=origin,
                                                            ids=ids)
    if method == "contours":
        surfaces, spacing, origin = contour_surfaces(labels, spacing=spacing, origin=origin, ids=ids)
    elif method == "marching-cubes":
        wanted = None if ids is None else list(ids)
        if chunks is None or interpolate_slices:
            chunks = tuple((int(s),) for s in labels.shape)
        results = [marching.extract_block(labels[reg], pad=pad, offset=off, labels=wanted)
                   for reg, pad, off in marching.block_regions(labels.shape, chunks)]
        surfaces = marching.merge_block_results(results, labels=wanted)
    else:
        raise ValueError(f"method = {method!r}: pick one of marching-cubes, contours")
    return surfaces, [float(s) for s in spacing], [float(o) for o in origin], input_euler


def stored_raw_surfaces(source: str, **kwargs):
    """:func:`raw_surfaces` of a whole stored labels array (a zarr array's path), read in this task."""
    import zarr

    return raw_surfaces(zarr.open_array(source, mode="r")[...], **kwargs)
