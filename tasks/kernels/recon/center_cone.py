"""The central ray's detector column of a fan- or cone-beam scan, from the sharpest trial slices (see :mod:`.center`)."""

from __future__ import annotations

import numpy as np

from .center import (
    PAIR_WARN_PX,
    CenterResult,
    _agreement,
    _full_turn,
    find_center_pair,
    opposite_views,
)
from .center_vo import _parabola_vertex

#: a fan or cone scan's opposite views start the sharpness search, which then spans this far (px)
#: either side
CONE_PAIR_REACH = 8.0
#: a sharpness peak is clear when the sharpness falls at least this much 2 px either side
#: (about 0.5 on the test phantoms' full scans, 0.01 on a short scan, where it still peaks right)
SHARP_MIN_FALL = 0.05


def find_center_cone(
    projections: np.ndarray,
    theta: np.ndarray,
    *,
    r_src: float,
    r_det: float,
    center_row: float | None = None,
    beam: str = "cone",
    start: float | None = None,
    stop: float | None = None,
    step: float = 0.25,
    size: int = 128,
) -> CenterResult:
    """The detector column of a cone- or fan-beam scan's central ray, from the sharpest trial slices.

    Trial slices are reconstructed at trial centres (the central slice
    ``z = 0`` by :func:`.fbp.fdk` in cone beam, which only the rows next to
    ``center_row`` see; each row by :func:`.fbp.fbp_fan` in fan beam), and
    their sharpness, the gradient energy ``sum |grad f|^2``, is maximised (as
    CIL's ``image_sharpness``): a wrong centre doubles and blurs every edge.
    Coarse (``size / 2`` pixels, 25 trials over the range), then fine
    (``size`` pixels, ``step``), then a parabola through the three best. On a
    360-degree scan without a range, the central row's opposite views
    (:func:`find_center_pair`) give the start: in fan geometry the ray
    opposite column ``u`` at ``theta`` is column ``-u`` at ``theta + pi + 2
    gamma``, so they match only near the central ray, and the search spans
    :data:`CONE_PAIR_REACH` px either side.

    Parameters
    ----------
    projections : (n_angles, n_rows, n_det) ndarray
        Line integrals (after ``-log``). Cone beam: detector rows about the
        central row (at least the two either side of ``center_row``); fan
        beam: any rows, each a fan slice.
    theta : (n_angles,) ndarray
        Source angles in radians: a full scan, or a short one of 180 degrees
        plus the fan (Parker-weighted; CIL finds sharpness less reliable there).
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances in detector pixels.
    center_row : float, optional
        Cone beam: the central ray's row, in this array's row index;
        ``(n_rows - 1) / 2`` by default. Not used in fan beam.
    beam : {"cone", "fan"}
    start, stop : float, optional
        The range of trial centres; the middle quarter of the detector by
        default (or the pair's start on a 360-degree scan).
    step : float
        The fine step, px.
    size : int
        The trial slices' width in pixels, covering the field of view at the axis.

    Returns
    -------
    CenterResult
        ``center`` (the offset is ``center - (n_det - 1) / 2``), ``method``
        ``"sharpness"``, ``per_row`` (one centre per fan slice; the central
        slice's alone in cone beam), ``depth`` (``1 - s(2 px off) / s(peak)``,
        the sharpness' fall 2 px either side of its peak, the smaller),
        ``pair`` (the opposite views' start, or None) and ``confidence``: the
        share of slices within 0.5 px of the median (0.75 for one slice),
        times 1 where the peak lies inside the range and falls by at least
        :data:`SHARP_MIN_FALL` 2 px either side, else 0.
    """
    proj = np.asarray(projections, dtype=np.float32)
    theta = np.asarray(theta, dtype=np.float64)
    if proj.ndim != 3 or theta.shape != (proj.shape[0],):
        raise ValueError(f"expected projections (n_angles, n_rows, n_det) and one angle each, got "
                         f"{proj.shape} and {theta.shape}")
    if beam not in ("cone", "fan"):
        raise ValueError(f"beam = {beam!r}: pick one of ['cone', 'fan'] (parallel beam: find_center)")
    if not 0 < step <= 1 or size < 16:
        raise ValueError(f"step = {step}, size = {size}: need a step in (0, 1] px and a size of at least 16")
    _, n_rows, n_det = proj.shape
    if beam == "cone":
        center_row = (n_rows - 1) / 2.0 if center_row is None else float(center_row)
        if not 0 <= center_row <= n_rows - 1:
            raise ValueError(f"center_row = {center_row}: the central row must lie among the {n_rows} rows "
                             "given (cone beam needs the rows about it)")
        r0 = max(0, int(np.floor(center_row)) - 1)
        slices = [(proj[:, r0 : min(n_rows, int(np.floor(center_row)) + 3), :], center_row - r0)]
        middle_row = int(round(center_row))
    else:
        slices = [(proj[:, r : r + 1, :], None) for r in range(n_rows)]
        middle_row = n_rows // 2
    pair = None
    if start is None and stop is None:
        pairs = opposite_views(theta)
        if _full_turn(theta) and pairs.size:
            i, j = pairs[0]
            pair = find_center_pair(proj[i, middle_row], proj[j, middle_row])
            start, stop = pair - CONE_PAIR_REACH, pair + CONE_PAIR_REACH
        else:
            start, stop = 0.375 * (n_det - 1), 0.625 * (n_det - 1)
    lo = max(0.0, float(start))
    hi = min(n_det - 1.0, float(stop))
    if not lo < hi:
        raise ValueError(f"start, stop = {start}, {stop}: need start < stop within [0, {n_det - 1}]")
    found = [_sharpest(rows, theta, c_row, r_src=r_src, r_det=r_det, lo=lo, hi=hi, step=step, size=size)
             for rows, c_row in slices]
    per_row = np.array([f[0] for f in found])
    fall = float(np.median([f[1] for f in found]))
    center = float(np.median(per_row))
    agree = _agreement(per_row, center)
    peak = float(np.clip(fall / SHARP_MIN_FALL, 0.0, 1.0))
    notes = []
    if peak < 1:
        short = "" if _full_turn(theta) else "; on a short scan the sharpness varies little with the centre"
        notes.append(f"the sharpest slice is no clear peak inside [{lo:.1f}, {hi:.1f}] (its sharpness falls "
                     f"{fall:.1%} 2 px away, under {SHARP_MIN_FALL:.0%}{short})")
    spread = float(per_row.max() - per_row.min())
    if spread > PAIR_WARN_PX:
        notes.append(f"the slices' centres spread over {spread:.1f} px")
    return CenterResult(center=center, method="sharpness", confidence=agree * peak,
                        per_row=tuple(float(c) for c in per_row),
                        rows=(middle_row,) if beam == "cone" else tuple(range(n_rows)), spread=spread,
                        depth=fall, pair=pair, warning="; ".join(notes) or None)


