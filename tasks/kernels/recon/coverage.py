"""What a scan covers: its angles, its rotation axis and its field of view.

Checks of a scan against what a reconstruction needs, each raising a
``ValueError`` whose message says what was found and what would be accepted;
a stage prefixes it with the key it came from. Lengths are in detector
pixels at the detector (as in :mod:`.backproject`), angles in radians.
"""

from __future__ import annotations

import numpy as np

from .backproject import scan_arc

#: radians: an arc this much short of what a reconstruction needs still passes
#: (one view of a 1000-view scan is 0.0063 rad at pi)
ARC_TOLERANCE = 1e-3


def half_fan(n_det: int, center: float, *, r_src: float, r_det: float) -> float:
    """The fan's half angle (radians): the widest ray's angle from the central ray.

    ``0`` for parallel beam (``r_src = 0``). The ray is the one through the
    centre of the outermost column on the wider side of ``center``, as in
    Parker's weights (:func:`.fbp.fan_weights`).
    """
    if r_src <= 0:
        return 0.0
    u = max(center, n_det - 1 - center)
    return float(np.arctan(u / (r_src + r_det)))


def check_angles(theta: np.ndarray, *, min_arc: float, need: str) -> None:
    """Raise unless ``theta`` is strictly increasing and covers ``min_arc``.

    Parameters
    ----------
    theta : (n_angles,) ndarray
        Projection (source) angles in radians.
    min_arc : float
        The arc the reconstruction needs, radians (pi for parallel beam, pi
        plus the fan for a fan or cone beam short scan).
    need : str
        What needs it, for the message ("'fbp' on a fan-beam scan").

    >>> check_angles(np.linspace(0, np.pi, 180, endpoint=False), min_arc=np.pi, need="fbp")
    >>> check_angles(np.array([0.0, 0.2, 0.2]), min_arc=0.1, need="fbp")
    Traceback (most recent call last):
    ...
    ValueError: angle 2 (11.459 deg) repeats angle 1; the angles must be strictly increasing, without duplicates
    """
    theta = np.asarray(theta, dtype=float)
    if theta.ndim != 1 or theta.size < 2:
        raise ValueError(f"{theta.size} angle(s): a reconstruction needs at least two, increasing")
    if not np.all(np.isfinite(theta)):
        raise ValueError("the angles hold NaN or infinite values")
    gaps = np.diff(theta)
    if np.any(gaps == 0):
        i = int(np.argmax(gaps == 0)) + 1
        raise ValueError(f"angle {i} ({np.degrees(theta[i]):.3f} deg) repeats angle {i - 1}; "
                         "the angles must be strictly increasing, without duplicates")
    if np.any(gaps < 0):
        i = int(np.argmax(gaps < 0)) + 1
        raise ValueError(f"angle {i} ({np.degrees(theta[i]):.3f} deg) is below angle {i - 1} "
                         f"({np.degrees(theta[i - 1]):.3f} deg); the angles must be strictly increasing "
                         "(sort the projections by angle)")
    arc = scan_arc(theta)
    if arc < min_arc - ARC_TOLERANCE:
        raise ValueError(f"the angles cover {np.degrees(arc):.2f} deg; {need} needs at least "
                         f"{np.degrees(min_arc):.2f} deg (180 deg plus the fan)" if min_arc > np.pi + 1e-9 else
                         f"the angles cover {np.degrees(arc):.2f} deg; {need} needs at least 180 deg")


def check_center(center: float, n_det: int) -> None:
    """Raise unless the rotation axis' column lies on the detector, ``[0, n_det - 1]``."""
    if not np.isfinite(center) or not 0 <= center <= n_det - 1:
        raise ValueError(f"{center:g} is outside the detector: a column in [0, {n_det - 1}] "
                         f"((n_det - 1) / 2 = {(n_det - 1) / 2:g} is geometric), or 'auto' for parallel beam")


