"""Ring removal against algotom, measured in the reconstructed image (issue 28).

Each case is a sinogram of a textured ellipse phantom (exact line integrals,
a 512-column detector, 720 angles over 180 deg, Poisson noise of 10^4
photons per pixel) with stripes of one family added in the intensity domain,
where detectors make them:

* ``full``: 12 narrow stripes (1-2 columns), gain errors of +-0.5 to 2 %;
* ``partial``: 12 narrow stripes present over a third to two thirds of the
  angles, +-1 to 3 %;
* ``dead``: 4 unresponsive columns (stuck at one value, 1-3 columns wide)
  and 2 fluctuating ones (10 times the noise);
* ``large``: 4 wide stripes (8 to 25 columns, a smooth profile, apart) of +-1 to 4 %;
* ``mixed``: all of the above in one sinogram.

The same noisy sinogram without stripes is the reference. Each method's
output is reconstructed with ctflow's ``fbp_parallel`` (ramp filter), and the
difference from the reference's reconstruction is measured inside the
reconstruction circle:

* ``rings``: the RMS over the radii of the difference's radial profile (its
  mean on each one-pixel ring about the rotation centre, ``(n - 1) / 2``):
  the rotationally symmetric part of the error, which is what a ring
  artefact is;
* ``rmse``: the plain RMS of the difference (rings, streaks and whatever the
  method does to the object and the noise).

Methods: none, ctflow's default ("vo-all", ``remove_all_stripes`` with snr 3,
large 51, small 21) and algotom's ``remove_all_stripe`` with its defaults
(snr 3, la_size 51, sm_size 21). The table gives the medians over the seeds
and the ratio ctflow / algotom; the bar is a ring ratio of at most 1.1 on
every family.

Then the measured scans of ``data/real/`` (tests/tasks/real_data.py: Diamond
I13-2 scan 24737, 160 columns and 91 angles, and TomoPy's tooth, 640 columns
and 181 angles), each its reference row with the same stripe families added
to its transmission, reconstructed about algotom's centre. Their reference is
the scan as measured, so a method that also takes out the scan's own rings
is charged for it; and Vo's windows (51 and 21 columns) are wide on a
160-column detector. Needs the bench extra (algotom). Run:
.venv/bin/python benchmarks/rings.py [--seeds 5] [--n 512] [--angles 720] [--amplitude 1] [--no-real]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "tasks"))
from analytic import ELLIPSES, parallel_sinogram, scaled  # noqa: E402
from ctflow.tasks.kernels.recon import rings  # noqa: E402
from ctflow.tasks.kernels.recon.fbp import fbp_parallel  # noqa: E402

FAMILIES = ("full", "partial", "dead", "large", "mixed")
PHOTONS = 1e4
PEAK_ATTENUATION = 2.5


# ---------------------------------------------------------------- cases

def textured_phantom(n: int, rng: np.random.Generator) -> list[tuple]:
    """The ellipse phantom filling 90 % of the detector, with 80 small random inclusions as texture."""
    half = 0.45 * n
    shapes = scaled(ELLIPSES, half)
    for _ in range(80):
        r = half * 0.55 * np.sqrt(rng.random())
        phi = 2 * np.pi * rng.random()
        a, b = half * rng.uniform(0.01, 0.06, 2)
        shapes.append((rng.choice([-1, 1]) * rng.uniform(0.05, 0.15), r * np.cos(phi), r * np.sin(phi), a, b,
                       rng.uniform(0, 180)))
    return shapes


def _narrow_columns(rng, n, count, widest=2):
    """``count`` stripes of 1 to ``widest`` columns at random places across the object, as (first, width)."""
    starts = rng.choice(np.arange(int(0.1 * n), int(0.9 * n)), count, replace=False)
    return [(int(s), int(rng.integers(1, widest + 1))) for s in starts]


def add_stripes(counts: np.ndarray, family: str, rng: np.random.Generator, *, amplitude: float = 1.0) -> np.ndarray:
    """Counts ``(n_angles, n_det)`` with one family's stripes (see the module's docstring).

    ``amplitude`` scales every stripe's attenuation (its logarithm of the
    counts' change), for a sweep; the families' own amplitudes are at 1.
    """
    k, n = counts.shape
    out = counts.astype(np.float64, copy=True)
    fams = FAMILIES[:-1] if family == "mixed" else (family,)
    if "full" in fams:
        for c, w in _narrow_columns(rng, n, 12):
            out[:, c:c + w] *= 1 + rng.choice([-1, 1]) * rng.uniform(0.005, 0.02)
    if "partial" in fams:
        for c, w in _narrow_columns(rng, n, 12):
            length = int(k * rng.uniform(1 / 3, 2 / 3))
            a0 = int(rng.integers(0, k - length))
            out[a0:a0 + length, c:c + w] *= 1 + rng.choice([-1, 1]) * rng.uniform(0.01, 0.03)
    if "dead" in fams:
        for c, w in _narrow_columns(rng, n, 4, widest=3):
            out[:, c:c + w] = np.median(counts[:, c:c + w]) * rng.uniform(0.5, 1.5)
        for c, _ in _narrow_columns(rng, n, 2):
            out[:, c] += 9 * np.sqrt(np.maximum(counts[:, c], 1)) * rng.standard_normal(k)
    if "large" in fams:
        x = np.arange(n)
        slot = 0.7 * n / 4  # one stripe in each quarter of [0.15 n, 0.85 n]: none overlaps another
        for i in range(4):
            width = min(rng.uniform(8, 25), slot / 2)  # a narrow detector has narrower slots
            centre = 0.15 * n + slot * i + rng.uniform(width, slot - width)
            profile = 1 / (1 + np.exp((np.abs(x - centre) - width / 2) / 1.5))  # a smooth top hat
            out *= 1 + rng.choice([-1, 1]) * rng.uniform(0.01, 0.04) * profile[None, :]
    out = np.maximum(out, 1.0)
    return counts * (out / counts) ** amplitude if amplitude != 1.0 else out


def case(family: str, seed: int, *, n: int, n_angles: int, amplitude: float = 1.0):
    """(theta, reference, striped): noisy attenuation sinograms (n_angles, n) without and with stripes."""
    rng = np.random.default_rng(seed)
    theta = np.linspace(0, np.pi, n_angles, endpoint=False)
    paths = parallel_sinogram(theta, n, textured_phantom(n, rng))
    paths *= PEAK_ATTENUATION / paths.max()
    counts = rng.poisson(PHOTONS * np.exp(-paths)).astype(np.float64)
    counts = np.maximum(counts, 1.0)
    striped = add_stripes(counts, family, rng, amplitude=amplitude)
    return theta, -np.log(counts / PHOTONS), -np.log(striped / PHOTONS)


# ---------------------------------------------------------------- methods and metrics

def algotom_all(sino: np.ndarray) -> np.ndarray:
    from algotom.prep.removal import remove_all_stripe

    return remove_all_stripe(np.asarray(sino, np.float32), snr=3.0, la_size=51, sm_size=21)


METHODS = {
    "none": lambda s: np.asarray(s, np.float32),
    "ctflow": lambda s: rings.remove_all_stripes(s, snr=3.0, large_size=51, small_size=21),
    "algotom": algotom_all,
}


def ring_metrics(image: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(rings, rmse) of ``image - reference`` (n, n) inside the reconstruction circle.

    ``rings`` is the RMS of the radial profile (one value per one-pixel ring,
    every radius counting alike); ``rmse`` that of the difference itself.
    """
    n = image.shape[-1]
    c = np.arange(n) - (n - 1) / 2
    r = np.hypot(c[None, :], c[:, None])
    inside = r < 0.5 * n - 2
    diff = (np.asarray(image, np.float64) - reference)[inside]
    ring = np.round(r[inside]).astype(int)
    profile = np.bincount(ring, diff) / np.maximum(np.bincount(ring), 1)
    return float(np.sqrt(np.mean(profile**2))), float(np.sqrt(np.mean(diff**2)))


