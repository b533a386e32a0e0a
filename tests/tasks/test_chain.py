"""simulate -> preprocess -> reconstruct agree on geometry in every beam shape.

An off-centre sphere scanned without noise must come back where it is, with
its own attenuation, in parallel, fan and cone beam: this pins the angle
direction, the detector orientation and the rotation centre across stages.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

CHAIN = """
[workflow]
name = "chain"
store = "store"
chunks = [16, 48, 48]

[stages.scan]
task = "simulate"
phantom = "sphere"
shape = [32, 48, 48]
voxel_size = 0.5
radius_mm = 5.0
center_mm = [2.0, -3.0, 4.0]
geometry = "{geometry}"
angles = 180
spectrum = "mono"
noise = false
gain_sigma = 0.0
ring_fraction = 0.0
dead_fraction = 0.0
hot_fraction = 0.0
zinger_fraction = 0.0

[stages.prep]
task = "preprocess"
input = "scan"

[stages.recon]
task = "reconstruct"
input = "prep"
algorithm = "{algorithm}"
"""


@pytest.mark.parametrize("geometry,algorithm", [("parallel", "fbp"), ("parallel", "gridrec"), ("fan", "fbp"),
                                                ("fan", "gridrec"), ("cone", "fdk")])
def test_sphere_comes_back_where_it_is(workflow, geometry, algorithm):
    wf = workflow(CHAIN.format(geometry=geometry, algorithm=algorithm))
    result = wf.run("threads")
    assert result.ok, {n: s.error for n, s in result.stages.items()}
    rec = wf.array("recon").compute()
    scan = wf.artifact("scan")
    mu = scan["truth/mu"][...]
    inside = scan["truth/labels"][...] > 0
    assert rec.shape == mu.shape
    found = rec > 0.5 * mu.max()
    np.testing.assert_allclose(ndimage.center_of_mass(found), ndimage.center_of_mass(inside), atol=0.1)
    assert found.sum() == pytest.approx(inside.sum(), rel=0.01)
    core = ndimage.binary_erosion(inside, iterations=2)
    assert rec[core].mean() == pytest.approx(mu.max(), rel=0.01)
