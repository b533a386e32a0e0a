"""Hexahedral test meshes with analytic answers, shaped like the hexmesh stage's output.

Voxel meshes: one hexahedron per True voxel of a (Z, Y, X) mask, points (x, y, z)
in mm, VTK node order, point sets ``xmin`` .. ``zmax`` (the bounding-box faces) and
``surface``, cell sets ``label-<id>``, cell data ``label`` and ``scaled_jacobian``.
"""

from __future__ import annotations

import meshio
import numpy as np


def voxel_hexmesh(mask: np.ndarray, *, spacing: float = 1.0, labels: np.ndarray | None = None) -> meshio.Mesh:
    """A hex mesh of the True voxels of a (Z, Y, X) mask, voxel size ``spacing`` mm."""
    mask = np.asarray(mask, bool)
    Z, Y, X = mask.shape
    z, y, x = np.nonzero(mask)

    def nid(i, j, k):  # grid node (x i, y j, z k)
        return (k * (Y + 1) + j) * (X + 1) + i

    cells = np.stack([nid(x, y, z), nid(x + 1, y, z), nid(x + 1, y + 1, z), nid(x, y + 1, z),
                      nid(x, y, z + 1), nid(x + 1, y, z + 1), nid(x + 1, y + 1, z + 1), nid(x, y + 1, z + 1)], 1)
    used, inv = np.unique(cells, return_inverse=True)
    cells = inv.reshape(cells.shape)
    k, rem = np.divmod(used, (X + 1) * (Y + 1))
    j, i = np.divmod(rem, X + 1)
    points = np.stack([i, j, k], 1).astype(float) * spacing
    sets = {}
    for a, n in enumerate("xyz"):
        lo, hi = points[:, a].min(), points[:, a].max()
        sets[n + "min"] = np.flatnonzero(np.isclose(points[:, a], lo))
        sets[n + "max"] = np.flatnonzero(np.isclose(points[:, a], hi))
    count = np.bincount(cells.ravel(), minlength=len(points))
    sets["surface"] = np.flatnonzero(count < 8)
    lab = np.ones(len(cells), np.int32) if labels is None else np.asarray(labels)[z, y, x].astype(np.int32)
    cell_sets = {f"label-{v}": [np.flatnonzero(lab == v)] for v in np.unique(lab)}
    return meshio.Mesh(points, [("hexahedron", cells)],
                       cell_data={"label": [lab], "scaled_jacobian": [np.ones(len(cells))]},
                       point_sets=sets, cell_sets=cell_sets)


def box_mask(nx: int, ny: int, nz: int) -> np.ndarray:
    return np.ones((nz, ny, nx), bool)


def cylinder_mask(radius: float, length: int) -> np.ndarray:
    """A z-axis cylinder of ``radius`` voxels: voxel centres within the radius."""
    n = int(np.ceil(radius)) * 2
    c = np.arange(n) + 0.5 - n / 2
    disc = c[None, :] ** 2 + c[:, None] ** 2 <= radius ** 2
    return np.broadcast_to(disc, (length, n, n)).copy()


def floating_mask() -> tuple[np.ndarray, np.ndarray]:
    """A 3×3×6 column (label 2) and a separate 2×2×2 block (label 3) beside it."""
    labels = np.zeros((6, 3, 8), np.int32)
    labels[:, :, :3] = 2
    labels[2:4, :2, 5:7] = 3
    return labels > 0, labels
