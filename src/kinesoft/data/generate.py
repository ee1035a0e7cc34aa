"""Dataset generation: warm-started random trajectories of servo commands and surface pushes.

One trajectory r is T quasi-static samples. Its random stream is `SeedSequence(seed, spawn_key=(r,))`
(the r-th child of `SeedSequence(seed).spawn`), so a trajectory depends on (seed, r) and the generator
settings only: the dataset is the same for any worker count and any interruption/resume pattern.

Per trajectory: a material drawn from the configured MaterialRange; servo angles through smooth random
waypoints inside |theta| <= servo_fraction * design.servo_limit (C1 smoothstep between waypoints, so
successive samples are close); with probability push_probability one push that occupies part of the
trajectory with a smooth (Tukey) onset and offset, like a finger or an object pressing: magnitude
uniform in push_force N, radius uniform in push_radius m, centred at an area-uniform point of the free
(unclamped) finger surface, directed inward along the surface normal with a tangential spread of up to
push_max_angle degrees. The direction follows the surface patch as the finger deforms (it is expressed
in the local frame of the pushed face of the previous converged state). With probability
release_probability a trajectory is instead kinesthetic teaching: servos released (tendons slack, stored
servo_angles NaN) and kinesthetic_pushes pushes one after another, the way demonstrations are recorded;
a demonstrator pushes in a fixed direction (the push's rest-frame direction: a dead load), while a contact's
push follows the surface.

Each sample's solve starts from the previous converged state (warm start); the first one of a
trajectory starts from rest.

Parallelism (`backend`): "process" runs W worker processes (spawn context), each pinned to one core with
one BLAS/OpenMP/numba thread; "ray" runs one Ray task per trajectory (kinesoft.data.ray_backend), on a local
Ray instance or an existing cluster. Both call the same unit of work, `simulate_trajectory`: plan trajectory
r, solve it, write its chunks, return its material and stats. Only the driver marks `done[r]`, after the
worker reported that r's arrays are written. Interrupt (Ctrl-C) or crash at any moment loses at most the
trajectories in flight, which a rerun of the same command (with either backend) recomputes.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import queue
import shlex
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from kinesoft.data.store import (
    SAMPLE_ARRAYS,
    DatasetError,
    SimDataset,
    create_sim_dataset,
    open_sim_dataset,
    write_trajectory,
)
from kinesoft.hand.material import MaterialRange  # the randomisation defaults live with the material
from kinesoft.io import to_jsonable

THREAD_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


@dataclass
class SimulateConfig:
    """Generate a simulated dataset of one MOE finger: random servo + push trajectories, warm-started.

    An existing store at --out made with the same settings is resumed (done trajectories are kept,
    the rest recomputed); pass --overwrite to start afresh.
    """

    out: Path
    """Output store directory (conventionally *.zarr)."""
    samples: int = 1000
    """Number of samples wanted; rounded up to whole trajectories."""
    workers: int = 2
    """Worker processes, each pinned to one core with one BLAS thread (0: run in this process); with --backend
    ray, trajectories run at once (the local Ray instance's CPUs), each task with one BLAS thread."""
    seed: int = 0
    """Root seed; trajectory r draws from SeedSequence(seed, spawn_key=(r,))."""
    steps_per_trajectory: int = 50
    """Samples T per trajectory."""
    element_size: float | None = None
    """Target tet size of the finger mesh [m] (None: the design's default)."""
    element_order: int = 1
    """1: linear tets (the default); 2: quadratic (10-node) tets, whose vertices include the mid-edge nodes
    (docs/convergence.md: the hollow finger's thin wall locks linear tets, not quadratic ones)."""
    variant: str | None = None
    """MOE finger variant: "solid" or "hollow" (the published cavity); None: the MOE default. The design's hash
    is stored and checked on resume, so the variant is not repeated among the generation settings."""
    overwrite: bool = False
    """Delete an existing store at --out instead of resuming it."""
    progress: bool = True
    """Show a progress bar (stderr)."""
    waypoint_spacing: int = 20
    """Steps between random servo waypoints (larger: smoother, closer successive samples: at 20 a step
    moves a servo by at most ~0.15 rad, which a warm-started Newton solve takes in ~3-4 iterations)."""
    servo_fraction: float = 1.0
    """Fraction of the design's servo_limit that waypoints may reach."""
    push_probability: float = 0.8
    """Probability that a trajectory contains a push."""
    push_force: tuple[float, float] = (0.05, 1.0)
    """Range of the peak push force magnitude [N]."""
    push_radius: tuple[float, float] = (0.010, 0.025)
    """Range of the push patch radius [m]."""
    push_duration: tuple[float, float] = (0.3, 0.7)
    """Range of the fraction of a trajectory a push occupies (onset + hold + offset)."""
    push_max_angle: float = 30.0
    """Largest angle between the push and the inward surface normal [deg]."""
    release_probability: float = 0.4
    """Probability that a trajectory is kinesthetic teaching: servos released (tendons slack; stored
    servo_angles are NaN) while a demonstrator presses the finger. Demonstrations are recorded this way, and
    a released finger bends far more under a push than one whose tendons a servo holds (1.8x the tip
    deflection at 0.8 N, 90 mm up), with another strain pattern (no tendon compression)."""
    kinesthetic_pushes: int = 3
    """Pushes one after another in a kinesthetic trajectory (each over an equal share of its steps; at most
    one per step)."""
    kinesthetic_push_force: tuple[float, float] = (0.1, 1.5)
    """Range of a kinesthetic push's peak force [N] (a person's fingertip)."""
    kinesthetic_push_radius: tuple[float, float] = (0.008, 0.015)
    """Range of a kinesthetic push's pad radius [m] (a fingertip)."""
    kinesthetic_heights: tuple[float, float] = (0.45, 0.92)
    """Where kinesthetic pushes land, as fractions of the finger's length along its axis: the distal half
    where a demonstrator presses to bend a finger, short of the tip cap. This is the training prior of the
    push location, which 4 strains cannot fully tell apart (a low push bends the finger more per unit of
    strain), so it must cover what demonstrators do and little else. Measured on the virtual hand: with
    pushes anywhere on the sides, calibration came out with every stretch kappa 4-22 % low against pushes at
    60-110 mm, while the compression kappas, pinned by tendon frames, were within 5 %."""
    youngs_modulus: tuple[float, float] = MaterialRange().youngs_modulus
    """Range of Young's modulus per trajectory [Pa]."""
    poisson_ratio: tuple[float, float] = MaterialRange().poisson_ratio
    """Range of Poisson's ratio per trajectory [-]."""
    density: tuple[float, float] = MaterialRange().density
    """Range of density per trajectory [kg/m^3]."""
    solver_backend: str = "auto"
    """Sparse solver for FingerSim: auto | cholmod | superlu (does not change the data beyond rounding)."""
    backend: Literal["process", "ray"] = "process"
    """Where trajectories run: "process", worker processes on this machine; "ray", one Ray task per trajectory
    (pip install 'kinesoft[ray]'), on a local Ray instance or the cluster at --ray-address. Not a generation
    setting: the samples are the same bits either way, and a store started with one resumes with the other."""
    ray_address: str | None = None
    """With --backend ray: address of a running Ray cluster ("auto", "ray://head:10001", ...), where --workers
    is the number of trajectories run at once; None starts a local Ray instance with --workers CPUs and stops it
    afterwards. On a cluster, --out must be on a filesystem every node mounts at the same path (the tasks write
    their chunks there) and kinesoft must be installed on every node."""

    def n_trajectories(self) -> int:
        return max(1, math.ceil(self.samples / self.steps_per_trajectory))

    def generation_params(self) -> dict[str, Any]:
        """Settings that determine the data (stored as the `generation` attribute, checked on resume)."""
        d = asdict(self)
        for k in ("out", "samples", "workers", "overwrite", "progress", "seed", "steps_per_trajectory",
                  "solver_backend", "backend", "ray_address", "variant"):
            d.pop(k)
        if d["element_order"] == 1:  # stores made before quadratic tets existed are linear: they still resume
            d.pop("element_order")
        return to_jsonable(d)

    def validate(self) -> None:
        """Raise ValueError with a clear message on an impossible setting."""
        from kinesoft.hand import MOE_VARIANTS

        if self.variant is not None and self.variant not in MOE_VARIANTS:
            raise ValueError(f"variant must be one of {MOE_VARIANTS} (or None for the default), got {self.variant!r}")
        def rng_ok(name: str, lo_min: float, hi_max: float = math.inf) -> None:
            lo, hi = getattr(self, name)
            if not (lo_min <= lo <= hi <= hi_max):
                raise ValueError(f"{name} range must satisfy {lo_min} <= lo <= hi <= {hi_max}, got ({lo}, {hi})")

        if self.element_order not in (1, 2):
            raise ValueError(f"element_order must be 1 (linear tets) or 2 (quadratic), got {self.element_order}")
        if self.samples < 1:
            raise ValueError(f"samples must be >= 1, got {self.samples}")
        if self.steps_per_trajectory < 1:
            raise ValueError(f"steps_per_trajectory must be >= 1, got {self.steps_per_trajectory}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0 (0: in-process), got {self.workers}")
        if self.backend not in ("process", "ray"):
            raise ValueError(f"backend must be 'process' or 'ray', got {self.backend!r}")
        if self.backend == "ray" and self.workers < 1:
            raise ValueError(f"workers must be >= 1 with backend 'ray' (trajectories run at once), got {self.workers}")
        if self.ray_address is not None and self.backend != "ray":
            raise ValueError(f"ray_address is only used with backend 'ray', got backend {self.backend!r} "
                             f"and ray_address {self.ray_address!r}")
        if self.element_size is not None and not (0 < self.element_size < 0.1):
            raise ValueError(f"element_size is in metres and must be in (0, 0.1), got {self.element_size}")
        if self.waypoint_spacing < 1:
            raise ValueError(f"waypoint_spacing must be >= 1, got {self.waypoint_spacing}")
        if not (0.0 <= self.servo_fraction <= 1.0):
            raise ValueError(f"servo_fraction must be in [0, 1], got {self.servo_fraction}")
        if not (0.0 <= self.push_probability <= 1.0):
            raise ValueError(f"push_probability must be in [0, 1], got {self.push_probability}")
        if not (0.0 <= self.push_max_angle < 90.0):
            raise ValueError(f"push_max_angle must be in [0, 90) degrees, got {self.push_max_angle}")
        if not (0.0 <= self.release_probability <= 1.0):
            raise ValueError(f"release_probability must be in [0, 1], got {self.release_probability}")
        if self.kinesthetic_pushes < 1:
            raise ValueError(f"kinesthetic_pushes must be >= 1, got {self.kinesthetic_pushes}")
        rng_ok("push_force", 0.0)
        rng_ok("kinesthetic_push_force", 0.0)
        rng_ok("kinesthetic_push_radius", 1e-6)
        rng_ok("kinesthetic_heights", 0.0, 1.0)
        rng_ok("push_radius", 1e-6)
        rng_ok("push_duration", 0.0, 1.0)
        rng_ok("youngs_modulus", 1.0)
        rng_ok("poisson_ratio", 0.0, 0.4999)
        rng_ok("density", 1e-9)


@dataclass
class SimulateReport:
    """What a run_simulate call did. Times in s, solve times in ms."""

    path: Path
    n_trajectories: int
    steps_per_trajectory: int
    trajectories_done: int
    """Done trajectories in the store after this run."""
    trajectories_run: int
    """Trajectories computed by this run."""
    samples_run: int
    dropped: int
    """Unconverged samples among all done trajectories of the store."""
    dropped_run: int
    solver_errors: int
    interrupted: bool
    wall_s: float
    compute_s: float
    """Time from all workers ready to the last trajectory done."""
    samples_per_s: float
    backend: str
    """The linear solver (cholmod / superlu)."""
    n_vertices: int
    n_tets: int
    workers: int
    solve_ms: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    iterations: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, dtype=np.int64))
    factorizations: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, dtype=np.int64))
    converged: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, dtype=bool))
    resume_command: str = ""
    parallel_backend: str = "process"
    """How the trajectories ran: process (worker processes, or in this process with workers=0) or ray."""
    worker_threads: int = 0
    """Most compute threads (BLAS/OpenMP pools, numba) any worker had while simulating (0: nothing ran)."""

    @property
    def complete(self) -> bool:
        return self.trajectories_done == self.n_trajectories

    @property
    def samples_done(self) -> int:
        return self.trajectories_done * self.steps_per_trajectory


