"""Thresholds from histograms: Otsu's and the valley between two modes.

Both take a histogram (counts over equal bins with their edges), so a
chunk-parallel caller sums per-chunk histograms (a reduction) and calls them
on the total: the threshold is the same whatever the chunking.
"""

from __future__ import annotations

import numpy as np

N_BINS = 256


def otsu(counts: np.ndarray, edges: np.ndarray) -> float:
    """Otsu's threshold: the bin edge that maximises the between-class variance.

    Parameters
    ----------
    counts : (B,) array of counts
    edges : (B + 1,) array, in the units of the image

    Returns
    -------
    float: the upper edge of the lower class's last bin (the middle of a plateau of equal scores)

    >>> otsu(np.array([5, 5, 0, 0, 5, 5]), np.arange(7.0))  # the middle of the gap
    3.0
    """
    counts = np.asarray(counts, dtype=np.float64)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(counts)[:-1]
    w1 = counts.sum() - w0
    s0 = np.cumsum(counts * centres)[:-1]
    s1 = (counts * centres).sum() - s0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = w0 * w1 * (s0 / w0 - s1 / w1) ** 2
    between = np.where((w0 > 0) & (w1 > 0), between, -1.0)
    best = np.flatnonzero(between == between.max())
    i = int(best[len(best) // 2])  # the middle of a plateau of equal scores
    return float(edges[i + 1])


def multi_otsu(counts: np.ndarray, edges: np.ndarray) -> tuple[float, float]:
    """Otsu's two thresholds for three classes (air, material, dense objects).

    An exhaustive search over pairs of bin edges of the between-class variance.

    Returns
    -------
    (t_low, t_high), in the units of the image
    """
    counts = np.asarray(counts, dtype=np.float64)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w = np.concatenate([[0.0], np.cumsum(counts)])
    s = np.concatenate([[0.0], np.cumsum(counts * centres)])
    n = len(counts)
    i = np.arange(1, n - 1)[:, None]  # the first class is bins [0, i)
    j = np.arange(2, n)[None, :]  # the second is [i, j), the third [j, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        w0, w1, w2 = w[i], w[j] - w[i], w[n] - w[j]
        s0, s1, s2 = s[i], s[j] - s[i], s[n] - s[j]
        score = s0**2 / w0 + s1**2 / w1 + s2**2 / w2
    score = np.where((j > i) & (w0 > 0) & (w1 > 0) & (w2 > 0), score, -np.inf)
    a, b = np.unravel_index(int(np.argmax(score)), score.shape)
    return float(edges[int(i[a, 0])]), float(edges[int(j[0, b])])


def valley(counts: np.ndarray, edges: np.ndarray, *, smooth_bins: int = 5) -> float:
    """The minimum of the histogram between its two highest modes.

    The histogram is smoothed with a moving average of ``smooth_bins`` bins
    (repeated until at most two modes remain, at most 50 times).

    Raises
    ------
    ValueError
        when the histogram has a single mode.
    """
    h = np.asarray(counts, dtype=np.float64)
    k = np.ones(smooth_bins) / smooth_bins
    for _ in range(50):
        peaks = [i for i in range(1, len(h) - 1) if h[i] > h[i - 1] and h[i] >= h[i + 1]]
        if h[0] > h[1]:
            peaks.insert(0, 0)
        if h[-1] > h[-2]:
            peaks.append(len(h) - 1)
        if len(peaks) <= 2:
            break
        h = np.convolve(h, k, mode="same")
    if len(peaks) < 2:
        raise ValueError("the histogram has a single mode: no valley between two modes")
    top = sorted(sorted(peaks, key=lambda i: h[i])[-2:])
    i = top[0] + int(np.argmin(h[top[0]: top[1] + 1]))
    return float(edges[i + 1])


#: a third class is a material of its own when its histogram's peak stands this much above the counts
#: at both of its thresholds. A two-phase volume's middle class is partial volume, U-shaped, with its
#: maximum at an end: measured at most 1.05 on 30 grain packings (of the closed volume); tissue or a
#: part's matrix gave 1.18-64 on 20 volumes of bones, tubes, bundles and parts
MODE_RATIO = 1.1

#: ... or when two peaks above the background hold at least this fraction of the voxels above it each
#: (a peak's mass: :func:`peak_masses`). Grains in air show one: the partial-volume voxels between air
#: and grains are a U with bumps of noise, whose second peak held at most 0.009 on 40 packings of three
#: radius ranges and two noise levels; the second peak held 0.022-0.40 on 70 volumes of tube pairs,
#: bundles, parts and hands, but 0.016 on hand.toml's reconstruction, which the middle class's mode reads
PEAK_MASS = 0.02


def peak_masses(counts: np.ndarray, *, smooth_bins: int = 5) -> list[tuple[int, float]]:
    """Every local maximum of the smoothed histogram, with its mass: ``[(bin, counts), ...]`` in bin order.

    A peak's mountain runs from it to each side as far as the counts stay
    at or below its own (to a higher peak, or the histogram's end); the
    lowest count on each side is a col, and the mass is what the mountain
    holds above the higher col (a side that runs off the histogram has a col
    of 0). A bump of noise on a slope has the slope itself for a col and
    holds little; a material's peak holds its voxels down to the valley.

    >>> h = np.r_[np.full(5, 50.0), np.full(5, 2.0), np.full(5, 20.0), np.full(5, 2.0), np.full(5, 30.0)]
    >>> [(i, round(m)) for i, m in peak_masses(h, smooth_bins=1)]
    [(4, 520), (14, 90), (24, 230)]
    """
    return _mountains(smoothed(counts, smooth_bins))


def smoothed(counts: np.ndarray, bins: int) -> np.ndarray:
    """The histogram's running mean over ``bins`` bins (zero beyond its ends), float64."""
    return np.convolve(np.asarray(counts, dtype=np.float64), np.ones(bins) / bins, mode="same")


def _mountains(sm: np.ndarray) -> list[tuple[int, float]]:
    n = len(sm)
    out = []
    for i in range(n):
        if sm[i] <= 0 or (i > 0 and sm[i] < sm[i - 1]) or (i < n - 1 and sm[i] <= sm[i + 1]):
            continue
        lo = i
        while lo > 0 and sm[lo - 1] <= sm[i]:
            lo -= 1
        hi = i
        while hi < n - 1 and sm[hi + 1] <= sm[i]:
            hi += 1
        col = max(sm[lo: i + 1].min() if lo > 0 else 0.0, sm[i: hi + 1].min() if hi < n - 1 else 0.0)
        out.append((i, float(np.clip(sm[lo: hi + 1] - col, 0, None).sum())))
    return out


def phases(counts: np.ndarray, edges: np.ndarray, *, smooth_bins: int = 5, ratio: float = MODE_RATIO,
           mass: float = PEAK_MASS) -> int:
    """How many materials the histogram shows: 3 when its middle Otsu class has a mode of its own, or when
    two peaks above the background hold at least ``mass`` of the voxels above it each; else 2.

    Grains in air (a powder, a sand) have two phases, and the voxels between
    their modes are partial volume: the middle class is U-shaped, its
    maximum at an end, and above the air one peak holds the voxels. Bones in
    soft tissue, or a metal insert in a part, have three: the middle class
    (tissue, the part) has a peak inside it. Where the upper Otsu threshold
    falls on the tissue's peak, or on the bones' rising flank above it, the
    middle class has no mode standing above both its ends; the tissue's peak
    still holds its voxels, which the second test counts (:func:`peak_masses`;
    the background is the lowest peak under the Otsu threshold that holds
    ``mass`` of all voxels, and "above it" starts where its flank ends). A small insert holds too few
    voxels for the second test, but the part round it is the middle class's
    mode. Call it on the closed volume (after the reconstruction), where a
    tissue sleeve's partial volume no longer hides the tissue's peak.

    >>> two = np.r_[np.full(10, 100), np.full(20, 3), np.full(10, 100)]
    >>> three = np.r_[np.full(10, 100), np.full(5, 3), np.full(10, 100), np.full(5, 3), np.full(10, 100)]
    >>> phases(two, np.arange(41.0)), phases(three, np.arange(41.0))
    (2, 3)
    """
    counts = np.asarray(counts, dtype=np.float64)
    return 3 if _middle_mode(counts, edges, smooth_bins, ratio) or _two_heavy_peaks(
        counts, edges, smooth_bins, mass) else 2


def _middle_mode(counts: np.ndarray, edges: np.ndarray, smooth_bins: int, ratio: float) -> bool:
    t1, t2 = multi_otsu(counts, edges)
    h = smoothed(counts, smooth_bins)
    i1, i2 = (int(np.clip(np.searchsorted(edges, t, side="left"), 0, len(h) - 1)) for t in (t1, t2))
    if i2 - i1 < 3:
        return False
    return bool(h[i1 + 1: i2 - 1].max() > ratio * max(h[i1], h[i2 - 1], 1.0))


def _two_heavy_peaks(counts: np.ndarray, edges: np.ndarray, smooth_bins: int, mass: float) -> bool:
    sm = smoothed(counts, smooth_bins)
    peaks = _mountains(sm)
    cut = np.searchsorted(edges, otsu(counts, edges), side="left")
    under = [i for i, m in peaks if i < cut and m >= mass * counts.sum()]  # the lowest such peak is the air
    if not under:
        return False
    air = under[0]
    end = air
    while end < len(sm) - 1 and sm[end + 1] <= sm[end]:
        end += 1
    total = sm[end:].sum()
    return total > 0 and sum(m >= mass * total for i, m in peaks if i > air) >= 2


#: a threshold must stand this many standard deviations of a class's noise above the class's peak
PEAK_SIGMAS = 3.0


def peak_and_spread(counts: np.ndarray, edges: np.ndarray, *, below: float) -> tuple[float, float] | None:
    """The highest peak of the histogram under ``below``, and its standard deviation: ``(mode, sigma)``.

    The histogram is smoothed over 3 bins. Sigma comes from the peak's lower
    flank, which the next class up does not reach: its half width at half
    maximum over ``sqrt(2 ln 2)`` (a Gaussian's). None when no bin lies under ``below``.

    >>> c = np.exp(-0.5 * ((np.arange(100) - 40.0) / 5) ** 2)
    >>> m, s = peak_and_spread(c, np.arange(101.0), below=80)
    >>> round(m, 1), round(s, 1)  # sigma 5, widened a little by the smoothing
    (40.5, 5.1)
    """
    centres = 0.5 * (edges[:-1] + edges[1:])
    h = np.convolve(np.asarray(counts, dtype=np.float64), np.ones(3) / 3, mode="same")
    under = np.flatnonzero(centres < below)
    if under.size == 0 or h[under].max() <= 0:
        return None
    m = int(under[np.argmax(h[under])])
    half = h[m] / 2
    j = m
    while j > 0 and h[j] > half:
        j -= 1
    x = centres[j] + (half - h[j]) / (h[j + 1] - h[j]) * (centres[j + 1] - centres[j]) if h[j] <= half < h[j + 1] \
        else centres[j]
    return float(centres[m]), float((centres[m] - x) / np.sqrt(2 * np.log(2)))


def above_peak(threshold: float, counts: np.ndarray, edges: np.ndarray, *, below: float,
               sigmas: float = PEAK_SIGMAS) -> float:
    """``threshold``, raised out of the noise of the class beneath it: at least its peak plus ``sigmas`` sigma.

    Otsu's criterion splits a histogram that one class dominates (air around a
    small sample, tissue around thin bones) inside that class's own peak; such a
    threshold is no boundary between materials, and everything above it takes
    in half the class's noise. The class beneath is the highest peak under
    ``below`` (:func:`peak_and_spread`); a threshold already clear of its noise stands.
    """
    peak = peak_and_spread(counts, edges, below=below)
    if peak is None:
        return threshold
    return max(threshold, peak[0] + sigmas * peak[1])


def histogram_edges(vmin: float, vmax: float, n_bins: int = N_BINS) -> np.ndarray:
    """Equal bins over [vmin, vmax] (widened a little when the two are equal)."""
    if not np.isfinite(vmin) or not np.isfinite(vmax):
        raise ValueError(f"the volume's range [{vmin}, {vmax}] is not finite")
    if vmax <= vmin:
        vmax = vmin + 1.0
    return np.linspace(vmin, vmax, n_bins + 1)


def histogram(values: np.ndarray, edges: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Counts of ``values`` (optionally where ``where``) in the bins ``edges``: (B,) int64."""
    v = np.asarray(values)
    if where is not None:
        v = v[np.asarray(where, dtype=bool)]
    return np.histogram(v, bins=edges)[0].astype(np.int64)


def pick(threshold: str | float, counts: np.ndarray, edges: np.ndarray, *, upper: bool = False) -> float:
    """``"otsu"``, ``"multi-otsu"``, ``"valley"`` or a number.

    ``"multi-otsu"`` is the lower of the three classes' thresholds (air |
    material | dense objects), or with ``upper`` the higher one.
    """
    if isinstance(threshold, str):
        if threshold == "otsu":
            return otsu(counts, edges)
        if threshold == "multi-otsu":
            return multi_otsu(counts, edges)[1 if upper else 0]
        if threshold == "valley":
            return valley(counts, edges)
        raise ValueError(f"threshold {threshold!r}: must be 'otsu', 'multi-otsu', 'valley' or a number")
    return float(threshold)


# ------------------------------------------------------------------ what surrounds the objects

#: voxels: the shell round the dense class that says what surrounds the objects: beyond the partial volume
#: (about two blur widths, sigma up to 1.2 voxels) and near enough for a thin tissue sleeve to fill it
SURROUND = (2.0, 3.0)
#: ... and the fraction of it above the air's threshold that makes it a material. Measured on 44 volumes of
#: the phantom families (segment_families*.py: 64^3 thin families, 96^3 tubes, bundles, parts, packings):
#: objects in air 0-0.04, objects in tissue or in a part 0.30-1.0 (the lowest where a sleeve 3 voxels
#: thick leaves air within the shell).
SURROUND_FRACTION = 0.15


def surround_shell(grey: np.ndarray, t_dense: float, *, shell: tuple[float, float] = SURROUND) -> np.ndarray:
    """The voxels between ``shell[0]`` (exclusive) and ``shell[1]`` voxels from the nearest voxel of
    ``grey > t_dense`` (bool, the same shape). Exact in a chunk grown by ``ceil(shell[1]) + 1`` voxels."""
    from .distance import distance_map

    dense = np.asarray(grey) > t_dense
    d = distance_map(~dense, cap=float(shell[1]) + 1.0)
    return (d > shell[0]) & (d <= shell[1]) & ~dense


def surrounded_by_material(shell_hist: np.ndarray, closed: np.ndarray, edges: np.ndarray) -> bool:
    """Whether what surrounds the dense class is a material: at least :data:`SURROUND_FRACTION` of
    ``shell_hist`` (the histogram of :func:`surround_shell`'s voxels) lies above the lower of the three
    classes' thresholds of ``closed`` (air | material | dense). True where the shell is empty.

    A thin blurred object in air (a ring, a helix, a few grains of their own densities) can give its
    histogram a second heavy peak, or a middle mode, as an envelope material does; but two voxels beyond
    its partial volume lies air, where bones lie in tissue and an insert in its part.
    """
    counts = np.asarray(shell_hist, dtype=np.float64)
    if counts.sum() == 0:
        return True
    above = 0.5 * (edges[:-1] + edges[1:]) > multi_otsu(closed, edges)[0]
    return bool(counts[above].sum() >= SURROUND_FRACTION * counts.sum())


# ------------------------------------------------------------------ Hounsfield units

#: the physical scale of a CT volume in Hounsfield units: (lowest, highest, placed) per threshold. Air is
#: about -1000 HU and lung -900 to -500, fat about -100, soft tissue 0 to 100 and bone from about +300
#: (cancellous bone 300-800, cortical 1000 and more). Air against material lies between air and fat; the
#: bone's threshold at the start of bone; the extent (tissue against the partial volume round a bone)
#: above soft tissue and at most the bone's threshold.
HU_BANDS = {"envelope": (-900.0, -200.0, -500.0), "objects": (200.0, 700.0, 300.0),
            "extent": (100.0, 700.0, 150.0)}


def hounsfield(kind: str, t: float, *, at_most: float | None = None) -> tuple[float, str]:
    """Check a threshold found in a volume's histogram against the physical scale of Hounsfield units.

    Parameters
    ----------
    kind : ``"envelope"``, ``"objects"`` or ``"extent"`` (:data:`HU_BANDS`)
    t : the threshold that the histogram gave, HU
    at_most : an upper bound the result keeps (the extent: the objects' threshold)

    Returns
    -------
    ``(threshold, source)``: ``t`` and ``"histogram"`` where it lies in the band, else the band's placed
    value and ``"HU scale"``. Where bone is a small fraction of the voxels (a head, a knee in its
    soft tissue) the three classes' upper threshold can fall between fat and muscle, and the lower
    one inside the air's noise; the physical scale does not depend on the fractions.

    >>> hounsfield("objects", 40.0)
    (300.0, 'HU scale')
    >>> hounsfield("envelope", -430.0)
    (-430.0, 'histogram')
    """
    try:
        lo, hi, placed = HU_BANDS[kind]
    except KeyError:
        raise ValueError(f"kind {kind!r}: must be one of {sorted(HU_BANDS)}") from None
    t, source = (float(t), "histogram") if lo <= t <= hi else (placed, "HU scale")
    if at_most is not None and t > at_most:
        t = float(at_most)
    return t, source


#: HU: soft tissue (fat to muscle and blood, with their noise)
HU_TISSUE = (-200.0, 200.0)


def hounsfield_phases(counts: np.ndarray, edges: np.ndarray, *, mass: float = PEAK_MASS) -> int:
    """A volume's materials on the Hounsfield scale: 3 (air, soft tissue, bone) where at least ``mass`` of
    the voxels above the air (-900 HU) are soft tissue (:data:`HU_TISSUE`), else 2 (a specimen in air).

    >>> edges = np.linspace(-1000, 1000, 21)
    >>> hounsfield_phases(np.r_[np.full(5, 100), np.full(5, 30), np.full(10, 1)], edges)
    3
    """
    c = np.asarray(counts, dtype=np.float64)
    centres = 0.5 * (edges[:-1] + edges[1:])
    material = c[centres > -900.0].sum()
    tissue = c[(centres >= HU_TISSUE[0]) & (centres <= HU_TISSUE[1])].sum()
    return 3 if material > 0 and tissue >= mass * material else 2
