"""Stable Neo-Hookean energy on linear and quadratic tetrahedra: per-element energy, gradient and Hessian
(numba). The linear-tet kernels come first; the quadratic (10-node) ones, which treat each quadrature point
as a constant-F element with D nodes, at the end of the module.

Energy density (Smith, de Goes, Kim 2018, "Stable Neo-Hookean Flesh Simulation", in the form of
Kim & Eberle 2022, "Dynamic Deformables", eq. 6.7, without the optional log term):

    Psi(F) = mu/2 (I_C - 3) - mu (J - 1) + lam/2 (J - 1)^2,     I_C = tr(F^T F), J = det F

It is rest-stable (P(I) = 0), finite under inversion (J <= 0 is allowed, unlike log(J) Neo-Hookean) and
its small-strain limit is linear elasticity with shear modulus mu and first Lame parameter lam - mu.
So to match a material of Young's modulus E and Poisson ratio nu we set
    mu = mu_L,   lam = lam_L + mu_L     (mu_L, lam_L: classical Lame parameters of E, nu).
First Piola-Kirchhoff stress:  P = mu F + (lam (J - 1) - mu) cof(F),  cof(F) = dJ/dF.
Its derivative: dP_ij/dF_kl = mu d_ik d_jl + lam cof_ij cof_kl + (lam (J - 1) - mu) d cof_ij / dF_kl,
with d cof_ij / dF_kl = eps_ikb eps_jld F_bd (one non-zero term for i != k, j != l).

Displacement gradient on a linear tet: F = sum_a x_a (x) grad N_a with constant shape-function
gradients grad N_a (rows of Dm^-1 for a = 1..3, minus their sum for a = 0).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from kinesoft.hand.tetmesh import P2_EDGES, p2_shape, p2_shape_derivatives  # noqa: F401 (re-exported)


def material_parameters(youngs_modulus: float, poisson_ratio: float) -> tuple[float, float]:
    """Stable Neo-Hookean (mu, lam) in Pa matching linear elasticity with E [Pa], nu [-] at small strain."""
    E, nu = float(youngs_modulus), float(poisson_ratio)
    if not (E > 0 and np.isfinite(E)):
        raise ValueError(f"Young's modulus must be positive and finite, got {E} Pa")
    if not (0.0 <= nu < 0.5):
        raise ValueError(f"Poisson ratio must be in [0, 0.5), got {nu}")
    mu_l = E / (2.0 * (1.0 + nu))
    lam_l = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return mu_l, lam_l + mu_l


def precompute_elements(rest: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape-function gradients and rest volumes of linear tets.

    rest: [N, 3] m, tets: [M, 4] vertex indices, positively oriented.
    Returns grad_n: [M, 4, 3] 1/m (gradient of each vertex's shape function), volume: [M] m^3.
    """
    x = rest[tets]  # [M, 4, 3]
    dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)  # columns
    det = np.linalg.det(dm)
    if np.any(det <= 0):
        bad = int(np.argmin(det))
        raise ValueError(f"tet {bad} has non-positive rest volume {det[bad] / 6:.3e} m^3 (inverted or flat)")
    dm_inv = np.linalg.inv(dm)  # [M, 3, 3]; row a-1 is grad N_a
    grad_n = np.empty((len(tets), 4, 3))
    grad_n[:, 1:] = dm_inv
    grad_n[:, 0] = -dm_inv.sum(axis=1)
    return grad_n, det / 6.0


@nb.njit(cache=True, inline="always")
def _deformation_gradient(x, tet, g):
    """F [3, 3] of one element: x [N, 3] m at its nodes tet [D] (4 for a linear tet, 10 for a quadratic one's
    quadrature point) with shape-function gradients g [D, 3] 1/m."""
    f = np.zeros((3, 3))
    for a in range(tet.shape[0]):
        v = tet[a]
        for i in range(3):
            for j in range(3):
                f[i, j] += x[v, i] * g[a, j]
    return f