# ---------------------------------------------------------------------------------------------
# simulator construction (runs in each worker; must be picklable by reference)


SimFactory = Callable[["SimulateConfig"], tuple[Any, Any]]


def default_sim_factory(cfg: SimulateConfig) -> tuple[Any, Any]:
    """(FingerDesign.moe(cfg.variant), FingerSim) for cfg.element_size and cfg.solver_backend."""
    from kinesoft.hand import FingerDesign
    from kinesoft.sim import FingerSim, SimConfig

    design = FingerDesign.moe(cfg.variant)
    sim = FingerSim(design, config=SimConfig(element_size=cfg.element_size, solver=cfg.solver_backend,
                                              element_order=cfg.element_order))
    return design, sim


def sim_backend(sim: Any) -> str:
    """The linear solver backend a simulator reports (cholmod / superlu / ...)."""
    for attr in ("backend", "solver_backend", "linear_solver"):
        v = getattr(sim, attr, None)
        if isinstance(v, str):
            return v
    solver = getattr(sim, "solver", None)
    if solver is not None and isinstance(getattr(solver, "backend", None), str):
        return solver.backend
    return "unknown"


def sim_config_dict(sim: Any) -> dict[str, Any]:
    c = getattr(sim, "config", None)
    if c is not None and is_dataclass(c):
        return to_jsonable(asdict(c))
    return {}


