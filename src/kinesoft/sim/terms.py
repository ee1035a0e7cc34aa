"""Energy terms of the total potential, one per kind of load (see fem.Term)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kinesoft.sim.fem import ElasticBody, Term
from kinesoft.sim.loads import Cable, Obstacle


class DeadLoad(Term):
    """Constant nodal forces f: [N, 3] N (gravity, pushes): E = -sum f . x."""

    def __init__(self, forces: np.ndarray):
        self.f = np.asarray(forces, float)

    def energy(self, x):
        return -float(np.sum(self.f * x))

    def add_gradient(self, x, g):
        g -= self.f

    def add_hessian(self, x, data, project, lowrank):
        pass


class CableTerm(Term):
    """Cable `k` of the body's coupling groups, tension- or displacement-controlled.

    Tension-controlled: E = T L(x), T >= 0 [N].
    Displacement-controlled: the servo has shortened the cable's free length to L_target [m]; the cable
    is stiff but not rigid (axial stiffness `stiffness` N/m) and cannot push, so
    E = stiffness/2 * max(0, L - L_target)^2 and the tension is stiffness * max(0, L - L_target).
    A cable at or below its free length carries exactly nothing, by construction: the free length is taken
    as L_target + SLACK_TOLERANCE, so the rounding of summing the segment lengths (~1e-16 m, and it differs
    with the BLAS kernel that evaluates the guide points) never registers as a tension of ~1e-12 N. The
    shift is 1 pm, i.e. 5e-8 N at the default 5e4 N/m: far below anything physical.
    """

    SLACK_TOLERANCE = 1e-12  # m

    def __init__(self, body: ElasticBody, index: int, cable: Cable, *, tension: float | None = None,
                 target_length: float | None = None, stiffness: float = 5e4):
        if (tension is None) == (target_length is None):
            raise ValueError("give exactly one of tension or target_length")
        self.body, self.index, self.cable = body, index, cable
        self.tension_set, self.k = tension, stiffness
        self.target = None if target_length is None else target_length + self.SLACK_TOLERANCE
        self._dw = np.diff(cable.w, axis=0)  # [K-1, V]: segment vectors d = dw @ x[cable.vertices]
        self._cache: tuple[bytes, dict] | None = None

    def _geometry(self, x, what: str):
        """The cable's length ("length", m), (length, dL/dx [V, 3]) ("gradient") or d2L/dx2 [3V, 3V] 1/m
        ("hessian") at x [N, 3] m, each computed once per configuration.

        The same quantities as Cable.length, length_gradient and length_hessian (to rounding), from the
        segment vectors d_s = (w_{s+1} - w_s) x_v: L = sum |d_s|, dL/dx_v = sum_s dw_s^T u_s and d2L/dx_v2 =
        sum_s (dw_s dw_s^T) (x) (I - u_s u_s^T) / |d_s| (u_s = d_s / |d_s|), a tenth of Cable's dense products.
        A Newton iteration asks for the length many times at the same x (tension, energy, gradient, Hessian,
        the line search's energies): the cable depends on x only through its own few vertices, so those are
        the cache key, compared exactly (bytes: far cheaper than np.array_equal)."""
        xv = x[self.cable.vertices]
        key = xv.tobytes()
        if self._cache is None or self._cache[0] != key:
            d = self._dw @ xv  # [S, 3]
            ln = np.sqrt(np.einsum("ij,ij->i", d, d))
            self._cache = (key, {"d": d, "ln": ln, "length": float(ln.sum())})
        got = self._cache[1]
        if what not in got:
            d, ln = got["d"], got["ln"]
            if np.any(ln <= 1e-12):
                raise FloatingPointError("two guide points of a cable coincide")
            u = d / ln[:, None]
            if what == "gradient":
                got[what] = (got["length"], self._dw.T @ u)
            else:
                s, v = self._dw.shape
                b = (np.eye(3)[None] - u[:, :, None] * u[:, None, :]) / ln[:, None, None]  # [S, 3, 3]
                h = self._dw.T @ (self._dw[:, :, None] * b.reshape(s, 1, 9)).reshape(s, v * 9)  # [V, V*9]
                got[what] = h.reshape(v, v, 3, 3).transpose(0, 2, 1, 3).reshape(3 * v, 3 * v)
        return got[what]

    def tension(self, x) -> float:
        if self.tension_set is not None:
            return float(self.tension_set)
        return self.k * max(0.0, self._geometry(x, "length") - self.target)

    def energy(self, x):
        ln = self._geometry(x, "length")
        if self.tension_set is not None:
            return self.tension_set * ln
        return 0.5 * self.k * max(0.0, ln - self.target) ** 2

    def add_gradient(self, x, g):
        t = self.tension(x)
        if t == 0.0:
            return
        _, gl = self._geometry(x, "gradient")
        g[self.cable.vertices] += t * gl  # cable.vertices are unique

    def add_hessian(self, x, data, project, lowrank):
        t = self.tension(x)
        taut = self.tension_set is None and t > 0
        if t == 0.0 and not taut:
            return
        if t > 0:
            self.body.add_coupling(self.index, t * self._geometry(x, "hessian"), data)  # PSD
        if taut:  # the servo-held cable's axial stiffness: rank one, kept out of the sparse matrix
            dofs = self.body.coupling_dofs[self.index]
            gv = self._geometry(x, "gradient")[1].reshape(-1)
            u = np.zeros(self.body.n_free)
            keep = dofs >= 0
            u[dofs[keep]] = gv[keep]
            lowrank.append((u, self.k))


class ContactTerm(Term):
    """Penalty contact of surface vertices with rigid obstacles: E = k/2 sum max(0, -phi)^2.

    stiffness: N/m per vertex. The Hessian uses the Gauss-Newton part k n n^T (PSD); the curvature
    term of a convex obstacle is negative and dropped, which the line search tolerates.
    """

    def __init__(self, body: ElasticBody, vertices: np.ndarray, obstacles: Sequence[Obstacle], stiffness: float):
        self.body, self.v, self.obstacles, self.k = body, np.asarray(vertices), list(obstacles), stiffness

    def _pen(self, x):
        out = []
        for ob in self.obstacles:
            phi, n = ob.signed_distance(x[self.v])
            hit = phi < 0
            out.append((self.v[hit], -phi[hit], n[hit]))
        return out

    def energy(self, x):
        return sum(0.5 * self.k * float(np.sum(d * d)) for _, d, _ in self._pen(x))

    def add_gradient(self, x, g):
        for v, d, n in self._pen(x):
            np.add.at(g, v, -self.k * d[:, None] * n)

    def add_hessian(self, x, data, project, lowrank):
        for v, _, n in self._pen(x):
            if len(v):
                self.body.add_diag_blocks(v, self.k * n[:, :, None] * n[:, None, :], data)

    def forces(self, x) -> np.ndarray:
        """Contact force on the body from each obstacle: [n_obstacles, 3] N."""
        return np.array([(self.k * d[:, None] * n).sum(axis=0) for _, d, n in self._pen(x)]).reshape(-1, 3)


class InertiaTerm(Term):
    """Implicit Euler inertia: E = 1/(2 h^2) (x - x_pred)^T M (x - x_pred), x_pred = x_n + h v_n."""

    def __init__(self, body: ElasticBody, x_pred: np.ndarray, dt: float):
        self.body, self.xp, self.c = body, x_pred, 1.0 / dt**2

    def energy(self, x):
        d = x - self.xp
        return 0.5 * self.c * float(np.sum(self.body.mass[:, None] * d * d))

    def add_gradient(self, x, g):
        g += self.c * self.body.mass[:, None] * (x - self.xp)

    def add_hessian(self, x, data, project, lowrank):
        n = len(self.body.mass)
        blocks = self.c * self.body.mass[:, None, None] * np.eye(3)[None]
        self.body.add_diag_blocks(np.arange(n), blocks, data)
