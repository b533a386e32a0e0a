"""Analytic shapes with known surfaces, and how far a mesh is from one.

A shape is a small dict in world coordinates (mm, ``(x, y, z)`` order)::

    {"shape": "sphere", "center": [x, y, z], "radius": r}
    {"shape": "torus", "center": [...], "major": R, "minor": r, "axis": "z"}
    {"shape": "box", "min": [x0, y0, z0], "max": [x1, y1, z1]}
    {"shape": "tube", "center": [...], "axis": "z", "length": h, "outer": ro, "inner": ri}

(``inner = 0`` is a solid cylinder; the tube is centred on ``center`` along
``axis``.) :func:`shape_distance` gives the unsigned distance of points to the
shape's surface, :func:`shape_volume` and :func:`shape_area` its exact volume
and area.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

SHAPES = ("sphere", "torus", "box", "tube")
_AXIS = {"x": 0, "y": 1, "z": 2}


def _axial(points: np.ndarray, shape: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(along the axis, distance from the axis) for each point."""
    p = np.asarray(points, float) - np.asarray(shape["center"], float)
    a = _AXIS[shape.get("axis", "z")]
    rest = [i for i in range(3) if i != a]
    return p[:, a], np.hypot(p[:, rest[0]], p[:, rest[1]])


def shape_distance(points: np.ndarray, shape: Mapping[str, Any]) -> np.ndarray:
    """Unsigned distance of ``points (N, 3)`` (mm) to the shape's surface, mm, ``(N,)``."""
    kind = shape["shape"]
    p = np.asarray(points, float)
    if kind == "sphere":
        return np.abs(np.linalg.norm(p - np.asarray(shape["center"], float), axis=1) - float(shape["radius"]))
    if kind == "torus":
        h, rho = _axial(p, shape)
        return np.abs(np.hypot(rho - float(shape["major"]), h) - float(shape["minor"]))
    if kind == "box":
        lo, hi = np.asarray(shape["min"], float), np.asarray(shape["max"], float)
        c, half = (lo + hi) / 2, (hi - lo) / 2
        q = np.abs(p - c) - half
        outside = np.linalg.norm(np.maximum(q, 0), axis=1)
        inside = np.minimum(q.max(axis=1), 0)
        return np.abs(outside + inside)
    if kind == "tube":
        h, rho = _axial(p, shape)
        ro, ri, hl = float(shape["outer"]), float(shape.get("inner", 0.0)), float(shape["length"]) / 2
        # 2-D signed distance in (radial, axial) to the rectangle [ri, ro] x [-hl, hl]
        cr, hr = (ro + ri) / 2, (ro - ri) / 2
        q = np.stack([np.abs(rho - cr) - hr, np.abs(h) - hl], axis=1)
        if ri <= 0:
            q[:, 0] = rho - ro
        outside = np.linalg.norm(np.maximum(q, 0), axis=1)
        inside = np.minimum(q.max(axis=1), 0)
        return np.abs(outside + inside)
    raise ValueError(f"unknown shape {kind!r}; known: {', '.join(SHAPES)}")


def shape_volume(shape: Mapping[str, Any]) -> float:
    """Exact volume, mm³."""
    kind = shape["shape"]
    if kind == "sphere":
        return 4.0 / 3.0 * np.pi * float(shape["radius"]) ** 3
    if kind == "torus":
        return 2.0 * np.pi**2 * float(shape["major"]) * float(shape["minor"]) ** 2
    if kind == "box":
        return float(np.prod(np.asarray(shape["max"], float) - np.asarray(shape["min"], float)))
    if kind == "tube":
        ro, ri = float(shape["outer"]), float(shape.get("inner", 0.0))
        return np.pi * (ro**2 - ri**2) * float(shape["length"])
    raise ValueError(f"unknown shape {kind!r}; known: {', '.join(SHAPES)}")


def shape_area(shape: Mapping[str, Any]) -> float:
    """Exact surface area, mm²."""
    kind = shape["shape"]
    if kind == "sphere":
        return 4.0 * np.pi * float(shape["radius"]) ** 2
    if kind == "torus":
        return 4.0 * np.pi**2 * float(shape["major"]) * float(shape["minor"])
    if kind == "box":
        a, b, c = np.asarray(shape["max"], float) - np.asarray(shape["min"], float)
        return float(2 * (a * b + b * c + c * a))
    if kind == "tube":
        ro, ri, h = float(shape["outer"]), float(shape.get("inner", 0.0)), float(shape["length"])
        return 2 * np.pi * (ro + ri) * h + 2 * np.pi * (ro**2 - ri**2)
    raise ValueError(f"unknown shape {kind!r}; known: {', '.join(SHAPES)}")


def surface_samples(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertices, face centroids and edge midpoints: ``(V + 4F, 3)`` points on the mesh."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return np.concatenate([verts, (a + b + c) / 3, (a + b) / 2, (b + c) / 2, (c + a) / 2])


def truth_errors(verts: np.ndarray, faces: np.ndarray, shape: Mapping[str, Any],
                 *, volume: float, area: float) -> dict[str, float]:
    """Distance to the true surface (mean, max; mm) and relative volume and area errors."""
    d = shape_distance(surface_samples(verts, faces), shape)
    tv, ta = shape_volume(shape), shape_area(shape)
    return {
        "truth_distance_mean_mm": float(d.mean()),
        "truth_distance_max_mm": float(d.max()),
        "volume_error": float(volume / tv - 1.0),
        "area_error": float(area / ta - 1.0),
        "truth_volume_mm3": float(tv),
        "truth_area_mm2": float(ta),
    }
