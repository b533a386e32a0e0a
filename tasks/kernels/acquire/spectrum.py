"""X-ray tube spectra and energy-dependent attenuation of the simulator's materials.

The mass attenuation coefficients come from ``data/attenuation/`` (NIST XCOM /
Hubbell & Seltzer tables; see ``data/README.md``) and are interpolated
log-log in energy. A spectrum is a set of energy bins with normalised photon
fluence weights; the transmission of a ray with path lengths ``L_m`` (mm) through
materials ``m`` is ``sum_E w_E exp(-sum_m mu_m(E) L_m)``.
"""

from __future__ import annotations

import csv
import hashlib
import os
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import numpy as np


def _data_dir() -> Path:
    """``CTFLOW_DATA``, else the package data ``ctflow.data`` (the repository's ``data/``, or the wheel's copy)."""
    if os.environ.get("CTFLOW_DATA"):
        return Path(os.environ["CTFLOW_DATA"])
    from importlib import resources

    return Path(str(resources.files("ctflow.data")))


#: where the attenuation tables live
DATA_DIR = _data_dir()
TABLE = DATA_DIR / "attenuation" / "nist_xray_mass_attenuation.csv"
MATERIALS = DATA_DIR / "attenuation" / "materials.csv"


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return [r for r in csv.reader(line for line in f if not line.startswith("#")) if r]


@lru_cache(maxsize=1)
def _tables() -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, tuple[float, str]]]:
    if not TABLE.exists():
        raise FileNotFoundError(f"{TABLE}: the attenuation table is missing; set CTFLOW_DATA to ctflow's data/ folder")
    rows = _rows(TABLE)
    header, body = rows[0], np.array([[float(v) for v in r] for r in rows[1:]])
    energies = body[:, 0]
    columns = {name: body[:, i] for i, name in enumerate(header) if i > 0}
    materials = {}
    for name, density, recipe, _note in _rows(MATERIALS)[1:]:
        materials[name] = (float(density), recipe)
    return energies, columns, materials


def tables_digest() -> str:
    """sha256 of the two table files (for a stage's cache key)."""
    h = hashlib.sha256()
    for p in (TABLE, MATERIALS):
        h.update(p.read_bytes())
    return h.hexdigest()


def material_names() -> list[str]:
    """The materials that :func:`mu` knows."""
    return sorted(_tables()[2])


def mass_attenuation(material: str, energy_kev: np.ndarray) -> np.ndarray:
    """mu/rho in cm^2/g of ``material`` at ``energy_kev`` (log-log interpolation).

    Parameters
    ----------
    material : str
        A name from ``data/attenuation/materials.csv``.
    energy_kev : (n,) array_like
        Photon energies in keV, within the table's 10 to 150 keV.
    """
    energies, columns, materials = _tables()
    if material not in materials:
        raise ValueError(f"unknown material {material!r}; known: {', '.join(sorted(materials))}")
    recipe = materials[material][1]
    if ":" in recipe:
        parts = [p.split(":") for p in recipe.split()]
        total = sum(float(w) for _, w in parts)
        table = sum(float(w) / total * columns[c] for c, w in parts)
    else:
        table = columns[recipe]
    e = np.asarray(energy_kev, dtype=np.float64)
    if np.any(e < energies[0] - 1e-9) or np.any(e > energies[-1] + 1e-9):
        raise ValueError(f"energies must lie in [{energies[0]:g}, {energies[-1]:g}] keV, the table's range")
    return np.exp(np.interp(np.log(e), np.log(energies), np.log(table)))


def mu(material: str, energy_kev: np.ndarray) -> np.ndarray:
    """Linear attenuation in 1/mm of ``material`` at ``energy_kev``."""
    density = _tables()[2][material][0] if material in _tables()[2] else None
    if density is None:
        raise ValueError(f"unknown material {material!r}; known: {', '.join(material_names())}")
    return mass_attenuation(material, energy_kev) * density / 10.0  # cm^2/g * g/cm^3 = 1/cm


