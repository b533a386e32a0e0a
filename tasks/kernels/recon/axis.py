"""Where the rotation axis lies: the centre a reconstruction uses, how it was found, and half acquisition.

:func:`locate` decides, from what the user asked (a column, ``"auto"``, or
nothing: the scan's own), the detector column of the rotation axis (of the
central ray in fan and cone beam) and whether the scan is a 360 deg half
acquisition (the axis near one edge of the detector, each view seeing a
little more than half the object; :mod:`.halfacq`):

* ``"auto"``, parallel beam: a 360 deg scan whose first and mirrored second
  half turns match at an overlap of at most half the detector
  (:func:`.halfacq.find_overlap`, Vo et al. 2021) is a half acquisition with
  that centre; any other scan takes Vo's Fourier method on several detector
  rows, cross-checked with the 0/180 deg pair (:func:`.center.find_center`).
* ``"auto"``, fan and cone beam: the sharpest of trial FDK central slices
  (:func:`.center_cone.find_center_cone`).
* A given or recorded centre on a 360 deg scan is a half acquisition when the
  scan says so (``half_acquisition`` in its geometry) or, when it says
  nothing, when the axis lies within a quarter of the detector's width of an
  edge (:func:`.halfacq.axis_side`): there the plain full-scan
  reconstruction would see less than half the object.

Detector rows are read through a callable, so that the stage reads only the
few rows it needs from a chunked array.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from . import center as centre
from . import center_cone, halfacq
from .backproject import scan_arc
from .fbp import FULL_SCAN_TOLERANCE

#: detector rows that the automatic centre looks at, at most (spread over the middle 80 %)
ROWS = 7
#: rows of a half acquisition's overlap search (each row's own match; their median is taken)
OVERLAP_ROWS = 3
#: a half acquisition's match below this confidence is not taken (:class:`.halfacq.Overlap`)
OVERLAP_CONFIDENCE = 0.5

#: a found centre of lower confidence than this is said in the run's summary, with the way to check it
CONFIDENCE_FLOOR = 0.5

ReadRows = Callable[[Sequence[int]], np.ndarray]


@dataclass(frozen=True)
class Axis:
    """The rotation axis a reconstruction uses."""

    center: float
    """Detector column (``(n_det - 1) / 2`` geometric), of the central ray in fan and cone beam."""
    mode: str
    """``"auto"``, ``"given"`` (the workflow's column) or ``"scan"`` (the scan's record)."""
    method: str
    """How it was found: ``"vo"``, ``"vo+pair"``, ``"pair"``, ``"overlap-360"``, ``"sharpness"``,
    or ``"given"`` / ``"scan"``."""
    confidence: float | None = None
    """In [0, 1] for a found centre (see :class:`.center.CenterResult`), None for a given one."""
    half_acquisition: str | None = None
    """``"left"`` or ``"right"``: the edge a half acquisition's axis is near; None for other scans."""
    warning: str | None = None
    """Why the centre may be wrong, for the run's summary."""
    details: dict = field(default_factory=dict)

    def record(self) -> dict:
        """The fields a reconstruction stores and shows (JSON-ready)."""
        out = {"center_col": float(self.center), "center_mode": self.mode, "center_method": self.method}
        if self.confidence is not None:
            out["center_confidence"] = round(float(self.confidence), 3)
        if self.half_acquisition:
            out["half_acquisition"] = self.half_acquisition
        out.update(self.details)
        return out


def sample_rows(n_rows: int, *, center_row: float, count: int = ROWS) -> list[int]:
    """Up to ``count`` detector rows spread over the middle 80 % of the detector, the central row among them.

    >>> sample_rows(16, center_row=7.5, count=5)
    [2, 4, 8, 10, 14]
    >>> sample_rows(2, center_row=0.5)
    [0, 1]
    """
    if n_rows <= count:
        return list(range(n_rows))
    rows = np.rint(np.linspace(0.1 * (n_rows - 1), 0.9 * (n_rows - 1), count)).astype(int)
    middle = int(np.clip(round(center_row), 0, n_rows - 1))
    rows[np.argmin(np.abs(rows - middle))] = middle  # the nearest sample moves onto the central row
    return sorted(set(rows.tolist()))


def is_full_scan(theta: np.ndarray) -> bool:
    """Whether the angles cover a whole turn (to :data:`.fbp.FULL_SCAN_TOLERANCE`)."""
    return bool(np.size(theta) > 2 and scan_arc(np.asarray(theta, float)) >= 2 * np.pi - FULL_SCAN_TOLERANCE)


def half_acquisition_side(n_det: int, center: float, theta: np.ndarray, *, recorded: bool | None) -> str | None:
    """The edge a half acquisition's axis is near, or None when the scan is not one.

    ``recorded`` is the scan's own word (NXtomo's ``half_acquisition``), None when it says nothing.
    A scan recorded as a half acquisition whose axis is not near an edge raises ``ValueError``.
    """
    if recorded is False or not is_full_scan(theta):
        if recorded and not is_full_scan(theta):
            raise ValueError(f"the scan is recorded as a half acquisition but its angles cover "
                             f"{np.degrees(scan_arc(np.asarray(theta, float))):.1f} deg; a half acquisition "
                             "is a 360 deg scan")
        return None
    try:
        side, _ = halfacq.axis_side(n_det, center)
    except ValueError:
        if recorded:
            raise
        return None
    return side


