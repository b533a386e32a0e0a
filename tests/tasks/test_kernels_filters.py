"""The windowed ramps: spatial-domain ramp, fraction-of-Nyquist cut-off."""

import numpy as np
import pytest
from ctflow.tasks.kernels.filters import FILTERS, fbp_filter, padded_length, ramp_spatial, window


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
