"""Bonemat-style CT-density materials: grey value -> density -> Young's modulus.

Each element's grey value is the volume average of the reconstructed volume,
trilinearly interpolated at the element's 2×2×2 Gauss points and weighted by
the Jacobian's determinant there (exact for trilinear fields on any trilinear
hexahedron). This is Bonemat's V2 (py_bonemat_abaqus's ``integration = HU``):
the grey value is averaged, then mapped to E. Bonemat V3 maps each sample to E
and averages that; with a convex power law it comes out higher (2–3 % on a
CT with sharp features, see ``docs/design/fem-verification.md``). A calibration (piecewise linear in
the grey value) gives the apparent density ρ in g/cm³, and the power law
E = a·ρ^b the modulus in MPa. Moduli are then grouped into ``bins`` levels
(Bonemat's "gap"), and each element's density takes its level's mean too, so
that a deck (CalculiX, FEBio, LS-DYNA) has at most ``bins`` materials and both
solvers see the same values.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

GAUSS = np.array([-1.0, 1.0]) / np.sqrt(3.0)
# VTK hexahedron corners in reference coordinates (-1..1)
CORNERS = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                    [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=float)


def gauss_points(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Physical 2×2×2 Gauss points of trilinear hexahedra: (C, 8, 3), mm."""
    g = np.array(np.meshgrid(GAUSS, GAUSS, GAUSS, indexing="ij")).reshape(3, -1).T  # (8, 3)
    N = np.prod(1 + g[:, None, :] * CORNERS[None, :, :], axis=2) / 8.0  # (8 gauss, 8 nodes)
    return np.einsum("qa,cai->cqi", N, points[cells])


def gauss_jacobians(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """det J of trilinear hexahedra at their 2×2×2 Gauss points: (C, 8), mm³ per reference volume."""
    g = np.array(np.meshgrid(GAUSS, GAUSS, GAUSS, indexing="ij")).reshape(3, -1).T  # (8, 3)
    factors = 1 + g[:, None, :] * CORNERS[None, :, :]  # (8 gauss, 8 nodes, 3)
    dN = np.empty_like(factors)
    for k in range(3):
        others = [j for j in range(3) if j != k]
        dN[..., k] = CORNERS[None, :, k] * factors[..., others[0]] * factors[..., others[1]] / 8.0
    J = np.einsum("qak,cai->cqik", dN, points[cells])  # (C, 8, 3, 3)
    return np.linalg.det(J)


def element_grey_values(volume: np.ndarray, points: np.ndarray, cells: np.ndarray, *,
                        spacing: Sequence[float], origin: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Mean grey value of the volume in each hexahedron.

    Parameters
    ----------
    volume : (Z, Y, X) ndarray, grey values (attenuation, 1/mm, or HU)
    points : (P, 3) ndarray, mm, (x, y, z)
    cells : (C, 8) int ndarray, VTK hexahedra
    spacing : (sz, sy, sx) voxel size in mm
    origin : (oz, oy, ox) the centre of voxel (0, 0, 0), mm

    Returns
    -------
    (C,) ndarray: the Gauss-point average of trilinear samples weighted by det J,
    the element's volume average (edge voxels repeat beyond the volume).
    """
    from scipy.ndimage import map_coordinates

    q = gauss_points(np.asarray(points, float), np.asarray(cells)).reshape(-1, 3)
    zyx = (q[:, ::-1] - np.asarray(origin, float)) / np.asarray(spacing, float)
    lo = np.maximum(np.floor(zyx.min(axis=0)).astype(int) - 1, 0)
    hi = np.minimum(np.ceil(zyx.max(axis=0)).astype(int) + 2, np.asarray(volume.shape))
    sub = np.asarray(volume[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], dtype=float)  # read the mesh's box only
    samples = map_coordinates(sub, (zyx - lo).T, order=1, mode="nearest")
    weights = np.abs(gauss_jacobians(np.asarray(points, float), np.asarray(cells)))
    return np.average(samples.reshape(len(cells), -1), axis=1, weights=weights)


def density_from_grey(grey: np.ndarray, calibration: Sequence[Sequence[float]], *,
                      rho_min: float = 1e-3) -> np.ndarray:
    """Apparent density (g/cm³) from grey values through a piecewise-linear calibration.

    ``calibration`` is [[grey, density], ...] with increasing grey values; beyond its
    ends the first and last segments extend linearly. Densities floor at ``rho_min``.
    """
    cal = np.asarray(calibration, float)
    g, r = cal[:, 0], cal[:, 1]
    rho = np.interp(grey, g, r)
    lo, hi = grey < g[0], grey > g[-1]
    rho[lo] = r[0] + (grey[lo] - g[0]) * (r[1] - r[0]) / (g[1] - g[0])
    rho[hi] = r[-1] + (grey[hi] - g[-1]) * (r[-1] - r[-2]) / (g[-1] - g[-2])
    return np.maximum(rho, rho_min)


def power_law_modulus(rho: np.ndarray, *, a: float, b: float, E_min: float = 1.0) -> np.ndarray:
    """E = a·ρ^b in MPa (ρ in g/cm³), floored at ``E_min``."""
    return np.maximum(a * np.power(rho, b), E_min)


def material_groups(E: np.ndarray, nu: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One material per distinct (E, ν, ρ), as every deck writes them: ((C,) group, (M, 3) its E, ν, ρ)."""
    uniq, group = np.unique(np.stack([E, nu, rho], axis=1), axis=0, return_inverse=True)
    return group.ravel(), uniq


def bin_index(E: np.ndarray, *, bins: int) -> np.ndarray | None:
    """Each modulus's level among ``bins`` equal-width levels from E.min() to E.max() (None: no binning)."""
    if bins <= 0 or E.size == 0 or np.ptp(E) == 0:
        return None
    edges = np.linspace(E.min(), E.max(), bins + 1)
    return np.clip(np.searchsorted(edges, E, side="right") - 1, 0, bins - 1)


def bin_means(values: np.ndarray, idx: np.ndarray | None, *, bins: int) -> np.ndarray:
    """Each element's value replaced by the mean of its level's (``idx`` from :func:`bin_index`)."""
    if idx is None:
        return values.copy()
    sums = np.bincount(idx, weights=values, minlength=bins)
    counts = np.bincount(idx, minlength=bins)
    return (sums / np.maximum(counts, 1))[idx]


def bin_moduli(E: np.ndarray, *, bins: int) -> np.ndarray:
    """Group moduli into ``bins`` equal-width levels; each element takes its level's mean."""
    return bin_means(E, bin_index(E, bins=bins), bins=bins)


def map_density(volume: np.ndarray, points: np.ndarray, cells: np.ndarray, *, spacing: Sequence[float],
                origin: Sequence[float], calibration, a: float, b: float, E_min: float = 1.0,
                rho_min: float = 1e-3, bins: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Element-wise (grey value, density g/cm³, E MPa) from a CT volume: see the module docstring."""
    grey = element_grey_values(volume, points, cells, spacing=spacing, origin=origin)
    rho = density_from_grey(grey, calibration, rho_min=rho_min)
    E = power_law_modulus(rho, a=a, b=b, E_min=E_min)
    # the density takes the modulus's level too, so that a deck has at most ``bins`` materials
    idx = bin_index(E, bins=bins)
    return grey, bin_means(rho, idx, bins=bins), bin_means(E, idx, bins=bins)
