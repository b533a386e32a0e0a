"""The rotation axis a reconstruction uses (kernels/recon/axis.py): rows sampled, half acquisitions told apart,
and a centre in doubt said so."""

from __future__ import annotations

import numpy as np
from analytic import ELLIPSES, parallel_sinogram, scaled
from ctflow.tasks.kernels.recon import axis


def _reader(sinos):
    return lambda rows: sinos[:, list(rows)]


def test_sample_rows_spread_over_the_detector_with_the_central_row():
    rows = axis.sample_rows(100, center_row=47.2)
    assert rows == sorted(set(rows)) and len(rows) == axis.ROWS
    assert min(rows) >= 9 and max(rows) <= 90 and 47 in rows
    assert axis.sample_rows(3, center_row=1.0) == [0, 1, 2]


def test_a_clear_centre_is_found_without_a_warning():
    theta = np.linspace(0, np.pi, 180, endpoint=False)
    sino = parallel_sinogram(theta, 128, scaled(ELLIPSES, 50.0), center=70.25).astype(np.float32)
    found = axis.locate(_reader(np.repeat(sino[:, None], 5, axis=1)), theta, beam="parallel", n_rows=5, n_det=128,
                        center_row=2.0, requested="auto", scan_center=None)
    assert abs(found.center - 70.25) < 0.5 and found.confidence >= axis.CONFIDENCE_FLOOR
    assert found.warning is None and found.half_acquisition is None
    assert found.record()["center_method"] == found.method


def test_a_centre_in_doubt_says_so_and_how_to_check_it():
    rng = np.random.default_rng(0)
    theta = np.linspace(0, np.pi, 90, endpoint=False)
    noise = rng.normal(0.0, 1.0, (90, 5, 96)).astype(np.float32)  # no object: nothing to find a centre by
    found = axis.locate(_reader(noise), theta, beam="parallel", n_rows=5, n_det=96, center_row=2.0,
                        requested="auto", scan_center=None)
    assert found.confidence < axis.CONFIDENCE_FLOOR
    assert "ctflow preview" in found.warning and f"confidence {found.confidence:.2f}" in found.warning


def test_a_given_centre_on_a_360_scan_near_an_edge_is_a_half_acquisition():
    theta = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    zeros = np.zeros((360, 1, 80), np.float32)
    kw = dict(beam="parallel", n_rows=1, n_det=80, center_row=0.0, scan_center=None)
    assert axis.locate(_reader(zeros), theta, requested=72.0, **kw).half_acquisition == "right"
    assert axis.locate(_reader(zeros), theta, requested=6.0, **kw).half_acquisition == "left"
    assert axis.locate(_reader(zeros), theta, requested=39.5, **kw).half_acquisition is None
    assert axis.locate(_reader(zeros), theta, requested=72.0, scan_half=False, **kw).half_acquisition is None
    half = np.linspace(0, np.pi, 180, endpoint=False)
    assert axis.locate(_reader(zeros[:180]), half, requested=72.0, **kw).half_acquisition is None
