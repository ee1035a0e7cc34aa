"""An in-workspace virtual demonstrator: pushes the released fingers into shapes the tendons can reach.

The KineSoft paper's demonstrators knew the finger's workspace (its limitations section says they must); the free
demonstrator of `kinesoft.control.track` (`demonstrator_loads`) pushes from random directions and heights, and
about 43 % of what it makes lies beyond any tendon command (issue 5), so both controllers sit on the same floor.
This demonstrator first decides on a shape the tendons can make, then pushes toward it:

1. Per finger and gesture it draws peak servo angles u_peak [J] rad within `servo_fraction` of the limits (at
   least `min_angle` rad in magnitude: beyond the tendon slack). Over the gesture the servo angles follow the
   press-hold-release envelope of the free demonstrator, u(t) = env(t) u_peak, and the *target* of each frame is
   the finger's true equilibrium at u(t) with no push (the hidden simulator: a person sees the real finger).
2. For each target it finds the push on the RELEASED finger (tendons slack) that reproduces it best. Candidate
   patches (radius `patch_radius` m) are centred on the outer skin in the bending plane, `patch_depths` m below
   the fingertip, on the concave and on the convex side; each candidate gets its own fit and the one with the
   smallest residual wins. A fit is Gauss-Newton on the sum of squared vertex-displacement errors over the
   force F [3] N of the patch, each step a non-negative least-squares problem in the weights of the four edge
   rays of the friction pyramid (pressing along the inward normal, tilted by +-`friction` along two tangents),
   so every push presses into the skin and stays within friction; a small ridge (`force_cost`) keeps forces a
   hand's. The Jacobian d x / d F starts from three probe solves at rest (linear response, cached per patch)
   and is refreshed by Broyden rank-one updates, one warm-started FEM solve per iteration (`iterations`; a
   gesture's later frames start from the previous frame's fit, `warm_iterations`).

The residual (mean vertex distance between the pushed shape and its tendon-made target, mm) is reported per
frame: it bounds the reachability floor of the reference from above (the target itself is a tendon shape).
What is left is mostly axial: a tendon bends the finger by pulling its tip toward the base off the axis, so it
bends and shortens it at once; a push bends it with a moment that grows toward the base (a different curve) and
shortens it less. Pressing the fingertip down on the concave side (normal into the tip, friction toward the
bend) comes closest; on the default mesh that leaves ~13 % of the mean deformation (0.47 mm of 3.64 mm for a
0.6 rad pull), the coarse 10 mm test mesh 20-30 %.

EVALUATION / HARNESS ONLY: this module solves on the virtual hand's hidden simulator (through its private
`_sims` and `_tendon_displacement`), exactly what the session harness and benches may do and controllers,
estimators and calibration never do. It imports the simulator's Push type and the virtual devices lazily,
inside the functions, so importing it (kinesoft.control.track does) loads no simulator.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kinesoft.control.reference import gesture_envelope

N_AXES = 3  # force components of a push, finger frame (x, y, z)


@dataclass(frozen=True)
class WorkspaceDemoConfig:
    """In-workspace demonstrator settings (MOE defaults; see the module doc for the method)."""

    servo_fraction: float = 0.7
    """Peak servo angles are drawn uniformly within this fraction of each servo's limits."""
    min_angle: float = 0.35
    """Least peak |u| [rad] (max over a finger's servos): smaller pulls mostly take up the tendon slack."""
    patch_depths: tuple[float, ...] = (0.002, 0.008)
    """Candidate patch centres [m] below the fingertip, each on the concave and the convex side."""
    patch_radius: float = 0.008
    """Push patch radius [m] (a fingertip's contact)."""
    friction: float = 1.0
    """Friction coefficient of the demonstrator's fingertip on the silicone: |F_t| <= friction |F_n|."""
    iterations: int = 6
    """Gauss-Newton (Broyden) iterations per candidate patch of a fresh fit, one FEM solve each."""
    warm_iterations: int = 3
    """Iterations of a fit warm-started from the previous frame of the gesture."""
    force_tol: float = 2e-3
    """Stop a fit once its force step is below this [N]."""
    probe_force: float = 0.05
    """Probe force [N] of the rest-state Jacobian (small: linear response)."""
    force_cost: float = 2e-4
    """Ridge on the push forces: 1 N costs as much as this RMS vertex error [m] (keeps forces a hand's)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.servo_fraction <= 1.0:
            raise ValueError(f"servo_fraction must be in (0, 1], got {self.servo_fraction!r}")
        if not 0.0 <= self.min_angle:
            raise ValueError(f"min_angle must be >= 0 rad, got {self.min_angle!r}")
        if not self.patch_depths or min(self.patch_depths) < 0:
            raise ValueError(f"patch_depths must be a non-empty tuple of depths >= 0 m, got {self.patch_depths!r}")
        if not (self.patch_radius > 0 and self.friction >= 0 and self.iterations >= 1 and self.warm_iterations >= 1
                and self.probe_force > 0):
            raise ValueError("patch_radius, probe_force must be > 0, friction >= 0, (warm_)iterations >= 1")


# ---------------------------------------------------------------------------------------------------------------
# The hidden simulator, solved aside (the hand's state is untouched)
# ---------------------------------------------------------------------------------------------------------------


def true_shape(hand: Any, f: int, *, servo: np.ndarray | None = None, pushes: tuple = (),
               x0: np.ndarray | None = None) -> np.ndarray:
    """EVALUATION ONLY: finger f's true equilibrium [N, 3] m on a VirtualHand's hidden simulator, solved aside:
    servo [J] rad through the true transmission (None: released, tendons slack), `kinesoft.sim.Push` loads,
    warm-started from x0 [N, 3] m (None: rest). Like `VirtualHand._shape_at_servos`, plus pushes and warm starts."""
    pulls = None if servo is None else hand._tendon_displacement(f, np.asarray(servo, dtype=np.float64))
    sim = hand._sims[f]
    st = sim.solve(tendon_displacement=pulls, pushes=tuple(pushes), x0=x0)
    if not st.converged and x0 is not None:  # a poor warm start: retry from rest
        st = sim.solve(tendon_displacement=pulls, pushes=tuple(pushes))
    return st.vertices


def _push(center: np.ndarray, force: np.ndarray, radius: float) -> Any:
    from kinesoft.sim import Push  # the harness may use the simulator's load type; see the module doc

    return Push(center=tuple(center), force=tuple(force), radius=radius)


def outward_normals(rest: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted outward vertex normals [N, 3] of a closed skin: rest [N, 3] m, faces [K, 3] (orientation
    made outward per face by pointing away from the finger axis at the face's height, or +y on the tip cap)."""
    tri = rest[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = tri.mean(axis=1)
    y_top = rest[:, 1].max()
    away = np.where(c[:, 1:2] > y_top - 0.004, np.array([[0.0, 1.0, 0.0]]), c * np.array([[1.0, 0.0, 1.0]]))
    n *= np.sign(np.einsum("kc,kc->k", n, away) + 1e-30)[:, None]
    out = np.zeros_like(rest)
    np.add.at(out, faces.ravel(), np.repeat(n, 3, axis=0))
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


# ---------------------------------------------------------------------------------------------------------------
# One push fit
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class PushFit:
    """The pushes found for one target: one patch per skin vertex in centres [K], forces [K, 3] N (finger rest
    frame; a zero row: that patch not used), weights [4K] >= 0 their friction-pyramid weights, patch radius m;
    residual_mm: mean vertex distance of the pushed shape vertices [N, 3] m to the target; solves: FEM solves
    spent; jacobian [3N, 3K] m/N (Broyden state, for the next frame's warm start); rest [N, 3] m (patch
    positions)."""

    centres: list[int]
    forces: np.ndarray
    weights: np.ndarray
    radius: float
    residual_mm: float
    vertices: np.ndarray
    solves: int
    jacobian: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, N_AXES)))
    rest: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 3)))

    @property
    def total_force_n(self) -> float:
        """Sum of the patch force magnitudes, N."""
        return float(np.linalg.norm(self.forces, axis=1).sum())

    @property
    def n_patches(self) -> int:
        """Patches that carry a force."""
        return int(np.any(self.forces != 0, axis=1).sum())

    def pushes(self) -> tuple:
        """The `kinesoft.sim.Push` loads (patches with a force only)."""
        return tuple(_push(self.rest[c], f, self.radius) for c, f in zip(self.centres, self.forces, strict=True)
                     if np.any(f != 0))


