"""Sparse symmetric positive-definite solves for Newton steps.

CHOLMOD (scikit-sparse over SuiteSparse) is used when importable; otherwise SciPy's SuperLU, so a
pip-only install still works (slower). The symbolic analysis (fill-reducing ordering) is done once
per sparsity pattern and reused (a new pattern, e.g. the world's Newton matrix when a contact touches
new vertices, is analysed again).

A factorisation is the expensive part of a Newton step (~30 ms for a 2k-vertex finger), so the solver
keeps the last one and, when allowed, uses it as a preconditioner for conjugate gradients on the
current matrix: warm-started quasi-static samples change the stiffness little, and a few CG
iterations with a stale Cholesky factor are far cheaper than a new factorisation.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

try:  # pragma: no cover - depends on the machine
    from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze

    HAVE_CHOLMOD = True
except ImportError:  # pragma: no cover
    HAVE_CHOLMOD = False

    class CholmodNotPositiveDefiniteError(Exception):  # type: ignore[no-redef]
        pass


class NotPositiveDefinite(RuntimeError):
    """The assembled stiffness matrix is not positive definite (caller should PSD-project)."""


def available_backends() -> list[str]:
    return (["cholmod"] if HAVE_CHOLMOD else []) + ["superlu"]


@dataclass
class SolveStats:
    factorizations: int = 0
    cg_iterations: int = 0
    solves: int = 0


class SystemMatrix:
    """A = K + U diag(d) U^T: sparse SPD part K [n, n] plus a low-rank PSD part U [n, r], d [r] >= 0.

    Displacement-controlled cables are stiff springs along their length gradient g: k g g^T couples
    every DOF along the cable. Kept out of K, they neither fill the Cholesky factor nor spoil a
    stale one; the solver applies them exactly by the Woodbury identity.
    """

    def __init__(self, k: sp.csc_matrix, u: np.ndarray | None = None, d: np.ndarray | None = None):
        self.k = k
        self.u = np.zeros((k.shape[0], 0)) if u is None else u
        self.d = np.zeros(0) if d is None else d

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        y = self.k @ x
        if self.d.size:
            y += self.u @ (self.d * (self.u.T @ x))
        return y


_THREADPOOLS = None  # threadpoolctl.ThreadpoolController, made at the first limited solve (BLAS loaded by then)


@contextlib.contextmanager
def blas_threads(n: int | None) -> Iterator[None]:
    """Within the block the BLAS libraries use at most n threads (None: as the process has them).

    A sparse Cholesky of a finger (16k unknowns) gains nothing from BLAS threads, and on a shared 2-core machine
    they cost: a hollow-finger solve took 3.5x longer with OpenBLAS's two threads than with one (measured, both
    ways in one process). The controller scans the loaded libraries once; a limit then costs ~30 us."""
    global _THREADPOOLS
    if n is None:
        yield
        return
    if _THREADPOOLS is None:
        from threadpoolctl import ThreadpoolController

        _THREADPOOLS = ThreadpoolController()
    with _THREADPOOLS.limit(limits=int(n), user_api="blas"):
        yield


class SPDSolver:
    """Solves A x = b for a sequence of SPD matrices A = K + U D U^T sharing K's sparsity pattern.

    backend: "auto" | "cholmod" | "superlu".
    reuse: if True, `solve` first tries CG preconditioned by the last factorisation of K (with the
    current low-rank part applied exactly) and refactorises only when CG needs more than `max_cg`
    iterations. mode, ordering: CHOLMOD's factorisation ("supernodal" | "simplicial") and fill-reducing
    ordering method (scikit-sparse's names: "best", "default", "amd", "metis", ...); supernodal with the
    best of several orderings pays off on a 2k-vertex finger, simplicial with AMD on smaller matrices
    (the world's coarse fingers). blas_threads: BLAS threads during a solve (`blas_threads`; None: the
    process's setting).
    """

    def __init__(self, backend: str = "auto", *, reuse: bool = True, max_cg: int = 12, cg_rtol: float = 1e-6,
                 refactor_after: int = 5, mode: str = "supernodal", ordering: str = "best",
                 blas_threads: int | None = 1):
        if backend == "auto":
            backend = "cholmod" if HAVE_CHOLMOD else "superlu"
        if backend not in ("cholmod", "superlu"):
            raise ValueError(f"unknown linear solver backend {backend!r}; choose from cholmod, superlu")
        if backend == "cholmod" and not HAVE_CHOLMOD:
            raise RuntimeError(
                "backend 'cholmod' requested but scikit-sparse is not installed "
                "(pip install 'kinesoft[cholmod]'; needs Debian's libsuitesparse-dev)"
            )
        self.backend = backend
        self.reuse = reuse
        self.max_cg = max_cg
        self.cg_rtol = cg_rtol
        # A CG solve that needed more than this many iterations says the factor has gone stale: the
        # next solve refactorises (a factorisation costs ~20 CG iterations; waiting for CG to fail
        # outright wastes more than it saves).
        self.refactor_after = refactor_after
        if mode not in ("supernodal", "simplicial"):
            raise ValueError(f"unknown CHOLMOD mode {mode!r}; choose supernodal or simplicial")
        self.mode, self.ordering = mode, ordering
        if blas_threads is not None and int(blas_threads) < 1:
            raise ValueError(f"blas_threads must be >= 1 or None, got {blas_threads!r}")
        self.blas_threads = blas_threads
        self._analysed = None  # (indptr, indices): the pattern of the symbolic analysis
        self._stale = False
        self.stats = SolveStats()
        self._symbolic = None
        self._factor = None
        self._factor_n = 0  # size of the factored matrix

    def invalidate(self) -> None:
        """Drop the stored factorisation (e.g. after a material change)."""
        self._factor = None

    def _factorize(self, a: sp.csc_matrix) -> None:
        self.stats.factorizations += 1
        self._factor_n = a.shape[0]
        if self.backend == "cholmod":
            if self._symbolic is None or not self._same_pattern(a):
                self._symbolic = analyze(a, mode=self.mode, ordering_method=self.ordering)
                self._analysed = (a.indptr.copy(), a.indices.copy())
            try:
                f = self._symbolic.cholesky(a)
            except CholmodNotPositiveDefiniteError as e:
                self._factor = None
                raise NotPositiveDefinite(str(e)) from e
            self._factor = f
        else:
            try:
                lu = spla.splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                               options={"SymmetricMode": True})
            except RuntimeError as e:  # exactly singular
                self._factor = None
                raise NotPositiveDefinite(str(e)) from e
            # SuperLU does not check definiteness: a negative pivot on U's diagonal tells.
            if np.any(lu.U.diagonal() <= 0):
                self._factor = None
                raise NotPositiveDefinite("SuperLU found a non-positive pivot")
            self._factor = lu

    def _same_pattern(self, a: sp.csc_matrix) -> bool:
        """True if a has the sparsity pattern of the last analysis."""
        indptr, indices = self._analysed
        return (a.shape[0] + 1 == len(indptr) and a.nnz == len(indices) and np.array_equal(a.indptr, indptr)
                and np.array_equal(a.indices, indices))

    def _apply_k(self, b: np.ndarray) -> np.ndarray:
        return self._factor(b) if self.backend == "cholmod" else self._factor.solve(b)

    def _preconditioner(self, a: SystemMatrix):
        """x -> (K_f + U D U^T)^-1 x with K_f the stored factor, by Woodbury."""
        if not a.d.size:
            return self._apply_k
        kinv_u = self._apply_k(a.u)  # [n, r]
        cap = np.diag(1.0 / a.d) + a.u.T @ kinv_u  # [r, r] capacitance matrix
        cap_inv = np.linalg.inv(cap)

        def apply(b):
            y = self._apply_k(b)
            return y - kinv_u @ (cap_inv @ (a.u.T @ y))

        return apply

    def solve(self, a: SystemMatrix | sp.csc_matrix, b: np.ndarray, *, force_factor: bool = False,
              rtol: float | None = None) -> np.ndarray:
        """x with A x = b. Raises NotPositiveDefinite when A is not SPD.

        rtol: relative residual accepted from the stale-factor CG (inexact Newton); default cg_rtol.
        """
        with blas_threads(self.blas_threads):
            return self._solve(a, b, force_factor, rtol)

    def _solve(self, a: SystemMatrix | sp.csc_matrix, b: np.ndarray, force_factor: bool,
               rtol: float | None) -> np.ndarray:
        if not isinstance(a, SystemMatrix):
            a = SystemMatrix(a)
        rtol = self.cg_rtol if rtol is None else rtol
        self.stats.solves += 1
        if (self.reuse and self._factor is not None and not force_factor and not self._stale
                and self._factor_n == a.k.shape[0]):
            c0 = self.stats.cg_iterations
            x, ok = self._pcg(a, b, rtol, self.max_cg)
            if ok:
                self._stale = self.stats.cg_iterations - c0 > self.refactor_after
                return x
        self._stale = False
        try:
            self._factorize(a.k)
            return self._preconditioner(a)(b)  # exact: Woodbury with a fresh factor
        except NotPositiveDefinite:
            if not a.d.size:
                raise
        # K alone can be indefinite where only the cables' rank-one stiffness makes A definite: a
        # tendon-compressed finger is a column that the servo-held cable keeps from buckling. Factor a
        # slightly shifted K and let CG on the true A (with the cables by Woodbury) finish the job.
        diag = np.abs(a.k.diagonal())
        for tau in (1e-3, 1e-2, 1e-1):
            try:
                self._factorize(a.k + sp.diags(tau * diag, format="csc"))
            except NotPositiveDefinite:
                continue
            x, ok = self._pcg(a, b, rtol, 4 * self.max_cg)
            if ok:
                return x
            break
        raise NotPositiveDefinite("stiffness matrix with cables is not positive definite")

    def _pcg(self, a: SystemMatrix, b: np.ndarray, rtol: float, max_iter: int) -> tuple[np.ndarray, bool]:
        """CG on A x = b preconditioned by the stored factor. Returns (x, converged)."""
        bnorm = np.linalg.norm(b)
        if bnorm == 0:
            return np.zeros_like(b), True
        prec = self._preconditioner(a)
        x = prec(b)  # the stale-factor solution is an excellent first guess
        r = b - a @ x
        tol = rtol * bnorm
        if np.linalg.norm(r) <= tol:
            return x, True
        z = prec(r)
        p = z.copy()
        rz = r @ z
        for it in range(max_iter):
            ap = a @ p
            pap = p @ ap
            if pap <= 0:  # negative curvature: A not SPD along p
                self.stats.cg_iterations += it
                return x, False
            alpha = rz / pap
            x += alpha * p
            r -= alpha * ap
            if np.linalg.norm(r) <= tol:
                self.stats.cg_iterations += it + 1
                return x, True
            z = prec(r)
            rz_new = r @ z
            p = z + (rz_new / rz) * p
            rz = rz_new
        self.stats.cg_iterations += max_iter
        return x, False
