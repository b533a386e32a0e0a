"""The trilinear hexahedron's reference element, and its incompatible-mode variant (C3D8I).

Reference coordinates ξ ∈ [-1, 1]³, nodes in VTK (= Abaqus C3D8) order, 2×2×2
Gauss points of unit weight. Shape functions N_a = ⅛ (1 + ξ ξ_a)(1 + η η_a)(1 + ζ ζ_a).

C3D8I adds Wilson's incompatible (bubble) modes to the displacement,
u = Σ_a N_a u_a + Σ_k (1 − ξ_k²) α_k (k = 1..3, each α_k a vector: 9 internal
dofs per element). Their gradients follow Taylor, Beresford and Wilson (1976):
they are mapped with the Jacobian at the element centre J₀ and scaled by
det J₀ / det J, so that ∫ ∇φ_k dV = 0 on any shape and the element passes the
patch test when distorted. The internal dofs are condensed out element by
element, K = K_uu − K_uα K_αα⁻¹ K_αu, batched over the elements of a chunk. The
element does not lock in bending: a slender cantilever meets PL³/3EI where
the fully integrated hexahedron is stiff by about 10% at 20×3×3.

References: E. L. Wilson, R. L. Taylor, W. P. Doherty, J. Ghaboussi, "Incompatible
displacement models", 1973; R. L. Taylor, P. J. Beresford, E. L. Wilson, "A non-conforming
element for stress analysis", Int. J. Numer. Meth. Eng. 10 (1976) 1211–1219.
"""

from __future__ import annotations

import numpy as np

#: (8, 3) the reference nodes, VTK order
REFERENCE_NODES = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                            [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=float)
#: (8, 3) the 2×2×2 Gauss points (weights 1)
GAUSS_POINTS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) / np.sqrt(3.0)
ELEMENTS = ("C3D8", "C3D8I")


def shape_values(xi: np.ndarray) -> np.ndarray:
    """N_a at reference points: (Q, 3) -> (Q, 8)."""
    xi = np.atleast_2d(xi)
    return np.prod(1.0 + xi[:, None, :] * REFERENCE_NODES[None], axis=2) / 8.0


def shape_gradients(xi: np.ndarray) -> np.ndarray:
    """dN_a/dξ_m at reference points: (Q, 3) -> (Q, 8, 3)."""
    xi = np.atleast_2d(xi)
    f = 1.0 + xi[:, None, :] * REFERENCE_NODES[None]  # (Q, 8, 3)
    out = np.empty(f.shape)
    for m in range(3):
        others = [k for k in range(3) if k != m]
        out[:, :, m] = REFERENCE_NODES[None, :, m] * f[:, :, others[0]] * f[:, :, others[1]] / 8.0
    return out


def jacobians(X: np.ndarray, dN: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians J_im = dx_i/dξ_m, their inverse and determinant.

    Parameters
    ----------
    X : (c, 8, 3) node coordinates, mm
    dN : (Q, 8, 3) from :func:`shape_gradients`

    Returns
    -------
    inv : (c, Q, 3, 3) J⁻¹ (dξ_m/dx_i as ``inv[..., m, i]``); det : (c, Q)
    """
    J = np.einsum("cai,qam->cqim", X, dN)
    cof = np.empty_like(J)
    for i in range(3):
        for j in range(3):
            i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
            cof[..., j, i] = J[..., i1, j1] * J[..., i2, j2] - J[..., i1, j2] * J[..., i2, j1]
    det = np.einsum("...m,...m->...", J[..., 0, :], cof[..., :, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = cof / det[..., None, None]
    return inv, det


def isotropic_stiffness(G: np.ndarray, dx: np.ndarray, lam: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Element stiffness of n vector shape functions from their gradients.

    Parameters
    ----------
    G : (c, Q, n, 3) gradients dφ_a/dx_i, 1/mm
    dx : (c, Q) weight × |det J|, mm³
    lam, mu : (c,) Lamé constants, MPa

    Returns
    -------
    (c, 3 n, 3 n) N/mm, dofs interleaved ``3 a + i``:
    K_ai,bj = ∫ λ φ_a,i φ_b,j + μ (φ_a,j φ_b,i + δ_ij ∇φ_a·∇φ_b) dV
    """
    c, q, n, _ = G.shape
    Gf = G.reshape(c, q, 3 * n)
    P = np.matmul((Gf * dx[:, :, None]).transpose(0, 2, 1), Gf).reshape(c, n, 3, n, 3)  # (c, a, i, b, j)
    S = np.einsum("caibi->cab", P)  # ∇φ_a·∇φ_b
    K = lam[:, None, None, None, None] * P + mu[:, None, None, None, None] * P.transpose(0, 1, 4, 3, 2)
    for i in range(3):
        K[:, :, i, :, i] += mu[:, None, None] * S
    return K.reshape(c, 3 * n, 3 * n)


def incompatible_gradients(X: np.ndarray, det: np.ndarray) -> np.ndarray:
    """Gradients of the three bubble modes at the Gauss points, Taylor's correction applied.

    Parameters
    ----------
    X : (c, 8, 3) node coordinates, mm
    det : (c, Q) det J at the Gauss points of :data:`GAUSS_POINTS`

    Returns
    -------
    (c, Q, 3, 3): dφ_k/dx_i = (det J₀ / det J) · (−2 ξ_k) · (J₀⁻¹)_ki, for φ_k = 1 − ξ_k²
    """
    inv0, det0 = jacobians(X, shape_gradients(np.zeros((1, 3))))  # (c, 1, 3, 3), (c, 1)
    ratio = det0 / det  # (c, Q)
    dphi = -2.0 * GAUSS_POINTS  # (Q, 3): dφ_k/dξ_k at each point (diagonal in k, m)
    return ratio[:, :, None, None] * dphi[None, :, :, None] * inv0  # (c, Q, k, i)


def condensed_stiffness(X: np.ndarray, grad: np.ndarray, dx: np.ndarray, det: np.ndarray,
                        lam: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """C3D8I element stiffness with the 9 internal dofs condensed out: (c, 24, 24) N/mm.

    Parameters
    ----------
    X : (c, 8, 3) node coordinates, mm
    grad : (c, Q, 8, 3) dN_a/dx_i at the Gauss points, 1/mm
    dx : (c, Q) |det J| (unit weights), mm³
    det : (c, Q) signed det J (its sign cancels in the correction's ratio)
    lam, mu : (c,) Lamé constants, MPa
    """
    G = np.concatenate([grad, incompatible_gradients(X, det)], axis=2)  # (c, Q, 11, 3)
    K = isotropic_stiffness(G, dx, lam, mu)  # (c, 33, 33)
    Kuu, Kua, Kaa = K[:, :24, :24], K[:, :24, 24:], K[:, 24:, 24:]
    return Kuu - Kua @ np.linalg.solve(Kaa, Kua.transpose(0, 2, 1))