class FingerPushFitter:
    """Fits demonstrator pushes to target shapes on one finger of a VirtualHand (see the module doc)."""

    def __init__(self, hand: Any, f: int, cfg: WorkspaceDemoConfig):
        self.hand, self.f, self.cfg = hand, f, cfg
        sim = hand._sims[f]
        self.rest = np.asarray(sim.rest_vertices, dtype=np.float64)
        self.surface = np.asarray(sim.surface_vertices)
        self.normals = outward_normals(self.rest, np.asarray(sim.surface_faces))
        self._probe: dict[int, np.ndarray] = {}  # rest Jacobian [3N, 3] m/N per centre vertex
        self.solves = 0

    def centres(self, bend: np.ndarray) -> list[int]:
        """Candidate patch-centre vertices for a bend toward unit bend [2] (x, z): per depth below the tip, the
        skin vertex in a 3 mm band at that height furthest toward +bend (concave side) and toward -bend (convex)."""
        pts = self.rest[self.surface]
        y_tip = pts[:, 1].max()
        d3 = np.array([bend[0], 0.0, bend[1]])
        out: list[int] = []
        for depth in self.cfg.patch_depths:
            band = np.flatnonzero(np.abs(pts[:, 1] - (y_tip - depth)) < 0.003)
            if not len(band):
                raise ValueError(f"no skin vertex {depth} m below the fingertip")
            side = pts[band] @ d3
            for k in (int(band[np.argmax(side)]), int(band[np.argmin(side)])):
                v = int(self.surface[k])
                if v not in out:
                    out.append(v)
        return out

    def rest_jacobian(self, centre: int) -> np.ndarray:
        """[3N, 3] m/N: displacement per unit force of a patch at `centre` in the linear regime (probe solves)."""
        if centre not in self._probe:
            p = self.cfg.probe_force
            cols = [(self._solve_many([centre], p * e[None], None) - self.rest).ravel() / p for e in np.eye(N_AXES)]
            self._probe[centre] = np.stack(cols, axis=1)
        return self._probe[centre]

    def cone_rays(self, centre: int) -> np.ndarray:
        """[4, 3] unit edge rays of the friction pyramid at skin vertex `centre`: pressing along the inward
        normal -n, tilted by +-friction along two tangents. Every force a hand can apply there (pressing in,
        |F_t| <= friction |F_n| per tangent axis) is a non-negative combination of them."""
        n = self.normals[centre]
        t1 = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        mu = self.cfg.friction
        rays = np.stack([-n + mu * t1, -n - mu * t1, -n + mu * t2, -n - mu * t2])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def fit_patches(self, target: np.ndarray, centres: list[int], weights0: np.ndarray | None = None,
                    jac0: np.ndarray | None = None, x0: np.ndarray | None = None) -> PushFit:
        """Fit one push per patch at `centres` (skin vertices) to target [N, 3] m: Gauss-Newton on the sum of
        squared vertex displacement errors, each step a non-negative least-squares problem in the friction-
        pyramid weights (so every patch presses within its cone), the Jacobian from rest probes refreshed by
        Broyden updates, one warm-started FEM solve per iteration."""
        from scipy.optimize import nnls

        cfg = self.cfg
        iterations = cfg.iterations if weights0 is None else cfg.warm_iterations
        want = (np.asarray(target, dtype=np.float64) - self.rest).ravel()
        rays = np.zeros((3 * len(centres), 4 * len(centres)))  # force [3K] = rays @ weights [4K]
        for k, c in enumerate(centres):
            rays[3 * k:3 * k + 3, 4 * k:4 * k + 4] = self.cone_rays(c).T
        jac = (np.hstack([self.rest_jacobian(c) for c in centres]) if jac0 is None else jac0).copy()
        scale = np.ones(rays.shape[1])

        # Force ridge: 1 N costs as much as a `force_cost` m RMS error on every vertex coordinate (without it the
        # linear model happily squeezes two opposite patches together with tens of N that cancel).
        ridge = math.sqrt(want.size) * cfg.force_cost * np.eye(rays.shape[1])

        def nnls_step(rhs: np.ndarray) -> np.ndarray:
            a = np.vstack([jac @ rays, ridge]) / scale
            w, _ = nnls(a, np.concatenate([rhs, np.zeros(rays.shape[1])]), maxiter=50 * rays.shape[1])
            return w / scale

        weights = nnls_step(want) if weights0 is None else np.asarray(weights0, dtype=np.float64).copy()
        start = self.solves
        x = self._solve_many(centres, (rays @ weights).reshape(-1, N_AXES), x0)
        best = (float(np.sum(((x - self.rest).ravel() - want) ** 2)), weights.copy(), x)
        for _ in range(iterations - 1):
            r = want - (x - self.rest).ravel()
            new = nnls_step(r + jac @ rays @ weights)
            step = rays @ (new - weights)  # [3K] N
            if np.linalg.norm(step) < cfg.force_tol:
                break
            x_new = self._solve_many(centres, (rays @ new).reshape(-1, N_AXES), x)
            dx = (x_new - x).ravel()
            jac += np.outer(dx - jac @ step, step) / float(step @ step)  # Broyden: now jac @ step == dx
            weights, x = new, x_new
            cost = float(np.sum(((x - self.rest).ravel() - want) ** 2))
            if cost < best[0]:
                best = (cost, weights.copy(), x)
        _, weights, x = best
        res = 1e3 * float(np.linalg.norm(x - target, axis=1).mean())
        return PushFit(centres=list(centres), forces=(rays @ weights).reshape(-1, N_AXES), weights=weights,
                       radius=cfg.patch_radius, residual_mm=res, vertices=x, solves=self.solves - start,
                       jacobian=jac, rest=self.rest)

    def _solve_many(self, centres: list[int], forces: np.ndarray, x0: np.ndarray | None) -> np.ndarray:
        self.solves += 1
        pushes = tuple(_push(self.rest[c], f, self.cfg.patch_radius)
                       for c, f in zip(centres, forces, strict=True) if np.any(f != 0))
        return true_shape(self.hand, self.f, pushes=pushes, x0=x0)

    def fit(self, target: np.ndarray, previous: PushFit | None = None) -> PushFit:
        """Pushes for target [N, 3] m: warm-started from `previous` (same patches: the next frame of a gesture),
        else on the candidate patches of the target's bending direction."""
        if previous is not None:
            return self.fit_patches(target, previous.centres, previous.weights, previous.jacobian,
                                    previous.vertices)
        disp = (np.asarray(target) - self.rest).mean(axis=0)
        bend = np.array([disp[0], disp[2]])
        bend = bend / max(float(np.linalg.norm(bend)), 1e-12)
        fits = [self.fit_patches(target, [c]) for c in self.centres(bend)]
        return min(fits, key=lambda p: p.residual_mm)


