"""Chunked local operators: the :mod:`..kernels.morphology` kernels under ``map_overlap``, exact.

Each runs with ``boundary="none"`` and a halo derived from its footprint
(:func:`.morphology.halo`), so every voxel sees the neighbourhood it has in one
array.
"""

from __future__ import annotations

import dask.array as da
import numpy as np
from scipy import ndimage as ndi

from ..kernels import morphology


def grey_dilation(volume: da.Array, *, radius: int, mode: str) -> da.Array:
    """Chunked :func:`.morphology.grey_dilation` (halo: the footprint's radius)."""
    return da.map_overlap(morphology.grey_dilation, volume, depth=morphology.halo(radius, mode),
                          boundary="none", dtype=volume.dtype, radius=radius, mode=mode)


def gradient(volume: da.Array, *, mode: str) -> da.Array:
    """Chunked :func:`.morphology.morphological_gradient` (halo 1)."""
    return da.map_overlap(morphology.morphological_gradient, volume, depth=morphology.halo(1, mode),
                          boundary="none", dtype=np.float32, mode=mode)


def _erode(mask, *, radius, mode):
    return ndi.binary_erosion(mask, structure=morphology.footprint(radius, mode), border_value=1)


def erosion(mask: da.Array, *, radius: int, mode: str) -> da.Array:
    """Chunked binary erosion by a ball or disc (halo: the radius)."""
    if radius == 0:
        return mask
    return da.map_overlap(_erode, mask, depth=morphology.halo(radius, mode), boundary="none", dtype=bool,
                          radius=radius, mode=mode)