@nb.njit(cache=True, inline="always")
def _cofactor(f):
    c = np.empty((3, 3))
    c[0, 0] = f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1]
    c[0, 1] = f[1, 2] * f[2, 0] - f[1, 0] * f[2, 2]
    c[0, 2] = f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0]
    c[1, 0] = f[0, 2] * f[2, 1] - f[0, 1] * f[2, 2]
    c[1, 1] = f[0, 0] * f[2, 2] - f[0, 2] * f[2, 0]
    c[1, 2] = f[0, 1] * f[2, 0] - f[0, 0] * f[2, 1]
    c[2, 0] = f[0, 1] * f[1, 2] - f[0, 2] * f[1, 1]
    c[2, 1] = f[0, 2] * f[1, 0] - f[0, 0] * f[1, 2]
    c[2, 2] = f[0, 0] * f[1, 1] - f[0, 1] * f[1, 0]
    return c


@nb.njit(cache=True, inline="always")
def _kinematics(x, tet, g):
    """(F, cof F, J) of one tet: the deformation gradient [3, 3], its cofactor [3, 3] and determinant."""
    f = _deformation_gradient(x, tet, g)
    c = _cofactor(f)
    return f, c, f[0, 0] * c[0, 0] + f[0, 1] * c[0, 1] + f[0, 2] * c[0, 2]


@nb.njit(cache=True)
def elastic_energy(x, tets, grad_n, volume, mu, lam):
    """Total elastic energy [J] of deformed positions x: [N, 3] m. mu, lam: [M] Pa per element."""
    e = 0.0
    for m in range(tets.shape[0]):
        f = _deformation_gradient(x, tets[m], grad_n[m])
        ic = 0.0
        for i in range(3):
            for j in range(3):
                ic += f[i, j] * f[i, j]
        jd = (
            f[0, 0] * (f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1])
            - f[0, 1] * (f[1, 0] * f[2, 2] - f[1, 2] * f[2, 0])
            + f[0, 2] * (f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0])
        )
        psi = 0.5 * mu[m] * (ic - 3.0) - mu[m] * (jd - 1.0) + 0.5 * lam[m] * (jd - 1.0) ** 2
        e += volume[m] * psi
    return e


@nb.njit(cache=True)
def elastic_gradient(x, tets, grad_n, volume, mu, lam, out):
    """Adds the elastic energy gradient (= minus the elastic nodal force) [N] into out: [N, 3]."""
    for m in range(tets.shape[0]):
        tet = tets[m]
        g = grad_n[m]
        f, c, jd = _kinematics(x, tet, g)
        s = lam[m] * (jd - 1.0) - mu[m]
        for a in range(4):
            v = tet[a]
            for i in range(3):
                acc = 0.0
                for j in range(3):
                    acc += (mu[m] * f[i, j] + s * c[i, j]) * g[a, j]
                out[v, i] += volume[m] * acc


@nb.njit(cache=True)
def _nearly_psd(a):
    """True if a (9 x 9 symmetric) + 1e-9 tr(a) I has a Cholesky factor, i.e. min eig >~ -1e-9 tr(a).

    Most elements are positive semi-definite even when the assembled matrix is not; this ~100-flop
    test lets the projection skip their eigendecomposition.
    """
    n = a.shape[0]
    shift = 0.0
    for i in range(n):
        shift += a[i, i]
    shift = 1e-9 * abs(shift) + 1e-300
    lo = np.empty((n, n))
    for j in range(n):
        d = a[j, j] + shift
        for k in range(j):
            d -= lo[j, k] * lo[j, k]
        if d <= 0.0:
            return False
        d = np.sqrt(d)
        lo[j, j] = d
        for i in range(j + 1, n):
            v = a[i, j]
            for k in range(j):
                v -= lo[i, k] * lo[j, k]
            lo[i, j] = v / d
    return True