# ---------------------------------------------------------------------------------------------
# trajectory planning (pure numpy, deterministic in rng)


@dataclass
class SurfaceSampler:
    """Area-uniform points on the free surface of a finger, with the faces' local frames.

    rest_vertices: [N, 3] m, surface_faces: [K, 3] outward, fixed: [N] bool. Faces touching a clamped
    vertex are excluded so pushes land on the part of the finger that can move.
    """

    faces: np.ndarray  # [K', 3]
    cdf: np.ndarray  # [K']
    rest_vertices: np.ndarray

    @classmethod
    def from_mesh(cls, rest_vertices: np.ndarray, surface_faces: np.ndarray, fixed: np.ndarray) -> SurfaceSampler:
        x = np.asarray(rest_vertices, float)
        f = np.asarray(surface_faces, np.int64)
        free = ~np.asarray(fixed, bool)[f].any(axis=1)
        if not free.any():
            raise ValueError("every surface face touches a clamped vertex: nowhere to push")
        f = f[free]
        area = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
        cdf = np.cumsum(area)
        return cls(faces=f, cdf=cdf / cdf[-1], rest_vertices=x)

    def sample(self, rng: np.random.Generator) -> tuple[int, np.ndarray]:
        """(face index into self.faces, rest-frame point [3] m)."""
        k = int(np.searchsorted(self.cdf, rng.random(), side="right"))
        k = min(k, len(self.faces) - 1)
        u, v = rng.random(2)
        if u + v > 1.0:
            u, v = 1.0 - u, 1.0 - v
        p = self.rest_vertices[self.faces[k]]
        return k, p[0] + u * (p[1] - p[0]) + v * (p[2] - p[0])

    def frame(self, k: int, x: np.ndarray) -> np.ndarray:
        """[3, 3] rows (e1, e2, n) of face k in configuration x [N, 3]: n outward unit normal."""
        p = x[self.faces[k]]
        e1 = p[1] - p[0]
        n = np.cross(e1, p[2] - p[0])
        n /= np.linalg.norm(n)
        e1 = e1 - (e1 @ n) * n
        e1 /= np.linalg.norm(e1)
        return np.stack([e1, np.cross(n, e1), n])


@dataclass
class TrajectoryPlan:
    """Inputs of one trajectory of T steps. servo_angles: [T, 2] rad (NaN: servos released, tendons slack);
    push_weight: [T] 0..1 envelope (force magnitude = push_weight * push_peak); push_face: [T] index into
    SurfaceSampler.faces (-1: no push); push_center: [T, 3] m rest frame; push_local: [T, 3] unit direction
    in the face frame (e1, e2, n); push_peak: [T] N; push_radius: [T] m; material: (E Pa, nu, rho kg/m^3).
    """

    servo_angles: np.ndarray
    push_weight: np.ndarray
    push_face: np.ndarray
    push_center: np.ndarray
    push_local: np.ndarray
    push_peak: np.ndarray
    push_radius: np.ndarray
    material: tuple[float, float, float]

    @property
    def released(self) -> bool:
        """A kinesthetic trajectory: servos released (servo_angles NaN)."""
        return bool(np.isnan(self.servo_angles).any())


