"""FingerSim: one tendon-driven silicone finger as a Neo-Hookean FEM model with embedded sensors."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from kinesoft.sim.energy import material_parameters
from kinesoft.sim.fem import ElasticBody, NewtonOptions, NewtonResult, Term, newton_minimize
from kinesoft.sim.linsolve import SPDSolver
from kinesoft.sim.loads import Cable, Embedding, Obstacle, Push, polyline_length, push_nodal_forces
from kinesoft.sim.terms import CableTerm, ContactTerm, DeadLoad, InertiaTerm


@dataclass(frozen=True)
class SimConfig:
    """Numerical and modelling parameters of the finger simulator (SI units)."""

    element_size: float | None = None  # m; None: the design's default mesh resolution
    # 1: linear tets (default); 2: quadratic 10-node tets (mesh_finger(..., order=2)), which do not lock in
    # bending or in the hollow finger's thin wall (docs/convergence.md). A mesh passed to FingerSim brings
    # its own order.
    element_order: int = 1
    # The KineSoft paper's cables are inextensible; ours are stiff (Dyneema-like line plus pulley
    # compliance) so that a servo-controlled cable is a smooth energy term. At 5e4 N/m a 2 N tension
    # stretches the cable by 0.04 mm, well below what the shape estimator resolves.
    tendon_stiffness: float = 5e4  # N/m
    contact_stiffness: float = 2e4  # N/m per surface vertex (penalty)
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s^2 in the finger frame
    solver: str = "auto"  # "auto" | "cholmod" | "superlu"
    reuse_factorization: bool = True  # stale Cholesky factor as CG preconditioner
    # CG on the stale factor may take up to max_cg iterations; one that needed more than refactor_after
    # renews the factor before the next solve. 20 / 8 against 12 / 12 (renew only after a failed CG): 0.88x,
    # 0.96x and 0.93x the time in three A/B runs of hollow trajectories (docs/convergence.md).
    max_cg: int = 20
    refactor_after: int = 8
    # BLAS threads during a linear solve (None: the process's setting). One: a hollow-finger solve took 3.5x
    # longer with OpenBLAS's two threads on the 2-core machine, so every run that did not pin its threads
    # (`kinesoft demo`, `record`, a notebook) paid that (sim.linsolve.blas_threads).
    blas_threads: int | None = 1
    max_iterations: int = 60
    # Newton stops when its update is below tol_step (1 um: 50x finer than the shape estimator's
    # tendon-only target) and the largest nodal force imbalance is below tol_residual.
    tol_step: float = 1e-6  # m
    tol_residual: float = 1e-4  # N

    def newton(self) -> NewtonOptions:
        return NewtonOptions(max_iterations=self.max_iterations, tol_step=self.tol_step,
                             tol_residual=self.tol_residual)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SimState:
    """Result of a solve.

    vertices: [N, 3] m; sensor_strain: [S] (L/L0 - 1); tendon_tension: [C] N; tendon_length: [C] m
    (inside the finger, through the guide points); converged: bool; residual: N (max nodal force
    imbalance); iterations, factorizations: counts; velocity: [N, 3] m/s (dynamics only).
    """

    vertices: np.ndarray
    sensor_strain: np.ndarray
    tendon_tension: np.ndarray
    tendon_length: np.ndarray
    converged: bool
    iterations: int
    residual: float
    factorizations: int
    energy: float
    seconds: float
    message: str = ""
    velocity: np.ndarray | None = None
    contact_force: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


class FingerSim:
    """Quasi-static and implicit-Euler FEM simulation of one finger.

    >>> sim = FingerSim(FingerDesign.moe())        # meshes the finger
    >>> st = sim.solve(tendon_tension=[0.0, 1.5, 0.0, 0.0])
    >>> st.vertices, st.sensor_strain, st.converged  # [N, 3] m, [S], bool

    surface_faces [K, 3] is the outer skin (for a hollow design the cavity wall is left out): pushes,
    contacts and the dataset's surface use it. The base region given by the design is clamped. Tendons
    follow design.tendons through guide points embedded in the tets (barycentric) and slide without
    friction; sensors are polylines embedded the same way and read engineering strain L / L0 - 1.

    With quadratic tets (config.element_order = 2, or a mesh of order 2) the vertices include the mid-edge
    nodes, `tets` [M, 4] are the corner tets and `elements` [M, 10] the FEM connectivity; guides and
    sensors are embedded with the quadratic shape functions, surface_faces are the 4 sub-triangles of each
    6-node face.
    """

    def __init__(self, design, *, material=None, config: SimConfig = SimConfig(), mesh=None):
        from kinesoft.hand import mesh_finger, outer_surface_faces  # geometry lives in hand; physics here

        self.design = design
        self.config = config
        self.mesh = mesh if mesh is not None else mesh_finger(design, element_size=config.element_size,
                                                              order=config.element_order)
        m = self.mesh
        self.rest_vertices = np.asarray(m.vertices, float)
        self.tets = np.asarray(m.tets, np.int64)
        self.order = getattr(m, "order", 1)
        self.elements = np.asarray(m.elements if self.order == 2 else m.tets, np.int64)  # [M, 4] or [M, 10]
        # The skin: a hollow finger's cavity wall is boundary too, but no push, obstacle or camera reaches it.
        self.surface_faces = np.asarray(outer_surface_faces(design, m), np.int64)
        self.fixed = np.asarray(m.fixed, bool)
        if self.order == 1:
            self.tendon_embeddings = [Embedding.from_located(self.tets, *m.locate(np.asarray(p, float)))
                                      for p in design.tendons]
            self.sensor_embeddings = [Embedding.from_located(self.tets, *m.locate(np.asarray(p, float)))
                                      for p in design.sensors]
        else:  # quadratic shape functions of the point's coordinates in its curved tet
            self.tendon_embeddings = [Embedding(*m.embed(np.asarray(p, float))) for p in design.tendons]
            self.sensor_embeddings = [Embedding(*m.embed(np.asarray(p, float))) for p in design.sensors]
        self.cables = [Cable(e) for e in self.tendon_embeddings]
        self.body = ElasticBody(self.rest_vertices, self.elements, np.repeat(self.fixed[:, None], 3, axis=1),
                                couplings=[(c.vertices, c.segment_cliques()) for c in self.cables])
        self.tendon_rest_length = np.array([c.length(self.rest_vertices) for c in self.cables])
        self.sensor_rest_length = np.array([polyline_length(e.positions(self.rest_vertices))
                                            for e in self.sensor_embeddings])
        # Surface vertices and their lumped areas, for pushes and contacts.
        f = self.surface_faces
        self.surface_vertices = np.unique(f)
        tri = self.rest_vertices[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        va = np.bincount(f.ravel(), weights=np.repeat(area / 3, 3), minlength=len(self.rest_vertices))
        self.surface_area = va[self.surface_vertices]
        self.solver = SPDSolver(config.solver, reuse=config.reuse_factorization, max_cg=config.max_cg,
                                refactor_after=config.refactor_after, blas_threads=config.blas_threads)
        self.set_material(material if material is not None else design.material)

    # ---- properties ---------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return len(self.rest_vertices)

    @property
    def n_tendons(self) -> int:
        return len(self.cables)

    @property
    def n_sensors(self) -> int:
        return len(self.sensor_embeddings)

    @property
    def backend(self) -> str:
        """Linear solver in use: "cholmod" or "superlu" (pip-only fallback)."""
        return self.solver.backend

    def set_material(self, material) -> None:
        """Material with youngs_modulus [Pa], poisson_ratio [-], density [kg/m^3]."""
        mu, lam = material_parameters(material.youngs_modulus, material.poisson_ratio)
        self.material = material
        self.body.set_material(mu, lam, material.density)
        self.solver.invalidate()

    # ---- readouts -----------------------------------------------------------------------------
    def sensor_strain(self, vertices: np.ndarray) -> np.ndarray:
        """Engineering strain L/L0 - 1 of each embedded sensor: [S], for vertices [N, 3] m."""
        ln = np.array([polyline_length(e.positions(vertices)) for e in self.sensor_embeddings])
        return ln / self.sensor_rest_length - 1.0

    def tendon_length(self, vertices: np.ndarray) -> np.ndarray:
        """Cable length through the guide points [C] m."""
        return np.array([c.length(vertices) for c in self.cables])

    def servo_to_tendon_displacement(self, servo_angles) -> np.ndarray:
        """Cable pull [C] m for servo angles [n_servos] rad; raises ValueError outside the servo limit."""
        th = np.asarray(servo_angles, float).reshape(-1)
        d = self.design
        if th.shape != (d.n_servos,):
            raise ValueError(f"expected {d.n_servos} servo angles, got shape {th.shape}")
        if not np.all(np.isfinite(th)):
            raise ValueError(f"servo command contains NaN or inf: {th}")
        if np.any(np.abs(th) > d.servo_limit + 1e-12):
            raise ValueError(f"servo command {th} rad outside the limit +-{d.servo_limit} rad")
        out = np.zeros(self.n_tendons)
        for j, (a, b) in enumerate(d.servo_pairs):
            out[a] += d.pulley_radius * th[j]
            out[b] -= d.pulley_radius * th[j]
        return out

    # ---- solves -------------------------------------------------------------------------------
    def _terms(self, tendon_tension, tendon_displacement, servo_angles, pushes, obstacles, gravity):
        given = [a is not None for a in (tendon_tension, tendon_displacement, servo_angles)]
        if sum(given) > 1:
            raise ValueError("give at most one of tendon_tension, tendon_displacement, servo_angles")
        if servo_angles is not None:
            tendon_displacement = self.servo_to_tendon_displacement(servo_angles)
        terms: list[Term] = []
        cable_terms: list[CableTerm] = []
        if tendon_tension is not None:
            t = np.asarray(tendon_tension, float).reshape(-1)
            if t.shape != (self.n_tendons,) or not np.all(np.isfinite(t)):
                raise ValueError(f"tendon_tension must be {self.n_tendons} finite values in N, got {t}")
            if np.any(t < 0):
                raise ValueError(f"a cable cannot push: tendon_tension must be >= 0 N, got {t}")
            cable_terms = [CableTerm(self.body, k, c, tension=float(t[k])) for k, c in enumerate(self.cables)]
        elif tendon_displacement is not None:
            d = np.asarray(tendon_displacement, float).reshape(-1)
            if d.shape != (self.n_tendons,) or not np.all(np.isfinite(d)):
                raise ValueError(f"tendon_displacement must be {self.n_tendons} finite values in m, got {d}")
            cable_terms = [CableTerm(self.body, k, c, target_length=float(self.tendon_rest_length[k] - d[k]),
                                     stiffness=self.config.tendon_stiffness) for k, c in enumerate(self.cables)]
        terms += cable_terms
        forces = np.zeros_like(self.rest_vertices)
        g = np.asarray(self.config.gravity if gravity is None else gravity, float)
        if np.any(g):
            forces += self.body.mass[:, None] * g[None, :]
        for p in pushes:
            if not isinstance(p, Push):
                raise TypeError(f"pushes must be Push objects, got {type(p).__name__}")
            v, f = push_nodal_forces(p, self.surface_vertices, self.rest_vertices[self.surface_vertices],
                                     self.surface_area)
            np.add.at(forces, v, f)
        if np.any(forces):
            terms.append(DeadLoad(forces))
        contact = None
        if obstacles:
            contact = ContactTerm(self.body, self.surface_vertices, obstacles, self.config.contact_stiffness)
            terms.append(contact)
        return terms, cable_terms, contact

    def _state(self, res: NewtonResult, cable_terms, contact, velocity=None) -> SimState:
        x = res.x
        tension = np.array([ct.tension(x) for ct in cable_terms]) if cable_terms else np.zeros(self.n_tendons)
        return SimState(
            vertices=x, sensor_strain=self.sensor_strain(x), tendon_tension=tension,
            tendon_length=self.tendon_length(x), converged=res.converged, iterations=res.iterations,
            residual=res.residual, factorizations=res.factorizations, energy=res.energy, seconds=res.seconds,
            message=res.message, velocity=velocity,
            contact_force=contact.forces(x) if contact is not None else np.zeros((0, 3)),
        )

    def _start(self, x0) -> np.ndarray:
        if x0 is None:
            return self.rest_vertices.copy()
        x0 = np.array(x0, dtype=float)
        if x0.shape != self.rest_vertices.shape or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be finite [N, 3] = {self.rest_vertices.shape} m")
        x0[self.fixed] = self.rest_vertices[self.fixed]
        if self.body.min_jacobian(x0) <= 0:
            x0 = self.rest_vertices.copy()  # an inverted guess is a poor start: begin from rest
        return x0

    def solve(self, tendon_tension: Sequence[float] | None = None, *,
              tendon_displacement: Sequence[float] | None = None,
              servo_angles: Sequence[float] | None = None,
              pushes: Sequence[Push] = (), obstacles: Sequence[Obstacle] = (),
              gravity: Sequence[float] | None = None, x0: np.ndarray | None = None) -> SimState:
        """Quasi-static equilibrium under the given loads.

        tendon_tension: [C] N (tension-controlled cables), or tendon_displacement: [C] m (each cable's
        pull; a slack cable carries nothing), or servo_angles: [n_servos] rad (through the design's
        pulleys). With none of them the cables are slack. pushes: Push loads; obstacles: rigid
        Sphere/Box/Capsule (penalty contact); gravity: [3] m/s^2 in the finger frame (default from
        config); x0: [N, 3] m warm start (e.g. the previous sample of a trajectory).
        """
        terms, cable_terms, contact = self._terms(tendon_tension, tendon_displacement, servo_angles,
                                                  pushes, obstacles, gravity)
        res = newton_minimize(self.body, terms, self._start(x0), self.solver, self.config.newton())
        return self._state(res, cable_terms, contact)

    def step(self, state: SimState | None, dt: float, tendon_tension=None, *, tendon_displacement=None,
             servo_angles=None, pushes: Sequence[Push] = (), obstacles: Sequence[Obstacle] = (),
             gravity=None) -> SimState:
        """One implicit-Euler step of length dt [s] from `state` (None: at rest). Loads as in solve()."""
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt} s")
        x_n = self.rest_vertices.copy() if state is None else np.asarray(state.vertices, float)
        v_n = np.zeros_like(x_n) if state is None or state.velocity is None else np.asarray(state.velocity)
        terms, cable_terms, contact = self._terms(tendon_tension, tendon_displacement, servo_angles,
                                                  pushes, obstacles, gravity)
        x_pred = x_n + dt * v_n
        x_pred[self.fixed] = self.rest_vertices[self.fixed]
        terms.append(InertiaTerm(self.body, x_pred, dt))
        res = newton_minimize(self.body, terms, self._start(x_pred), self.solver, self.config.newton())
        v = (res.x - x_n) / dt
        v[self.fixed] = 0.0
        return self._state(res, cable_terms, contact, velocity=v)
