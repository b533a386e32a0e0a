"""The built-in solver: trilinear hexahedra, AMG-preconditioned CG.

The element is the 8-node trilinear hexahedron at 2×2×2 Gauss points, scikit-fem's
``ElementHex1`` with its isoparametric mapping. :func:`hex_geometry` forms the
gradients and ``dx`` itself, in one numba loop (faster and lighter than building
scikit-fem's ``Basis`` at 10⁶ dofs), and the tests check the assembled matrices against
scikit-fem's generic ``asm``. ``element = "C3D8I"`` adds the incompatible modes of
:mod:`.hex8i`, condensed element by element. The measurements behind these
choices are in ``docs/design/fem-solver.md``.

The block pattern (3×3 blocks per node pair, BSR) is built from the node–element
adjacency, and the element matrices are summed straight into it by a numba
kernel, element after element: memory stays linear in the number of elements,
no (element, a, b) index array and no dense global matrix is ever made.
Dirichlet conditions are applied by symmetric elimination in place, keeping the
3×3 blocks; the rows of the prescribed dofs are kept aside for the reactions.
The system is solved by conjugate gradients with a pyamg smoothed-aggregation
preconditioner whose near-nullspace is the six rigid-body modes. Modal analysis
is shift-invert Lanczos (``eigsh``, σ = 0) on the constrained system.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.sparse as sp

from . import hex8i
from .femodel import G_PER_CM3_TO_T_PER_MM3, FEModel, FEModelError, rigid_body_modes

CHUNK = 20000  # elements per chunk of the batched NumPy steps
CHUNK_C3D8I = 4000  # elements per chunk of the 33×33 condensation
ELEMENTS = hex8i.ELEMENTS
#: smoothed aggregation for elasticity: node-block aggregates (BSR 3×3), the rigid-body
#: modes as near-nullspace, a cheap local Jacobi prolongation smoother (6× faster set-up
#: than the default spectral-radius estimate, for a few more CG iterations); one forward
#: block Gauss–Seidel sweep before and one backward after (a symmetric V-cycle at half
#: the sweeps of pyamg's default symmetric pre- and post-smoothing, ~25% less CG time)
AMG_OPTIONS = {"strength": ("symmetric", {"theta": 0.0}), "max_coarse": 500,
               "smooth": ("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}), "improve_candidates": None,
               "coarse_solver": "splu", "presmoother": ("block_gauss_seidel", {"sweep": "forward"}),
               "postsmoother": ("block_gauss_seidel", {"sweep": "backward"})}


@dataclass
class HexGeometry:
    """Shape-function data of a hexahedral mesh at its Gauss points.

    Attributes
    ----------
    grad : (C, Q, 8, 3) ndarray, dN_a/dx_i in 1/mm, local nodes in ``cells`` order
    value : (Q, 8) ndarray, N_a at the reference Gauss points
    dx : (C, Q) ndarray, quadrature weight × |J|, mm³
    cells : (C, 8) int ndarray, the local node order that ``grad`` uses (VTK's)
    det : (C, Q) ndarray, the signed det J (incompatible modes use it)
    points : (P, 3) ndarray, mm
    """

    grad: np.ndarray
    value: np.ndarray
    dx: np.ndarray
    cells: np.ndarray
    det: np.ndarray | None = None
    points: np.ndarray | None = None


@numba.njit(cache=True)
def _hex_gradients(points, cells, dN, grad, det):
    """dN_a/dx_i (C, Q, 8, 3) and det J (C, Q) from the reference gradients dN (Q, 8, 3)."""
    J = np.empty((3, 3))
    inv = np.empty((3, 3))
    for e in range(cells.shape[0]):
        for q in range(dN.shape[0]):
            J[:] = 0.0
            for a in range(8):
                n = cells[e, a]
                for i in range(3):
                    for m in range(3):
                        J[i, m] += points[n, i] * dN[q, a, m]
            d = (J[0, 0] * (J[1, 1] * J[2, 2] - J[1, 2] * J[2, 1]) - J[0, 1] * (J[1, 0] * J[2, 2] - J[1, 2] * J[2, 0])
                 + J[0, 2] * (J[1, 0] * J[2, 1] - J[1, 1] * J[2, 0]))
            det[e, q] = d
            r = 1.0 / d if d != 0.0 else 0.0
            for i in range(3):
                for j in range(3):
                    i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
                    inv[j, i] = (J[i1, j1] * J[i2, j2] - J[i1, j2] * J[i2, j1]) * r
            for a in range(8):
                for i in range(3):
                    grad[e, q, a, i] = dN[q, a, 0] * inv[0, i] + dN[q, a, 1] * inv[1, i] + dN[q, a, 2] * inv[2, i]


def hex_geometry(points: np.ndarray, cells: np.ndarray) -> HexGeometry:
    """Gauss-point data of VTK-ordered hexahedra (2×2×2 points).

    Parameters
    ----------
    points : (P, 3) ndarray, mm
    cells : (C, 8) int ndarray, VTK hexahedron order

    Raises
    ------
    FEModelError
        An element whose Jacobian vanishes or changes sign inside it (inverted or degenerate).
    """
    points = np.ascontiguousarray(points, dtype=float)
    cells = np.ascontiguousarray(cells, dtype=np.int64)
    C, Q = len(cells), len(hex8i.GAUSS_POINTS)
    grad = np.empty((C, Q, 8, 3))
    det = np.empty((C, Q))
    _hex_gradients(points, cells, hex8i.shape_gradients(hex8i.GAUSS_POINTS), grad, det)
    bad = ~((det > 0).all(axis=1) | (det < 0).all(axis=1))
    if bad.any():
        raise FEModelError(f"{int(bad.sum())} hexahedra are inverted or degenerate (a Jacobian that vanishes "
                           f"or changes sign inside the element), the first is element {int(np.argmax(bad))}")
    return HexGeometry(grad=grad, value=hex8i.shape_values(hex8i.GAUSS_POINTS), dx=np.abs(det), cells=cells,
                       det=det, points=points)


@numba.njit(cache=True)
def _block_pattern(cells, n_nodes):
    """CSR pattern of the node-pair blocks (indptr int64, sorted indices int32), from the node–element lists."""
    count = np.zeros(n_nodes + 1, np.int64)
    for e in range(cells.shape[0]):
        for a in range(8):
            count[cells[e, a] + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    owner = np.empty(start[-1], np.int64)
    for e in range(cells.shape[0]):
        for a in range(8):
            n = cells[e, a]
            owner[fill[n]] = e
            fill[n] += 1
    mark = np.full(n_nodes, -1, np.int64)
    indptr = np.zeros(n_nodes + 1, np.int64)
    for r in range(n_nodes):
        k = 0
        for t in range(start[r], start[r + 1]):
            for b in range(8):
                c = cells[owner[t], b]
                if mark[c] != r:
                    mark[c] = r
                    k += 1
        indptr[r + 1] = indptr[r] + k
    indices = np.empty(indptr[-1], np.int32)
    mark[:] = -1
    for r in range(n_nodes):
        k = indptr[r]
        for t in range(start[r], start[r + 1]):
            for b in range(8):
                c = cells[owner[t], b]
                if mark[c] != r:
                    mark[c] = r
                    indices[k] = c
                    k += 1
        indices[indptr[r]:k] = np.sort(indices[indptr[r]:k])
    return indptr, indices


@numba.njit(cache=True, inline="always")
def _find(indices, lo, hi, c):
    while lo < hi:
        mid = (lo + hi) // 2
        if indices[mid] < c:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(cache=True)
def _add_hex8_stiffness(kdata, indptr, indices, cells, grad, dx, lam, mu):
    """Sum the C3D8 element stiffnesses into the BSR data (nb, 3, 3), element by element."""
    P = np.empty((8, 8, 3, 3))
    for e in range(cells.shape[0]):
        P[:] = 0.0
        for q in range(dx.shape[1]):
            w = dx[e, q]
            for a in range(8):
                for i in range(3):
                    ga = grad[e, q, a, i] * w
                    for b in range(8):
                        for j in range(3):
                            P[a, b, i, j] += ga * grad[e, q, b, j]
        lm, m = lam[e], mu[e]
        for a in range(8):
            row = cells[e, a]
            for b in range(8):
                k = _find(indices, indptr[row], indptr[row + 1], cells[e, b])
                s = m * (P[a, b, 0, 0] + P[a, b, 1, 1] + P[a, b, 2, 2])
                for i in range(3):
                    for j in range(3):
                        kdata[k, i, j] += lm * P[a, b, i, j] + m * P[a, b, j, i]
                    kdata[k, i, i] += s


@numba.njit(cache=True)
def _add_blocks(kdata, indptr, indices, cells, Ke):
    """Sum element matrices Ke (c, 24, 24), dofs ``3 a + i``, into the BSR data."""
    for e in range(cells.shape[0]):
        for a in range(8):
            row = cells[e, a]
            for b in range(8):
                k = _find(indices, indptr[row], indptr[row + 1], cells[e, b])
                for i in range(3):
                    for j in range(3):
                        kdata[k, i, j] += Ke[e, 3 * a + i, 3 * b + j]


@numba.njit(cache=True)
def _add_mass(mdata, indptr, indices, cells, value, dx, rho):
    """Sum the consistent scalar mass ∫ ρ N_a N_b dV into one value per block."""
    for e in range(cells.shape[0]):
        for a in range(8):
            row = cells[e, a]
            for b in range(8):
                k = _find(indices, indptr[row], indptr[row + 1], cells[e, b])
                s = 0.0
                for q in range(dx.shape[1]):
                    s += value[q, a] * value[q, b] * dx[e, q]
                mdata[k] += rho[e] * s


def _check_element(element: str) -> None:
    if element not in ELEMENTS:
        raise FEModelError(f"element = {element!r}: pick one of {', '.join(map(repr, ELEMENTS))}")


def assemble(geometry: HexGeometry, n_nodes: int, *, E: np.ndarray, nu: np.ndarray,
             rho: np.ndarray | None = None, element: str = "C3D8") -> tuple[sp.bsr_matrix, sp.bsr_matrix | None]:
    """Stiffness (N/mm) and, with ``rho``, consistent mass (t) matrices, 3×3-block sparse.

    Parameters
    ----------
    geometry : from :func:`hex_geometry`
    n_nodes : P
    E, nu : (C,) ndarray, MPa and 1
    rho : (C,) ndarray in g/cm³, or None for no mass matrix
    element : ``"C3D8"`` (full integration) or ``"C3D8I"`` (incompatible modes, condensed);
        the mass matrix is the trilinear one for both

    Returns
    -------
    K, M : (3 P, 3 P) ``scipy.sparse.bsr_matrix``; dofs interleaved ``3 * node + axis``
    """
    _check_element(element)
    cells = geometry.cells
    C = len(cells)
    E = np.broadcast_to(np.asarray(E, float), (C,))
    nu = np.broadcast_to(np.asarray(nu, float), (C,))
    indptr, indices = _block_pattern(cells, n_nodes)
    kdata = np.zeros((len(indices), 3, 3))
    lam = np.ascontiguousarray(E * nu / ((1 + nu) * (1 - 2 * nu)))
    mu = np.ascontiguousarray(E / (2 * (1 + nu)))
    if element == "C3D8":
        _add_hex8_stiffness(kdata, indptr, indices, cells, geometry.grad, geometry.dx, lam, mu)
    else:
        if geometry.points is None or geometry.det is None:
            raise FEModelError("element = 'C3D8I' needs the geometry's points and Jacobians (use hex_geometry)")
        for s in range(0, C, CHUNK_C3D8I):
            e = slice(s, min(C, s + CHUNK_C3D8I))
            Ke = hex8i.condensed_stiffness(geometry.points[cells[e]], geometry.grad[e], geometry.dx[e],
                                           geometry.det[e], lam[e], mu[e])
            _add_blocks(kdata, indptr, indices, cells[e], Ke)
    shape = (3 * n_nodes, 3 * n_nodes)
    K = sp.bsr_matrix((kdata, indices, indptr), shape=shape)
    M = None
    if rho is not None:
        r = np.ascontiguousarray(np.broadcast_to(np.asarray(rho, float), (C,)) * G_PER_CM3_TO_T_PER_MM3)
        mdata = np.zeros(len(indices))
        _add_mass(mdata, indptr, indices, cells, geometry.value, geometry.dx, r)
        M = sp.bsr_matrix((mdata[:, None, None] * np.eye(3), indices.copy(), indptr.copy()), shape=shape)
    return K, M


@numba.njit(cache=True)
def _eliminate(data, indptr, indices, keep, scale):
    for r in range(indptr.shape[0] - 1):
        for k in range(indptr[r], indptr[r + 1]):
            c = indices[k]
            for i in range(3):
                for j in range(3):
                    data[k, i, j] *= keep[3 * r + i] * keep[3 * c + j]
                if c == r and keep[3 * r + i] == 0.0:
                    data[k, i, i] = scale


def _block_rows(K: sp.bsr_matrix, nodes: np.ndarray) -> sp.bsr_matrix:
    """The block rows ``nodes`` of a BSR matrix, as a (3 len(nodes), n) BSR matrix (copied)."""
    lo, hi = K.indptr[nodes], K.indptr[nodes + 1]
    counts = hi - lo
    take = np.repeat(lo - np.cumsum(np.r_[0, counts[:-1]]), counts) + np.arange(counts.sum())
    indptr = np.r_[0, np.cumsum(counts)]
    return sp.bsr_matrix((K.data[take], K.indices[take], indptr), shape=(3 * len(nodes), K.shape[1]))


def constrain(K: sp.bsr_matrix, fixed: np.ndarray, values: np.ndarray, f: np.ndarray, *,
              in_place: bool = False):
    """Symmetric elimination of prescribed dofs, keeping K's 3×3 blocks.

    Returns ``(A, b)``: A has the prescribed rows and columns zeroed and a unit-scaled
    diagonal there, b = f − K u_D on the free dofs and the scaled values on the
    prescribed ones, so that A x = b gives x = u on every dof. With ``in_place``,
    A is K itself, modified (no copy of its data).
    """
    n = K.shape[0]
    u_d = np.zeros(n)
    u_d[fixed] = values
    b = f - K @ u_d
    keep = np.ones(n)
    keep[fixed] = 0.0
    scale = float(K.diagonal().mean())
    A = K if in_place else K.copy()
    _eliminate(A.data, A.indptr.astype(np.int64), A.indices, keep, scale)
    b[fixed] = scale * values
    return A, b


def amg_cg(A, ml, b: np.ndarray, *, x0: np.ndarray | None = None, rtol: float = 1e-10,
           maxiter: int = 2000) -> tuple[np.ndarray, list[float]]:
    """CG on A x = b preconditioned by one V-cycle of ``ml`` (a pyamg hierarchy of A).

    The V-cycle is called directly: pyamg's own ``aspreconditioner`` runs it through
    ``solve(maxiter=1)``, which adds two residuals on the finest level (two products
    with A) to every CG iteration. Returns x and the residual norms, one per iteration
    and the initial one.
    """
    import pyamg
    import scipy.sparse.linalg as sla

    def vcycle(r):
        if len(ml.levels) == 1:  # a problem below max_coarse: the coarse solver alone
            return ml.coarse_solver(ml.levels[0].A, np.ravel(r))
        z = np.zeros(A.shape[0])
        ml._MultilevelSolver__solve(0, z, np.ravel(r), "V")
        return z

    residuals: list[float] = []
    M = sla.LinearOperator(A.shape, matvec=vcycle, dtype=float)
    x, _ = pyamg.krylov.cg(A, b, x0=x0, tol=rtol, maxiter=maxiter, M=M, residuals=residuals)
    return x, residuals


@dataclass
class StaticSolution:
    displacement: np.ndarray  # (P, 3) mm
    reaction: np.ndarray  # (3 P,) N, K u - f
    iterations: int
    residual: float  # ||b - A x|| / ||b||
    seconds: dict = field(default_factory=dict)


def solve_static(model: FEModel, *, rtol: float = 1e-10, maxiter: int = 2000,
                 geometry: HexGeometry | None = None, element: str = "C3D8") -> StaticSolution:
    """Linear static solution of ``model`` by AMG-preconditioned CG.

    Parameters
    ----------
    model : an :class:`~.femodel.FEModel`
    rtol : relative residual at which CG stops
    maxiter : CG iterations at most
    geometry : :func:`hex_geometry` of the model, if already made
    element : ``"C3D8"`` or ``"C3D8I"`` (see :func:`assemble`)

    Returns
    -------
    :class:`StaticSolution` with displacement (P, 3) in mm and nodal reactions in N
    """
    import pyamg

    _check_element(element)
    t0 = time.perf_counter()
    geometry = geometry or hex_geometry(model.points, model.cells)
    t1 = time.perf_counter()
    K, _ = assemble(geometry, len(model.points), E=model.E, nu=model.nu, element=element)
    t2 = time.perf_counter()
    fixed = np.asarray(model.fixed, np.int64)
    nodes = np.unique(fixed // 3)
    K_fixed = _block_rows(K, nodes)  # kept for the reactions
    A, b = constrain(K, fixed, model.fixed_values, model.forces, in_place=True)
    del K
    t3 = time.perf_counter()
    ml = pyamg.smoothed_aggregation_solver(A, B=rigid_body_modes(model.points), **AMG_OPTIONS)
    t4 = time.perf_counter()
    x0 = np.zeros_like(b)
    x0[fixed] = model.fixed_values
    x, residuals = amg_cg(A, ml, b, x0=x0, rtol=rtol, maxiter=maxiter)
    del ml
    t5 = time.perf_counter()
    x[fixed] = model.fixed_values
    reaction = A @ x - b  # K u - f on the free dofs, as u = u_D on the prescribed ones
    nb = float(np.linalg.norm(b)) or 1.0
    residual = float(np.linalg.norm(reaction)) / nb  # (b - A x vanishes on the prescribed dofs)
    row = 3 * np.searchsorted(nodes, fixed // 3) + fixed % 3
    reaction[fixed] = (K_fixed @ x)[row] - model.forces[fixed]
    return StaticSolution(displacement=x.reshape(-1, 3), reaction=reaction, iterations=len(residuals) - 1,
                          residual=residual,
                          seconds={"geometry": t1 - t0, "assemble": t2 - t1, "constrain": t3 - t2,
                                   "setup": t4 - t3, "solve": t5 - t4, "reaction": time.perf_counter() - t5})


@dataclass
class ModalSolution:
    frequencies: np.ndarray  # (k,) Hz
    modes: np.ndarray  # (k, P, 3), each scaled to a largest displacement of 1
    seconds: dict = field(default_factory=dict)


def solve_modal(model: FEModel, *, modes: int = 6, direct_limit: int = 60000,
                rtol: float = 1e-10, geometry: HexGeometry | None = None, element: str = "C3D8") -> ModalSolution:
    """The lowest ``modes`` natural frequencies: shift-invert Lanczos about σ = 0.

    The constrained dofs are removed. Up to ``direct_limit`` free dofs the inverse
    is a sparse LU factorisation; beyond, each application is an AMG-preconditioned
    CG solve to ``rtol``, so memory stays linear in the mesh size. ``element``: see
    :func:`assemble`.
    """
    import scipy.sparse.linalg as sla

    _check_element(element)
    t0 = time.perf_counter()
    geometry = geometry or hex_geometry(model.points, model.cells)
    K, M = assemble(geometry, len(model.points), E=model.E, nu=model.nu, rho=model.rho, element=element)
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
        Kr = Kf.tocsr()
        ml = pyamg.smoothed_aggregation_solver(Kr, B=B, **AMG_OPTIONS)

        def inv(v):
            return amg_cg(Kr, ml, np.asarray(v).ravel(), rtol=rtol, maxiter=1000)[0]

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
    these are tensor components); ``von_mises`` (C,) MPa. The incompatible modes of
    C3D8I average to zero over each element (Taylor's correction), so the averages
    are the same for both elements.
    """
    C = len(geometry.cells)
    strain = np.empty((C, 6))
    for s in range(0, C, CHUNK):
        e = slice(s, min(C, s + CHUNK))
        ue = displacement[geometry.cells[e]]  # (c, 8, 3)
        w = geometry.dx[e] / geometry.dx[e].sum(axis=1, keepdims=True)
        mean_grad = np.einsum("cqai,cq->cai", geometry.grad[e], w)  # volume-averaged dN_a/dx_i
        g = np.einsum("cai,caj->cji", mean_grad, ue)  # du_j/dx_i -> (c, j, i)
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