def trajectory_rng(seed: int, r: int) -> np.random.Generator:
    """The random stream of trajectory r (== default_rng(SeedSequence(seed).spawn(R)[r]))."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(r),)))


def smooth_waypoints(rng: np.random.Generator, t: int, spacing: int, limit: float, n: int,
                     start: float | None = None) -> np.ndarray:
    """[t, n] values through random waypoints uniform in [-limit, limit], C1 smoothstep between them.

    start: if given, the first waypoint is this value instead of a random one (the draws are the same).
    """
    n_wp = max(2, math.ceil((t - 1) / spacing) + 1)
    wp = rng.uniform(-limit, limit, size=(n_wp, n))
    if start is not None:
        wp[0] = start
    s = np.arange(t) / spacing
    i = np.minimum(np.floor(s).astype(int), n_wp - 2)
    u = (s - i)[:, None]
    h = u * u * (3.0 - 2.0 * u)
    return wp[i] * (1.0 - h) + wp[i + 1] * h


def tukey_envelope(length: int, taper: float = 2.0 / 3.0) -> np.ndarray:
    """[length] smooth 0 -> 1 -> 0 window (cosine onset and offset, flat top), all entries > 0."""
    u = (np.arange(length) + 1.0) / (length + 1.0)
    w = np.ones(length)
    a = taper / 2.0
    lo, hi = u < a, u > 1.0 - a
    w[lo] = 0.5 * (1.0 - np.cos(np.pi * u[lo] / a))
    w[hi] = 0.5 * (1.0 - np.cos(np.pi * (1.0 - u[hi]) / a))
    return w


class DrawnPush(NamedTuple):
    """One planned push: face index into SurfaceSampler.faces, centre [3] m (rest frame), local direction [3]
    (face frame), peak force N, radius m."""

    face: int
    center: np.ndarray
    local: np.ndarray
    peak: float
    radius: float


def _draw_push(rng: np.random.Generator, cfg: SimulateConfig, surface: SurfaceSampler, force: tuple[float, float],
               radius: tuple[float, float], heights: tuple[float, float] | None = None) -> DrawnPush:
    """One push, drawn in a fixed order.
    heights: redraw the point until its rest height (finger y) is in this range [m] (None: anywhere)."""
    for _ in range(100_000):
        face, center = surface.sample(rng)
        if heights is None or heights[0] <= center[1] <= heights[1]:
            break
    else:
        raise ValueError(f"no free finger surface between heights {heights[0]:.4f} and {heights[1]:.4f} m")
    peak = float(rng.uniform(*force))
    r = float(rng.uniform(*radius))
    theta = math.radians(cfg.push_max_angle) * math.sqrt(rng.random())
    phi = 2.0 * math.pi * rng.random()
    local = np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), -math.cos(theta)])
    return DrawnPush(face, center, local, peak, r)


def plan_trajectory(rng: np.random.Generator, cfg: SimulateConfig, servo_limit: float, n_servos: int,
                    surface: SurfaceSampler, material_range: Any) -> TrajectoryPlan:
    """Draw one trajectory's inputs from rng (fixed order of draws: material, servos, push, release, and the
    kinesthetic pushes last, so release_probability = 0 reproduces the draws of datasets made before it)."""
    t = cfg.steps_per_trajectory
    m = material_range.sample(rng)
    material = (float(m.youngs_modulus), float(m.poisson_ratio), float(m.density))
    # Each trajectory leaves the released hand (servos at 0) like a session on the real hand does; it also
    # spares its first, cold-started solve a jump to a random pose (~10 Newton iterations instead of ~4).
    servo = smooth_waypoints(rng, t, cfg.waypoint_spacing, cfg.servo_fraction * servo_limit, n_servos, start=0.0)
    servo = np.clip(servo, -servo_limit, servo_limit)

    weight = np.zeros(t)
    face_t = np.full(t, -1, dtype=np.int64)
    center_t, local_t = np.zeros((t, 3)), np.zeros((t, 3))
    peak_t, radius_t = np.zeros(t), np.zeros(t)

    def place(start: int, stop: int, push: DrawnPush) -> None:
        weight[start:stop] = tukey_envelope(stop - start)
        face_t[start:stop], center_t[start:stop], local_t[start:stop] = push.face, push.center, push.local
        peak_t[start:stop], radius_t[start:stop] = push.peak, push.radius

    has_push = rng.random() < cfg.push_probability
    # Always draw the push parameters so the stream layout does not depend on has_push.
    frac = rng.uniform(*cfg.push_duration)
    dur = int(np.clip(round(frac * t), 1, t))
    onset = int(rng.integers(0, t - dur + 1))
    push = _draw_push(rng, cfg, surface, cfg.push_force, cfg.push_radius)
    if rng.random() < cfg.release_probability:
        # Kinesthetic teaching: servos released (tendons slack), the demonstrator presses the finger
        # kinesthetic_pushes times in a row, each over an equal share of the trajectory.
        servo = np.full_like(servo, np.nan)
        length = float(np.max(surface.rest_vertices[:, 1]))
        heights = (cfg.kinesthetic_heights[0] * length, cfg.kinesthetic_heights[1] * length)
        bounds = np.linspace(0, t, min(cfg.kinesthetic_pushes, t) + 1).round().astype(int)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            place(int(a), int(b), _draw_push(rng, cfg, surface, cfg.kinesthetic_push_force,
                                             cfg.kinesthetic_push_radius, heights))
    elif has_push and push.peak > 0:
        place(onset, onset + dur, push)
    return TrajectoryPlan(servo_angles=servo, push_weight=weight, push_face=face_t, push_center=center_t,
                          push_local=local_t, push_peak=peak_t, push_radius=radius_t, material=material)


# ---------------------------------------------------------------------------------------------
# running one trajectory

_SOLVER_FAILURES: tuple[type[BaseException], ...] = (ArithmeticError, np.linalg.LinAlgError, RuntimeError)


WARM_START_ORDER = 3  # degree of the warm-start extrapolation (warm_start)


def warm_start(history: list[np.ndarray]) -> np.ndarray | None:
    """Start of the next solve: the polynomial through the last converged samples of a trajectory (oldest
    first, [N, 3] m each; up to WARM_START_ORDER + 1 of them), evaluated one sample ahead. None: cold start.

    The servo commands are C1 smoothstep curves, cubic between waypoints, and the pushes' envelopes smooth,
    so the samples lie on a smooth path. Measured on the hollow finger (12 trajectories alternating on one
    core, docs/convergence.md): Newton iterations per sample 3.87 (line through two) -> 3.66-3.88 (quadratic)
    -> 3.15-3.74 (cubic) -> 4.09 (quartic: extrapolation noise wins), the cubic 1.16x the quadratic's samples/s.
    """
    k = min(len(history), WARM_START_ORDER + 1)
    if k == 0:
        return None
    # Newton's forward-difference extrapolation: x_next = sum_j (-1)^j C(k, j + 1) x[-1 - j]
    return sum((-1) ** j * math.comb(k, j + 1) * history[-1 - j] for j in range(k))


class TrajectoryRunner:
    """Runs trajectories on one simulator (one per worker process)."""

    def __init__(self, cfg: SimulateConfig, design: Any, sim: Any):
        from kinesoft.hand import MaterialRange
        from kinesoft.sim import Push

        self.cfg, self.design, self.sim = cfg, design, sim
        self.Push = Push
        self.material_range = MaterialRange(youngs_modulus=tuple(cfg.youngs_modulus),
                                            poisson_ratio=tuple(cfg.poisson_ratio),
                                            density=tuple(cfg.density))
        self.rest = np.asarray(sim.rest_vertices, float)
        self.surface = SurfaceSampler.from_mesh(self.rest, sim.surface_faces, sim.fixed)
        self.n_servos = int(getattr(design, "n_servos", 2))

    def run(self, seed: int, r: int) -> tuple[dict[str, np.ndarray], tuple[float, float, float], dict]:
        """Arrays {name: [T, ...]} of trajectory r, its material (E, nu, rho), per-sample stats."""
        from kinesoft.hand import Material

        cfg, sim = self.cfg, self.sim
        t_steps = cfg.steps_per_trajectory
        plan = plan_trajectory(trajectory_rng(seed, r), cfg, float(self.design.servo_limit), self.n_servos,
                               self.surface, self.material_range)
        e, nu, rho = plan.material
        # A material change also resets any solver state kept between solves, so trajectory r does not
        # depend on what this worker computed before it.
        sim.set_material(Material(youngs_modulus=e, poisson_ratio=nu, density=rho))

        n = self.rest.shape[0]
        out: dict[str, np.ndarray] = {}
        stats = {"solve_ms": np.zeros(t_steps), "iterations": np.zeros(t_steps, np.int64),
                 "factorizations": np.zeros(t_steps, np.int64), "errors": 0}
        history: list[np.ndarray] = []  # the last converged samples since a failure, for warm_start
        rows: dict[str, list] = {k: [] for k in SAMPLE_ARRAYS}
        for t in range(t_steps):
            servo = plan.servo_angles[t]
            pushes: tuple = ()
            center, force, radius = np.zeros(3), np.zeros(3), 0.0
            w = plan.push_weight[t]
            if plan.push_face[t] >= 0 and w > 0:
                # A contact's force follows the deforming surface; a demonstrator pushes in a fixed direction
                # (a dead load, which on a bent finger also pulls along its axis).
                shape = self.rest if not history or plan.released else history[-1]
                frame = self.surface.frame(plan.push_face[t], shape)
                force = (plan.push_peak[t] * w) * (plan.push_local[t] @ frame)
                center, radius = plan.push_center[t], float(plan.push_radius[t])
                pushes = (self.Push(center=center, force=force, radius=radius),)
            t0 = time.perf_counter()
            try:
                st = sim.solve(servo_angles=None if plan.released else servo, pushes=pushes, x0=warm_start(history))
                ok = bool(st.converged)
            except _SOLVER_FAILURES:
                st, ok = None, False
                stats["errors"] += 1
            stats["solve_ms"][t] = 1e3 * (time.perf_counter() - t0)
            if st is not None:
                stats["iterations"][t] = int(getattr(st, "iterations", 0))
                stats["factorizations"][t] = int(getattr(st, "factorizations", 0))
                rows["vertices"].append(np.asarray(st.vertices))
                rows["sensor_strain"].append(np.asarray(st.sensor_strain))
                rows["tendon_tension"].append(np.asarray(st.tendon_tension))
                rows["tendon_length"].append(np.asarray(st.tendon_length))
            else:
                rows["vertices"].append(np.full((n, 3), np.nan))
                rows["sensor_strain"].append(None)
                rows["tendon_tension"].append(None)
                rows["tendon_length"].append(None)
            rows["servo_angles"].append(servo)
            rows["push_center"].append(center)
            rows["push_force"].append(force)
            rows["push_radius"].append(radius)
            rows["converged"].append(ok)
            if ok:
                history = [*history[-WARM_START_ORDER:], np.asarray(st.vertices, float)]
            else:  # restart the extrapolation from the next converged sample
                history = history[-1:]
        s = int(self.design.n_sensors)
        c = int(self.design.n_tendons)
        for k, v in rows.items():
            if k in ("sensor_strain", "tendon_tension", "tendon_length"):
                width = s if k == "sensor_strain" else c
                v = [np.full(width, np.nan) if a is None else a for a in v]
            out[k] = np.stack([np.asarray(a) for a in v]) if k not in ("push_radius", "converged") else np.asarray(v)
        stats["converged"] = out["converged"].astype(bool)
        return out, plan.material, stats


# ---------------------------------------------------------------------------------------------
# store preparation / resume


def _prepare_store(cfg: SimulateConfig, design: Any, sim: Any) -> SimDataset:
    """Create the store, or reopen a compatible one to resume. Raises DatasetError on a mismatch."""
    path = Path(cfg.out)
    r = cfg.n_trajectories()
    want = {
        "design_hash": str(design.design_hash()),
        "seed": int(cfg.seed),
        "steps_per_trajectory": int(cfg.steps_per_trajectory),
        "n_trajectories": r,
        "generation": cfg.generation_params(),
    }
    if path.exists() and not cfg.overwrite:
        ds = open_sim_dataset(path, mode="r+")
        diff = [f"{k}: store has {ds.attrs.get(k)!r}, this run {v!r}" for k, v in want.items()
                if to_jsonable(ds.attrs.get(k)) != to_jsonable(v)]
        if ds.n_vertices != len(sim.rest_vertices):
            diff.append(f"mesh: store has {ds.n_vertices} vertices, this run {len(sim.rest_vertices)}")
        if diff:
            raise DatasetError(
                f"{path}: exists with different settings, so it cannot be resumed:\n  " + "\n  ".join(diff)
                + "\nRerun with the original settings to resume, choose another --out, or pass --overwrite."
            )
        for tmp in path.rglob("*.partial"):  # chunk writes cut short by a kill (zarr writes tmp + rename)
            tmp.unlink(missing_ok=True)
        return ds
    return create_sim_dataset(
        path,
        design=design.to_dict(),
        design_hash=want["design_hash"],
        rest_vertices=sim.rest_vertices,
        tets=sim.tets,
        surface_faces=sim.surface_faces,
        n_trajectories=r,
        steps_per_trajectory=cfg.steps_per_trajectory,
        n_sensors=int(design.n_sensors),
        n_tendons=int(design.n_tendons),
        sim_config=sim_config_dict(sim),
        seed=cfg.seed,
        extra_attrs={"generation": want["generation"], "backend": sim_backend(sim),
                     "element_size": cfg.element_size, "solver_errors": 0},
        overwrite=cfg.overwrite,
    )


def resume_command(cfg: SimulateConfig) -> str:
    """A shell command that reruns (and so resumes) this configuration."""
    default = SimulateConfig(out=cfg.out)
    parts = ["kinesoft", "simulate", "--out", str(cfg.out)]
    for k, v in asdict(cfg).items():
        if k in ("out", "overwrite") or v == getattr(default, k):
            continue
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            parts.append(flag if v else "--no-" + k.replace("_", "-"))
        elif isinstance(v, (tuple, list)):
            parts += [flag, *map(str, v)]
        else:
            parts += [flag, str(v)]
    return " ".join(shlex.quote(p) for p in parts)


# ---------------------------------------------------------------------------------------------
# the unit of work, shared by every backend


def _limit_threads_here() -> None:
    """One compute thread in this process (env for libraries not yet loaded; threadpoolctl if present)."""
    for k in THREAD_ENV_VARS:
        os.environ[k] = "1"
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover - a dependency, but the env vars already do the job
        pass
    torch = sys.modules.get("torch")  # already imported (a worker that loads an estimator): one thread too
    if torch is not None:
        torch.set_num_threads(1)


def exit_when_orphaned(poll_s: float = 1.0) -> threading.Thread:
    """In a worker process: a daemon thread that ends the process (exit status 3) within poll_s s once its parent
    is gone (killed by SIGTERM or SIGKILL, which leave no time to stop the workers), so a pool worker does not go
    on computing an episode nobody will read. Returns the thread."""
    ppid = os.getppid()

    def watch() -> None:
        while os.getppid() == ppid:
            time.sleep(poll_s)
        os._exit(3)

    t = threading.Thread(target=watch, name="kinesoft-orphan-watch", daemon=True)
    t.start()
    return t


@contextlib.contextmanager
def one_thread_env() -> Iterator[None]:
    """Within the block the THREAD_ENV_VARS are "1", so processes spawned in it start with one BLAS / OpenMP /
    numba thread before they import anything; the parent's values are restored after."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV_VARS}
    try:
        for k in THREAD_ENV_VARS:
            os.environ[k] = "1"
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def compute_threads() -> int:
    """The most threads a compute pool of this process may use: its BLAS/OpenMP pools (threadpoolctl) and numba.

    A worker should report 1: small sparse solves only lose from extra threads, and W workers on W cores
    would oversubscribe them.
    """
    n = 1
    try:
        from threadpoolctl import threadpool_info

        n = max([n, *(int(info.get("num_threads") or 1) for info in threadpool_info())])
    except ImportError:  # pragma: no cover - a dependency
        pass
    numba = sys.modules.get("numba")
    if numba is not None:  # fixed at numba's import from NUMBA_NUM_THREADS, hence the env vars
        n = max(n, int(numba.config.NUMBA_NUM_THREADS))
    return n