@nb.njit(cache=True, inline="always")
def _dpdf(f, c, jd, mu, lam, eps3, a9, project):
    """dP_ij / dF_kl [9, 9] (row-major (i, j)) of the stable Neo-Hookean energy at (F, cof F, J), written into
    a9; with project, its PSD projection (eigenvalues clipped at 0; a new array) where a9 is not nearly PSD."""
    s = lam * (jd - 1.0) - mu
    for i in range(3):
        for j in range(3):
            for k in range(3):
                for l in range(3):
                    v = lam * c[i, j] * c[k, l]
                    if i == k and j == l:
                        v += mu
                    if i != k and j != l:
                        v += s * eps3[i, k] * eps3[j, l] * f[3 - i - k, 3 - j - l]
                    a9[3 * i + j, 3 * k + l] = v
    if project and not _nearly_psd(a9):
        w, q = np.linalg.eigh(a9)
        if w[0] < 0.0:
            for r in range(9):
                if w[r] < 0.0:
                    w[r] = 0.0
            return (q * w) @ q.T
    return a9


@nb.njit(cache=True)
def _elastic_hessian_blocks(x, tets, grad_n, volume, mu, lam, index, out):
    """The exact (unprojected) element Hessians of elastic_hessian_assemble, in closed form per vertex pair:

        H_ab = V (mu (g_a . g_b) I + lam (C g_a)(C g_b)^T - s [F (g_a x g_b)]_x),   s = lam (J - 1) - mu,

    g_a = grad N_a, C = cof F, [w]_x the cross-product matrix: the three parts of dP/dF (mu I, lam C (x) C and
    s dC/dF, with dC_ij/dF_kl = eps_ikm eps_jln F_mn) contracted with g_a, g_b. The upper blocks (b >= a)
    are computed and mirrored: ~600 flops a tet against ~3000 through the 9 x 9 dP/dF."""
    cg = np.empty((4, 3))
    blk = np.empty((3, 3))
    for m in range(tets.shape[0]):
        tet = tets[m]
        g = grad_n[m]
        f, c, jd = _kinematics(x, tet, g)
        vol = volume[m]
        vmu, vlam, vs = vol * mu[m], vol * lam[m], vol * (lam[m] * (jd - 1.0) - mu[m])
        for a in range(4):
            for i in range(3):
                cg[a, i] = c[i, 0] * g[a, 0] + c[i, 1] * g[a, 1] + c[i, 2] * g[a, 2]
        base = m * 144
        for a in range(4):
            for b in range(a, 4):
                gg = g[a, 0] * g[b, 0] + g[a, 1] * g[b, 1] + g[a, 2] * g[b, 2]
                for i in range(3):
                    for k in range(3):
                        blk[i, k] = vlam * cg[a, i] * cg[b, k]
                    blk[i, i] += vmu * gg
                if b != a:  # (g_a x g_a = 0: the diagonal blocks have no cofactor-derivative part)
                    n0 = g[a, 1] * g[b, 2] - g[a, 2] * g[b, 1]
                    n1 = g[a, 2] * g[b, 0] - g[a, 0] * g[b, 2]
                    n2 = g[a, 0] * g[b, 1] - g[a, 1] * g[b, 0]
                    w0 = vs * (f[0, 0] * n0 + f[0, 1] * n1 + f[0, 2] * n2)
                    w1 = vs * (f[1, 0] * n0 + f[1, 1] * n1 + f[1, 2] * n2)
                    w2 = vs * (f[2, 0] * n0 + f[2, 1] * n1 + f[2, 2] * n2)
                    blk[0, 1] += w2
                    blk[0, 2] -= w1
                    blk[1, 0] -= w2
                    blk[1, 2] += w0
                    blk[2, 0] += w1
                    blk[2, 1] -= w0
                for i in range(3):
                    for k in range(3):
                        e = index[base + (3 * a + i) * 12 + 3 * b + k]
                        if e >= 0:
                            out[e] += blk[i, k]
                        if b != a:
                            e = index[base + (3 * b + k) * 12 + 3 * a + i]
                            if e >= 0:
                                out[e] += blk[i, k]