def run_case(theta, reference, striped, center=None) -> dict:
    """{method: (rings, rmse, seconds)} for one case, the methods reconstructed in one stack."""
    outs, secs = {}, {}
    for name, fn in METHODS.items():
        t = time.perf_counter()
        outs[name] = np.asarray(fn(striped), np.float32)
        secs[name] = time.perf_counter() - t
    stack = np.stack([reference.astype(np.float32)] + [outs[m] for m in METHODS], axis=1)
    recon = fbp_parallel(stack, theta, center=center)
    return {m: (*ring_metrics(recon[i + 1], recon[0]), secs[m]) for i, m in enumerate(METHODS)}


def real_sinograms():
    """(name, theta, sinogram, centre) of each scan in data/real/ (tests/tasks/real_data.py): its reference row.

    The centre is algotom's (``find_center_vo``, data/real/reference.json), so
    that the rotation axis is the reconstruction's centre and its rings are
    centred where the metric averages.
    """
    try:
        from real_data import SCANS, real_sinogram, reference
    except ImportError:
        return
    for name in SCANS:
        try:
            sino, theta = real_sinogram(name)
        except (FileNotFoundError, OSError):
            continue
        yield name, theta, sino.astype(np.float32), float(reference()[name]["vo_default"])


def real_case(sino: np.ndarray, family: str, seed: int, *, amplitude: float = 1.0) -> np.ndarray:
    """A real sinogram with one family's stripes, added to its transmission as to counts of 10^4 photons."""
    rng = np.random.default_rng(seed)
    counts = PHOTONS * np.exp(-np.asarray(sino, np.float64))
    return (-np.log(add_stripes(counts, family, rng, amplitude=amplitude) / PHOTONS)).astype(np.float32)