@dataclass(frozen=True)
class Spectrum:
    """Energy bins (keV) and their normalised photon-fluence weights."""

    energy_kev: np.ndarray
    weight: np.ndarray
    kvp: float
    polychromatic: bool

    def mu_table(self, materials: list[str]) -> np.ndarray:
        """(n_materials, n_energies) float64 linear attenuation in 1/mm."""
        return np.stack([mu(m, self.energy_kev) for m in materials]) if materials else np.zeros((0, self.energy_kev.size))

    def mean_energy(self) -> float:
        return float(np.sum(self.weight * self.energy_kev))

    def effective_energy(self, material: str, thickness_mm: float) -> float:
        """The mono-energy whose attenuation in ``material`` equals the spectrum's after ``thickness_mm``.

        That is the energy E with ``mu(E) = -ln(T) / t``, where ``T`` is the
        spectrum's transmission through ``t = thickness_mm`` of ``material``.
        """
        if not self.polychromatic:
            return float(self.energy_kev[0])
        m = mu(material, self.energy_kev)
        t = max(float(thickness_mm), 1e-6)
        mu_eff = -np.log(np.sum(self.weight * np.exp(-m * t))) / t
        grid = np.linspace(10.0, min(150.0, self.kvp), 2000)
        curve = mu(material, grid)  # decreasing with energy in 10-150 keV for every table material
        return float(grid[np.argmin(np.abs(curve - mu_eff))])


def monochromatic(energy_kev: float) -> Spectrum:
    """A single-energy beam."""
    return Spectrum(np.array([float(energy_kev)]), np.array([1.0]), float(energy_kev), False)


def kramers(kvp: float, *, filter_al_mm: float = 2.5, filter_cu_mm: float = 0.0, bin_kev: float = 2.0) -> Spectrum:
    """A tube spectrum from Kramers' law with inherent and added filtration.

    Photon fluence per energy bin ``N(E) ~ (kVp - E) / E`` (Kramers 1923, thick
    tungsten target, no characteristic lines), attenuated by ``filter_al_mm`` of
    aluminium and ``filter_cu_mm`` of copper (iron's table stands in for copper,
    within the accuracy wanted here), binned at ``bin_kev`` from 10 keV to kVp,
    each bin represented by its centre.

    >>> s = kramers(60.0, filter_al_mm=2.5)
    >>> round(float(s.weight.sum()), 12), s.polychromatic
    (1.0, True)
    """
    if not 12.0 <= kvp <= 150.0:
        raise ValueError(f"kvp = {kvp}: must be in [12, 150] kV, the attenuation table's range")
    edges = np.arange(10.0, kvp + 1e-9, bin_kev)
    if edges[-1] < kvp:
        edges = np.append(edges, kvp)
    centres = 0.5 * (edges[:-1] + edges[1:])
    fluence = (kvp - centres) / centres * np.diff(edges)
    fluence = fluence * np.exp(-mu("aluminium", centres) * filter_al_mm)
    if filter_cu_mm > 0:
        # copper: iron's mu/rho scaled to copper's density (8.96 g/cm^3)
        fluence = fluence * np.exp(-mu("iron", centres) * 8.96 / 7.874 * filter_cu_mm)
    keep = fluence > fluence.max() * 1e-6
    w = fluence[keep] / fluence[keep].sum()
    return Spectrum(centres[keep], w, float(kvp), True)