class Worker(NamedTuple):
    """What a worker builds once and reuses for every trajectory it runs."""

    runner: TrajectoryRunner
    store: Any
    """The zarr group (or SimDataset) the trajectories' chunks are written to."""
    solver: str
    """The simulator's linear solver (cholmod / superlu)."""


def start_worker(cfg: SimulateConfig, factory: SimFactory, warmup: bool, store: Any = None,
                 built: tuple[Any, Any] | None = None) -> Worker:
    """Build a worker: the simulator (factory(cfg), or built = (design, sim)), its runner, and the store at
    cfg.out opened for writing (or store). warmup: one untimed solve (JIT kernels, symbolic factorisation)."""
    design, sim = built if built is not None else factory(cfg)
    runner = TrajectoryRunner(cfg, design, sim)
    if warmup:
        sim.solve(servo_angles=np.zeros(runner.n_servos), pushes=(), x0=None)
    if store is None:
        import zarr

        store = zarr.open_group(str(cfg.out), mode="r+")
    check_worker_mesh(sim, store, where=str(cfg.out))
    return Worker(runner, store, sim_backend(sim))


MESH_MATCH_TOL = 1e-9
"""m: a worker's rest vertices may differ from the store's by rounding only (another CPU of a cluster)."""


def check_worker_mesh(sim: Any, store: Any, where: str = "the store") -> None:
    """Raise DatasetError unless this worker's simulator meshes the finger as the store records it.

    Every sample is per-vertex of the store's mesh (`rest_vertices`, `tets`), written by the driver's
    simulator; a worker that meshed differently (another gmsh build, other meshing options on a cluster
    node) would write vertices of another mesh into it without any other error.
    """
    g = store.group if isinstance(store, SimDataset) else store
    rest = np.asarray(sim.rest_vertices, float)
    want_rest = np.asarray(g["rest_vertices"][:], float)
    problem = ""
    if rest.shape != want_rest.shape:
        problem = f"{len(rest)} vertices, the store's mesh {len(want_rest)}"
    else:
        tets, want_tets = np.asarray(sim.tets), np.asarray(g["tets"][:])
        gap = float(np.abs(rest - want_rest).max()) if rest.size else 0.0
        if tets.shape != want_tets.shape or not np.array_equal(tets, want_tets):
            problem = f"{len(tets)} tets that differ from the store's {len(want_tets)}"
        elif gap > MESH_MATCH_TOL:
            problem = f"rest vertices up to {gap:.3g} m from the store's"
    if problem:
        raise DatasetError(
            f"worker pid {os.getpid()}: its simulator's mesh has {problem}, so its samples would not belong to "
            f"{where}. Every worker must mesh with the same kinesoft, gmsh and element size as the driver."
        )



