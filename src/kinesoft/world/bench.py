"""`kinesoft bench world`: wall time of the manipulation world per simulated second, with contact.

The scene is a grasp: the MOE hand (wrist pointing down) over a 50 g cylinder (r 28 mm) on the table closes its tendons
on it for the first half of the run and lifts the wrist for the second half, stepped at the controller's rate
(`dt`, optionally in `substeps`): world steps of 0.05 s (demonstrations) by default, and again (`fine_dt`) at the
0.01 s that `kinesoft rollout` steps the world at (its 100 Hz shape controller). The process is pinned to one
core.

Warm-up is reported apart from the steady state: a process's first world step pays one-off costs (numba loading
its compiled kernels from the cache or compiling them, ipctk's and CHOLMOD's first calls), once per process; a
separate warm-up step on its own scene takes them before the timed runs. Optionally (`gap`) the discretisation
gap of the world's finger mesh is measured: the fingertip deflection at the same tendon command (no contact) on
the world mesh against the default (estimator's) mesh.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class BenchWorldConfig:
    """Benchmark the manipulation world (grasp and lift of a cylinder), printing one JSON object."""

    element_size: float | None = 8e-3
    """World finger mesh size [m] (None: the default ~1.6k-vertex mesh; 8e-3: the coarse world mesh)."""
    seconds: float = 1.0
    """Simulated time [s]."""
    dt: float = 0.1
    """Controller period [s] (the policy's 10 Hz frame rate)."""
    substeps: int = 2
    """World steps per controller period (2: 0.05 s steps, as the demonstrations)."""
    fine_dt: float | None = 0.01
    """Also run the scene with world steps of this length [s] (0.01: the 100 Hz shape controller of `kinesoft
    rollout`); None: skip."""
    servo: float = 1.2
    """Final servo angle of the closing command [rad]."""
    gap: bool = True
    """Also measure the discretisation gap against the default mesh (a few s more)."""
    one_core: bool = True
    """Pin the process to one core (the issue's 'on one core')."""


def _grasp_scene(element_size):
    from kinesoft.sim import FingerSim, SimConfig
    from kinesoft.tasks.base import task_hand
    from kinesoft.world import RigidBody, World, WorldConfig, cylinder_mesh

    hd = task_hand()  # the hand the tasks run
    sims = [FingerSim(fd, config=SimConfig(element_size=element_size)) for fd in hd.fingers]
    length = float(sims[0].rest_vertices[:, 1].max())
    wrist = np.eye(4)
    wrist[:3, :3] = np.diag([1.0, -1.0, -1.0])  # fingers point down
    wrist[:3, 3] = (0.0, 0.0, length + 0.02)
    cyl = RigidBody("cylinder", cylinder_mesh(0.028, 0.03, 16), mass=0.05, position=(0.0, 0.0, 0.0301))
    return sims, World(WorldConfig(), fingers=sims, mounts=hd.mounts, wrist=wrist, bodies=[cyl]), wrist


def tip_deflection(element_size, servo: float) -> float:
    """Fingertip displacement [m] of a free task-hand finger (`task_hand`) at servo angles (servo, 0) rad on the
    given mesh (the mean of the rest mesh's top 2 mm of vertices)."""
    from kinesoft.sim import FingerSim, SimConfig
    from kinesoft.tasks.base import task_hand

    sim = FingerSim(task_hand().fingers[0], config=SimConfig(element_size=element_size))
    x0 = sim.rest_vertices
    tip = x0[:, 1] > x0[:, 1].max() - 2e-3
    st = sim.solve(servo_angles=[servo, 0.0])
    return float(np.linalg.norm((st.vertices[tip] - x0[tip]).mean(axis=0)))


def _warm_up(element_size) -> float:
    """Wall time [s] of one world step of a fresh grasp scene in a process that has not stepped a world yet
    (the one-off costs; about the step's own cost when they were paid already)."""
    sims, world, _ = _grasp_scene(element_size)
    for k, s in enumerate(sims):
        world.set_finger_load(k, tendon_displacement=s.servo_to_tendon_displacement([0.1, 0.0]))
    t = time.perf_counter()
    world.step(0.05)
    return time.perf_counter() - t


def _grasp_run(cfg: BenchWorldConfig, substeps: int) -> dict[str, Any]:
    """One grasp-and-lift run with `substeps` world steps per controller period; its step statistics."""
    from kinesoft.world.world import interpolate_pose

    sims, world, wrist = _grasp_scene(cfg.element_size)
    h = cfg.dt / substeps
    n_ctrl = max(1, round(cfg.seconds / cfg.dt))
    steps, walls, cpus = [], [], []
    for i in range(n_ctrl):
        frac = (i + 1) / n_ctrl
        close = min(1.0, 2 * frac)
        for k, s in enumerate(sims):
            world.set_finger_load(k, tendon_displacement=s.servo_to_tendon_displacement([cfg.servo * close, 0.0]))
        start = world.wrist
        target = start.copy()
        if frac > 0.5:  # lift at 4 cm/s
            target[2, 3] = wrist[2, 3] + 0.04 * (frac - 0.5) * cfg.seconds
        for j in range(substeps):  # the arm moves at constant speed through the period (as WorldHand.step)
            world.set_wrist(interpolate_pose(start, target, (j + 1) / substeps))
            t, c = time.perf_counter(), time.process_time()
            steps.append(world.step(h))
            walls.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c)
    sim_time = n_ctrl * cfg.dt
    walls, cpus = np.array(walls), np.array(cpus)
    it = np.array([s.iterations for s in steps])
    return {
        "finger_vertices": int(sims[0].n_vertices),
        "finger_surface_vertices": int(len(sims[0].surface_vertices)),
        "contact_vertices": int(world.n_surface),
        "dt": h,
        "steps": len(steps),
        # steady state: the mean step; the scene's first step (its own first factorisation) is in it
        "step_ms_mean": 1e3 * float(walls.mean()),
        "step_ms_median": 1e3 * float(np.median(walls)),
        "step_ms_max": 1e3 * float(walls.max()),
        "step_cpu_ms_mean": 1e3 * float(cpus.mean()),
        "first_step_ms": 1e3 * float(walls[0]),
        "newton_iterations_mean": float(it.mean()),
        "newton_iterations_max": int(it.max()),
        "friction_solves_mean": float(np.mean([s.solves for s in steps])),
        # linear solves: Cholesky factorisations, and CG iterations on the last factor between them
        "factorizations_per_step": float(np.mean([s.factorizations for s in steps])),
        "cg_iterations_per_step": float(np.mean([s.cg_iterations for s in steps])),
        "warm_started_fraction": float(np.mean([s.warm_started for s in steps])),
        "contacts_max": int(max(s.contacts for s in steps)),
        "linear_solve_fraction": float(sum(s.linear_seconds for s in steps) / walls.sum()),
        "ccd_fraction": float(sum(s.ccd_seconds for s in steps) / walls.sum()),
        "unconverged_steps": int(sum(not s.converged for s in steps)),
        "min_distance_m": float(min(s.min_distance for s in steps)),
        "intersections": bool(world.has_intersections()),
        "seconds_per_simulated_second": float(walls.sum()) / sim_time,
        "cpu_seconds_per_simulated_second": float(cpus.sum()) / sim_time,
        "object_lift_m": float(world.body("cylinder").pose()[1][2] - 0.03),
    }