def field_of_view(n_det: int, center: float, *, r_src: float = 0.0, r_det: float = 0.0) -> float:
    """Radius about the axis (detector pixels) that every projection sees whole.

    Parameters
    ----------
    n_det : int
        Detector columns.
    center : float
        The column of the rotation axis (of the central ray in fan beam).
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances, detector pixels; 0 for
        parallel beam.

    >>> field_of_view(64, 31.5)
    32.0
    """
    u = min(center, n_det - 1 - center) + 0.5
    if r_src <= 0:
        return float(u)
    return float(r_src * np.sin(np.arctan(u / (r_src + r_det))))


def check_uniform(theta: np.ndarray, *, need: str) -> None:
    """Raise unless the angles are uniformly spaced (to 1e-3 of a step), as rebinning needs."""
    theta = np.asarray(theta, dtype=float)
    step = (theta[-1] - theta[0]) / max(1, theta.size - 1)
    worst = float(np.abs(np.diff(theta) - step).max()) if theta.size > 2 else 0.0
    if worst > 1e-3 * abs(step):
        raise ValueError(f"{need} needs uniformly spaced angles; these stray by up to {np.degrees(worst):.4f} deg "
                         f"from a step of {np.degrees(step):.4f} deg (use algorithm 'fbp')")


def check_field_of_view(shape_yx: tuple[int, int], voxel: float, fov: float) -> None:
    """Raise unless the slices' inscribed circle (radius ``max(shape) * voxel / 2``) lies within ``fov``.

    ``voxel`` and ``fov`` (the radius of :func:`field_of_view`) in the same
    unit (mm); half a voxel of slack.
    """
    radius = 0.5 * max(shape_yx) * voxel
    if radius > fov + 0.5 * voxel:
        raise ValueError(f"the slices' inscribed circle (radius {radius:.3f} mm) is wider than the field of view "
                         f"the detector covers (radius {fov:.3f} mm); give at most {int(2 * fov / voxel)} voxels "
                         f"across at {voxel:g} mm, or voxel_mm <= {2 * fov / max(shape_yx):.4g}")


def check_rows(rows: np.ndarray, n_rows: int, *, center_row: float, rows_per_slice: float) -> None:
    """Raise unless the slices' fractional detector ``rows`` lie on the detector's ``0 .. n_rows - 1``."""
    rows = np.asarray(rows, dtype=float)
    if rows.min() < -1e-6 or rows.max() > n_rows - 1 + 1e-6:
        half = min(center_row, n_rows - 1 - center_row) / rows_per_slice
        most = int(np.floor(2 * half + 1e-6)) + 1
        raise ValueError(f"the {rows.size} slices reach detector rows {rows.min():.1f}..{rows.max():.1f}, "
                         f"outside the detector's 0..{n_rows - 1}; give at most {most} slices at this voxel size")


def outside_circle(shape_yx: tuple[int, int], *, radius: float) -> np.ndarray:
    """The pixels of a slice whose centre lies farther than ``radius`` from the axis.

    Parameters
    ----------
    shape_yx : (ny, nx)
        Slice shape; the axis passes through the slice's centre ``((ny - 1) / 2, (nx - 1) / 2)``.
    radius : float
        The scanned circle's radius in slice pixels (:func:`field_of_view` over the voxel size).

    Returns
    -------
    outside : (ny, nx) bool ndarray
        True where no projection saw the pixel whole: the reconstruction sets them to zero.

    >>> outside_circle((4, 4), radius=1.6).astype(int)
    array([[1, 0, 0, 1],
           [0, 0, 0, 0],
           [0, 0, 0, 0],
           [1, 0, 0, 1]])
    """
    ny, nx = (int(v) for v in shape_yx)
    y = np.arange(ny) - (ny - 1) / 2.0
    x = np.arange(nx) - (nx - 1) / 2.0
    return y[:, None] ** 2 + x[None, :] ** 2 > float(radius) ** 2