# ---------------------------------------------------------------------------------------------------------------
# The demonstrator
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class WorkspaceDemo:
    """What the demonstrator does: loads [T] LoadFrames (pushes only, servos released), targets [T, F, N, 3] m
    (the tendon-made shape each frame aims at), servo [T, F, J] rad (the servo angles that made it), and per
    frame and finger the push fit's residual_mm [T, F] (0 at rest), force_n [T, F] N (sum over its patches) and
    patches [T, F] (how many carry a force)."""

    loads: list[Any]
    targets: np.ndarray
    servo: np.ndarray
    residual_mm: np.ndarray
    force_n: np.ndarray
    patches: np.ndarray
    solves: int
    seconds: float

    def report(self) -> dict[str, Any]:
        """JSON-able summary (residual over frames with a push)."""
        pushed = self.force_n > 0
        r = self.residual_mm[pushed]
        return {"method": "tendon target per frame (hidden sim), one-patch push fitted by Gauss-Newton/Broyden "
                          "over candidate patches at the fingertip, friction cone enforced",
                "pushed_frames": int(pushed.any(axis=1).sum()),
                "fit_residual_mm_mean": float(r.mean()) if r.size else 0.0,
                "fit_residual_mm_max": float(r.max()) if r.size else 0.0,
                "patches_mean": float(self.patches[pushed].mean()) if r.size else 0.0,
                "push_force_n_max": float(self.force_n.max()),
                "solves": self.solves, "seconds": self.seconds}


