"""Peer segmentations that the benchmarks measure ctflow against (never imported by ctflow).

* :func:`snow`: porespy's SNOW partitioning (Gostick 2017, *Phys. Rev. E* 96,
  023307): an Otsu threshold of the raw volume, then
  ``porespy.filters.snow_partitioning(binary, r_max=4, sigma=0.4)``: the
  distance transform, smoothed, its peaks found with a maximum filter of
  radius ``r_max`` and trimmed (saddles and plateaus), then a marker-controlled
  watershed of the distance transform inside the binary. porespy is MIT
  licensed; ``pip install porespy`` (the ``bench`` extra).
"""

from __future__ import annotations

import numpy as np


def snow(volume: np.ndarray, *, r_max: int = 4, sigma: float = 0.4) -> np.ndarray:
    """porespy's SNOW on the Otsu-thresholded volume, in ctflow's numbering.

    Parameters
    ----------
    volume : (Z, Y, X) float ndarray, the grey values (objects bright)
    r_max : voxels, the maximum filter's radius that finds the peaks
    sigma : voxels, the Gaussian smoothing of the distance transform

    Returns
    -------
    (Z, Y, X) uint32: 0 below the threshold, the regions numbered 2, 3, ...
    (nothing is 1: SNOW knows no envelope)
    """
    try:
        import porespy
    except ImportError as e:
        raise ImportError("benchmarks/peers.py: snow() needs porespy: pip install porespy "
                          "(or pip install -e '.[bench]')") from e
    from skimage.filters import threshold_otsu

    v = np.asarray(volume, dtype=np.float32)
    binary = v > threshold_otsu(v)
    regions = porespy.filters.snow_partitioning(binary, r_max=r_max, sigma=sigma).regions
    return np.where(regions > 0, regions.astype(np.uint32) + 1, 0).astype(np.uint32)