def simulate_trajectory(worker: Worker, seed: int, r: int) -> tuple[tuple[float, float, float], dict[str, Any]]:
    """Plan trajectory r, solve it, write its chunks: the unit of work of every backend.

    Returns its material (E Pa, nu, rho kg/m^3) and per-sample stats (solve_ms [T], iterations [T],
    factorizations [T], converged [T], errors, threads: compute_threads() of this worker). Does not mark r
    done: the driver does that once this has returned, so a trajectory cut short is recomputed on resume.
    """
    arrays, material, stats = worker.runner.run(seed, r)
    write_trajectory(worker.store, r, arrays)
    stats["threads"] = compute_threads()
    return material, stats


class Driver:
    """The driver's side of a run, whatever the backend: marks done[r] (only here), collects the stats, moves
    the progress bar, and keeps the clock (started: all workers ready)."""

    def __init__(self, ds: SimDataset, bar: Any, solver: str):
        self.ds, self.bar, self.solver = ds, bar, solver
        self.t_go = time.perf_counter()
        self.collected: dict[str, list] = {"solve_ms": [], "iterations": [], "factorizations": [], "converged": []}
        self.run = self.dropped = self.errors = self.threads = 0

    def started(self, solver: str | None = None) -> None:
        """All workers are ready: the compute clock starts now."""
        self.t_go = time.perf_counter()
        if solver is not None:
            self.solver = solver

    def accept(self, r: int, material: tuple[float, float, float], stats: dict[str, Any]) -> None:
        """Trajectory r's chunks are written (simulate_trajectory returned): record it as done."""
        self.ds.mark_done(r, material)
        self.run += 1
        self.dropped += int((~np.asarray(stats["converged"], bool)).sum())
        self.errors += int(stats["errors"])
        self.threads = max(self.threads, int(stats.get("threads", 0)))
        for k in self.collected:
            self.collected[k].append(np.asarray(stats[k]))
        self.bar.update(len(stats["converged"]))
        self.bar.set_postfix(dropped=self.dropped, refresh=False)


