"""Smoothing, cleaning, decimation and Hausdorff distances, through pymeshlab.

pymeshlab imports on a headless machine even when its meshing filters could
not load (they need ``libOpenGL.so.0``); :func:`require_pymeshlab` checks that
the filters used here exist and says how to fix it when they do not.

Every function takes and returns plain ``verts (V, 3)`` float64 and
``faces (F, 3)`` int64 arrays, in any length unit.
"""

from __future__ import annotations

import functools
import threading
from functools import lru_cache

import numpy as np

FILTERS = (
    "meshing_decimation_quadric_edge_collapse",
    "apply_coord_taubin_smoothing",
    "apply_coord_laplacian_smoothing",
    "apply_coord_two_steps_smoothing",
    "get_topological_measures",
    "get_hausdorff_distance",
    "meshing_remove_duplicate_vertices",
    "meshing_remove_null_faces",
    "meshing_remove_unreferenced_vertices",
)

INSTALL_HINT = (
    "install the Debian packages libgl1 libopengl0 libglib2.0-0 "
    "(`make install` does so as root), or `pip install pymeshlab`"
)


class MeshlabMissing(RuntimeError):
    """pymeshlab or one of its filters is not available."""


#: pymeshlab is not thread-safe (two threads in its filters crash the process):
#: every call into it holds this lock
_MESHLAB_LOCK = threading.RLock()


def _one_at_a_time(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with _MESHLAB_LOCK:
            return fn(*args, **kwargs)

    return wrapper


@lru_cache(maxsize=1)
@_one_at_a_time
def missing_filters() -> tuple[str, ...]:
    """The filters of :data:`FILTERS` that this pymeshlab lacks (all of them without pymeshlab)."""
    try:
        pymeshlab = _pymeshlab()
    except ImportError:
        return FILTERS
    ms = pymeshlab.MeshSet()
    return tuple(f for f in FILTERS if not hasattr(ms, f))


def require_pymeshlab() -> None:
    """Raise :class:`MeshlabMissing`, saying how to fix it, if a needed filter is missing."""
    missing = missing_filters()
    if missing:
        raise MeshlabMissing(
            f"pymeshlab lacks the filters {', '.join(missing)} (its plugins need libOpenGL.so.0): "
            + INSTALL_HINT
        )


def _pymeshlab():
    """pymeshlab, its faulty exit handlers skipped at the process's end (see ctflow._native)."""
    from ctflow._native import skip_exit_handlers_of

    skip_exit_handlers_of("pymeshlab")
    import pymeshlab

    return pymeshlab


def _meshset(verts: np.ndarray, faces: np.ndarray):
    pymeshlab = _pymeshlab()

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.ascontiguousarray(verts, dtype=np.float64),
                               np.ascontiguousarray(faces, dtype=np.int32)))
    return ms


def _out(ms) -> tuple[np.ndarray, np.ndarray]:
    # copies: the matrices may view memory that the MeshSet owns and frees
    m = ms.current_mesh()
    return (np.array(m.vertex_matrix(), dtype=np.float64, copy=True),
            np.array(m.face_matrix(), dtype=np.int64, copy=True))