@nb.njit(cache=True)
def elastic_hessian_assemble(x, tets, grad_n, volume, mu, lam, project, index, out):
    """Element Hessians [M, 12, 12] N/m added straight into sparse-matrix data.

    index: [M * 144] position in `out` of each element entry (row-major 12 x 12, dof order vertex-major,
    xyz within a vertex), -1 for entries on clamped DOFs. Assembling in the element loop avoids
    writing and re-reading 1.3 M block entries per Newton step for a 9k-tet finger.

    project: if True each element's dP/dF is projected onto the PSD cone (eigenvalues clamped at 0),
    which makes the assembled matrix positive semi-definite far from equilibrium (Teran et al. 2005).
    Without projection the blocks come in closed form (_elastic_hessian_blocks, the same values to
    rounding, 1.7x faster).
    """
    if not project:
        _elastic_hessian_blocks(x, tets, grad_n, volume, mu, lam, index, out)
        return
    eps3 = np.array([[0.0, 1.0, -1.0], [-1.0, 0.0, 1.0], [1.0, -1.0, 0.0]])
    a9 = np.empty((9, 9))
    t = np.empty((3, 3, 4, 3))
    for m in range(tets.shape[0]):
        tet = tets[m]
        g = grad_n[m]
        f, c, jd = _kinematics(x, tet, g)
        h9 = _dpdf(f, c, jd, mu[m], lam[m], eps3, a9, project)
        # H[3a+i, 3b+k] = V sum_jl h9[ij, kl] g[a, j] g[b, l]
        for i in range(3):
            for j in range(3):
                for b in range(4):
                    for k in range(3):
                        acc = 0.0
                        for l in range(3):
                            acc += h9[3 * i + j, 3 * k + l] * g[b, l]
                        t[i, j, b, k] = acc
        vol = volume[m]
        for a in range(4):
            for i in range(3):
                for b in range(4):
                    for k in range(3):
                        acc = 0.0
                        for j in range(3):
                            acc += g[a, j] * t[i, j, b, k]
                        e = index[m * 144 + (3 * a + i) * 12 + 3 * b + k]
                        if e >= 0:
                            out[e] += vol * acc


@nb.njit(cache=True)
def min_jacobian(x, tets, grad_n):
    """Smallest det F over all elements (<= 0 means some element is inverted)."""
    best = np.inf
    for m in range(tets.shape[0]):
        f = _deformation_gradient(x, tets[m], grad_n[m])
        jd = (
            f[0, 0] * (f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1])
            - f[0, 1] * (f[1, 0] * f[2, 2] - f[1, 2] * f[2, 0])
            + f[0, 2] * (f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0])
        )
        if jd < best:
            best = jd
    return best


@nb.njit(cache=True)
def scatter_add(values, index, out):
    """out[index[e]] += values[e] for flat arrays (the sparse-matrix assembly step)."""
    for e in range(index.shape[0]):
        k = index[e]
        if k >= 0:
            out[k] += values[e]


# ---- quadratic (10-node) tetrahedra ---------------------------------------------------------------
#
# Node order of a 10-node tet: corners 0..3, then the mid-edge nodes of edges P2_EDGES in that order;
# shape functions (hand.tetmesh.p2_shape, geometry) of the barycentric coordinates l (l_0 = 1 - xi_1 - xi_2
# - xi_3, l_k = xi_k): corners l_i (2 l_i - 1), edges 4 l_i l_j. The elements are isoparametric (a mid-edge
# node off the straight edge, e.g. on a curved skin, curves the tet), integrated with the 4-point rule that
# is exact for degree 2 (the stiffness of a straight-sided quadratic tet, grad N_a . grad N_b, is of degree 2;
# its 4 x 6 strain samples are just enough for the 24 non-rigid modes, and all its weights are positive).
# The elastic kernels below treat each (tet, quadrature point) pair as one constant-F "element" with the
# tet's 10 nodes, shape-function gradients [10, 3] and weight w_q det J / 6; they serve any node count D.

_QA, _QB = 0.5854101966249685, 0.1381966011250105  # (5 + 3 sqrt 5) / 20, (5 - sqrt 5) / 20
P2_QUADRATURE_POINTS = np.array([[_QA, _QB, _QB, _QB], [_QB, _QA, _QB, _QB], [_QB, _QB, _QA, _QB],
                                 [_QB, _QB, _QB, _QA]])  # [4, 4] barycentric coordinates