def locate(read_rows: ReadRows, theta: np.ndarray, **kw) -> Axis:
    """The rotation axis of a scan (:func:`find_axis`), with a warning when a found centre is in doubt.

    A centre found with a confidence under :data:`CONFIDENCE_FLOOR` says so, and how to check it,
    even where the finder itself raised no doubt.
    """
    found = find_axis(read_rows, theta, **kw)
    if found.confidence is None or found.confidence >= CONFIDENCE_FLOOR:
        return found
    doubt = (f"confidence {found.confidence:.2f} (under {CONFIDENCE_FLOOR}) in the centre {found.center:.2f} "
             f"({found.method}): check it with 'ctflow preview WORKFLOW STAGE -o centre.png', or give center")
    return replace(found, warning=f"{found.warning}; {doubt}" if found.warning else doubt)


def find_axis(read_rows: ReadRows, theta: np.ndarray, *, beam: str, n_rows: int, n_det: int, center_row: float,
              requested: float | str | None, scan_center: float | None, scan_half: bool | None = None,
              r_src: float = 0.0, r_det: float = 0.0) -> Axis:
    """The rotation axis of a scan: see the module docstring.

    Parameters
    ----------
    read_rows : callable
        ``read_rows(rows) -> (n_angles, len(rows), n_det)`` line integrals of those detector rows.
    theta : (n_angles,) ndarray
        Angles in radians, increasing.
    beam : {"parallel", "fan", "cone"}
    n_rows, n_det : int
        Detector rows and columns.
    center_row : float
        The central ray's row.
    requested : float, "auto" or None
        The workflow's ``center``.
    scan_center : float or None
        The scan's recorded column; ``(n_det - 1) / 2`` when None.
    scan_half : bool or None
        The scan's ``half_acquisition`` record.
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels (fan and cone beam).

    Returns
    -------
    Axis
    """
    theta = np.asarray(theta, dtype=np.float64)
    if requested != "auto":
        mode = "scan" if requested is None else "given"
        c = float((n_det - 1) / 2.0 if scan_center is None else scan_center) if requested is None else float(requested)
        side = half_acquisition_side(n_det, c, theta, recorded=scan_half) if np.isfinite(c) else None
        return Axis(c, mode, mode, half_acquisition=side)
    if beam == "parallel":
        if is_full_scan(theta) and scan_half is not False:
            found = _overlap_360(read_rows, theta, n_rows=n_rows, center_row=center_row)
            if found is not None:
                return found
        rows = sample_rows(n_rows, center_row=center_row)
        res = centre.find_center(read_rows(rows), theta)
        side = half_acquisition_side(n_det, res.center, theta, recorded=scan_half)
        return Axis(res.center, "auto", res.method, res.confidence, side, res.warning,
                    {"center_rows": [int(r) for r in rows], "center_per_row": [round(float(v), 3) for v in res.per_row],
                     "center_spread": round(float(res.spread), 3),
                     **({"center_pair": round(float(res.pair), 3)} if res.pair is not None else {})})
    if beam == "cone":  # the central slice: the rows either side of the central ray
        first = int(np.clip(np.floor(center_row) - 1, 0, max(0, n_rows - 4)))
        rows = list(range(first, min(n_rows, first + 4)))
    else:
        rows = sample_rows(n_rows, center_row=center_row, count=3)
    res = center_cone.find_center_cone(read_rows(rows), theta, r_src=r_src, r_det=r_det,
                                  center_row=float(center_row - rows[0]) if beam == "cone" else None,
                                  beam=beam)
    side = half_acquisition_side(n_det, res.center, theta, recorded=scan_half)
    return Axis(res.center, "auto", res.method, res.confidence, side, res.warning,
                {"center_rows": [int(r) for r in rows]})


def _overlap_360(read_rows: ReadRows, theta: np.ndarray, *, n_rows: int, center_row: float) -> Axis | None:
    """A half acquisition's axis from the overlap of its half turns, or None when the scan is not one."""
    rows = sample_rows(n_rows, center_row=center_row, count=OVERLAP_ROWS)
    sinos = np.asarray(read_rows(rows), dtype=np.float32)
    found = []
    for k in range(sinos.shape[1]):
        try:
            found.append(halfacq.find_overlap(sinos[:, k], theta))
        except ValueError:
            continue
    good = [f for f in found if f.confidence >= OVERLAP_CONFIDENCE]
    if not good or 2 * len(good) < len(found):
        return None
    sides = {f.side for f in good}
    if len(sides) > 1:
        return None
    centres = np.array([f.center for f in good])
    c = float(np.median(centres))
    spread = float(centres.max() - centres.min())
    conf = float(np.median([f.confidence for f in good])) * (len(good) / len(found))
    warning = (f"the half turns' overlap gives centres {spread:.2f} px apart over rows {rows}"
               if spread > 1.0 else None)
    return Axis(c, "auto", "overlap-360", conf, good[0].side, warning,
                {"center_rows": [int(r) for r in rows], "center_per_row": [round(float(v), 3) for v in centres],
                 "center_spread": round(spread, 3), "overlap": round(float(np.median([f.overlap for f in good])), 3)})
