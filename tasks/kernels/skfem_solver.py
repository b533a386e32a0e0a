"""The built-in solver: trilinear hexahedra through scikit-fem, AMG-preconditioned CG.

scikit-fem gives the element (``ElementHex1``, the 8-node trilinear hexahedron)
and its isoparametric mapping: shape-function gradients and ``dx`` at the
2×2×2 Gauss points. The element stiffness matrices are formed from them as one
batched product, and summed straight into a block-sparse (BSR, 3×3 blocks per
node pair) matrix, chunk by chunk: memory stays linear in the number of
elements and no dense global matrix is ever made. (scikit-fem's generic
``asm`` of ``ElementVector(ElementHex1())`` gives the same matrix, see the
tests, but takes 15× the time and 4× the memory at 10⁵ elements.)

Dirichlet conditions are applied by symmetric elimination in place, which keeps
the 3×3 block structure; the system is solved by conjugate gradients with a
pyamg smoothed-aggregation preconditioner whose near-nullspace is the six
rigid-body modes. Modal analysis is shift-invert Lanczos (``eigsh``, σ = 0) on
the constrained system.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .femodel import G_PER_CM3_TO_T_PER_MM3, FEModel, rigid_body_modes

CHUNK = 20000  # elements per assembly chunk
#: smoothed aggregation for elasticity: node-block aggregates (BSR 3×3), the rigid-body
#: modes as near-nullspace, a cheap local Jacobi prolongation smoother (6× faster set-up
#: than the default spectral-radius estimate, for a few more CG iterations)
AMG_OPTIONS = {"strength": ("symmetric", {"theta": 0.0}), "max_coarse": 500,
               "smooth": ("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}), "improve_candidates": None,
               "coarse_solver": "splu"}


@dataclass
class HexGeometry:
    """Shape-function data of a hexahedral mesh at its Gauss points.

    Attributes
    ----------
    grad : (C, Q, 8, 3) ndarray, dN_a/dx_i in 1/mm, local nodes in ``cells`` order
    value : (Q, 8) ndarray, N_a at the reference Gauss points
    dx : (C, Q) ndarray, quadrature weight × |J|, mm³
    cells : (C, 8) int ndarray, the local node order that ``grad`` uses
    """

    grad: np.ndarray
    value: np.ndarray
    dx: np.ndarray
    cells: np.ndarray


def hex_geometry(points: np.ndarray, cells: np.ndarray) -> HexGeometry:
    """Gauss-point data of VTK-ordered hexahedra, through scikit-fem's ``ElementHex1``.

    Parameters
    ----------
    points : (P, 3) ndarray, mm
    cells : (C, 8) int ndarray, VTK hexahedron order
    """
    from skfem import Basis, ElementHex1, MeshHex1
    from skfem.io.meshio import INV_HEX_MAPPING

    order = np.asarray(INV_HEX_MAPPING[:8])
    t = np.ascontiguousarray(np.asarray(cells, dtype=np.int64)[:, order].T)
    mesh = MeshHex1(np.ascontiguousarray(np.asarray(points, float).T), t)
    basis = Basis(mesh, ElementHex1(), intorder=2)
    grad = np.stack([b[0].grad for b in basis.basis], axis=0)  # (8, 3, C, Q)
    value = np.stack([np.asarray(b[0])[0] for b in basis.basis], axis=-1)  # (Q, 8)
    if np.any(basis.dx <= 0):
        bad = int((basis.dx <= 0).any(axis=1).sum())
        from .femodel import FEModelError

        raise FEModelError(f"{bad} hexahedra are inverted or degenerate (a non-positive Jacobian)")
    return HexGeometry(grad=np.ascontiguousarray(grad.transpose(2, 3, 0, 1)), value=value,
                       dx=np.asarray(basis.dx), cells=t.T)


def _block_pattern(cells: np.ndarray, n_nodes: int):
    """BSR pattern of the node-pair blocks: (indptr, indices, position of each (e, a, b))."""
    rows = np.repeat(cells, 8, axis=1).ravel()
    cols = np.tile(cells, (1, 8)).ravel()
    key = rows * n_nodes + cols
    uniq, pos = np.unique(key, return_inverse=True)
    brow, bcol = np.divmod(uniq, n_nodes)
    indptr = np.zeros(n_nodes + 1, dtype=np.int64)
    np.add.at(indptr, brow + 1, 1)
    return np.cumsum(indptr), bcol, pos.reshape(len(cells), 64)


def assemble(geometry: HexGeometry, n_nodes: int, *, E: np.ndarray, nu: np.ndarray,
             rho: np.ndarray | None = None) -> tuple[sp.bsr_matrix, sp.bsr_matrix | None]:
    """Stiffness (N/mm) and, with ``rho``, consistent mass (t) matrices, 3×3-block sparse.

    Parameters
    ----------
    geometry : from :func:`hex_geometry`
    n_nodes : P
    E, nu : (C,) ndarray, MPa and 1
    rho : (C,) ndarray in g/cm³, or None for no mass matrix

    Returns
    -------
    K, M : (3 P, 3 P) ``scipy.sparse.bsr_matrix``; dofs interleaved ``3 * node + axis``
    """
    cells = geometry.cells
    C = len(cells)
    indptr, indices, pos = _block_pattern(cells, n_nodes)
    nb = len(indices)
    kdata = np.zeros((nb, 3, 3))
    mdata = np.zeros(nb) if rho is not None else None
    lam_all = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu_all = E / (2 * (1 + nu))
    eye = np.eye(3)
    for s in range(0, C, CHUNK):
        e = slice(s, min(C, s + CHUNK))
        G = geometry.grad[e]  # (c, Q, 8, 3)
        c, Q = G.shape[:2]
        Gf = G.reshape(c, Q, 24)
        P = np.matmul((Gf * geometry.dx[e][:, :, None]).transpose(0, 2, 1), Gf)  # (c, 24, 24)
        P = P.reshape(c, 8, 3, 8, 3).transpose(0, 1, 3, 2, 4)  # (c, a, b, i, j) = Σ dNa/dxi dNb/dxj dx
        S = np.trace(P, axis1=3, axis2=4)  # (c, a, b)
        lam = lam_all[e][:, None, None, None, None]
        mu = mu_all[e][:, None, None, None, None]
        Ke = lam * P + mu * (P.transpose(0, 1, 2, 4, 3) + S[..., None, None] * eye)
        p = pos[e].ravel()
        Ke = Ke.reshape(-1, 9)
        for k in range(9):
            kdata[:, k // 3, k % 3] += np.bincount(p, weights=Ke[:, k], minlength=nb)
        if mdata is not None:
            r = rho[e] * G_PER_CM3_TO_T_PER_MM3
            Me = np.einsum("qa,qb,cq,c->cab", geometry.value, geometry.value, geometry.dx[e], r)
            mdata += np.bincount(p, weights=Me.ravel(), minlength=nb)
    shape = (3 * n_nodes, 3 * n_nodes)
    K = sp.bsr_matrix((kdata, indices, indptr), shape=shape)
    M = None
    if mdata is not None:
        M = sp.bsr_matrix((mdata[:, None, None] * eye, indices, indptr), shape=shape)
    return K, M


def constrain(K: sp.bsr_matrix, fixed: np.ndarray, values: np.ndarray, f: np.ndarray):
    """Symmetric elimination of prescribed dofs, keeping K's 3×3 blocks.

    Returns ``(A, b)``: A has the prescribed rows and columns zeroed and a unit-scaled
    diagonal there, b = f − K u_D on the free dofs and the scaled values on the
    prescribed ones, so that A x = b gives x = u on every dof.
    """
    n = K.shape[0]
    u_d = np.zeros(n)
    u_d[fixed] = values
    b = f - K @ u_d
    keep = np.ones(n)
    keep[fixed] = 0.0
    scale = float(K.diagonal().mean())
    A = K.tocsr()
    A = sp.diags(keep) @ A @ sp.diags(keep) + sp.diags((1.0 - keep) * scale)
    b[fixed] = scale * values
    return A.tobsr(blocksize=(3, 3)), b


@dataclass
class StaticSolution:
    displacement: np.ndarray  # (P, 3) mm
    reaction: np.ndarray  # (3 P,) N, K u - f
    iterations: int
    residual: float  # ||b - A x|| / ||b||
    seconds: dict = field(default_factory=dict)


def solve_static(model: FEModel, *, rtol: float = 1e-10, maxiter: int = 2000,
                 geometry: HexGeometry | None = None) -> StaticSolution:
    """Linear static solution of ``model`` by AMG-preconditioned CG.

    Parameters
    ----------
    model : an :class:`~.femodel.FEModel`
    rtol : relative residual at which CG stops
    maxiter : CG iterations at most

    Returns
    -------
    :class:`StaticSolution` with displacement (P, 3) in mm and nodal reactions in N
    """
    import pyamg

    t0 = time.perf_counter()
    geometry = geometry or hex_geometry(model.points, model.cells)
    K, _ = assemble(geometry, len(model.points), E=model.E, nu=model.nu)
    t1 = time.perf_counter()
    A, b = constrain(K, model.fixed, model.fixed_values, model.forces)
    B = rigid_body_modes(model.points)
    ml = pyamg.smoothed_aggregation_solver(A, B=B, **AMG_OPTIONS)
    t2 = time.perf_counter()
    residuals: list[float] = []
    x0 = np.zeros_like(b)
    x0[model.fixed] = model.fixed_values
    x = ml.solve(b, x0=x0, tol=rtol, maxiter=maxiter, accel="cg", residuals=residuals)
    t3 = time.perf_counter()
    nb = float(np.linalg.norm(b)) or 1.0
    residual = float(np.linalg.norm(b - A @ x)) / nb
    reaction = K @ x - model.forces
    return StaticSolution(displacement=x.reshape(-1, 3), reaction=reaction, iterations=len(residuals) - 1,
                          residual=residual,
                          seconds={"assemble": t1 - t0, "setup": t2 - t1, "solve": t3 - t2})


@dataclass
class ModalSolution:
    frequencies: np.ndarray  # (k,) Hz
    modes: np.ndarray  # (k, P, 3), each scaled to a largest displacement of 1
    seconds: dict = field(default_factory=dict)


def solve_modal(model: FEModel, *, modes: int = 6, direct_limit: int = 60000,
                rtol: float = 1e-10, geometry: HexGeometry | None = None) -> ModalSolution:
    """The lowest ``modes`` natural frequencies: shift-invert Lanczos about σ = 0.

    The constrained dofs are removed. Up to ``direct_limit`` free dofs the inverse
    is a sparse LU factorisation; beyond, each application is an AMG-preconditioned
    CG solve to ``rtol``, so memory stays linear in the mesh size.
    """
    import scipy.sparse.linalg as sla

    t0 = time.perf_counter()
    geometry = geometry or hex_geometry(model.points, model.cells)
    K, M = assemble(geometry, len(model.points), E=model.E, nu=model.nu, rho=model.rho)
    free = np.ones(K.shape[0], bool)
    free[model.fixed] = False
    Kf = K.tocsr()[free][:, free].tocsc()
    Mf = M.tocsr()[free][:, free].tocsc()
    t1 = time.perf_counter()
    k = min(modes, Kf.shape[0] - 2)
    if Kf.shape[0] <= direct_limit:
        vals, vecs = sla.eigsh(Kf, k=k, M=Mf, sigma=0.0, which="LM")
    else:
        import pyamg

        B = rigid_body_modes(model.points)[free]
        ml = pyamg.smoothed_aggregation_solver(Kf.tocsr(), B=B, **AMG_OPTIONS)

        def inv(v):
            return ml.solve(np.asarray(v).ravel(), tol=rtol, accel="cg", maxiter=1000)

        op = sla.LinearOperator(Kf.shape, matvec=inv, dtype=float)
        vals, vecs = sla.eigsh(Kf, k=k, M=Mf, sigma=0.0, which="LM", OPinv=op)
    order = np.argsort(vals)
    vals, vecs = vals[order], vecs[:, order]
    full = np.zeros((k, K.shape[0]))
    full[:, free] = vecs.T
    shapes = full.reshape(k, -1, 3)
    peak = np.abs(shapes).reshape(k, -1).max(axis=1)
    shapes = shapes / np.where(peak > 0, peak, 1.0)[:, None, None]
    freq = np.sqrt(np.clip(vals, 0, None)) / (2 * np.pi)
    return ModalSolution(frequencies=freq, modes=shapes,
                         seconds={"assemble": t1 - t0, "eigsh": time.perf_counter() - t1})


def element_fields(geometry: HexGeometry, displacement: np.ndarray, *, E: np.ndarray,
                   nu: np.ndarray) -> dict[str, np.ndarray]:
    """Element strain, stress and von Mises stress: volume averages over each element.

    Parameters
    ----------
    geometry : from :func:`hex_geometry`
    displacement : (P, 3) ndarray, mm
    E, nu : (C,) ndarray, MPa and 1

    Returns
    -------
    ``strain`` (C, 6) and ``stress`` (C, 6) in MPa, components in ParaView's
    symmetric-tensor order XX, YY, ZZ, XY, YZ, XZ (engineering shear is not used:
    these are tensor components); ``von_mises`` (C,) MPa.
    """
    C = len(geometry.cells)
    strain = np.empty((C, 6))
    for s in range(0, C, CHUNK):
        e = slice(s, min(C, s + CHUNK))
        ue = displacement[geometry.cells[e]]  # (c, 8, 3)
        grad = np.einsum("cqai,caj->cqji", geometry.grad[e], ue)  # du_j/dx_i -> (c, q, j, i)
        w = geometry.dx[e] / geometry.dx[e].sum(axis=1, keepdims=True)
        g = np.einsum("cqji,cq->cji", grad, w)
        eps = 0.5 * (g + g.transpose(0, 2, 1))
        strain[e] = np.stack([eps[:, 0, 0], eps[:, 1, 1], eps[:, 2, 2], eps[:, 0, 1], eps[:, 1, 2],
                              eps[:, 0, 2]], axis=1)
    lam = (E * nu / ((1 + nu) * (1 - 2 * nu)))[:, None]
    mu = (E / (2 * (1 + nu)))[:, None]
    tr = strain[:, :3].sum(axis=1, keepdims=True)
    stress = 2 * mu * strain
    stress[:, :3] += lam * tr
    return {"strain": strain, "stress": stress, "von_mises": von_mises(stress)}


def von_mises(stress: np.ndarray) -> np.ndarray:
    """Von Mises stress of (N, 6) tensors in XX, YY, ZZ, XY, YZ, XZ order."""
    sx, sy, sz, sxy, syz, sxz = stress.T
    return np.sqrt(0.5 * ((sx - sy) ** 2 + (sy - sz) ** 2 + (sz - sx) ** 2)
                   + 3.0 * (sxy ** 2 + syz ** 2 + sxz ** 2))
