"""`kinesoft bench world`: wall time of the manipulation world per simulated second, with contact.

The scene is a grasp: the MOE hand (wrist pointing down) over a 50 g cylinder (r 28 mm) on the table closes its tendons
on it for the first half of the run and lifts the wrist for the second half, stepped at the controller's rate
(`dt`, optionally in `substeps`). The process is pinned to one core. Optionally (`gap`) the discretisation gap
of the world's finger mesh is measured: the fingertip deflection at the same tendon command (no contact) on the
world mesh against the default (estimator's) mesh.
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
    """World steps per controller period."""
    servo: float = 1.2
    """Final servo angle of the closing command [rad]."""
    gap: bool = True
    """Also measure the discretisation gap against the default mesh (a few s more)."""
    one_core: bool = True
    """Pin the process to one core (the issue's 'on one core')."""


def _grasp_scene(element_size):
    from kinesoft.hand import HandDesign
    from kinesoft.sim import FingerSim, SimConfig
    from kinesoft.world import RigidBody, World, WorldConfig, cylinder_mesh

    hd = HandDesign.moe()
    sims = [FingerSim(fd, config=SimConfig(element_size=element_size)) for fd in hd.fingers]
    length = float(sims[0].rest_vertices[:, 1].max())
    wrist = np.eye(4)
    wrist[:3, :3] = np.diag([1.0, -1.0, -1.0])  # fingers point down
    wrist[:3, 3] = (0.0, 0.0, length + 0.02)
    cyl = RigidBody("cylinder", cylinder_mesh(0.028, 0.03, 16), mass=0.05, position=(0.0, 0.0, 0.0301))
    return sims, World(WorldConfig(), fingers=sims, mounts=hd.mounts, wrist=wrist, bodies=[cyl]), wrist


def tip_deflection(element_size, servo: float) -> float:
    """Fingertip displacement [m] of a free MOE finger at servo angles (servo, 0) rad on the given mesh (the
    mean of the rest mesh's top 2 mm of vertices)."""
    from kinesoft.hand import FingerDesign
    from kinesoft.sim import FingerSim, SimConfig

    sim = FingerSim(FingerDesign.moe(), config=SimConfig(element_size=element_size))
    x0 = sim.rest_vertices
    tip = x0[:, 1] > x0[:, 1].max() - 2e-3
    st = sim.solve(servo_angles=[servo, 0.0])
    return float(np.linalg.norm((st.vertices[tip] - x0[tip]).mean(axis=0)))


def run_bench_world(cfg: BenchWorldConfig) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-able summary (times in s or ms)."""
    if not (cfg.seconds > 0 and cfg.dt > 0 and cfg.substeps >= 1):
        raise ValueError(f"seconds, dt must be > 0 and substeps >= 1, got {cfg.seconds}, {cfg.dt}, {cfg.substeps}")
    if cfg.one_core and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    from kinesoft.world.world import interpolate_pose

    sims, world, wrist = _grasp_scene(cfg.element_size)
    h = cfg.dt / cfg.substeps
    n_ctrl = max(1, round(cfg.seconds / cfg.dt))
    steps, t_wall = [], time.perf_counter()
    for i in range(n_ctrl):
        frac = (i + 1) / n_ctrl
        close = min(1.0, 2 * frac)
        for k, s in enumerate(sims):
            world.set_finger_load(k, tendon_displacement=s.servo_to_tendon_displacement([cfg.servo * close, 0.0]))
        start = world.wrist
        target = start.copy()
        if frac > 0.5:  # lift at 4 cm/s
            target[2, 3] = wrist[2, 3] + 0.04 * (frac - 0.5) * cfg.seconds
        for j in range(cfg.substeps):  # the arm moves at constant speed through the period (as WorldHand.step)
            world.set_wrist(interpolate_pose(start, target, (j + 1) / cfg.substeps))
            steps.append(world.step(h))
    wall = time.perf_counter() - t_wall
    sim_time = n_ctrl * cfg.dt
    it = np.array([s.iterations for s in steps])
    out: dict[str, Any] = {
        "benchmark": "world",
        "finger_vertices": int(sims[0].n_vertices),
        "finger_surface_vertices": int(len(sims[0].surface_vertices)),
        "contact_vertices": int(world.n_surface),
        "element_size": cfg.element_size,
        "dt": h,
        "controller_dt": cfg.dt,
        "steps": len(steps),
        "step_ms_mean": 1e3 * wall / len(steps),
        "step_ms_max": 1e3 * max(s.seconds for s in steps),
        "newton_iterations_mean": float(it.mean()),
        "newton_iterations_max": int(it.max()),
        "friction_solves_mean": float(np.mean([s.solves for s in steps])),
        "contacts_max": int(max(s.contacts for s in steps)),
        "linear_solve_fraction": float(sum(s.linear_seconds for s in steps) / wall),
        "ccd_fraction": float(sum(s.ccd_seconds for s in steps) / wall),
        "unconverged_steps": int(sum(not s.converged for s in steps)),
        "min_distance_m": float(min(s.min_distance for s in steps)),
        "intersections": bool(world.has_intersections()),
        "seconds_per_simulated_second": wall / sim_time,
        "object_lift_m": float(world.body("cylinder").pose()[1][2] - 0.03),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
    }
    if cfg.gap:
        coarse, fine = tip_deflection(cfg.element_size, cfg.servo), tip_deflection(None, cfg.servo)
        out.update({"tip_deflection_world_m": coarse, "tip_deflection_default_m": fine,
                    "discretisation_gap": coarse / fine - 1.0})
    return out
