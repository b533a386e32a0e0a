"""An Abaqus input deck of a hexahedral mesh that CalculiX ``ccx`` reads as it is.

meshio's writer is not accepted by ccx: it names linear hexahedra ``C3D8RH``
(unknown to ccx) and writes coordinates in ``.16e``, wider than ccx's
20-character fields. Here elements are ``C3D8`` (or ``C3D8R``), numbers are
``.12e`` (at most 19 characters with the sign), node and element numbers start
at 1, and node and element sets become ``*NSET`` and ``*ELSET`` blocks of at
most 16 entries a line. VTK's hexahedron node order is Abaqus's C3D8 order.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

ELEMENT_TYPES = ("C3D8", "C3D8R", "C3D8I")


def _id_lines(ids: np.ndarray, per_line: int = 16) -> list[str]:
    ids = np.asarray(ids, np.int64).ravel()
    return [", ".join(str(int(i)) for i in ids[k:k + per_line]) for k in range(0, len(ids), per_line)]


def set_name(name: str) -> str:
    """A set name that Abaqus and ccx accept: letters, digits, ``_`` and ``-``, starting with a letter."""
    out = "".join(ch if ch.isalnum() or ch in "_-" else "_" for ch in str(name))
    if not out or not out[0].isalpha():
        out = "S" + out
    return out[:80]


def write_inp(
    path: str | Path,
    points: np.ndarray,
    hexes: np.ndarray,
    *,
    point_sets: Mapping[str, np.ndarray] | None = None,
    cell_sets: Mapping[str, np.ndarray] | None = None,
    element_type: str = "C3D8",
    float_fmt: str = ".12e",
    heading: str = "ctflow hexmesh",
) -> Path:
    """Write an Abaqus/CalculiX deck with nodes, C3D8 elements and sets.

    Parameters
    ----------
    points : (N, 3) float, node coordinates (mm)
    hexes : (E, 8) int, zero-based node ids, VTK order
    point_sets : name -> zero-based node ids; written as ``*NSET``
    cell_sets : name -> zero-based element ids; written as ``*ELSET``
    element_type : ``C3D8`` (default), ``C3D8R`` or ``C3D8I``
    float_fmt : format of coordinates; at most 20 characters wide for ccx

    Returns
    -------
    The path written.
    """
    if element_type not in ELEMENT_TYPES:
        raise ValueError(f"element_type {element_type!r}: pick one of {', '.join(ELEMENT_TYPES)}")
    width = len(format(-1.2345678901234567e-100, float_fmt))
    if width > 20:
        raise ValueError(f"float_fmt {float_fmt!r} writes {width} characters; ccx reads at most 20")
    pts = np.asarray(points, float)
    hx = np.asarray(hexes, np.int64)
    if pts.ndim != 2 or pts.shape[1] != 3 or hx.ndim != 2 or hx.shape[1] != 8:
        raise ValueError(f"points must be (N, 3) and hexes (E, 8); got {pts.shape} and {hx.shape}")
    path = Path(path)
    lines = ["*HEADING", heading, "*NODE"]
    lines += [f"{k + 1}, {p[0]:{float_fmt}}, {p[1]:{float_fmt}}, {p[2]:{float_fmt}}" for k, p in enumerate(pts)]
    lines.append(f"*ELEMENT, TYPE={element_type}, ELSET=EALL")
    lines += [f"{e + 1}, " + ", ".join(str(int(n) + 1) for n in h) for e, h in enumerate(hx)]
    for name, ids in (point_sets or {}).items():
        ids = np.asarray(ids, np.int64)
        if ids.size:
            lines.append(f"*NSET, NSET={set_name(name)}")
            lines += _id_lines(np.unique(ids) + 1)
    for name, ids in (cell_sets or {}).items():
        ids = np.asarray(ids, np.int64)
        if ids.size:
            lines.append(f"*ELSET, ELSET={set_name(name)}")
            lines += _id_lines(np.unique(ids) + 1)
    path.write_text("\n".join(lines) + "\n")
    return path