# ---------------------------------------------------------------- the table

def _row(name, values):
    return f"{name:<10}" + "".join(f"{v:>12.4g}" if isinstance(v, float) else f"{v:>12}" for v in values)


def table(title: str, cases) -> float:
    """Print one table: per family, the medians over ``cases[family]`` (a list of run_case inputs); the worst ratio."""
    print(title)
    print(_row("family", ["none rings", "ctflow", "algotom", "ring ratio", "none rmse", "ctflow", "algotom",
                          "rmse ratio", "ctflow s", "algotom s"]))
    worst = 0.0
    for fam, runs in cases.items():
        per = {m: [] for m in METHODS}
        for args in runs:
            for m, v in run_case(*args).items():
                per[m].append(v)
        med = {m: np.median(np.asarray(v), axis=0) for m, v in per.items()}
        ratio = float(med["ctflow"][0] / med["algotom"][0])
        worst = max(worst, ratio)
        print(_row(fam, [float(med["none"][0]), float(med["ctflow"][0]), float(med["algotom"][0]), ratio,
                         float(med["none"][1]), float(med["ctflow"][1]), float(med["algotom"][1]),
                         float(med["ctflow"][1] / med["algotom"][1]), float(med["ctflow"][2]),
                         float(med["algotom"][2])]))
    return worst


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--angles", type=int, default=720)
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--amplitude", type=float, default=1.0, help="a factor on every stripe's attenuation")
    ap.add_argument("--no-real", action="store_true", help="synthetic cases only")
    a = ap.parse_args(argv)
    families = [f for f in a.families.split(",") if f]
    seeds = range(a.seeds)

    def lazy(fam):  # the cases are made as the table reaches them
        for seed in seeds:
            yield case(fam, seed, n=a.n, n_angles=a.angles, amplitude=a.amplitude)

    worst = table(f"synthetic: {a.n} columns, {a.angles} angles, {PHOTONS:g} photons, stripes x{a.amplitude:g}, "
                  f"seeds 0-{a.seeds - 1}; medians over seeds", {fam: lazy(fam) for fam in families})
    for name, theta, sino, centre in ([] if a.no_real else real_sinograms()):
        cases = {fam: [(theta, sino, real_case(sino, fam, seed, amplitude=a.amplitude), centre) for seed in seeds]
                 for fam in families}
        worst = max(worst, table(f"real: {name}, reference row, {sino.shape[1]} columns, {sino.shape[0]} angles, "
                                 f"centre {centre:g}, with the synthetic stripes; the reference is the scan as "
                                 "measured (its own rings included)", cases))
    print(f"worst ring ratio ctflow / algotom: {worst:.3f} (bar: 1.1)")


if __name__ == "__main__":
    from _report import recording  # writes docs/benchmarks/rings.md from what main() prints

    with recording("rings", "Ring removal: ctflow against algotom"):
        main()