P2_QUADRATURE_WEIGHTS = np.full(4, 0.25)  # fractions of the reference volume; they sum to 1


def precompute_quadratic(rest: np.ndarray, tets10: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape-function gradients and quadrature weights of (possibly curved) 10-node tets.

    rest: [N, 3] m; tets10: [M, 10] node indices (corners positively oriented, edge nodes as P2_EDGES).
    Returns grad_n [M, 4, 10, 3] 1/m (per quadrature point, d N_a / d X) and weight [M, 4] m^3
    (w_q det J / 6: the volume each quadrature point stands for; a row sums to the tet's volume).
    Raises ValueError if det J <= 0 at a quadrature point (an edge node pulled so far that the tet folds).
    """
    x = np.asarray(rest, float)[np.asarray(tets10, np.int64)]  # [M, 10, 3]
    dn = p2_shape_derivatives(P2_QUADRATURE_POINTS)  # [Q, 10, 3]
    jac = np.einsum("mad,qak->mqdk", x, dn, optimize=True)  # [M, Q, 3, 3] dX_d / dxi_k
    det = np.linalg.det(jac)
    if np.any(det <= 0):
        bad = int(np.argmin(det.min(axis=1)))
        raise ValueError(f"quadratic tet {bad} has a non-positive Jacobian {det[bad].min():.3e} m^3 at a "
                         "quadrature point (inverted or too curved)")
    jinv = np.linalg.inv(jac)  # [M, Q, 3, 3] dxi_k / dX_d
    grad_n = np.ascontiguousarray(np.einsum("qak,mqkd->mqad", dn, jinv, optimize=True))
    return grad_n, det * P2_QUADRATURE_WEIGHTS[None, :] / 6.0


@nb.njit(cache=True)
def qp_elastic_energy(x, elems, grad_n, weight, mu, lam):
    """Total elastic energy [J] of x [N, 3] m on elements with quadrature points.

    elems: [M, D] node indices; grad_n: [M, Q, D, 3] 1/m; weight: [M, Q] m^3; mu, lam: [M] Pa."""
    e = 0.0
    for m in range(elems.shape[0]):
        for q in range(grad_n.shape[1]):
            f, c, jd = _kinematics(x, elems[m], grad_n[m, q])
            ic = 0.0
            for i in range(3):
                for j in range(3):
                    ic += f[i, j] * f[i, j]
            psi = 0.5 * mu[m] * (ic - 3.0) - mu[m] * (jd - 1.0) + 0.5 * lam[m] * (jd - 1.0) ** 2
            e += weight[m, q] * psi
    return e


@nb.njit(cache=True)
def qp_elastic_gradient(x, elems, grad_n, weight, mu, lam, out):
    """Adds the elastic energy gradient [N] into out: [N, 3] (arguments as qp_elastic_energy)."""
    nd = elems.shape[1]
    for m in range(elems.shape[0]):
        nodes = elems[m]
        for q in range(grad_n.shape[1]):
            g = grad_n[m, q]
            f, c, jd = _kinematics(x, nodes, g)
            s = lam[m] * (jd - 1.0) - mu[m]
            w = weight[m, q]
            for a in range(nd):
                v = nodes[a]
                for i in range(3):
                    acc = 0.0
                    for j in range(3):
                        acc += (mu[m] * f[i, j] + s * c[i, j]) * g[a, j]
                    out[v, i] += w * acc


@nb.njit(cache=True)
def qp_elastic_hessian_assemble(x, elems, grad_n, weight, mu, lam, project, index, out):
    """Element Hessians [M, 3D, 3D] N/m (summed over each element's quadrature points) added straight
    into sparse-matrix data.

    index: [M * 9 D^2] position in `out` of each element entry (row-major 3D x 3D, dofs node-major, xyz
    within a node), -1 for clamped DOFs. Without projection each quadrature point contributes the closed
    form of _elastic_hessian_blocks (valid for any node count: F is linear in the nodes); with `project`
    each quadrature point's 9 x 9 dP/dF is clamped to the PSD cone first, so the sum over quadrature points
    (positive weights) is PSD as well.
    """
    nd = elems.shape[1]
    n3 = 3 * nd
    eps3 = np.array([[0.0, 1.0, -1.0], [-1.0, 0.0, 1.0], [1.0, -1.0, 0.0]])
    a9 = np.empty((9, 9))
    t = np.empty((3, 3, nd, 3))
    cg = np.empty((nd, 3))
    loc = np.empty((n3, n3))
    for m in range(elems.shape[0]):
        nodes = elems[m]
        loc[:, :] = 0.0
        for q in range(grad_n.shape[1]):
            g = grad_n[m, q]
            f, c, jd = _kinematics(x, nodes, g)
            w = weight[m, q]
            if not project:
                vmu, vlam, vs = w * mu[m], w * lam[m], w * (lam[m] * (jd - 1.0) - mu[m])
                for a in range(nd):
                    for i in range(3):
                        cg[a, i] = c[i, 0] * g[a, 0] + c[i, 1] * g[a, 1] + c[i, 2] * g[a, 2]
                for a in range(nd):
                    for b in range(a, nd):
                        gg = g[a, 0] * g[b, 0] + g[a, 1] * g[b, 1] + g[a, 2] * g[b, 2]
                        for i in range(3):
                            for k in range(3):
                                loc[3 * a + i, 3 * b + k] += vlam * cg[a, i] * cg[b, k]
                            loc[3 * a + i, 3 * b + i] += vmu * gg
                        if b != a:
                            n0 = g[a, 1] * g[b, 2] - g[a, 2] * g[b, 1]
                            n1 = g[a, 2] * g[b, 0] - g[a, 0] * g[b, 2]
                            n2 = g[a, 0] * g[b, 1] - g[a, 1] * g[b, 0]
                            w0 = vs * (f[0, 0] * n0 + f[0, 1] * n1 + f[0, 2] * n2)
                            w1 = vs * (f[1, 0] * n0 + f[1, 1] * n1 + f[1, 2] * n2)
                            w2 = vs * (f[2, 0] * n0 + f[2, 1] * n1 + f[2, 2] * n2)
                            r, s = 3 * a, 3 * b
                            loc[r + 0, s + 1] += w2
                            loc[r + 0, s + 2] -= w1
                            loc[r + 1, s + 0] -= w2
                            loc[r + 1, s + 2] += w0
                            loc[r + 2, s + 0] += w1
                            loc[r + 2, s + 1] -= w0
                continue
            h9 = _dpdf(f, c, jd, mu[m], lam[m], eps3, a9, True)
            for i in range(3):
                for j in range(3):
                    for b in range(nd):
                        for k in range(3):
                            acc = 0.0
                            for l in range(3):
                                acc += h9[3 * i + j, 3 * k + l] * g[b, l]
                            t[i, j, b, k] = acc
            for a in range(nd):
                for i in range(3):
                    for b in range(a, nd):
                        for k in range(3):
                            acc = 0.0
                            for j in range(3):
                                acc += g[a, j] * t[i, j, b, k]
                            loc[3 * a + i, 3 * b + k] += w * acc
        # loc holds the upper blocks (b >= a; within a diagonal block every entry): mirror on scatter.
        base = m * n3 * n3
        for a in range(nd):
            for b in range(a, nd):
                for i in range(3):
                    for k in range(3):
                        val = loc[3 * a + i, 3 * b + k]
                        e = index[base + (3 * a + i) * n3 + 3 * b + k]
                        if e >= 0:
                            out[e] += val
                        if b != a:
                            e = index[base + (3 * b + k) * n3 + 3 * a + i]
                            if e >= 0:
                                out[e] += val


@nb.njit(cache=True)
def qp_min_jacobian(x, elems, grad_n):
    """Smallest det F over all elements' quadrature points (<= 0: some element is inverted there)."""
    best = np.inf
    for m in range(elems.shape[0]):
        for q in range(grad_n.shape[1]):
            f, c, jd = _kinematics(x, elems[m], grad_n[m, q])
            if jd < best:
                best = jd
    return best