@_one_at_a_time
def smooth(
    verts: np.ndarray,
    faces: np.ndarray,
    *,
    method: str = "taubin",
    iterations: int = 20,
    lambda_: float = 0.5,
    mu: float = -0.51,
    feature_angle: float = 60.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Move the vertices; the connectivity is unchanged.

    Parameters
    ----------
    verts : (V, 3) float
    faces : (F, 3) int
    method : {"taubin", "laplacian", "feature-preserving", "none"}
        ``taubin``: alternating shrink (``lambda_``) and inflate (``mu``) steps,
        a low-pass filter that keeps the volume; ``laplacian``: uniform
        umbrella steps, which shrink; ``feature-preserving``: two-step
        smoothing (face normals are averaged only with neighbours within
        ``feature_angle / 2`` degrees -- marching cubes bevels an edge into two
        bends of half its angle -- then vertices are fitted to the normals),
        which keeps edges sharper than ``feature_angle`` and flat faces flat.
    iterations : int
        Smoothing steps (Taubin: shrink/inflate pairs; two-step: outer rounds).
    lambda_, mu : float
        Taubin's factors; the defaults give a pass-band of ``1/λ + 1/μ ≈ 0.04``,
        gentler than MeshLab's ``-0.53``, which inflates the flat caps that a
        voxelised sphere has at its poles by up to 0.15 voxel.
    feature_angle : float
        Degrees, for ``feature-preserving``.

    Returns
    -------
    verts : (V, 3) float64
    faces : (F, 3) int64
    """
    if method == "none" or iterations == 0:
        return np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    require_pymeshlab()
    ms = _meshset(verts, faces)
    if method == "taubin":
        ms.apply_coord_taubin_smoothing(lambda_=float(lambda_), mu=float(mu), stepsmoothnum=int(iterations))
    elif method == "laplacian":
        ms.apply_coord_laplacian_smoothing(stepsmoothnum=int(iterations), cotangentweight=False)
    elif method == "feature-preserving":
        # marching cubes bevels an edge of angle θ into two bends of about θ/2
        # (a 90° cube edge becomes two 45° bends), so neighbouring face normals
        # are averaged only within half the feature angle
        ms.apply_coord_two_steps_smoothing(stepsmoothnum=int(iterations), normalthr=float(feature_angle) / 2,
                                           stepnormalnum=20, stepfitnum=20)
    else:
        raise ValueError(f"smoothing method {method!r}: pick one of taubin, laplacian, feature-preserving, none")
    v, f = _out(ms)
    if len(f) != len(faces):  # pragma: no cover - the filters only move vertices
        raise RuntimeError(f"{method} smoothing changed the face count from {len(faces)} to {len(f)}")
    return v, f


@_one_at_a_time
def clean(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove duplicate vertices, zero-area faces and unreferenced vertices (these open holes when decimating)."""
    require_pymeshlab()
    ms = _meshset(verts, faces)
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    return _out(ms)


@_one_at_a_time
def decimate(
    verts: np.ndarray, faces: np.ndarray, *, fraction: float = 0.7, euler: int = 2,
    planar: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge collapse that removes ``fraction`` of the vertices, keeping topology and boundaries.

    Parameters
    ----------
    verts : (V, 3) float
    faces : (F, 3) int
        A closed triangle mesh (cleaned: see :func:`clean`).
    fraction : float
        Fraction of the vertices to remove, in ``[0, 1)``.
    euler : int
        Euler characteristic of the whole mesh: a closed mesh with ``V``
        vertices has ``2 (V - euler)`` faces, which turns the vertex target into
        the face target that the filter takes.
    planar : bool
        Add MeshLab's planar quadric term (better triangles on flat faces).

    Returns
    -------
    verts : (V', 3) float64
    faces : (F', 3) int64
    """
    if fraction <= 0:
        return np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    require_pymeshlab()
    ms = _meshset(verts, faces)
    target_v = max(int(round((1.0 - fraction) * len(verts))), 4)
    target_f = max(2 * (target_v - int(euler)), 4)
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_f), qualitythr=0.3, preserveboundary=True, boundaryweight=1.0,
        preservenormal=True, preservetopology=True, optimalplacement=True, planarquadric=bool(planar),
        autoclean=True,
    )
    ms.meshing_remove_unreferenced_vertices()
    return _out(ms)


@_one_at_a_time
def hausdorff(
    verts_a: np.ndarray, faces_a: np.ndarray, verts_b: np.ndarray, faces_b: np.ndarray,
) -> dict[str, float]:
    """Symmetric Hausdorff distance between two surfaces, sampled at vertices and faces.

    Returns
    -------
    dict
        ``mean`` (mean of the two one-sided means), ``max`` (the larger one-sided
        maximum) and ``rms``, in the vertices' unit.
    """
    require_pymeshlab()
    pymeshlab = _pymeshlab()

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.ascontiguousarray(verts_a, np.float64), np.ascontiguousarray(faces_a, np.int32)))
    ms.add_mesh(pymeshlab.Mesh(np.ascontiguousarray(verts_b, np.float64), np.ascontiguousarray(faces_b, np.int32)))
    n = int(max(len(verts_a), len(verts_b)) * 2)
    ab = ms.get_hausdorff_distance(sampledmesh=0, targetmesh=1, samplevert=True, sampleface=True, samplenum=n)
    ba = ms.get_hausdorff_distance(sampledmesh=1, targetmesh=0, samplevert=True, sampleface=True, samplenum=n)
    return {
        "mean": float((ab["mean"] + ba["mean"]) / 2),
        "max": float(max(ab["max"], ba["max"])),
        "rms": float(np.sqrt((ab["RMS"] ** 2 + ba["RMS"] ** 2) / 2)),
    }
