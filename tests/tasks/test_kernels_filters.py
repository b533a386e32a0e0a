"""The windowed ramps: spatial-domain ramp, fraction-of-Nyquist cut-off."""

import numpy as np
import pytest
from ctflow.tasks.kernels.recon.filters import (
    FILTERS,
    FilterSpec,
    fbp_filter,
    filter_projections,
    padded_length,
    ramp_spatial,
    window,
)


def test_padding_is_at_least_twice_the_detector():
    for n in (1, 63, 64, 65, 512, 1000):
        assert padded_length(n) >= 2 * n


def test_spatial_ramp_keeps_a_positive_dc_and_follows_abs_f():
    n = 1024
    H = np.real(np.fft.rfft(ramp_spatial(n)))
    f = np.arange(n // 2 + 1) / n
    assert H[0] > 0  # the sampled |f| would be exactly 0 here
    assert np.allclose(H[5:], f[5:], rtol=0.02, atol=2e-4)


@pytest.mark.parametrize("name", FILTERS)
@pytest.mark.parametrize("cutoff", [0.3, 0.5, 1.0])
def test_every_filter_is_zero_above_the_cutoff(name, cutoff):
    H = fbp_filter(256, filter=name, cutoff=cutoff)
    nu = np.arange(129) / 128
    assert np.all(H[nu > cutoff + 1e-12] == 0)
    assert np.all(H[(nu > 0) & (nu < cutoff * 0.9)] > 0)
    assert np.all(H <= np.real(np.fft.rfft(ramp_spatial(256))) + 1e-12)


def test_windows_follow_astra_convention_at_the_cutoff():
    # the value at nu = cutoff, i.e. x = 1
    assert window(np.array([0.5]), filter="shepp-logan", cutoff=0.5)[0] == pytest.approx(2 / np.pi)
    assert window(np.array([0.5]), filter="cosine", cutoff=0.5)[0] == pytest.approx(0, abs=1e-12)
    assert window(np.array([0.5]), filter="hamming", cutoff=0.5)[0] == pytest.approx(0.08)
    assert window(np.array([0.5]), filter="hann", cutoff=0.5)[0] == pytest.approx(0, abs=1e-12)


def test_bad_filter_and_cutoff_are_named():
    with pytest.raises(ValueError, match="pick one of"):
        window(np.zeros(3), filter="lanczos")
    with pytest.raises(ValueError, match="fraction of the Nyquist"):
        window(np.zeros(3), cutoff=1.7)


def test_butterworth_order_reaches_the_filter():
    p = np.random.default_rng(0).standard_normal((3, 64))
    q4 = filter_projections(p, filter=FilterSpec("butterworth", cutoff=0.5, order=4))
    q8 = filter_projections(p, filter=FilterSpec("butterworth", cutoff=0.5, order=8))
    assert np.abs(q8 - q4).max() > 1e-3 * np.abs(q4).max()
    # a higher order is flatter in the pass band and steeper at the cut-off
    nu = np.array([0.25, 0.45])
    w4 = window(nu, filter="butterworth", cutoff=0.5, order=4)
    w8 = window(nu, filter="butterworth", cutoff=0.5, order=8)
    assert w8[0] > w4[0] and np.allclose(FilterSpec("butterworth", 0.5, 8).response(256),
                                         fbp_filter(256, filter="butterworth", cutoff=0.5, order=8))


def test_filter_spec_validates_and_names_what_is_accepted():
    with pytest.raises(ValueError, match="pick one of"):
        FilterSpec("lanczos")
    with pytest.raises(ValueError, match="fraction of the Nyquist"):
        FilterSpec("hann", cutoff=0.0)
    with pytest.raises(ValueError, match="positive integer"):
        FilterSpec("butterworth", order=0)
    assert FilterSpec.of("hann") == FilterSpec("hann", 1.0, 4)