def draw_peak_servo(limits: Any, cfg: WorkspaceDemoConfig, rng: np.random.Generator) -> np.ndarray:
    """Peak servo angles [F, J] rad: uniform within servo_fraction of the limits, redrawn until the largest
    |u| of each finger is at least min_angle (or 100 tries)."""
    lo, hi = cfg.servo_fraction * np.asarray(limits.low), cfg.servo_fraction * np.asarray(limits.high)
    if np.any(np.maximum(np.abs(lo), np.abs(hi)).max(axis=1) < cfg.min_angle):
        raise ValueError(f"min_angle {cfg.min_angle} rad is beyond servo_fraction x the limits")
    u = rng.uniform(lo, hi)
    for _ in range(100):
        small = np.abs(u).max(axis=1) < cfg.min_angle
        if not small.any():
            break
        u[small] = rng.uniform(lo[small], hi[small])
    return u


def workspace_demonstration(hand: Any, times: np.ndarray, duration: float, *, seed: int = 0, gestures: int = 2,
                            cfg: WorkspaceDemoConfig = WorkspaceDemoConfig()) -> WorkspaceDemo:
    """The in-workspace demonstrator's pushes at `times` [T] s over a reference of `duration` s on a VirtualHand,
    `gestures` press-hold-release gestures per finger, peak servo angles drawn with `seed` (see the module doc).
    Frames with the same servo target reuse one fit; a gesture's frames are fitted in order of growing envelope,
    each warm-started from the previous one (at most `warm_iterations` solves)."""
    from kinesoft.devices.virtual import LoadFrame

    t_start = time.perf_counter()
    times = np.asarray(times, dtype=np.float64)
    if gestures < 1 or duration <= 0:
        raise ValueError(f"need gestures >= 1 and duration > 0 s, got {gestures!r} and {duration!r}")
    rng = np.random.default_rng([seed, 0xD3E0])
    f_count, g = hand.n_fingers, gestures
    limits = hand.servo_limits
    peaks = np.stack([draw_peak_servo(limits, cfg, rng) for _ in range(g)])  # [G, F, J]
    span = duration / g
    gesture = np.minimum((times // span).astype(int), g - 1)
    env = gesture_envelope((times - gesture * span) / span)
    env = np.where(env <= 1e-3, 0.0, env)  # as the free demonstrator: no push at the ends of a gesture
    fitters = [FingerPushFitter(hand, f, cfg) for f in range(f_count)]
    n = fitters[0].rest.shape[0]
    t_count, j = len(times), limits.low.shape[1]
    targets = np.broadcast_to(np.stack([ft.rest for ft in fitters]), (t_count, f_count, n, 3)).copy()
    servo = np.zeros((t_count, f_count, j))
    residual = np.zeros((t_count, f_count))
    force = np.zeros((t_count, f_count))
    patches = np.zeros((t_count, f_count), dtype=np.int64)
    tendon_solves = 0
    pushes: list[list[tuple]] = [[() for _ in range(f_count)] for _ in range(t_count)]
    for k in range(g):
        frames = np.flatnonzero((gesture == k) & (env > 0))
        levels = np.unique(np.round(env[frames], 9))  # rise and fall share their levels; the hold is one level
        for f, fitter in enumerate(fitters):
            prev, x_tendon = None, None
            for level in levels:  # growing: each fit starts from the last one
                u = level * peaks[k, f]
                x_tendon = true_shape(hand, f, servo=u, x0=x_tendon)
                tendon_solves += 1
                fit = fitter.fit(x_tendon, prev)
                if prev is not None and fit.residual_mm > 1.5 * prev.residual_mm + 0.1:  # lost the track: afresh
                    fit = min((fit, fitter.fit(x_tendon)), key=lambda p: p.residual_mm)
                prev = fit
                for i in frames[np.round(env[frames], 9) == level]:
                    targets[i, f], servo[i, f] = x_tendon, u
                    residual[i, f], force[i, f], patches[i, f] = fit.residual_mm, fit.total_force_n, fit.n_patches
                    pushes[i][f] = fit.pushes()
    loads = [LoadFrame(pushes=tuple(p), servo_angles=None) for p in pushes]
    return WorkspaceDemo(loads=loads, targets=targets, servo=servo, residual_mm=residual, force_n=force,
                         patches=patches, solves=sum(ft.solves for ft in fitters) + tendon_solves,
                         seconds=time.perf_counter() - t_start)