def run_bench_world(cfg: BenchWorldConfig) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-able summary (times in s or ms; wall times unless named cpu).

    Top-level keys are the run at dt / substeps; `fine` holds the same keys for the run at fine_dt; `warmup_s`
    the process's one-off first step (not in either run's figures)."""
    if not (cfg.seconds > 0 and cfg.dt > 0 and cfg.substeps >= 1):
        raise ValueError(f"seconds, dt must be > 0 and substeps >= 1, got {cfg.seconds}, {cfg.dt}, {cfg.substeps}")
    if cfg.fine_dt is not None and not (0 < cfg.fine_dt <= cfg.dt):
        raise ValueError(f"fine_dt must be in (0, dt = {cfg.dt}] s or None, got {cfg.fine_dt}")
    if cfg.one_core and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    warmup = _warm_up(cfg.element_size)
    out: dict[str, Any] = {"benchmark": "world", "element_size": cfg.element_size, "controller_dt": cfg.dt,
                           "warmup_s": warmup}
    out.update(_grasp_run(cfg, cfg.substeps))
    if cfg.fine_dt is not None:
        out["fine"] = _grasp_run(cfg, max(1, round(cfg.dt / cfg.fine_dt)))
    out["cores"] = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    # other processes on the machine slow the wall times (cpu times much less): say how busy it was
    out["load_average_1min"] = [load_before, os.getloadavg()[0] if hasattr(os, "getloadavg") else None]
    if cfg.gap:
        coarse, fine = tip_deflection(cfg.element_size, cfg.servo), tip_deflection(None, cfg.servo)
        out.update({"tip_deflection_world_m": coarse, "tip_deflection_default_m": fine,
                    "discretisation_gap": coarse / fine - 1.0})
    return out