def _sharpest(rows, theta, center_row, *, r_src, r_det, lo, hi, step, size) -> tuple[float, float]:
    """The centre of the sharpest trial slice in [lo, hi], and the sharpness' fall 2 px off (0 at an end)."""
    from .fbp import fbp_fan, fdk

    n_det = rows.shape[-1]
    mag = (r_src + r_det) / r_src

    def sharpness(center: float, width: int) -> float:
        pixel = n_det / (mag * width)  # the field of view at the axis
        try:
            if center_row is None:
                image = fbp_fan(rows, theta, r_src=r_src, r_det=r_det, shape=(width, width), pixel=pixel,
                                center=center)[0]
            else:
                image = fdk(rows, theta, r_src=r_src, r_det=r_det, shape=(1, width, width), pixel=pixel,
                            center=center, center_row=center_row)[0]
        except ValueError:  # a short scan that this centre leaves some rays unmeasured
            return -np.inf
        gy, gx = np.gradient(image.astype(np.float64))
        return float((gx**2 + gy**2).sum())

    coarse = max((hi - lo) / 24.0, step)
    trials = np.arange(lo, hi + 1e-9, coarse)
    score = np.array([sharpness(c, max(32, size // 2)) for c in trials])
    at_end = int(np.argmax(score)) in (0, trials.size - 1)
    best = float(trials[int(np.argmax(score))])
    reach = max(2 * coarse, 2.0 + step)
    trials = np.arange(best - reach, best + reach + 1e-9, step)
    trials = trials[(trials >= lo) & (trials <= hi)]
    score = np.array([sharpness(c, size) for c in trials])
    k = int(np.argmax(score))
    center = float(trials[k])
    if 0 < k < trials.size - 1 and np.all(np.isfinite(score[k - 1 : k + 2])):
        center += _parabola_vertex(-score[k - 1 : k + 2]) * step
    near = np.abs(np.abs(trials - trials[k]) - 2.0) < 0.5 * step
    if at_end or not near.any() or 0 in (k, trials.size - 1) or not score[k] > 0:
        return center, 0.0
    sides = [score[near & (trials < trials[k])], score[near & (trials > trials[k])]]
    if any(side.size == 0 for side in sides):
        return center, 0.0
    return center, float(1.0 - max(side.max() for side in sides) / score[k])
