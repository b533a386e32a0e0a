"""Filters of filtered back-projection: windowed ramps and the filtering itself.

Conventions
-----------
* **The ramp** is built from its spatial-domain (band-limited) form, Kak &
  Slaney (1988) eq. 3.61, on the detector-pixel grid::

      h(0) = 1/4,   h(n) = 0 for even n,   h(n) = -1 / (pi n)^2 for odd n,

  and transformed with an FFT of the padded length. Sampling ``|f|`` in the
  frequency domain instead loses the ramp's value at DC and gives a bias and
  cupping.
* **The cut-off** is a fraction of the Nyquist frequency (ASTRA's ``FilterD``
  convention): with ``nu = f / f_Nyquist`` in [0, 1] and ``x = nu / cutoff``
  the window ``w(x)`` multiplies the ramp for ``x <= 1``, and the filter is
  zero above the cut-off. The windows are::

      ramp          1
      shepp-logan   sin(pi x / 2) / (pi x / 2)
      cosine        cos(pi x / 2)
      hamming       0.54 + 0.46 cos(pi x)
      hann          0.5 + 0.5 cos(pi x)
      parzen        1 - 6 x^2 + 6 x^3 (x <= 1/2),  2 (1 - x)^3 (x > 1/2)
      butterworth   1 / sqrt(1 + x^(2 order))

  so that ``cutoff = 1`` with ``shepp-logan`` is ASTRA's ``shepp-logan`` and
  TIGRE's, while TomoPy (cycles per pixel) and scikit-image (no cut-off)
  differ.
* **Padding:** the projections are zero-padded to at least twice the
  detector width (the next power of two), so the circular convolution of the
  FFT does not wrap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FILTERS = ("ramp", "shepp-logan", "cosine", "hamming", "hann", "parzen", "butterworth")


@dataclass(frozen=True)
class FilterSpec:
    """The filter of a filtered back-projection: the window, its cut-off and order.

    One value travels from a stage's params to the filter itself, so that no
    option is validated (and hashed) but dropped on the way.

    Parameters
    ----------
    window : str
        One of :data:`FILTERS`.
    cutoff : float
        A fraction of the Nyquist frequency in (0, 1]; the filter is zero above it.
    order : int
        The Butterworth order (the other windows have none).

    Examples
    --------
    >>> FilterSpec("butterworth", cutoff=0.5, order=8)
    FilterSpec(window='butterworth', cutoff=0.5, order=8)
    >>> FilterSpec.of("hann").cutoff
    1.0
    """

    window: str = "ramp"
    cutoff: float = 1.0
    order: int = 4

    def __post_init__(self):
        if self.window not in FILTERS:
            raise ValueError(f"unknown filter {self.window!r}; pick one of {', '.join(FILTERS)}")
        if not 0 < self.cutoff <= 1:
            raise ValueError(f"cutoff = {self.cutoff}: must be in (0, 1], a fraction of the Nyquist frequency")
        if int(self.order) != self.order or self.order < 1:
            raise ValueError(f"order = {self.order}: the Butterworth order must be a positive integer")
        object.__setattr__(self, "cutoff", float(self.cutoff))
        object.__setattr__(self, "order", int(self.order))

    @classmethod
    def of(cls, spec: FilterSpec | str) -> FilterSpec:
        """``spec`` itself, or the window named ``spec`` with the default cut-off and order."""
        return spec if isinstance(spec, FilterSpec) else cls(spec)

    def response(self, n_pad: int) -> np.ndarray:
        """The windowed ramp on the ``rfft`` bins of ``n_pad`` (see :func:`fbp_filter`)."""
        return fbp_filter(n_pad, filter=self.window, cutoff=self.cutoff, order=self.order)


#: padded samples filtered at once (bounds the FFT's working memory to about 100 MB)
FILTER_BATCH = 1 << 22

def padded_length(n_det: int, *, factor: float = 2.0) -> int:
    """The FFT length used for ``n_det`` detector columns: a power of two >= factor * n_det.

    >>> padded_length(512)
    1024
    >>> padded_length(100)
    256
    """
    if n_det < 1:
        raise ValueError(f"n_det must be positive, got {n_det}")
    return int(2 ** int(np.ceil(np.log2(max(2.0, factor * n_det)))))


def ramp_spatial(n_pad: int) -> np.ndarray:
    """The spatial-domain band-limited ramp (Kak & Slaney) on ``n_pad`` circular samples.

    Parameters
    ----------
    n_pad : int
        The (even) padded length.

    Returns
    -------
    h : (n_pad,) ndarray of float64
        ``h[k]`` for the circular offsets ``k = 0, 1, ..., -2, -1`` (unit
        detector spacing).
    """
    n = np.concatenate((np.arange(0, n_pad // 2 + 1), np.arange(-(n_pad // 2) + 1, 0)))
    h = np.zeros(n_pad)
    h[0] = 0.25
    odd = (n % 2) == 1
    h[odd] = -1.0 / (np.pi * n[odd]) ** 2
    return h


def window(nu: np.ndarray, *, filter: str = "ramp", cutoff: float = 1.0, order: int = 4) -> np.ndarray:
    """The filter's window at frequencies ``nu`` given as fractions of Nyquist.

    Parameters
    ----------
    nu : ndarray
        Absolute frequency over the Nyquist frequency, in [0, 1].
    filter : str
        One of :data:`FILTERS`.
    cutoff : float
        The cut-off as a fraction of Nyquist, in (0, 1]; the window is zero above it.
    order : int
        The Butterworth order.

    Returns
    -------
    w : ndarray, the shape of ``nu``
    """
    if filter not in FILTERS:
        raise ValueError(f"unknown filter {filter!r}; pick one of {', '.join(FILTERS)}")
    if not 0 < cutoff <= 1:
        raise ValueError(f"cutoff = {cutoff}: must be in (0, 1], a fraction of the Nyquist frequency")
    x = np.abs(np.asarray(nu, dtype=float)) / cutoff
    if filter == "ramp":
        w = np.ones_like(x)
    elif filter == "shepp-logan":
        w = np.sinc(x / 2)  # np.sinc(u) = sin(pi u) / (pi u)
    elif filter == "cosine":
        w = np.cos(np.pi * x / 2)
    elif filter == "hamming":
        w = 0.54 + 0.46 * np.cos(np.pi * x)
    elif filter == "hann":
        w = 0.5 + 0.5 * np.cos(np.pi * x)
    elif filter == "parzen":
        w = np.where(x <= 0.5, 1 - 6 * x**2 + 6 * x**3, 2 * np.clip(1 - x, 0, None) ** 3)
    else:  # butterworth
        w = 1.0 / np.sqrt(1.0 + x ** (2 * order))
    return np.where(x <= 1.0, w, 0.0)


def fbp_filter(n_pad: int, *, filter: str = "ramp", cutoff: float = 1.0, order: int = 4) -> np.ndarray:
    """The frequency response of the windowed ramp on ``n_pad`` FFT bins.

    Parameters
    ----------
    n_pad : int
        The FFT length (see :func:`padded_length`).
    filter, cutoff, order
        See :func:`window`.

    Returns
    -------
    H : (n_pad // 2 + 1,) ndarray of float64
        The response at the ``rfft`` frequencies ``k / n_pad`` cycles per pixel;
        ``H ~ |f|`` (cycles per pixel) times the window.

    Examples
    --------
    >>> H = fbp_filter(8)
    >>> bool(H[0] > 0), bool(np.all(np.diff(H) > 0))
    (True, True)
    >>> float(fbp_filter(8, cutoff=0.5)[-1])
    0.0
    """
    H = np.real(np.fft.rfft(ramp_spatial(n_pad)))
    nu = np.arange(n_pad // 2 + 1) / (n_pad / 2)
    return H * window(nu, filter=filter, cutoff=cutoff, order=order)


def pad_with_ends(rows: np.ndarray, before: int, after: int) -> np.ndarray:
    """Rows padded along their last axis with their first and last values (algotom's and TomoPy's padding).

    >>> pad_with_ends(np.array([[1.0, 3.0, 5.0]]), 2, 1)
    array([[1., 1., 1., 3., 5., 5.]])
    """
    return np.pad(rows, [(0, 0)] * (rows.ndim - 1) + [(before, after)], mode="edge")


def filter_projections(
    projections: np.ndarray,
    *,
    filter: FilterSpec | str = "ramp",
    n_pad: int | None = None,
) -> np.ndarray:
    """Filter projections along their last (detector column) axis.

    Parameters
    ----------
    projections : (..., n_det) ndarray
        Line integrals, any leading shape (angles, rows).
    filter : FilterSpec or str
        The window, cut-off and order (a name alone takes the defaults).
    n_pad : int, optional
        The FFT length; by default :func:`padded_length` of ``n_det``.

    Returns
    -------
    filtered : (..., n_det) ndarray of float32
        The projections convolved with the windowed ramp (unit detector
        spacing). Each projection is padded to ``n_pad`` with its own end
        values, half the padding on either side (:func:`pad_with_ends`, as
        algotom and TomoPy pad): an object that fills the
        detector (a truncated scan) then meets no false edge at the
        detector's ends, whose ramp-filtered jump would brighten the slice's
        rim; an object in air is padded with the air's zero, as by
        zero-padding.
    """
    p = np.asarray(projections, dtype=np.float32)
    n_det = p.shape[-1]
    n_pad = n_pad or padded_length(n_det)
    if n_pad < n_det:
        raise ValueError(f"n_pad = {n_pad} is shorter than the detector ({n_det} columns)")
    H = FilterSpec.of(filter).response(n_pad).astype(np.float32)
    # a few projection rows at a time: the padded complex spectrum is 8 times the
    # rows' own size (and more with padding), so the whole block at once would
    # make the memory of a task grow with the detector, not with the chunk
    flat = p.reshape(-1, n_det)
    out = np.empty(flat.shape, dtype=np.float32)
    step = max(1, FILTER_BATCH // n_pad)
    left = (n_pad - n_det) // 2
    for i in range(0, len(flat), step):
        rows = pad_with_ends(flat[i:i + step], left, n_pad - n_det - left)
        spec = np.fft.rfft(rows, axis=-1)
        spec *= H
        out[i:i + step] = np.fft.irfft(spec, n=n_pad, axis=-1)[:, left:left + n_det]
    return out.reshape(p.shape)
