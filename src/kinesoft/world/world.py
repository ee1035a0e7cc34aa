"""The manipulation world: FEM fingers on a wrist, rigid bodies on joints, a table, gravity and IPC contact.

One step of length h is one minimisation (the incremental potential of implicit Euler) over the
generalised coordinates q = (free vertex positions of every finger in its finger frame, the joint coordinates
of every rigid body):

    E(q) = sum_f [elastic_f + tendons_f + pushes_f + gravity_f](X_f)                   fingers, quasi-static
         + sum_b [1/(2h^2) int rho |x(q_b) - x_pred|^2 dV - m g . t_b + joint_b(q_b)]   bodies, implicit Euler
         + kappa B(x) + D(x - x_prev)                                                   ipctk barrier, friction

x are the world positions of every contact surface vertex: a finger's are a rigid image of its own vertices
(x = R_f X + t_f, R_f, t_f from the wrist and the finger's mount), a body's are R(q_b) r + t(q_b) of its
body-frame vertices, the table's are fixed. Contact terms are computed by ipctk on x and chained to q with the
Jacobian dx/dq (J^T g and J^T H J) plus, for bodies, the second-order terms of the pose map (see
`kinesoft.world.bodies`). The body inertia term is the kinetic energy of every material point of the body
against its predicted affine motion, 1/(2h^2) (m |t - t_pred|^2 + tr((R - R_pred) J (R - R_pred)^T)) with J
the body's second moment of mass: exact rigid-body implicit Euler, no Euler-angle bookkeeping.

Fingers are quasi-static (no finger inertia: the silicone's own dynamics are far faster than a 10-100 Hz
controller and the finger simulator is quasi-static everywhere else too); bodies carry their inertia.

Friction is IPC's lagged smoothed Coulomb friction: the normal forces and tangent bases are taken from the
configuration at the start of the step (the "lag"), and the step is re-solved once with them updated when some
vertex's normal force changed by more than friction_tol / mu over the step; sliding is measured as the
displacement over the step, with the smoothing velocity eps_v (a contact slipping slower than eps_v transmits a
proportionally smaller friction force: static friction is modelled as a very steep viscous law).

Newton: the Hessian of every term (elastic and tendon terms from FingerSim, ipctk's Hessians projected to PSD,
each body's small dense block projected to PSD) is assembled in one sparse matrix, into a sparsity pattern kept
across iterations and steps (`_NewtonPattern`: contact couplings join it when first seen), and solved by CG
preconditioned by the last CHOLMOD factor (SciPy's SuperLU without it), factoring afresh only when CG is slow
(`WorldConfig.reuse_factorization`). Contact terms reach q through a small dense Jacobian of the touching
vertices; ipctk's broad-phase candidates are kept while no vertex moves more than `contact_margin`. Newton
starts from the step extrapolated from the last one (warm start: the bodies' inertial prediction, the fingers'
shape velocity) when that is collision free and lower in energy, and stops when the last update moved no vertex
by more than tol_step and the forces after it balance to tol_force.
The line search starts from the largest step that continuous collision detection (ipctk) allows, verifies each
trial endpoint with a CCD query along the straight path from the current vertices (a rotating body's vertices
do not move straight, so the endpoint itself is checked), and then backtracks on the energy (Armijo). So
surfaces never pass through each other. (CCD is skipped for a move too short to close the smallest gap: see
`World._clear`.)

The wrist pose is kinematic: at the start of a step the hand moves rigidly to its new pose as far as CCD
allows (fingers stopped by an object stay behind and the step's solve pulls them along elastically).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import ipctk
import numpy as np
import scipy.sparse as sp

from kinesoft.sim.linsolve import (
    HAVE_CHOLMOD,
    CholmodNotPositiveDefiniteError,
    NotPositiveDefinite,
    SPDSolver,
    SystemMatrix,
)
from kinesoft.sim.loads import Push
from kinesoft.world.bodies import FreeJoint, HingeJoint, RigidBody, SurfaceMesh, box_mesh, matrix_rotvec, rotvec_matrix

# The FEM solver's probe for scikit-sparse (and its fallback exception class) decides for the world too.
if HAVE_CHOLMOD:  # pragma: no cover - depends on the machine
    from sksparse.cholmod import analyze, cholesky


# Force of ipctk's physical barrier per unit stiffness at d = dhat / 2 (independent of dhat): the barrier
# stiffness is set from a force so that its unit is N.
_DEBUG = False
_PSD = "CLAMP"
_BARRIER_FORCE_AT_HALF_DHAT = 4.329441541679836


class WorldError(RuntimeError):
    """The world cannot take the step asked for (an interpenetrating start, a kinematic move into an object)."""


@dataclass(frozen=True)
class TableConfig:
    """A fixed table: its top surface at z = height m (world frame), half extents of its top in x, y m,
    thickness m, Coulomb friction coefficient."""

    height: float = 0.0
    half_size: tuple[float, float] = (0.3, 0.3)
    thickness: float = 0.02
    friction: float = 0.5


@dataclass(frozen=True)
class WorldConfig:
    """Settings of a World (SI units).

    dt: time step s (the controller's rate or a divisor of it). gravity: [3] m/s^2, world frame. dhat: barrier
    activation distance m (surfaces closer than this repel). contact_stiffness: barrier stiffness given as the
    force one contact pair exerts at d = dhat / 2, N. eps_v: friction smoothing velocity m/s (slip slower than
    this is partially stuck). finger_friction: Coulomb coefficient of the silicone fingers. table: a
    TableConfig or None. max_iterations, tol_step (m, largest vertex move of a Newton update; 10 um is 0.2 mm/s
    of velocity at 20 Hz and far below what the shape estimator resolves), tol_force (N or N m, largest
    generalised force imbalance): Newton stopping rule (the last Newton update moved no vertex by more than
    tol_step and the force imbalance after it is below tol_force). friction_updates: at most this many extra
    solves with the friction lag refreshed; friction_tol (N): refreshed only when the lag is off by more than
    this, i.e. some contact vertex's normal force changed over the step by more than friction_tol / mu.
    warm_start: start Newton from the step extrapolated from the last one (fingers' shape velocity, bodies'
    inertial prediction) when that is reachable without collision and lowers the energy (the solution is the
    same minimum; only the iterations to it change). reuse_factorization: solve a Newton system by conjugate
    gradients preconditioned by the last Cholesky factor (kept across iterations and steps) when that converges
    in a few iterations, and factor afresh only when it does not (False: a new factorisation every Newton
    iteration; the steps converge to the same tolerances either way).
    max_rotation: rad, largest body rotation of one Newton update (keeps rotating vertices near straight lines
    for CCD). contact_margin: m, how far any contact vertex may move from where the broad phase last ran before
    it runs again (its candidate pairs are kept across Newton iterations and steps: a larger margin rebuilds
    them less often and gives the narrow phase more pairs to test; the contacts found are the same).
    finger_self_contact: a finger's surface may touch itself (off: fingers touch each other, bodies
    and the table, not themselves; much cheaper). ccd: narrow phase of the continuous collision detection.
    """

    dt: float = 0.01
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    dhat: float = 2e-4
    contact_stiffness: float = 1.0
    eps_v: float = 1e-3
    finger_friction: float = 0.8
    table: TableConfig | None = field(default_factory=TableConfig)
    max_iterations: int = 40
    tol_step: float = 1e-5
    tol_force: float = 1e-3
    friction_updates: int = 1
    friction_tol: float = 1e-2
    warm_start: bool = True
    reuse_factorization: bool = True
    max_rotation: float = 0.1
    contact_margin: float = 1e-3
    finger_self_contact: bool = False
    ccd: str = "additive"  # "additive" (ipctk AdditiveCCD, fast near contact) | "tight_inclusion"

    def __post_init__(self):
        if self.ccd not in ("additive", "tight_inclusion"):
            raise ValueError(f"WorldConfig.ccd must be 'additive' or 'tight_inclusion', got {self.ccd!r}")
        for name in ("dt", "dhat", "contact_stiffness", "eps_v", "tol_step", "max_rotation", "friction_tol",
                     "contact_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"WorldConfig.{name} must be a positive finite number, got {v!r}")


@dataclass
class StepStats:
    """What one World.step did: Newton iterations, friction re-solves, active contact pairs, wall time s,
    converged, and the smallest surface distance m at the end; time in CCD, contact terms and linear solves s,
    Cholesky factorisations (none for a Newton iteration that conjugate gradients on the last factor solved, see
    WorldConfig.reuse_factorization) and those CG iterations, whether the warm start's guess was taken."""

    iterations: int = 0
    solves: int = 0
    contacts: int = 0
    seconds: float = 0.0
    converged: bool = True
    min_distance: float = math.inf
    ccd_seconds: float = 0.0
    contact_seconds: float = 0.0
    linear_seconds: float = 0.0
    factorizations: int = 0
    cg_iterations: int = 0
    warm_started: bool = False


