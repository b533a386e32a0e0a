"""Step 6, the quality: the fitted template keeps the floor of the scaled Jacobian, or it is refused."""

from __future__ import annotations

import numpy as np

from .. import hexquality, spine

__all__ = ["check_floor"]


def check_floor(points: np.ndarray, hexes: np.ndarray, *, floor: float, origin_xyz: np.ndarray) -> np.ndarray:
    """The scaled Jacobian ``(H,)`` of every hexahedron; :class:`spine.SpineError` below ``floor``.

    ``origin_xyz`` (mm) is added to the worst element's position in the message.
    """
    sj = hexquality.scaled_jacobian(points[hexes])
    if sj.min() < floor:
        worst = int(np.argmin(sj))
        raise spine.SpineError(
            f"the swept template reaches a scaled Jacobian of {sj.min():.3f} (floor {floor}) near "
            f"{np.round(points[hexes[worst]].mean(0) + origin_xyz, 2).tolist()} mm")
    return sj
