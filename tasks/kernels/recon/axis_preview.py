"""Trial centres: one slice reconstructed at columns about an estimate, and the strip a user looks at.

Beamline users check a centre by eye: at a wrong one every edge doubles and
the slice grows crescents. No number is given to judge the trials by (a wrong
centre's streaks raise the gradient energy that a sharpness measure rewards).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import fbp, halfacq
from .axis import Axis
from .coverage import field_of_view, outside_circle
from .filters import FilterSpec

#: the trial centres' offsets from the estimate, px
OFFSETS = (-4.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 4.0)


def trial_slices(views: np.ndarray, theta: np.ndarray, found: Axis, *, beam: str, r_src: float = 0.0,
                 r_det: float = 0.0, center_row: float = 0.0, filter: FilterSpec | str = "ramp",
                 offsets: tuple[float, ...] = OFFSETS) -> list[tuple[float, float, np.ndarray]]:
    """The slice of the central detector row(s) at ``found.center + offset`` for each offset.

    Parameters
    ----------
    views : (n_angles, n_rows, n_det) ndarray
        Line integrals: one row (parallel, fan), or the rows about the central ray (cone).
    theta : (n_angles,) ndarray
        Angles in radians.
    found : Axis
        The estimate (:func:`.axis.locate`); a half acquisition is weighted and padded at each trial.
    beam : {"parallel", "fan", "cone"}
    r_src, r_det : float
        Source-to-axis and axis-to-detector distances, detector pixels (fan, cone).
    center_row : float
        Cone beam: the central ray's row in ``views``.
    filter : FilterSpec or str
        The reconstruction's window and cut-off.

    Returns
    -------
    trials : list of (center, offset, (n, n) float32 ndarray)
        Zero outside each trial's scanned circle.
    """
    pixel = 1.0 if beam == "parallel" else r_src / (r_src + r_det)
    out = []
    for off in offsets:
        c = found.center + off
        v, ce = views, c
        if found.half_acquisition:
            v, ce = halfacq.weight_displaced_detector(views, theta, center=c, r_src=r_src, r_det=r_det)
        n = v.shape[-1]
        if beam == "parallel":
            img = fbp.fbp_parallel(v[:, :1], theta, center=ce, filter=filter)[0]
        elif beam == "fan":
            img = fbp.fbp_fan(v[:, :1], theta, r_src=r_src, r_det=r_det, center=ce, filter=filter, pixel=pixel)[0]
        else:
            img = fbp.fdk(v, theta, r_src=r_src, r_det=r_det, center=ce, center_row=center_row, shape=(1, n, n),
                          pixel=pixel, filter=filter)[0]
        img[outside_circle(img.shape, radius=field_of_view(n, ce, r_src=r_src, r_det=r_det) / pixel)] = 0.0
        out.append((float(c), float(off), img))
    return out


def draw_strip(trials: list[tuple[float, float, np.ndarray]], found: Axis, out: Path, *, title: str = "") -> Path:
    """The trials side by side in one PNG, the estimate's title in red, one grey scale for all."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(trials), figsize=(2.0 * len(trials), 2.6), dpi=100, squeeze=False)
    lo, hi = np.percentile(np.concatenate([img.ravel() for _, _, img in trials]), [1, 99.5])
    for ax, (c, off, img) in zip(axes[0], trials, strict=True):
        ax.imshow(img, cmap="gray", vmin=lo, vmax=hi)
        ax.set_title(f"{c:.2f}" + (" (estimate)" if off == 0 else f" ({off:+g})"), fontsize=8,
                     color="C3" if off == 0 else "black")
        ax.axis("off")
    how = found.method + (f", confidence {found.confidence:.2f}" if found.confidence is not None else "")
    fig.suptitle(f"trial centres about {found.center:.2f} ({how}){', ' + title if title else ''}", fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return Path(out)
