"""A simulated flat-panel / CCD detector: noise, gain, defects and 14-bit counts.

Every random number is a pure function of ``(seed, stream, frame, row,
column, draw)`` (a counter-based generator: the SplitMix64 finaliser applied
to the counter), so a pixel's value does not depend on how the detector is
split into chunks, nor on the order in which chunks run.

The detector model, for a pixel of gain ``g`` and a beam of transmission ``T``:

``counts = dark_level + read_noise * N(0, 1) + counts_per_photon * Poisson(photons * g * T)``

* **gain:** ``g = 1 + gain_sigma * N(0, 1)`` per pixel, the same in flats and
  projections (flat-fielding removes it, up to noise).
* **rings:** a fraction ``ring_fraction`` of pixels are unstable: their gain
  during the projections differs from their gain during the flats by a factor
  ``1 +- ring_strength``, so flat-fielding leaves a stripe in the sinogram and
  a ring in the reconstruction.
* **dead pixels** (fraction ``dead_fraction``) read 0 in every frame;
  **hot pixels** (``hot_fraction``) read full scale, 16383.
* **zingers:** in each frame, a fraction ``zinger_fraction`` of pixels take a
  direct hit that adds ``zinger_strength * U(0.5, 1) * 16383`` counts.
* Poisson noise is exact (by inversion) below 64 expected photons and a normal
  approximation above; read noise is Gaussian; counts are rounded and
  clipped to 14 bits.
"""

from __future__ import annotations

import numba
import numpy as np

from .counts import FULL_SCALE

# random streams
STREAM_GAIN, STREAM_DEFECT, STREAM_RING = 1, 2, 3
STREAM_PROJECTION, STREAM_FLAT, STREAM_DARK = 10, 11, 12

# pixel states
OK, DEAD, HOT = 0, 1, 2

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)


@numba.njit(cache=True, nogil=True, inline="always")
def _mix(z):
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@numba.njit(cache=True, nogil=True)
def row_key(seed, stream, frame, row):
    """The hashed counter prefix ``(seed, stream, frame, row)`` of a detector row."""
    h = _mix(np.uint64(seed) * _G + np.uint64(stream))
    h = _mix(h + np.uint64(frame) * _G)
    return _mix(h + np.uint64(row) * _G)


@numba.njit(cache=True, nogil=True, inline="always")
def _u(key, col, draw):
    h = _mix(key + (np.uint64(col) * np.uint64(8) + np.uint64(draw)) * _G)
    return (np.float64(h >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True, nogil=True)
def uniform(seed, stream, frame, row, col, draw):
    """A uniform number in (0, 1) for the counter ``(seed, stream, frame, row, col, draw)``, draw < 8."""
    return _u(row_key(seed, stream, frame, row), col, draw)


@numba.njit(cache=True, nogil=True)
def _normal(seed, stream, frame, row, col, draw):
    key = row_key(seed, stream, frame, row)
    u1, u2 = _u(key, col, draw), _u(key, col, draw + 1)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


@numba.njit(cache=True, nogil=True)
def pixel_maps(n_rows, n_cols, seed, gain_sigma, dead_fraction, hot_fraction, ring_fraction, ring_strength):
    """The detector's fixed per-pixel maps.

    Returns
    -------
    gain : (n_rows, n_cols) float64
        Gain during the flats.
    ring : (n_rows, n_cols) float64
        Extra gain factor during the projections (1 except for unstable pixels).
    state : (n_rows, n_cols) uint8
        0 good, 1 dead, 2 hot.
    """
    gain = np.empty((n_rows, n_cols))
    ring = np.ones((n_rows, n_cols))
    state = np.zeros((n_rows, n_cols), dtype=np.uint8)
    for r in range(n_rows):
        for c in range(n_cols):
            gain[r, c] = max(0.0, 1.0 + gain_sigma * _normal(seed, STREAM_GAIN, 0, r, c, 0))
            u = uniform(seed, STREAM_DEFECT, 0, r, c, 0)
            if u < dead_fraction:
                state[r, c] = DEAD
            elif u < dead_fraction + hot_fraction:
                state[r, c] = HOT
            v = uniform(seed, STREAM_RING, 0, r, c, 0)
            if v < ring_fraction:
                ring[r, c] = 1.0 + ring_strength if uniform(seed, STREAM_RING, 0, r, c, 1) < 0.5 else 1.0 - ring_strength
    return gain, ring, state


@numba.njit(cache=True, nogil=True)
def expose(transmission, frame0, row0, stream, seed, photons, gain, state, dark_level, read_noise,
           counts_per_photon, zinger_fraction, zinger_strength, noise, out):
    """Detector counts for a block of frames.

    Parameters
    ----------
    transmission : (n_frames, n_rows, n_cols) float ndarray
        Beam transmission ``I / I0`` at each pixel (1 for a flat, 0 for a dark).
    frame0, row0 : int
        Absolute index of the block's first frame and first detector row.
    stream : int
        The random stream (projections, flats or darks).
    seed : int
    photons : float
        Mean detected photons per pixel of the open beam.
    gain : (n_rows, n_cols) float ndarray
        Effective gain of each pixel in this block's rows (ring factor included).
    state : (n_rows, n_cols) uint8 ndarray
        0 good, 1 dead, 2 hot.
    dark_level, read_noise, counts_per_photon : float
        Offset (counts), read-noise standard deviation (counts), conversion gain.
    zinger_fraction, zinger_strength : float
    noise : bool
        False for a noiseless detector (photon and read noise off; defects stay).
    out : (n_frames, n_rows, n_cols) uint16 ndarray
        The 14-bit counts, written in place.
    """
    nf, nr, nc = transmission.shape
    for f in range(nf):
        frame = frame0 + f
        for r in range(nr):
            key = row_key(seed, stream, frame, row0 + r)
            for c in range(nc):
                s = state[r, c]
                if s == DEAD:
                    out[f, r, c] = 0
                    continue
                if s == HOT:
                    out[f, r, c] = FULL_SCALE
                    continue
                lam = photons * gain[r, c] * transmission[f, r, c]
                if noise:
                    # one Box-Muller pair: read noise, and the photon noise above 64 photons
                    rad = np.sqrt(-2.0 * np.log(_u(key, c, 0)))
                    ang = 2.0 * np.pi * _u(key, c, 1)
                    value = dark_level + read_noise * rad * np.cos(ang)
                    if lam <= 0.0:
                        n = 0.0
                    elif lam < 64.0:
                        u = _u(key, c, 2)
                        p = np.exp(-lam)
                        cdf = p
                        k = 0
                        while u > cdf and k < 1000:
                            k += 1
                            p *= lam / k
                            cdf += p
                        n = float(k)
                    else:
                        n = max(0.0, np.floor(lam + np.sqrt(lam) * rad * np.sin(ang) + 0.5))
                    value += counts_per_photon * n
                else:
                    value = dark_level + counts_per_photon * lam
                if zinger_fraction > 0.0 and _u(key, c, 3) < zinger_fraction:
                    value += zinger_strength * (0.5 + 0.5 * _u(key, c, 4)) * FULL_SCALE
                value = np.floor(value + 0.5)
                if value < 0.0:
                    value = 0.0
                elif value > FULL_SCALE:
                    value = FULL_SCALE
                out[f, r, c] = np.uint16(value)
    return out
