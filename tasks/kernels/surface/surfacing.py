"""One label's surface from its marching-cubes mesh: checked, smoothed, cleaned, decimated and measured.

After each step the surface is checked (:mod:`.topology`): watertight,
manifold, oriented outward, its Euler characteristic that of the voxel object,
its genus and orientation per component unchanged; a failed check is a
:class:`SurfaceCheckError` naming the label and the step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ctflow.errors import StageError

from . import shapes as shapes
from . import smoothing as meshlab
from . import topology

__all__ = ["SurfaceCheckError", "check_surface", "finish_surface", "to_world"]


class SurfaceCheckError(StageError):
    """A surface failed a check (watertight, manifold, oriented, topology)."""


def to_world(verts: np.ndarray, faces: np.ndarray, normals: np.ndarray,
              spacing: Sequence[float], origin: Sequence[float]):
    """Voxel indices (iz, iy, ix) to mm (x, y, z); the axis swap mirrors, so the winding is reversed."""
    sp = np.asarray(spacing, float)[::-1]
    org = np.asarray(origin, float)[::-1]
    return org + verts[:, ::-1] * sp, faces[:, ::-1].copy(), normals[:, ::-1] / sp


def check_surface(label: int, step: str, verts, faces, *, raw: topology.Topology | None = None,
           normals=None, voxel_euler: int | None = None, expect_genus: int | None = None):
    t = topology.check_topology(verts, faces)
    where = f"label {label}, after {step}"
    if not t.ok:
        raise SurfaceCheckError(f"surface of {where}: " + "; ".join(t.problems))
    if normals is not None:
        _, flab = topology.face_components(len(verts), faces)
        for c in range(t.components):
            frac = topology.outward_fraction(verts, faces[flab == c], normals)
            if frac < 0.5:
                raise SurfaceCheckError(f"surface of {where}: component {c} faces inward "
                                        f"({frac:.0%} of its area faces outward)")
    if voxel_euler is not None and sum(t.euler) != 2 * voxel_euler:
        raise SurfaceCheckError(
            f"surface of {where}: Euler characteristic {sum(t.euler)} but the voxel object's "
            f"(6-connected) Euler number is {voxel_euler}, so it should be {2 * voxel_euler}")
    if raw is not None:
        if sorted(t.genus) != sorted(raw.genus):
            raise SurfaceCheckError(f"surface of {where}: genus per component {sorted(t.genus)} "
                                    f"changed from {sorted(raw.genus)}")
        if sorted(np.sign(t.volumes)) != sorted(np.sign(raw.volumes)):
            raise SurfaceCheckError(f"surface of {where}: a component turned inside out")
    if expect_genus is not None and sum(t.genus) != expect_genus:
        raise SurfaceCheckError(f"surface of {where}: genus {sum(t.genus)} (per component "
                                f"{t.genus}), expected {expect_genus}")
    return t


def finish_surface(
    label: int,
    verts: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    voxel_euler: int,
    *,
    spacing: Sequence[float],
    origin: Sequence[float],
    smoothing: Any,
    feature_angle: float,
    decimate: float,
    expect_genus: int | None = None,
    truth: Mapping[str, Any] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Check, smooth, clean, decimate and measure one label's welded surface.

    Parameters
    ----------
    label : int
    verts : (V, 3) float
        Raw marching-cubes vertices, voxel indices ``(iz, iy, ix)``.
    faces : (F, 3) int
        Outward in index space.
    normals : (V, 3) float
        Outward normals from the voxels (see :func:`.mcubes.march_label`), index space.
    voxel_euler : int
        Euler number of the label's 6-connected voxel object.
    spacing, origin : (3,) floats
        mm, array-axis order ``(z, y, x)``.
    smoothing : the stage's ``Smoothing`` (``method``, ``iterations``, ``lambda_``, ``mu``)
    feature_angle : degrees, for ``method = "feature-preserving"``
    decimate : fraction of the vertices removed (0: none)
    expect_genus : the label's genus, when it is known
    truth : the label's analytic shape (:mod:`.mesh`), for its errors

    Returns
    -------
    points : (V', 3) float64
        mm, ``(x, y, z)``.
    faces : (F', 3) int64
    report : dict
        The sidecar entry of this label.
    """
    v, f, n = to_world(verts, faces, normals, spacing, origin)
    raw_t = check_surface(label, "marching cubes", v, f, normals=n, voxel_euler=voxel_euler,
                   expect_genus=expect_genus)
    raw_v, raw_f = v, f
    report: dict[str, Any] = {
        "vertices_raw": int(len(v)), "faces_raw": int(len(f)),
        "volume_raw_mm3": topology.signed_volume(v, f), "area_raw_mm2": topology.surface_area(v, f),
        "voxel_euler": int(voxel_euler),
    }
    v, f = meshlab.smooth(v, f, method=smoothing.method, iterations=smoothing.iterations,
                          lambda_=smoothing.lambda_, mu=smoothing.mu, feature_angle=feature_angle)
    check_surface(label, f"{smoothing.method} smoothing", v, f, raw=raw_t, expect_genus=expect_genus)
    if decimate > 0:
        v, f = meshlab.clean(v, f)
        check_surface(label, "cleaning", v, f, raw=raw_t, expect_genus=expect_genus)
        n_before = len(v)
        v, f = meshlab.decimate(v, f, fraction=decimate, euler=sum(raw_t.euler),
                                planar=smoothing.method == "feature-preserving")
        report["decimated_fraction"] = float(1 - len(v) / n_before)
    final = check_surface(label, "decimation" if decimate > 0 else "smoothing", v, f, raw=raw_t,
                   expect_genus=expect_genus)
    h = meshlab.hausdorff(v, f, raw_v, raw_f)
    report.update({
        "vertices": int(len(v)), "faces": int(len(f)),
        "volume_mm3": topology.signed_volume(v, f), "area_mm2": topology.surface_area(v, f),
        "components": final.components, "euler": final.euler, "genus": final.genus,
        "genus_total": int(sum(final.genus)),
        "watertight": final.watertight, "manifold": final.manifold, "oriented": final.oriented,
        "outward": True,
        "hausdorff_mean_mm": h["mean"], "hausdorff_max_mm": h["max"],
    })
    if truth:
        report.update(shapes.truth_errors(v, f, truth, volume=report["volume_mm3"], area=report["area_mm2"]))
        raw_err = shapes.truth_errors(raw_v, raw_f, truth, volume=report["volume_raw_mm3"],
                                      area=report["area_raw_mm2"])
        report.update({f"raw_{k}": val for k, val in raw_err.items() if not k.startswith("truth_v")
                       and not k.startswith("truth_a")})
    return v, f, report