@dataclass
class _Finger:
    sim: object  # kinesoft.sim.FingerSim
    mount: np.ndarray  # [4, 4] finger -> hand
    x: np.ndarray  # [N, 3] m, finger frame, current
    tendon_displacement: np.ndarray | None = None
    pushes: tuple[Push, ...] = ()
    friction: float = 0.8
    offset: int = 0  # first generalised coordinate
    cterms: list = field(default_factory=list)  # CableTerms of the current loads (tension readout)
    velocity: np.ndarray | None = None  # [N, 3] m/s, finger frame, over the last step (the warm start's guess)


class World:
    """A scene that steps: FEM fingers on a wrist, rigid bodies on joints, a table, gravity, IPC contact.

    >>> world = World(WorldConfig(), bodies=[RigidBody("cube", box_mesh([0.01] * 3), position=(0, 0, 0.0102))])
    >>> world.step(); world.bodies[0].pose()        # (R [3, 3], t [3] m)

    fingers: FingerSim per finger (their rest meshes are the fingers' rest shapes; their materials are used);
    mounts: [4, 4] finger -> hand transform per finger (or MountPose); wrist: [4, 4] hand -> world.
    statics: extra fixed surfaces (name, SurfaceMesh in world coordinates, friction) besides the table.
    """

    def __init__(self, config: WorldConfig = WorldConfig(), *, fingers: Sequence = (), mounts: Sequence = (),
                 wrist: np.ndarray | None = None, bodies: Sequence[RigidBody] = (),
                 statics: Sequence[tuple[str, SurfaceMesh, float]] = ()):
        if len(fingers) != len(mounts):
            raise ValueError(f"one mount per finger: got {len(fingers)} fingers and {len(mounts)} mounts")
        self.config = config
        self.time = 0.0
        self._wrist = np.eye(4) if wrist is None else _check_pose(wrist, "wrist")
        self._wrist_target = self._wrist.copy()
        self.fingers = [_Finger(sim=s, mount=_as_matrix(m), x=s.rest_vertices.copy(), friction=config.finger_friction)
                        for s, m in zip(fingers, mounts, strict=True)]
        self.bodies = list(bodies)
        names = [b.name for b in self.bodies]
        if len(set(names)) != len(names):
            raise ValueError(f"body names must be unique, got {names}")
        static = list(statics)
        if config.table is not None:
            tb = config.table
            m = box_mesh([tb.half_size[0], tb.half_size[1], tb.thickness / 2])
            static.insert(0, ("table", SurfaceMesh(m.vertices + [0, 0, tb.height - tb.thickness / 2], m.faces),
                              tb.friction))
        self.statics = static
        self._build_mesh()
        x = self.surface_positions()
        if ipctk.has_intersections(self.mesh, x):
            raise WorldError("the initial scene has intersecting surfaces: place bodies apart from each other, "
                             "the fingers and the table")
        # Newton systems: CG on the last factor while it converges fast (the 100 Hz steps of a grasp change the
        # matrix little: ~5 CG iterations to a relative residual of 1e-6, ~1 ms each, against a 12 ms
        # factorisation; 1e-6 of a step's forces is far below tol_force, the Newton iterations are the
        # same as with exact solves, measured on bench world's grasp at 100 Hz); simplicial
        # CHOLMOD with AMD (20 % faster than supernodal on these ~2k-DOF matrices: the supernodes of a
        # 344-vertex finger are too small for BLAS to pay off)
        self._linear = SPDSolver(reuse=config.reuse_factorization, max_cg=12, cg_rtol=1e-6, refactor_after=8,
                                 mode="simplicial", ordering="default")
        self.stats = StepStats()
        self.totals = {"steps": 0, "iterations": 0, "seconds": 0.0, "unconverged": 0}
        """Running totals over all steps: steps, Newton iterations, wall time s, unconverged steps."""

    # ---- geometry ------------------------------------------------------------------------------------------
    def _build_mesh(self) -> None:
        """The ipctk collision mesh of every surface: fingers, bodies, statics (in that order)."""
        faces, mu, owner = [], [], []
        off = 0
        self._finger_rows = []
        for k, f in enumerate(self.fingers):
            sv = f.sim.surface_vertices
            remap = np.full(f.sim.n_vertices, -1, np.int64)
            remap[sv] = np.arange(len(sv)) + off
            faces.append(remap[f.sim.surface_faces])
            self._finger_rows.append((off, sv))
            mu.append(np.full(len(sv), f.friction))
            owner.append(np.full(len(sv), k))
            off += len(sv)
        self._body_rows = []
        for k, b in enumerate(self.bodies):
            nv = len(b.local_vertices)
            faces.append(b.faces + off)
            self._body_rows.append(off)
            mu.append(np.full(nv, b.friction))
            owner.append(np.full(nv, len(self.fingers) + k))
            off += nv
        self._static_rows = []
        self._static_x = []
        for k, (_, m, fr) in enumerate(self.statics):
            nv = len(m.vertices)
            faces.append(np.asarray(m.faces) + off)
            self._static_rows.append(off)
            self._static_x.append(np.asarray(m.vertices, float))
            mu.append(np.full(nv, fr))
            owner.append(np.full(nv, len(self.fingers) + len(self.bodies) + k))
            off += nv
        self.n_surface = off
        self.surface_faces = np.concatenate(faces).astype(np.int32)
        self.vertex_owner = np.concatenate(owner)
        """Component of each contact vertex: finger index, then F + body index, then F + B + static index."""
        self._mu = np.concatenate(mu)
        x = self.surface_positions()
        self.mesh = ipctk.CollisionMesh(np.asfortranarray(x), ipctk.edges(self.surface_faces),
                                        self.surface_faces)
        # Rigid bodies and statics cannot touch themselves; a finger's own surface only with finger_self_contact.
        # Filtering those pairs out (ipctk's patch filter, in C++) spares the broad phase most of its candidates.
        patch = self.vertex_owner.copy()
        if self.config.finger_self_contact:
            is_finger = patch < len(self.fingers)
            patch[is_finger] = -1 - np.flatnonzero(is_finger)  # every finger vertex its own patch
        self.mesh.can_collide = ipctk.make_vertex_patches_filter(patch.astype(np.int32))
        # LBVH: of ipctk's broad phases the fastest on a grasp scene (7 ms per CCD against 20-40 ms for sweep and
        # prune or the hash grid, whose cells the table's few huge triangles fill)
        self.broad_phase = ipctk.LBVH()
        self.narrow_phase = ipctk.AdditiveCCD() if self.config.ccd == "additive" else ipctk.TightInclusionCCD()
        self.barrier = ipctk.BarrierPotential(self.config.dhat, self.config.contact_stiffness
                                              / _BARRIER_FORCE_AT_HALF_DHAT, True)
        self._candidate_cache = None

    def _candidates(self, x0: np.ndarray, x1: np.ndarray | None = None) -> ipctk.Candidates | None:
        """Broad-phase candidate pairs that hold every primitive pair within dhat of each other at x0 [V, 3] m
        and, when x1 is given, every pair that can touch on the straight move x0 -> x1; None when that move is
        longer than contact_margin (the caller lets ipctk sweep it).

        The broad phase (an LBVH over every surface) costs ~5 ms, the narrow phase on its candidates ~0.1 ms,
        and a step asks for contacts or CCD ~7 times: so the candidates are built with their boxes inflated by
        contact_margin + dhat / 2 and kept while no vertex is farther than contact_margin (in any coordinate)
        from where they were built. A pair left out had boxes more than dhat + 2 margin apart along some axis
        there; each box has moved at most the margin since, so the pair is still more than dhat apart, at every
        point of a straight move between two such configurations too."""
        m = self.config.contact_margin
        if x1 is not None and float(np.abs(x1 - x0).max()) > m:
            return None
        c = self._candidate_cache
        if (c is None or float(np.abs(x0 - c[0]).max()) > m
                or (x1 is not None and float(np.abs(x1 - c[0]).max()) > m)):
            cand = ipctk.Candidates()
            cand.build(self.mesh, np.asfortranarray(x0), m + 0.5 * self.config.dhat, self.broad_phase)
            c = self._candidate_cache = (x0.copy(), cand)
        return c[1]

    def _ccd(self, x0: np.ndarray, x1: np.ndarray) -> float:
        """Largest fraction in [0, 1] of the straight move x0 -> x1 ([V, 3] m) that stays collision free."""
        cand = self._candidates(x0, x1)
        if cand is None:
            return float(ipctk.compute_collision_free_stepsize(self.mesh, x0, x1, 0.0, self.broad_phase,
                                                               self.narrow_phase))
        return float(cand.compute_collision_free_stepsize(self.mesh, np.asfortranarray(x0), np.asfortranarray(x1),
                                                          0.0, self.narrow_phase))

    def _clear(self, x0: np.ndarray, x1: np.ndarray, coll0: ipctk.NormalCollisions) -> bool:
        """True when no contact can occur on the way from x0 to x1 ([V, 3] m; coll0: the pairs within dhat at x0),
        so that CCD can be skipped: a primitive pair's distance shrinks by at most twice the largest vertex move
        (every point of a triangle or edge moves no more than its vertices), and every pair is at least
        d0 = min(dhat, closest pair in coll0) apart at x0. Moves below d0 / 4 leave at least d0 / 2."""
        d0 = self.config.dhat
        if len(coll0):
            d0 = min(d0, math.sqrt(max(coll0.compute_minimum_distance(self.mesh, x0), 0.0)))
        return 4.0 * float(np.sqrt(((x1 - x0) ** 2).sum(axis=1).max())) < d0

    def _collisions(self, x: np.ndarray) -> ipctk.NormalCollisions:
        """ipctk's contact pairs within dhat at surface positions x [V, 3] m. The last set built is kept and
        reused for the same positions (to 1e-12 m, the round-off of committing a pose): a step asks for the
        pairs of its start, its friction lag and its end, which are often the same configuration."""
        cached = getattr(self, "_collision_cache", None)
        if cached is not None and cached[0].shape == x.shape and float(np.abs(cached[0] - x).max()) < 1e-12:
            return cached[1]
        coll = ipctk.NormalCollisions()
        coll.build(self._candidates(x), self.mesh, np.asfortranarray(x), self.config.dhat, 0.0)
        self._collision_cache = (x.copy(), coll)
        return coll

    def component_names(self) -> list[str]:
        """Names of the contact components, indexed like `vertex_owner`."""
        return ([f"finger{k}" for k in range(len(self.fingers))] + [b.name for b in self.bodies]
                + [s[0] for s in self.statics])

    def finger_transform(self, k: int, wrist: np.ndarray | None = None) -> np.ndarray:
        """[4, 4] finger k frame -> world."""
        return (self._wrist if wrist is None else wrist) @ self.fingers[k].mount

    def surface_positions(self, finger_x: Sequence[np.ndarray] | None = None, body_dq=None,
                          wrist: np.ndarray | None = None) -> np.ndarray:
        """World positions [V, 3] m of every contact vertex (fingers' surface vertices, bodies, statics)."""
        out = np.empty((self.n_surface, 3))
        for k, f in enumerate(self.fingers):
            off, sv = self._finger_rows[k]
            t = self.finger_transform(k, wrist)
            xf = f.x if finger_x is None else finger_x[k]
            out[off:off + len(sv)] = xf[sv] @ t[:3, :3].T + t[:3, 3]
        for k, b in enumerate(self.bodies):
            off = self._body_rows[k]
            out[off:off + len(b.local_vertices)] = b.vertices(None if body_dq is None else body_dq[k])
        for off, xs in zip(self._static_rows, self._static_x, strict=True):
            out[off:off + len(xs)] = xs
        return out

    # ---- controls ------------------------------------------------------------------------------------------
    @property
    def wrist(self) -> np.ndarray:
        """[4, 4] hand frame -> world, now."""
        return self._wrist.copy()

    @property
    def wrist_target(self) -> np.ndarray:
        """[4, 4] the wrist pose the next step moves to."""
        return self._wrist_target.copy()

    def set_wrist(self, pose: np.ndarray) -> None:
        """Wrist target [4, 4] (hand -> world, m), reached at the start of the next step."""
        self._wrist_target = _check_pose(pose, "wrist")

    def set_finger_load(self, k: int, *, tendon_displacement=None, pushes: Sequence[Push] = ()) -> None:
        """Finger k's loads from now on: tendon_displacement [C] m (None: tendons slack, servos released) and
        pushes (kinesoft.sim.Push in the finger's rest frame)."""
        f = self.fingers[k]
        f.tendon_displacement = None if tendon_displacement is None else np.asarray(tendon_displacement, float)
        f.pushes = tuple(pushes)

    def finger_vertices(self, k: int) -> np.ndarray:
        """Finger k's vertices [N, 3] m in its finger frame."""
        return self.fingers[k].x.copy()

    def tendon_tension(self, k: int) -> np.ndarray:
        """Finger k's tendon tensions [C] N at its current shape."""
        f = self.fingers[k]
        if not f.cterms:
            return np.zeros(f.sim.n_tendons)
        return np.array([c.tension(f.x) for c in f.cterms])

    # ---- the step ------------------------------------------------------------------------------------------
    def step(self, dt: float | None = None) -> StepStats:
        """Advance by dt s (default config.dt): move the wrist, then solve the incremental potential."""
        h = self.config.dt if dt is None else float(dt)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"dt must be a positive time in s, got {dt!r}")
        t0 = time.perf_counter()
        st = StepStats()
        x_prev = self.surface_positions()
        self._move_wrist(x_prev)
        for b in self.bodies:  # predictions and joint step state
            r, t = b.pose()
            b._start = (r, t)
            b._pred = (rotvec_matrix(h * b.angular_velocity) @ r, t + h * b.velocity)
            if hasattr(b.joint, "begin_step"):
                b.joint.begin_step(h)
        fterms = [self._finger_terms(k) for k in range(len(self.fingers))]
        x_start = [f.x.copy() for f in self.fingers]  # finger frames, after the wrist move
        guess = self._extrapolate(h) if self.config.warm_start else None
        lag = x_prev
        for solve in range(1 + max(0, self.config.friction_updates)):
            tangential, lag_force = self._friction_lag(lag)
            converged = self._newton(h, fterms, x_prev, tangential, st, guess if solve == 0 else None)
            self._last_friction = (tangential, x_prev, h)  # for the joint wrenches of breakaways
            st.solves += 1
            x = self.surface_positions()
            coll = self._collisions(x)
            st.contacts = len(coll)
            if solve == self.config.friction_updates:
                break
            # the lag's friction is off by mu |delta normal force| per vertex: solve again only if that matters
            force = self._vertex_contact_forces(coll, x)
            if float((self._mu * np.linalg.norm(force - lag_force, axis=1)).max()) <= self.config.friction_tol:
                break
            lag = x
        for f, xs in zip(self.fingers, x_start, strict=True):
            f.velocity = (f.x - xs) / h
        st.converged = converged
        st.min_distance = math.sqrt(coll.compute_minimum_distance(self.mesh, x)) if len(coll) else math.inf
        self._finish_step(h)
        self.time += h
        st.seconds = time.perf_counter() - t0
        self.stats = st
        self.totals["steps"] += 1
        self.totals["iterations"] += st.iterations
        self.totals["seconds"] += st.seconds
        self.totals["unconverged"] += int(not converged)
        return st

    def _move_wrist(self, x_prev: np.ndarray) -> None:
        if np.array_equal(self._wrist_target, self._wrist):
            return
        new = self._wrist_target
        x_new = self.surface_positions(wrist=new)
        alpha = 1.0
        if self.fingers:
            alpha = 1.0 if self._clear(x_prev, x_new, self._collisions(x_prev)) else self._ccd(x_prev, x_new)
        for k, f in enumerate(self.fingers):
            # free vertices go as far as CCD allows (in world), clamped ones with the wrist
            t_old, t_new = self.finger_transform(k), self.finger_transform(k, new)
            world_old = f.x @ t_old[:3, :3].T + t_old[:3, 3]
            world_new = f.x @ t_new[:3, :3].T + t_new[:3, 3]
            world = world_old + alpha * (world_new - world_old)
            local = (world - t_new[:3, 3]) @ t_new[:3, :3]
            fixed = f.sim.fixed
            local[fixed] = f.sim.rest_vertices[fixed]
            f.x = local
        self._wrist = new.copy()
        if alpha < 1.0 and ipctk.has_intersections(self.mesh, self.surface_positions()):
            raise WorldError("the wrist move drove a finger base into an object; move the wrist in smaller steps")

    def _finger_terms(self, k: int):
        f = self.fingers[k]
        g_local = self.finger_transform(k)[:3, :3].T @ np.asarray(self.config.gravity, float)
        terms, cterms, _ = f.sim._terms(None, f.tendon_displacement, None, f.pushes, (), g_local)
        f.cterms = cterms
        return terms

    def _friction_lag(self, x_lag: np.ndarray):
        """The lagged friction (ipctk TangentialCollisions) at surface positions x_lag [V, 3] m and the normal
        contact force on every surface vertex there [V, 3] N."""
        coll = self._collisions(x_lag)
        tang = ipctk.TangentialCollisions()
        if len(coll):
            mu = self._mu.reshape(-1, 1)
            tang.build(self.mesh, x_lag, coll, self.barrier, mu, mu)
        return tang, self._vertex_contact_forces(coll, x_lag)

    def _vertex_contact_forces(self, coll, x: np.ndarray) -> np.ndarray:
        """Barrier (normal contact) force on every surface vertex [V, 3] N at positions x [V, 3] m."""
        if not len(coll):
            return np.zeros((self.n_surface, 3))
        return -np.asarray(self.barrier.gradient(coll, self.mesh, x)).reshape(-1, 3)

    def _extrapolate(self, h: float):
        """The warm start's guess: every finger's vertices carried on by its velocity over the last step (its
        clamped vertices stay), every body by its velocity (its inertial prediction) -> (finger vertices [N, 3] m
        per finger, joint increments [n] per body)."""
        fx = []
        for f in self.fingers:
            x = f.x.copy()
            if f.velocity is not None and f.velocity.shape == x.shape:
                flat = x.reshape(-1)
                flat[f.sim.body.free] += h * f.velocity.reshape(-1)[f.sim.body.free]
            fx.append(x)
        # (bodies: velocity only; adding the last step's acceleration helps free flight but costs more
        # iterations than it saves in a grasp, where contact makes the acceleration jumpy)
        bq = [b.joint.predicted_increment(b.velocity, b.angular_velocity, h) for b in self.bodies]
        return fx, bq

    # ---- Newton over (finger vertices, joint coordinates) --------------------------------------------------
    def _layout(self) -> int:
        off = 0
        for f in self.fingers:
            f.offset = off
            off += f.sim.body.n_free
        for b in self.bodies:
            b._offset = off
            off += b.joint.n
        return off

    def _contact_jacobian(self, verts: np.ndarray, derivs) -> tuple[np.ndarray, np.ndarray]:
        """dx/dq of the surface vertices `verts` [A] (sorted ids): (cols [C], the generalised coordinates they
        move with, sorted; J [3A, C], dense, rows xyz per vertex). A finger vertex moves with its own free
        coordinates (x = R_f X + t_f), a body vertex with its joint's (x = R(q) r + t(q)), a static one with none.
        Only touching vertices have contact forces, so this small dense block is all of dx/dq that a Newton
        iteration needs (derivs: each body's joint.derivatives())."""
        n_q = self._pattern.n
        owner = self.vertex_owner[verts]
        nf = len(self.fingers)
        rows, cols, vals = [], [], []
        sel = np.flatnonzero(owner < nf)
        if len(sel):  # x = R_f X + t_f: the rotation's entries, on the vertex's free coordinates
            rots = np.stack([self.finger_transform(k)[:3, :3] for k in range(nf)])[owner[sel]]  # [a, 3, 3]
            c = np.broadcast_to(self._surface_dofs[verts[sel]][:, None, :], rots.shape)  # q index or -1
            r = np.broadcast_to((3 * sel)[:, None, None] + np.arange(3)[None, :, None], rots.shape)
            ok = c >= 0
            rows.append(r[ok])
            cols.append(c[ok])
            vals.append(rots[ok])
        for k, b in enumerate(self.bodies):
            n = b.joint.n
            sel = np.flatnonzero(owner == nf + k)
            if n == 0 or not len(sel):
                continue
            dr, dt = derivs[k][:2]
            jac = np.einsum("kab,vb->vak", dr, b.local_vertices[verts[sel] - self._body_rows[k]]) + dt.T[None]
            rows.append(np.broadcast_to((3 * sel)[:, None, None] + np.arange(3)[None, :, None], jac.shape).ravel())
            cols.append(np.broadcast_to(b._offset + np.arange(n)[None, None, :], jac.shape).ravel())
            vals.append(jac.ravel())  # [a, 3, n]
        if not rows:
            return np.zeros(0, np.int64), np.zeros((3 * len(verts), 0))
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        used = np.zeros(n_q, bool)
        used[cols] = True
        ucols = np.flatnonzero(used)
        lut = np.empty(n_q, np.int64)
        lut[ucols] = np.arange(len(ucols))
        jd = np.zeros((3 * len(verts), len(ucols)))
        jd[rows, lut[cols]] = np.concatenate(vals)  # (row, column) pairs are distinct
        return ucols, jd

    def _pattern_for_layout(self, n_q: int) -> _NewtonPattern:
        """The Newton matrix pattern of the current layout (fingers' free DOFs, bodies' joints), kept while the
        layout stays (a released joint changes it)."""
        layout = (n_q, tuple(f.offset for f in self.fingers), tuple((b._offset, b.joint.n) for b in self.bodies))
        if getattr(self, "_pattern", None) is None or self._pattern.layout != layout:
            blocks = []
            for f in self.fingers:
                body = f.sim.body
                cols = np.repeat(np.arange(body.n_free, dtype=np.int64), np.diff(body.indptr))
                blocks.append((f.offset + cols) * n_q + f.offset + body.indices.astype(np.int64))
            for b in self.bodies:
                d = b._offset + np.arange(b.joint.n, dtype=np.int64)
                blocks.append(np.add.outer(d * n_q, d).ravel())  # column-major: entry (r, c) at c * n + r
            self._pattern = _NewtonPattern(n_q, blocks, layout)
            self._linear.invalidate()  # (its factor is of another layout's matrix)
            # each finger surface vertex's three generalised coordinates (-1: clamped; bodies and statics: -1)
            self._surface_dofs = np.full((self.n_surface, 3), -1, np.int64)
            for k, f in enumerate(self.fingers):
                off, sv = self._finger_rows[k]
                dm = f.sim.body.dof_map.reshape(-1, 3)[sv]
                self._surface_dofs[off:off + len(sv)] = np.where(dm >= 0, f.offset + dm, -1)
        return self._pattern

    def _body_energy(self, b: RigidBody, dq: np.ndarray, h: float) -> float:
        r, t = b.pose(dq)
        rp, tp = b._pred
        d = r - rp
        e = 0.5 / h**2 * (b.mass * float((t - tp) @ (t - tp)) + float(np.sum((d @ b.second_moment) * d)))
        e -= float((b.mass * np.asarray(self.config.gravity) + b.external_force) @ t)
        return e + b.joint.energy(dq)[0]

    def _body_block(self, b: RigidBody, deriv, h: float, s_c: np.ndarray, f_c: np.ndarray):
        """Gradient [n] and PSD-projected Hessian [n, n] of body b's own energy plus the second-order terms of
        the contact energy through its pose map (s_c = sum g_i r_i^T [3, 3], f_c = sum g_i [3])."""
        n = b.joint.n
        dr, dt, d2r, d2t = deriv
        r, t = b.pose()
        rp, tp = b._pred
        s = (r - rp) @ b.second_moment / h**2  # dE_own/dR
        f = b.mass / h**2 * (t - tp) - b.mass * np.asarray(self.config.gravity) - b.external_force  # dE_own/dt
        _, gj, hj = b.joint.energy(np.zeros(n))
        g = np.einsum("kab,ab->k", dr, s) + dt @ f + gj
        s, f = s + s_c, f + f_c  # the second-order terms see the contact forces too
        hh = (np.einsum("kab,bc,lac->kl", dr, b.second_moment, dr) / h**2 + b.mass / h**2 * dt @ dt.T
              + np.einsum("klab,ab->kl", d2r, s) + np.einsum("kla,a->kl", d2t, f) + hj)
        w, v = np.linalg.eigh(0.5 * (hh + hh.T))
        return g, (v * np.maximum(w, 0.0)) @ v.T

    def _newton(self, h, fterms, x_prev, tangential, st: StepStats, guess=None) -> bool:
        """Minimise the step's incremental potential over q from the current configuration, or from `guess`
        (finger vertices [N, 3] m per finger, joint increments [n] per body) when a straight collision-free
        path reaches it and its energy is lower. True when converged (see WorldConfig.tol_step, tol_force)."""
        cfg = self.config
        n_q = self._layout()
        if n_q == 0:
            return True
        pattern = self._pattern_for_layout(n_q)
        friction = ipctk.FrictionPotential(cfg.eps_v * h)  # displacements over the step: eps in m
        have_friction = len(tangential) > 0
        psd = getattr(ipctk.PSDProjectionMethod, _PSD)

        def finger_trial(dq, alpha):
            out = []
            for f in self.fingers:
                x = f.x.copy().reshape(-1)
                x[f.sim.body.free] += alpha * dq[f.offset:f.offset + f.sim.body.n_free]
                out.append(x.reshape(-1, 3))
            return out

        def body_trial(dq, alpha):
            return [alpha * dq[b._offset:b._offset + b.joint.n] for b in self.bodies]

        def energy(fx, bq, x, coll):
            e = 0.0
            for f, terms, xf in zip(self.fingers, fterms, fx, strict=True):
                e += f.sim.body.energy(xf) + sum(t.energy(xf) for t in terms)
            for b, q in zip(self.bodies, bq, strict=True):
                e += self._body_energy(b, q, h)
            if len(coll):
                e += self.barrier(coll, self.mesh, x)
            if have_friction:
                e += friction(tangential, self.mesh, x - x_prev)
            return e

        def commit(fx, bq):
            for f, xf in zip(self.fingers, fx, strict=True):
                f.x = xf
            for b, q in zip(self.bodies, bq, strict=True):
                b.joint.commit(q)

        x = self.surface_positions()
        coll = self._collisions(x)
        e = energy([f.x for f in self.fingers], [np.zeros(b.joint.n) for b in self.bodies], x, coll)
        if guess is not None:  # warm start: any collision-free point of lower energy is as good a start
            fx, bq = guess
            xg = self.surface_positions(fx, bq)
            # (a guess that runs into something is not taken: going part of the way measured no better)
            tc = time.perf_counter()
            reachable = self._clear(x, xg, coll) or self._ccd(x, xg) >= 1.0
            st.ccd_seconds += time.perf_counter() - tc
            if reachable:
                cg = self._collisions(xg)
                eg = energy(fx, bq, xg, cg)
                if np.isfinite(eg) and eg < e:
                    commit(fx, bq)
                    x, e, coll = xg, eg, cg
                    st.warm_started = True
        move = math.inf  # largest vertex move of the last full Newton update, m
        for it in range(cfg.max_iterations + 1):
            # gradient over q: contact terms through the Jacobian, fingers' own terms, bodies' own blocks
            tc = time.perf_counter()
            derivs = [b.joint.derivatives() for b in self.bodies]
            gc = np.zeros(3 * self.n_surface)
            if len(coll):
                gc = gc + self.barrier.gradient(coll, self.mesh, x)
            if have_friction:
                gc = gc + friction.gradient(tangential, self.mesh, x - x_prev)
            st.contact_seconds += time.perf_counter() - tc
            grad = np.zeros(n_q)
            gcv = gc.reshape(-1, 3)
            touching = np.flatnonzero(np.any(gcv != 0.0, axis=1))  # vertices with a contact force
            if len(touching):
                cols, jt = self._contact_jacobian(touching, derivs)
                grad[cols] += jt.T @ gcv[touching].reshape(-1)
            for f, terms in zip(self.fingers, fterms, strict=True):
                gfull = np.zeros_like(f.x)
                f.sim.body.add_gradient(f.x, gfull)
                for t in terms:
                    t.add_gradient(f.x, gfull)
                grad[f.offset:f.offset + f.sim.body.n_free] += gfull.reshape(-1)[f.sim.body.free]
            body_hessians = []
            for k, b in enumerate(self.bodies):
                if b.joint.n == 0:
                    continue
                off = self._body_rows[k]
                gi = gcv[off:off + len(b.local_vertices)]
                gb, hb = self._body_block(b, derivs[k], h, gi.T @ b.local_vertices, gi.sum(axis=0))
                grad[b._offset:b._offset + b.joint.n] += gb  # its contact part is already in J^T gc
                body_hessians.append((k, hb))
            # converged: the last full update moved no vertex by more than tol_step and the forces balance
            # after it (a stuck friction contact's stiff Hessian also makes a short step, far from balance)
            if move < cfg.tol_step and float(np.abs(grad).max()) < cfg.tol_force:
                return True
            if it == cfg.max_iterations:
                return False
            st.iterations += 1
            # Hessian: fingers (sparse + servo cables by Woodbury), bodies, contact J^T H J, assembled into the
            # kept pattern (contact couplings first: they may add entries to it)
            tc = time.perf_counter()
            hcs = []
            if len(coll):
                hcs.append(self.barrier.hessian(coll, self.mesh, x, psd))
            if have_friction:
                hcs.append(friction.hessian(tangential, self.mesh, x - x_prev, psd))
            st.contact_seconds += time.perf_counter() - tc
            c_pos, c_val = self._contact_coupling(hcs, derivs, n_q, pattern)
            data = np.zeros(pattern.nnz)
            lowrank_u, lowrank_d = [], []
            for k, (f, terms) in enumerate(zip(self.fingers, fterms, strict=True)):
                kf, lr = self._finger_hessian(f, terms, project=False)
                data[pattern.block_pos[k]] = kf
                for u, stiff in lr:  # servo-held cables: rank one each, kept out of the sparse matrix (Woodbury)
                    ug = np.zeros(n_q)
                    ug[f.offset:f.offset + f.sim.body.n_free] = u
                    lowrank_u.append(ug)
                    lowrank_d.append(stiff)
            for k, hb in body_hessians:
                data[pattern.block_pos[len(self.fingers) + k]] += hb.T.ravel()
            data[c_pos] += c_val
            hess = pattern.matrix(data)
            tl = time.perf_counter()
            dq = self._solve(hess, -grad, np.array(lowrank_u).T.reshape(n_q, -1), np.array(lowrank_d), st)
            st.linear_seconds += time.perf_counter() - tl
            if dq is None or not grad @ dq < 0:  # not a descent direction: a scaled gradient step
                dq = -grad / max(float(np.abs(hess.diagonal()).max()), 1e-12)
            # largest step: rotation cap, then CCD along the straight vertex paths
            alpha = 1.0
            for b in self.bodies:
                seg = dq[b._offset:b._offset + b.joint.n]
                rot = seg[3:] if isinstance(b.joint, FreeJoint) else seg if isinstance(b.joint, HingeJoint) else ()
                mr = float(np.abs(rot).max()) if len(rot) else 0.0
                if mr > cfg.max_rotation:
                    alpha = min(alpha, cfg.max_rotation / mr)
            tc = time.perf_counter()
            x1 = self.surface_positions(finger_trial(dq, alpha), body_trial(dq, alpha))
            move = float(np.abs(x1 - x).max()) / alpha
            if not self._clear(x, x1, coll):
                alpha *= min(1.0, self._ccd(x, x1))
            st.ccd_seconds += time.perf_counter() - tc
            slope = float(grad @ dq)
            # A rotating body's vertices leave the straight path CCD checked, by about r theta^2 / 2: verify the
            # trial endpoints when that could matter (more than 1 % of dhat).
            rotating = False
            for b in self.bodies:
                if isinstance(b.joint, (FreeJoint, HingeJoint)):
                    seg = dq[b._offset + (3 if isinstance(b.joint, FreeJoint) else 0):b._offset + b.joint.n]
                    r_max = float(np.linalg.norm(b.local_vertices, axis=1).max())
                    if isinstance(b.joint, HingeJoint):
                        r_max += float(np.linalg.norm(b.pose()[1] - b.joint._p))
                    theta = alpha * float(np.abs(seg).max())
                    rotating |= 0.5 * r_max * theta**2 > 0.01 * cfg.dhat
            accepted = False
            for _ in range(40):
                fx, bq = finger_trial(dq, alpha), body_trial(dq, alpha)
                xt = self.surface_positions(fx, bq)
                # (_clear bounds the distance at every point of the straight path x -> xt, rotation or not)
                if rotating and not (self._clear(x, xt, coll) or self._ccd(x, xt) >= 1.0):
                    alpha *= 0.5
                    continue
                ct = self._collisions(xt)
                et = energy(fx, bq, xt, ct)
                if np.isfinite(et) and (et <= e + 1e-4 * alpha * slope or abs(alpha * slope) < 1e-15 * max(abs(e), 1)):
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                return False
            commit(fx, bq)
            x, e, coll = xt, et, ct
            if _DEBUG:
                print(f"  it alpha={alpha:.3g} move={move:.3g} g={float(np.abs(grad).max()):.3g} e={e:.9g} "
                      f"contacts={len(coll)}")
        return False

    def _finger_hessian(self, f: _Finger, terms, project: bool) -> tuple[np.ndarray, list]:
        """Finger f's Hessian over its free DOFs: the data of its sparse part in the finger's own CSC pattern
        (both triangles; `f.sim.body.matrix(data)`) and rank-one cable parts [(u [n_free], k N/m)]."""
        body = f.sim.body
        data = np.zeros(body.nnz)
        lowrank: list = []
        body.add_hessian(f.x, data, project)
        for t in terms:
            t.add_hessian(f.x, data, project, lowrank)
        return data, lowrank

    def _contact_coupling(self, hcs, derivs, n_q: int, pattern: _NewtonPattern) -> tuple[np.ndarray, np.ndarray]:
        """The contact Hessians hcs (ipctk's, over surface positions, CSC) chained to q, J^T H J, as positions in
        the pattern's data and values (the pattern grows when a coupling is new to it)."""
        if not hcs or not any(h.nnz for h in hcs):
            return np.zeros(0, np.int64), np.zeros(0)
        hcs = [h.tocsc() for h in hcs]
        row = np.concatenate([h.indices for h in hcs]).astype(np.int64)
        col = np.concatenate([np.repeat(np.arange(h.shape[1]), np.diff(h.indptr)) for h in hcs])
        val = np.concatenate([h.data for h in hcs])
        touching = np.zeros(self.n_surface, bool)
        touching[row // 3] = True  # the touching vertices (the Hessians are symmetric)
        verts = np.flatnonzero(touching)
        cols, jd = self._contact_jacobian(verts, derivs)
        if not len(cols):
            return np.zeros(0, np.int64), np.zeros(0)
        local = np.cumsum(touching) - 1  # surface vertex -> its index in verts
        li = 3 * local[row // 3] + row % 3
        lj = 3 * local[col // 3] + col % 3
        hd = np.zeros((3 * len(verts), 3 * len(verts)))
        np.add.at(hd, (li, lj), val)
        cd = jd.T @ hd @ jd  # [C, C]
        r, c = np.nonzero(cd)
        return pattern.locate(cols[c] * n_q + cols[r]), cd[r, c]

    def _solve(self, a: sp.csc_matrix, b: np.ndarray, u: np.ndarray, d: np.ndarray,
               st: StepStats) -> np.ndarray | None:
        """Solve (A + U diag(d) U^T) x = b: A sparse SPD [n, n] by Cholesky (or CG preconditioned by its last
        factor), U [n, r] dense by Woodbury (a servo-held cable couples every DOF along it: in A it would fill
        the factor). None if A is not positive definite even when shifted."""
        lin = self._linear
        f0, c0 = lin.stats.factorizations, lin.stats.cg_iterations
        try:
            return lin.solve(SystemMatrix(a, u, d), b)
        except NotPositiveDefinite:
            lin.invalidate()
        finally:
            st.factorizations += lin.stats.factorizations - f0
            st.cg_iterations += lin.stats.cg_iterations - c0
        # not positive definite: factor A shifted by a small multiple of its largest diagonal entry
        st.factorizations += 1
        solve_a = self._factor(a)
        if solve_a is None:
            return None
        if not d.size:
            return solve_a(b)
        rhs = solve_a(np.column_stack([b, u]))
        y, z = rhs[:, 0], rhs[:, 1:]
        small = np.diag(1.0 / d) + u.T @ z
        return y - z @ np.linalg.solve(small, u.T @ y)

    def _factor(self, a: sp.csc_matrix):
        a = a.tocsc()
        if HAVE_CHOLMOD:
            a.sort_indices()
            # the fill-reducing ordering is reused while the sparsity pattern (fingers + contacts) is unchanged
            key = (a.shape[0], a.nnz, hash(a.indptr.tobytes()), hash(a.indices.tobytes()))
            if getattr(self, "_symbolic_key", None) != key:
                # simplicial: 20 % faster than supernodal on these ~2k-DOF matrices (measured, the supernodes
                # of a 344-vertex finger are too small for BLAS to pay off)
                self._symbolic = analyze(a, mode="simplicial")
                self._symbolic_key = key
            for shift in (0.0, 1e-8, 1e-5):
                try:
                    m = a if shift == 0 else a + shift * float(np.abs(a.diagonal()).max()) * sp.identity(
                        a.shape[0], format="csc")
                    return cholesky(m) if shift else self._symbolic.cholesky(m)
                except CholmodNotPositiveDefiniteError:
                    continue
            return None
        import scipy.sparse.linalg as spla

        try:
            return spla.splu(a).solve
        except RuntimeError:
            return None

    def _finish_step(self, h: float) -> None:
        """Velocities from the step, then breakaways."""
        g = np.asarray(self.config.gravity, float)
        for k, b in enumerate(self.bodies):
            r0, t0 = b._start
            r, t = b.pose()
            v_old, w_old = b.velocity.copy(), b.angular_velocity.copy()
            b.velocity = (t - t0) / h
            b.angular_velocity = matrix_rotvec(r @ r0.T) / h
            if b.broken:
                continue
            if b.joint.released():
                b.release()
                continue
            brk = b.joint.breakaway
            if brk is None:
                continue
            # the joint's wrench on the body = inertial wrench - applied (contact, gravity, external) wrench
            f_c, tau_c = self._contact_wrench(k)
            force = b.mass * (b.velocity - v_old) / h - (f_c + b.mass * g + b.external_force)
            torque = b.inertia @ (b.angular_velocity - w_old) / h - tau_c
            if np.linalg.norm(force) > brk.max_force or np.linalg.norm(torque) > brk.max_torque:
                b.release()
                b.break_wrench = (force, torque)

    def _contact_wrench(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Contact force [3] N and torque about the centre of mass [3] N m on body k over the last step: normal
        (barrier) and friction forces (a berry pulled off its stem by a frictional grip breaks it too)."""
        x = self.surface_positions()
        coll = self._collisions(x)
        if not len(coll):
            return np.zeros(3), np.zeros(3)
        force = -self.barrier.gradient(coll, self.mesh, x).reshape(-1, 3)
        tangential, x_prev, h = getattr(self, "_last_friction", (None, None, None))
        if tangential is not None and len(tangential):
            friction = ipctk.FrictionPotential(self.config.eps_v * h)
            force = force - friction.gradient(tangential, self.mesh, x - x_prev).reshape(-1, 3)
        b = self.bodies[k]
        off = self._body_rows[k]
        fi = force[off:off + len(b.local_vertices)]
        _, t = b.pose()
        return fi.sum(axis=0), np.cross(x[off:off + len(b.local_vertices)] - t, fi).sum(axis=0)

    # ---- readouts ------------------------------------------------------------------------------------------
    def contact_forces(self) -> dict[tuple[str, str], np.ndarray]:
        """Normal contact force between each touching pair of components, {(a, b): force on a from b [3] N}
        (barrier forces, per collision stencil, now)."""
        x = self.surface_positions()
        coll = self._collisions(x)
        names = self.component_names()
        out: dict[tuple[str, str], np.ndarray] = {}
        edges, faces = self.mesh.edges, self.mesh.faces
        for i in range(len(coll)):
            c = coll[i]
            ids = np.asarray(c.vertex_ids(edges, faces))
            ids = ids[ids >= 0]
            grad = np.asarray(self.barrier.gradient(c, c.dof(x, edges, faces))).reshape(-1, 3)[:len(ids)]
            owners = self.vertex_owner[ids]
            comps = np.unique(owners)
            for a in comps:
                for bb in comps:
                    if a == bb:
                        continue
                    key = (names[a], names[bb])
                    out[key] = out.get(key, np.zeros(3)) - grad[owners == a].sum(axis=0)
        return out

    def min_distance(self) -> float:
        """Smallest distance between non-adjacent surface elements now, m (inf when nothing is within dhat)."""
        x = self.surface_positions()
        coll = self._collisions(x)
        return math.sqrt(coll.compute_minimum_distance(self.mesh, x)) if len(coll) else math.inf

    def has_intersections(self) -> bool:
        """True if any two surfaces interpenetrate now (ipctk's exact test)."""
        return bool(ipctk.has_intersections(self.mesh, self.surface_positions()))

    def body(self, name: str) -> RigidBody:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(f"no body named {name!r}; bodies: {[b.name for b in self.bodies]}")

    def scene(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every surface for rendering: (vertices [V, 3] m world, faces [K, 3], component per face [K])."""
        x = self.surface_positions()
        f = self.surface_faces.astype(np.int64)
        return x, f, self.vertex_owner[f[:, 0]]


class _NewtonPattern:
    """The sparsity pattern (CSC over q, both triangles) of the world's Newton matrix, kept across iterations and
    steps so that assembling is writing into fixed positions and CHOLMOD's ordering is reused.

    Its fixed part is block diagonal: each finger's own pattern (FingerSim's elastic pattern with its cable
    cliques) and each body's dense joint block. Contact adds couplings J^T H J between the coordinates of
    touching vertices: those entries join the pattern when they first appear and stay (explicit zeros once out
    of contact), so the pattern changes only when a contact touches new vertices; it restarts from the couplings
    in use when the kept ones outnumber them by far (a contact sliding over a surface)."""

    def __init__(self, n: int, blocks: list[np.ndarray], layout):
        self.n, self.layout = n, layout
        self._blocks = blocks  # keys (column * n + row) of each diagonal block's entries, in its data order
        self._base = np.unique(np.concatenate(blocks)) if blocks else np.zeros(0, np.int64)
        self._extra = np.zeros(0, np.int64)
        self._build()

    def _build(self) -> None:
        self.keys = np.union1d(self._base, self._extra)  # sorted: CSC order
        cols = self.keys // self.n
        self.indices = (self.keys - cols * self.n).astype(np.int32)
        self.indptr = np.zeros(self.n + 1, np.int32)
        np.cumsum(np.bincount(cols, minlength=self.n), out=self.indptr[1:])
        self.nnz = len(self.keys)
        self.block_pos = [np.searchsorted(self.keys, b) for b in self._blocks]

    def locate(self, keys: np.ndarray) -> np.ndarray:
        """Data positions of entries keys [E] (column * n + row, distinct), adding those not in the pattern."""
        pos = np.minimum(np.searchsorted(self.keys, keys), max(self.nnz - 1, 0))
        new = self.keys[pos] != keys if self.nnz else np.ones(len(keys), bool)
        if new.any():
            if len(self._extra) > 4 * len(keys) + 4096:
                self._extra = np.setdiff1d(keys, self._base)
            else:
                self._extra = np.union1d(self._extra, keys[new])
            self._build()
            pos = np.searchsorted(self.keys, keys)
        return pos

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        """The [n, n] CSC matrix with these data (in pattern order)."""
        m = sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))
        m.has_sorted_indices = True
        return m


def interpolate_pose(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The rigid transform [4, 4] a fraction s in [0, 1] of the way from a to b (translation linear, rotation
    along the geodesic)."""
    out = np.eye(4)
    rel = b[:3, :3] @ a[:3, :3].T
    out[:3, :3] = rotvec_matrix(s * matrix_rotvec(rel)) @ a[:3, :3]
    out[:3, 3] = (1 - s) * a[:3, 3] + s * b[:3, 3]
    return out


def _as_matrix(m) -> np.ndarray:
    if hasattr(m, "matrix"):
        return m.matrix()
    return _check_pose(m, "mount")


def _check_pose(p, what: str) -> np.ndarray:
    a = np.asarray(p, float)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be a finite [4, 4] transform, got shape {a.shape}")
    r = a[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError(f"{what} rotation is not a proper rotation: {r.tolist()}")
    return a.copy()