# ---------------------------------------------------------------------------------------------
# backend "process": in this process (workers=0) or a pool of pinned worker processes


def _run_here(cfg: SimulateConfig, design: Any, sim: Any, ds: SimDataset, pending: list[int], warmup: bool,
              driver: Driver) -> None:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):  # as in a worker: small sparse solves only lose from BLAS threads
        worker = start_worker(cfg, None, warmup, store=ds, built=(design, sim))
        driver.started()
        for r in pending:
            driver.accept(r, *simulate_trajectory(worker, cfg.seed, r))


def _worker_main(wid: int, core: int | None, cfg: SimulateConfig, factory: SimFactory, warmup: bool,
                 tasks: Any, results: Any, go: Any) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates us
    _limit_threads_here()
    if core is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {core})
        except OSError:
            pass
    ppid = os.getppid()
    r = -1
    try:
        worker = start_worker(cfg, factory, warmup)
        results.send(("ready", wid, worker.solver))
        while not go.wait(1.0):
            if os.getppid() != ppid:  # orphaned: the parent was killed
                return
        while True:
            try:
                r = tasks.get(timeout=1.0)
            except queue.Empty:
                if os.getppid() != ppid:
                    return
                continue
            if r is None:
                break
            material, stats = simulate_trajectory(worker, cfg.seed, r)
            results.send(("done", wid, r, material, stats))  # synchronous: in the pipe when it returns
            r = -1
    except BaseException:  # report everything, including errors in the factory
        try:
            results.send(("error", wid, r, traceback.format_exc()))
        except OSError:  # the parent is gone
            pass
        raise SystemExit(1) from None


def _spawn_workers(ctx, cfg: SimulateConfig, factory: SimFactory, n: int, warmup: bool, tasks, go):
    """Start n workers; returns [(process, read end of its result pipe)]."""
    try:
        cores = sorted(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = []
    out = []
    with one_thread_env():  # inherited by the spawned interpreters before they import anything
        for i in range(n):
            core = cores[i % len(cores)] if cores else None
            reader, writer = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_worker_main, name=f"kinesoft-sim-{i}",
                            args=(i, core, cfg, factory, warmup, tasks, writer, go), daemon=True)
            p.start()
            writer.close()  # the worker holds the only write end: EOF here when it exits or dies
            out.append((p, reader))
    return out


def _stop_workers(procs, timeout: float = 5.0) -> None:
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + timeout
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():  # pragma: no cover
            p.kill()
            p.join(1.0)


def _run_process_pool(cfg: SimulateConfig, factory: SimFactory, pending: list[int], warmup: bool,
                      driver: Driver) -> None:
    n_workers = min(cfg.workers, len(pending))
    ctx = mp.get_context("spawn")
    tasks, go = ctx.Queue(), ctx.Event()
    for r in pending:
        tasks.put(r)
    for _ in range(n_workers):
        tasks.put(None)
    procs: list = []
    conns: list = []
    try:
        workers = _spawn_workers(ctx, cfg, factory, n_workers, warmup, tasks, go)
        procs = [p for p, _ in workers]
        conns = [c for _, c in workers]
        owner = {id(c): p for p, c in workers}
        open_conns = list(conns)
        ready = 0
        remaining = len(pending)
        while remaining:
            for c in mp_connection.wait(open_conns, timeout=1.0):
                try:
                    msg = c.recv()
                except EOFError:  # that worker has exited (its messages were all read before EOF)
                    open_conns.remove(c)
                    p = owner[id(c)]
                    p.join(5.0)
                    if p.exitcode != 0:
                        raise RuntimeError(f"a simulation worker died ({p.name}: exit code {p.exitcode})") from None
                    continue
                kind = msg[0]
                if kind == "ready":
                    ready += 1
                    if ready == n_workers:
                        driver.started(msg[2])
                        go.set()
                elif kind == "done":
                    _, _wid, r, material, stats = msg
                    driver.accept(r, material, stats)
                    remaining -= 1
                else:
                    _, wid, r, tb = msg
                    where = f" on trajectory {r}" if r >= 0 else " while starting"
                    raise RuntimeError(f"simulation worker {wid} failed{where}:\n{tb}")
            if remaining and not open_conns:
                raise RuntimeError(f"all simulation workers exited with {remaining} trajectories left")
    finally:
        _stop_workers(procs)
        tasks.cancel_join_thread()
        tasks.close()
        for c in conns:
            c.close()


