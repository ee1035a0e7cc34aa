"""Tetrahedral elastic body: DOF bookkeeping, sparse Hessian pattern, assembly, Newton minimisation.

Quasi-static equilibrium is the minimum of the total potential energy E(x) (elastic + loads); implicit
Euler is the same minimisation with an added inertia term. One Newton solver serves both.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from kinesoft.sim import energy as ke
from kinesoft.sim.linsolve import NotPositiveDefinite, SPDSolver, SystemMatrix


class ElasticBody:
    """Tet mesh with clamped DOFs and a fixed sparse pattern for the reduced Hessian.

    rest: [N, 3] m; tets: [M, 4] linear tets, or [M, 10] quadratic ones (corners, then the mid-edge nodes of
    energy.P2_EDGES; integrated with 4 quadrature points, energy.precompute_quadratic); fixed_dofs: [N, 3]
    bool (True = position prescribed);
    couplings: per load that couples vertices beyond the tets (a cable), a pair
    (vertices [V], cliques): `cliques` lists local-index arrays of vertices coupled densely (a cable
    segment's guide-point vertices); `add_coupling(k, h)` then takes a dense [3V, 3V] Hessian whose
    entries outside the cliques must be zero.
    """

    def __init__(self, rest: np.ndarray, tets: np.ndarray, fixed_dofs: np.ndarray,
                 couplings: Sequence[tuple[np.ndarray, Sequence[np.ndarray]]] = ()):
        self.rest = np.ascontiguousarray(rest, dtype=np.float64)
        self.tets = np.ascontiguousarray(tets, dtype=np.int64)
        if self.tets.ndim != 2 or self.tets.shape[1] not in (4, 10):
            raise ValueError(f"tets must be [M, 4] (linear) or [M, 10] (quadratic), got {self.tets.shape}")
        self.order = 1 if self.tets.shape[1] == 4 else 2
        n = len(self.rest)
        fixed_dofs = np.asarray(fixed_dofs, bool)
        if fixed_dofs.shape != (n, 3):
            raise ValueError(f"fixed_dofs must be [N, 3] = [{n}, 3], got {fixed_dofs.shape}")
        if fixed_dofs.all():
            raise ValueError("every DOF is fixed: nothing to solve")
        if self.order == 1:
            self.grad_n, self.volume = ke.precompute_elements(self.rest, self.tets)
        else:  # grad_n [M, 4, 10, 3] per quadrature point, qp_weight [M, 4] m^3, volume [M] m^3
            self.grad_n, self.qp_weight = ke.precompute_quadratic(self.rest, self.tets)
            self.volume = self.qp_weight.sum(axis=1)
        self.fixed_dofs = fixed_dofs
        self.free = np.flatnonzero(~fixed_dofs.ravel())  # reduced index -> flat dof
        dof_map = np.full(3 * n, -1, dtype=np.int64)
        dof_map[self.free] = np.arange(len(self.free))
        self.dof_map = dof_map
        self.n_free = len(self.free)
        self._build_pattern([(np.asarray(v, np.int64), [np.asarray(c, np.int64) for c in cl])
                             for v, cl in couplings])
        self.set_material(1e5, 1e5, 1000.0)

    # ---- sparse pattern ---------------------------------------------------------------------
    def _dofs(self, verts: np.ndarray) -> np.ndarray:
        """[..., 3*len] reduced dof indices (vertex-major) of vertex arrays."""
        return self.dof_map[(3 * verts[..., :, None] + np.arange(3)).reshape(*verts.shape[:-1], -1)]

    def _build_pattern(self, couplings) -> None:
        n = self.n_free

        def keys_of(d):  # d: [G, D] reduced dofs of dense groups -> [G * D * D] keys (col * n + row)
            r = np.broadcast_to(d[:, :, None], d.shape + (d.shape[1],))
            c = np.broadcast_to(d[:, None, :], r.shape)
            return np.where((r >= 0) & (c >= 0), c * n + r, -1).reshape(-1)

        elem_keys = keys_of(self._dofs(self.tets))  # [M * 144] (linear), [M * 900] (quadratic)
        diag_keys = keys_of(self._dofs(np.arange(len(self.rest))[:, None]))  # [N * 9]
        clique_keys = [keys_of(self._dofs(verts[c][None, :])) for verts, cl in couplings for c in cl]
        every = np.concatenate([elem_keys, diag_keys, *clique_keys])
        uniq = np.unique(every[every >= 0])
        self.indices = (uniq % n).astype(np.int32)
        self.indptr = np.zeros(n + 1, dtype=np.int32)
        np.cumsum(np.bincount(uniq // n, minlength=n), out=self.indptr[1:])
        self.nnz = len(uniq)

        def locate(keys):  # data index of each key, -1 for clamped DOFs or entries not in the pattern
            idx = np.minimum(np.searchsorted(uniq, np.maximum(keys, 0)), len(uniq) - 1)
            return np.where((keys >= 0) & (uniq[idx] == keys), idx, -1).astype(np.int64)

        self.elem_index = locate(elem_keys)
        self.diag_index = locate(diag_keys).reshape(-1, 3, 3)
        self.coupling_index = [locate(keys_of(self._dofs(verts[None, :]))) for verts, _ in couplings]
        self.coupling_dofs = [self._dofs(verts[None, :])[0] for verts, _ in couplings]  # [3V] reduced

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n_free, self.n_free))

    # ---- material ---------------------------------------------------------------------------
    def set_material(self, mu, lam, density) -> None:
        """mu, lam: stable Neo-Hookean parameters [Pa] (scalar or [M]); density: kg/m^3 (scalar or [M])."""
        m = len(self.tets)
        self.mu = np.broadcast_to(np.asarray(mu, float), (m,)).copy()
        self.lam = np.broadcast_to(np.asarray(lam, float), (m,)).copy()
        rho = np.broadcast_to(np.asarray(density, float), (m,))
        if self.order == 1:
            # Lumped mass: a quarter of each tet's mass to each of its vertices.
            self.mass = np.bincount(self.tets.ravel(), weights=np.repeat(rho * self.volume / 4, 4),
                                    minlength=len(self.rest))
        else:
            # HRZ lumping of the quadratic tet's consistent mass (row sums would give the corners -1/20):
            # the diagonal (int N_a^2 dV = V/70 at a corner, 8V/105 at an edge node) scaled to the tet's
            # mass, i.e. 1/36 to each corner and 4/27 to each edge node.
            share = np.array([1 / 36] * 4 + [4 / 27] * 6)
            self.mass = np.bincount(self.tets.ravel(), weights=((rho * self.volume)[:, None] * share).ravel(),
                                    minlength=len(self.rest))

    # ---- elastic terms ----------------------------------------------------------------------
    def energy(self, x: np.ndarray) -> float:
        if self.order == 2:
            return ke.qp_elastic_energy(x, self.tets, self.grad_n, self.qp_weight, self.mu, self.lam)
        return ke.elastic_energy(x, self.tets, self.grad_n, self.volume, self.mu, self.lam)

    def add_gradient(self, x: np.ndarray, g: np.ndarray) -> None:
        if self.order == 2:
            ke.qp_elastic_gradient(x, self.tets, self.grad_n, self.qp_weight, self.mu, self.lam, g)
            return
        ke.elastic_gradient(x, self.tets, self.grad_n, self.volume, self.mu, self.lam, g)

    def add_hessian(self, x: np.ndarray, data: np.ndarray, project: bool) -> None:
        if self.order == 2:
            ke.qp_elastic_hessian_assemble(x, self.tets, self.grad_n, self.qp_weight, self.mu, self.lam,
                                           project, self.elem_index, data)
            return
        ke.elastic_hessian_assemble(x, self.tets, self.grad_n, self.volume, self.mu, self.lam, project,
                                    self.elem_index, data)

    def min_jacobian(self, x: np.ndarray) -> float:
        """Smallest det F over the elements (linear) or their quadrature points (quadratic) at x [N, 3] m."""
        if self.order == 2:
            return ke.qp_min_jacobian(x, self.tets, self.grad_n)
        return ke.min_jacobian(x, self.tets, self.grad_n)

    def add_diag_blocks(self, verts: np.ndarray, blocks: np.ndarray, data: np.ndarray) -> None:
        """data += blocks [P, 3, 3] on the diagonal 3x3 blocks of vertices verts [P]."""
        ke.scatter_add(np.ascontiguousarray(blocks).reshape(-1), self.diag_index[verts].reshape(-1), data)

    def add_coupling(self, k: int, h_local: np.ndarray, data: np.ndarray) -> None:
        """data += dense local Hessian [3V, 3V] of coupling group k."""
        ke.scatter_add(np.ascontiguousarray(h_local).reshape(-1), self.coupling_index[k], data)


class Term:
    """An energy term of the total potential: E(x) [J], gradient [N, 3] N, Hessian into CSC data."""

    def energy(self, x: np.ndarray) -> float:
        raise NotImplementedError

    def add_gradient(self, x: np.ndarray, g: np.ndarray) -> None:
        raise NotImplementedError

    def add_hessian(self, x: np.ndarray, data: np.ndarray, project: bool, lowrank: list) -> None:
        """Adds the Hessian into CSC data; with project=True only a PSD approximation.

        A stiff rank-one part k g g^T goes to `lowrank` as (g over reduced DOFs [n_free], k) instead.
        """


@dataclass
class NewtonResult:
    x: np.ndarray  # [N, 3] m
    converged: bool
    iterations: int
    residual: float  # N, max nodal force imbalance on free DOFs at x
    step: float  # m, max-norm of the last update
    energy: float  # J
    factorizations: int
    cg_iterations: int
    seconds: float
    message: str = ""


@dataclass(frozen=True)
class NewtonOptions:
    max_iterations: int = 60
    tol_step: float = 1e-7  # m: stop when the max-norm of the Newton update falls below
    tol_residual: float = 1e-4  # N: ... and the largest free nodal force imbalance is below this
    armijo: float = 1e-4
    max_halvings: int = 30
    # Inexact Newton: the CG forcing term (relative residual of the linear solve) shrinks with the
    # gradient (Eisenstat & Walker 1996, choice 2), from `forcing_max` down to `forcing_min`.
    forcing_max: float = 1e-3  # a loose first solve leaves soft bending modes unresolved
    forcing_min: float = 1e-8
    # No oversolving: the linear residual r = H dx + g is what the next gradient is made of (to first
    # order), so solving below `oversolve * tol_residual` (2-norm, N; it bounds the max-norm that the
    # stopping test reads) buys nothing. Near the minimum this turns the last, confirming Newton step
    # into one stale-factor solve instead of ~8 CG iterations. The stopping test is unchanged.
    oversolve: float = 0.1
    forcing_cap: float = 0.5  # the loosest relative residual the floor above may ask for


def newton_minimize(body: ElasticBody, terms: Sequence[Term], x0: np.ndarray, solver: SPDSolver,
                    opts: NewtonOptions = NewtonOptions(),
                    callback: Callable[[int, float, float], None] | None = None) -> NewtonResult:
    """Minimise body energy + sum(terms) over free DOFs from x0: [N, 3] m (fixed DOFs stay at x0).

    Newton with a backtracking (Armijo) line search on the energy; direction from `solver`
    (stale-factor PCG or a fresh factorisation); an element-wise PSD projection of the Hessian is used
    only when the exact one is not positive definite.
    """
    t0 = time.perf_counter()
    f0, c0 = solver.stats.factorizations, solver.stats.cg_iterations
    x = np.array(x0, dtype=np.float64, order="C")
    free = body.free

    def total_energy(y):
        return body.energy(y) + sum(t.energy(y) for t in terms)

    def total_gradient(y):
        g = np.zeros_like(y)
        body.add_gradient(y, g)
        for t in terms:
            t.add_gradient(y, g)
        return g.reshape(-1)[free]

    def hessian(y, project):
        data = np.zeros(body.nnz)
        lowrank: list = []
        body.add_hessian(y, data, project)
        for t in terms:
            t.add_hessian(y, data, project, lowrank)
        if not lowrank:
            return SystemMatrix(body.matrix(data))
        u = np.stack([g for g, _ in lowrank], axis=1)
        return SystemMatrix(body.matrix(data), u, np.array([k for _, k in lowrank]))

    e = total_energy(x)
    gnorm_prev = None
    if not np.isfinite(e):
        raise FloatingPointError("energy of the initial state is not finite")
    step = np.inf
    message = ""
    it = 0
    converged = False
    while True:
        g = total_gradient(x)
        res = float(np.abs(g).max()) if len(g) else 0.0
        if callback is not None:
            callback(it, e, res)
        if res < opts.tol_residual and (step < opts.tol_step or res == 0.0):
            converged = True
            break
        if it >= opts.max_iterations:
            message = f"no convergence in {opts.max_iterations} Newton iterations"
            break
        it += 1
        gnorm = float(np.linalg.norm(g))
        eta = opts.forcing_max if gnorm_prev is None else 0.9 * (gnorm / gnorm_prev) ** 2
        eta = float(np.clip(eta, opts.forcing_min, opts.forcing_max))
        if gnorm > 0:
            eta = max(eta, min(opts.oversolve * opts.tol_residual / gnorm, opts.forcing_cap))
        gnorm_prev = gnorm
        dx = None
        for project in (False, True):  # the element-wise PSD projection is slow and rarely needed
            try:
                dx = solver.solve(hessian(x, project), -g, force_factor=project, rtol=eta)
            except NotPositiveDefinite:
                continue
            if g @ dx < 0:
                break
            dx = None
        if dx is None:  # both failed: fall back to a scaled gradient step
            dx = -g / max(np.abs(body.mass).max(), 1e-12)
            message = "Hessian not positive definite; gradient step"
        slope = float(g @ dx)
        alpha = 1.0
        xt = x.copy()
        xt_flat = xt.reshape(-1)
        x_flat = x.reshape(-1)
        accepted = False
        for _ in range(opts.max_halvings):
            xt_flat[free] = x_flat[free] + alpha * dx
            et = total_energy(xt)
            # Near the minimum the predicted decrease drops below round-off of E: accept then.
            if np.isfinite(et) and (et <= e + opts.armijo * alpha * slope or
                                    abs(alpha * slope) < 1e-14 * max(abs(e), 1e-12)):
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            message = "line search failed"
            break
        step = float(np.abs(alpha * dx).max())
        x, e = xt, et
    return NewtonResult(x=x, converged=converged, iterations=it, residual=res, step=step, energy=e,
                        factorizations=solver.stats.factorizations - f0,
                        cg_iterations=solver.stats.cg_iterations - c0,
                        seconds=time.perf_counter() - t0, message=message)