def transmission_table(mu_table: np.ndarray, weight: np.ndarray, max_path_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A look-up table of ``log T`` over path lengths, for one or two channels.

    Parameters
    ----------
    mu_table : (n_channels, n_energies) float array, 1/mm
    weight : (n_energies,) float array
    max_path_mm : float
        The longest path the table covers (longer ones are clipped).

    Returns
    -------
    table : (4097,) or (1025, 1025) float64 ndarray
        ``log T`` at path lengths ``i * step`` (each channel on its own axis).
    step : (n_channels,) float64 ndarray, mm

    The grid is fixed by the scan (not by a chunk), so every chunk looks up the
    same table. Bilinear interpolation of ``log T`` errs by about
    ``step^2 var(mu) / 8``: below 1e-4 for the simulator's spectra.
    """
    k = mu_table.shape[0]
    n = 4097 if k == 1 else 1025
    step = np.full(k, float(max_path_mm) / (n - 1))
    grid = np.arange(n) * step[0]
    if k == 1:
        a = grid[:, None] * mu_table[0][None, :]
    elif k == 2:
        a = grid[:, None, None] * mu_table[0][None, None, :] + grid[None, :, None] * mu_table[1][None, None, :]
    else:
        raise ValueError(f"a transmission table takes one or two channels, not {k}")
    return np.log(np.exp(-a) @ np.asarray(weight, np.float64)), step


def _lookup1(paths, table, step, out):
    n = table.shape[0]
    for i in range(paths.shape[0]):
        x = min(max(paths[i, 0] / step[0], 0.0), n - 1.000001)
        j = int(x)
        f = x - j
        out[i] = np.exp((1.0 - f) * table[j] + f * table[j + 1])


def _lookup2(paths, table, step, out):
    n0, n1 = table.shape
    for i in range(paths.shape[0]):
        x = min(max(paths[i, 0] / step[0], 0.0), n0 - 1.000001)
        y = min(max(paths[i, 1] / step[1], 0.0), n1 - 1.000001)
        j, k = int(x), int(y)
        f, g = x - j, y - k
        v = ((1.0 - f) * ((1.0 - g) * table[j, k] + g * table[j, k + 1])
             + f * ((1.0 - g) * table[j + 1, k] + g * table[j + 1, k + 1]))
        out[i] = np.exp(v)


@cache
def _compiled():
    # compiled on first use, so that reading the tables (a key's fingerprint)
    # does not import numba
    import numba

    jit = numba.njit(cache=True, nogil=True)
    return jit(_lookup1), jit(_lookup2)


def transmission_from_paths(paths: np.ndarray, mu_table: np.ndarray, weight: np.ndarray,
                            table: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Spectrum-weighted transmission ``sum_E w_E exp(-sum_m mu_mE L_m)``.

    Parameters
    ----------
    paths : (..., n_materials) float array
        Path length of each ray through each material, in mm.
    mu_table : (n_materials, n_energies) float array
        Linear attenuation in 1/mm.
    weight : (n_energies,) float array
        Normalised photon fluence of each energy bin.

    Returns
    -------
    (...) float64 ndarray in (0, 1].

    table : the result of :func:`transmission_table`, optional
        Look ``log T`` up instead of summing over energies.

    Monochromatic beams are computed exactly in float64; polychromatic ones by
    the table when given, else summed in float32 (relative error ~1e-6).
    """
    shape = paths.shape[:-1]
    flat = paths.reshape(-1, paths.shape[-1])
    if weight.size == 1:  # monochromatic: exact, in float64
        return np.exp(-(flat.astype(np.float64) @ np.asarray(mu_table, np.float64)[:, 0])).reshape(shape)
    if table is not None:
        out = np.empty(flat.shape[0], dtype=np.float64)
        lut, step = table
        _compiled()[0 if lut.ndim == 1 else 1](np.ascontiguousarray(flat, dtype=np.float64), lut, step, out)
        return out.reshape(shape)
    mu32 = np.asarray(mu_table, np.float32)
    w32 = np.asarray(weight, np.float32)
    out = np.empty(flat.shape[0], dtype=np.float64)
    step = 1 << 18
    for i in range(0, flat.shape[0], step):
        a = np.asarray(flat[i:i + step], np.float32) @ mu32  # (n, n_energies)
        np.negative(a, out=a)
        np.exp(a, out=a)
        out[i:i + step] = a @ w32
    return out.reshape(shape)