# ---------------------------------------------------------------------------------------------
# driver


def run_simulate(cfg: SimulateConfig, *, sim_factory: SimFactory | None = None, warmup: bool = False,
                 quiet: bool = False) -> SimulateReport:
    """Generate (or resume) the dataset described by cfg. Returns a SimulateReport.

    sim_factory(cfg) -> (design, sim) builds the simulator in each worker (default: FingerDesign.moe()
    and FingerSim); it must be a module-level function so worker processes can import it.
    warmup: one untimed solve per worker before the clock starts (benchmarks).
    On Ctrl-C the workers are stopped, completed trajectories are kept and the report has
    interrupted=True; the printed resume command recomputes only what is missing.
    With cfg.backend == "ray", sim_factory must also be picklable by Ray (a module-level function or a
    functools.partial of one, importable on every node of a cluster).
    """
    cfg.validate()
    if cfg.backend == "ray":  # fail before any meshing when Ray is missing
        from kinesoft.data.ray_backend import require_ray

        require_ray()
    factory = sim_factory or default_sim_factory
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    t_start = time.perf_counter()
    lock = None
    if Path(cfg.out).exists() and not cfg.overwrite:
        open_sim_dataset(cfg.out)  # a foreign or corrupt store fails here, before any meshing
        lock = _lock_store(Path(cfg.out))
    try:
        design, sim = factory(cfg)
        ds = _prepare_store(cfg, design, sim)
        if lock is None:
            lock = _lock_store(ds.path)
        return _run(cfg, factory, design, sim, ds, warmup, quiet, say, t_start)
    finally:
        if lock is not None:
            lock.close()


class _StoreLock:
    """An exclusive advisory lock (flock) on the store directory itself, released when the process dies."""

    def __init__(self, path: Path):
        self.fd: int | None = os.open(path, os.O_RDONLY)
        try:
            import fcntl

            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        except OSError:
            self.close()
            raise DatasetError(f"{path}: another `kinesoft simulate` is writing to this store right now") from None

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _lock_store(path: Path) -> _StoreLock:
    return _StoreLock(Path(path))


def _run(cfg: SimulateConfig, factory: SimFactory, design: Any, sim: Any, ds: SimDataset, warmup: bool, quiet: bool,
         say: Callable[..., None], t_start: float) -> SimulateReport:
    r_total, t_steps = ds.n_trajectories, ds.steps_per_trajectory
    if r_total * t_steps != cfg.samples:
        say(f"{cfg.samples} samples rounded up to {r_total * t_steps} "
            f"({r_total} trajectories x {t_steps} steps)")
    done0 = ds.done()
    pending = [int(r) for r in np.nonzero(~done0)[0]]
    if done0.any():
        say(f"resuming {cfg.out}: {int(done0.sum())}/{r_total} trajectories already done")

    from tqdm.auto import tqdm

    bar = tqdm(total=len(pending) * t_steps, unit="sample", desc="simulate", disable=not cfg.progress or quiet,
               file=sys.stderr, dynamic_ncols=True)
    driver = Driver(ds, bar, sim_backend(sim))
    interrupted = failed = False
    t_end = driver.t_go
    try:
        if not pending:
            pass
        elif cfg.backend == "ray":
            from kinesoft.data.ray_backend import run_ray

            run_ray(cfg, factory, pending, warmup, driver, say)
        elif cfg.workers == 0:
            _run_here(cfg, design, sim, ds, pending, warmup, driver)
        else:
            _run_process_pool(cfg, factory, pending, warmup, driver)
        t_end = time.perf_counter()
    except KeyboardInterrupt:
        interrupted = True
        t_end = time.perf_counter()
    except BaseException:
        failed = True
        raise
    finally:
        bar.close()
        done = ds.done()
        dropped = ds.count_dropped()
        prev_errors = int(ds.attrs.get("solver_errors", 0) or 0)
        extra = {}
        if driver.run:  # which backends wrote this store: a record only, never compared on resume
            extra["parallel_backends"] = sorted({*(ds.attrs.get("parallel_backends") or []), cfg.backend})
        ds.update_attrs(dropped=dropped, solver_errors=prev_errors + driver.errors,
                        trajectories_done=int(done.sum()), **extra)
        if failed:
            say(f"{int(done.sum())}/{r_total} trajectories are safely stored in {cfg.out}; "
                f"after fixing the problem, resume with:\n  {resume_command(cfg)}")

    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in driver.collected.items()}
    n_run = driver.run * t_steps
    compute_s = max(t_end - driver.t_go, 1e-9)
    report = SimulateReport(
        path=Path(cfg.out), n_trajectories=r_total, steps_per_trajectory=t_steps,
        trajectories_done=int(done.sum()), trajectories_run=driver.run, samples_run=n_run,
        dropped=dropped, dropped_run=driver.dropped, solver_errors=driver.errors,
        interrupted=interrupted, wall_s=time.perf_counter() - t_start, compute_s=compute_s,
        samples_per_s=n_run / compute_s if n_run else 0.0, backend=driver.solver,
        n_vertices=int(ds.n_vertices), n_tets=int(ds["tets"].shape[0]),
        workers=min(cfg.workers, len(pending)),
        solve_ms=cat["solve_ms"], iterations=cat["iterations"].astype(np.int64),
        factorizations=cat["factorizations"].astype(np.int64), converged=cat["converged"].astype(bool),
        resume_command=resume_command(cfg), parallel_backend=cfg.backend, worker_threads=driver.threads,
    )
    if interrupted:
        say(f"\ninterrupted: {report.trajectories_done}/{r_total} trajectories are safely stored in {cfg.out}."
            f"\nResume with:\n  {report.resume_command}")
    return report
