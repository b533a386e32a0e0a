"""CT-density materials: the element average is a volume average, and a deck gets at most ``bins`` materials."""

import numpy as np
from ctflow.tasks.kernels.fem import materials

CUBE = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
HEX = np.array([[0, 1, 3, 2, 4, 5, 7, 6]])  # VTK order of CUBE's corners


def test_gauss_jacobians_sum_to_the_element_volume():
    pts = CUBE * 2.0
    assert np.allclose(materials.gauss_jacobians(pts, HEX), 1.0)  # 8 reference units of 1 each: 2³
    skewed = CUBE.copy()
    skewed[7] += [1.0, 0.5, 0.3]  # one corner pulled out: a trilinear, non-parallelepiped element
    # the divergence theorem's volume of that hexahedron, through its 2x2x2 rule (exact for trilinear maps)
    assert np.isclose(materials.gauss_jacobians(skewed, HEX).sum(), 1.45)


def test_grey_value_is_the_volume_average_on_a_distorted_element():
    """A CT whose grey value is x (mm): the element's value is its centroid's x, weighted by volume."""
    x = np.arange(40) * 0.25
    volume = np.broadcast_to(x[None, None, :], (40, 40, 40)).copy()
    pts = CUBE * 3.0 + 1.0
    pts[7] += [3.0, 1.0, 1.0]  # strongly distorted: the plain Gauss mean is off
    grey = materials.element_grey_values(volume, pts, HEX, spacing=(0.25,) * 3)
    # the exact centroid by a fine tensor rule in reference coordinates
    g, w = np.polynomial.legendre.leggauss(6)
    xi = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    wt = np.prod(np.array(np.meshgrid(w, w, w, indexing="ij")).reshape(3, -1).T, axis=1)
    N = np.prod(1 + xi[:, None, :] * materials.CORNERS[None], axis=2) / 8
    X = N @ pts[HEX[0]]
    eps = 1e-6
    J = np.stack([(np.prod(1 + (xi + eps * np.eye(3)[k])[:, None, :] * materials.CORNERS[None], axis=2) / 8
                   - N) @ pts[HEX[0]] / eps for k in range(3)], axis=1)
    dJ = np.abs(np.linalg.det(J))
    exact = (X[:, 0] * dJ * wt).sum() / (dJ * wt).sum()
    plain = materials.gauss_points(pts, HEX)[0][:, 0].mean()
    assert abs(grey[0] - exact) < 1e-4 * exact
    assert abs(plain - exact) > 1e-2 * exact  # the unweighted mean would not be


def test_density_mapping_gives_at_most_bins_materials():
    rng = np.random.default_rng(0)
    n = 12
    i, j, k = np.meshgrid(np.arange(n + 1), np.arange(n + 1), np.arange(n + 1), indexing="ij")
    pts = np.c_[i.ravel(), j.ravel(), k.ravel()].astype(float)

    def nid(a, b, c):
        return (a * (n + 1) + b) * (n + 1) + c

    a, b, c = (v.ravel() for v in np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij"))
    cells = np.stack([nid(a, b, c), nid(a + 1, b, c), nid(a + 1, b + 1, c), nid(a, b + 1, c),
                      nid(a, b, c + 1), nid(a + 1, b, c + 1), nid(a + 1, b + 1, c + 1), nid(a, b + 1, c + 1)], 1)
    volume = rng.uniform(0, 1500, size=(n + 2,) * 3)
    _, rho, E = materials.map_density(volume, pts, cells, spacing=(1, 1, 1), origin=(0, 0, 0),
                                      calibration=[[0, 0.1], [1000, 0.8]], a=6850.0, b=1.49, bins=16)
    assert len(np.unique(np.c_[E, rho], axis=0)) <= 16
    assert len(np.unique(E)) == len(np.unique(np.c_[E, rho], axis=0))
    # each level's density is its elements' mean density: the model's mass is kept
    _, rho_raw, _ = materials.map_density(volume, pts, cells, spacing=(1, 1, 1), origin=(0, 0, 0),
                                          calibration=[[0, 0.1], [1000, 0.8]], a=6850.0, b=1.49, bins=0)
    assert np.isclose(rho.sum(), rho_raw.sum())
