"""Where does the shape estimate's error on a pad-pressed finger come from? (issue 12, bottle_unscrew)

The bottle demonstrations' recorded estimate over-states the fingertip travel in grip by 3.5-9 mm (3.5-3.7 mm
with a perfect gain calibration; `grip_estimate.py`). This separates the causes on one released finger of the
task hand under the bottle demonstrator's pad push (a dead load, pad at --height m along the finger, --radius m,
pressing the finger's outer side toward the hand's axis), at several forces, by solving the FEM statically:

- `estimator mesh`: the mesh the estimator was trained on (the design default), the nominal material: what the
  estimator alone gets wrong on such a push (no gap at all);
- `world mesh`: the task world's coarse mesh (--element-size, 8 mm), the nominal material: adds the
  discretisation gap between the world's finger and the estimator's;
- `world mesh, hidden material`: the virtual hand's true Young's modulus (gap seed 0) on the world mesh: the
  demonstrations' physics, with a perfect gain calibration (the true polyline strains);
- `estimator mesh, hidden material`: the material gap alone.

--cap adds the bottle's cap as a rigid obstacle (penalty contact): a box face --cap-gap m from the finger's
axis toward the hand's (50 mm circle - 22 mm cap radius = 28 mm), over finger y 0.088-0.100 m (the cap's side at
the demonstrator's grip depth, tips 25-27 mm below its top), so the pad pushes the finger against it as a grip
does: a load pair (pad in, cap back) that a free push does not make.

Per case and force: the true fingertip travel (mean of the 5 % most distal vertices), the estimate's travel, their
difference (mm), and the mean vertex error (mm, on the estimator's mesh; the world mesh's truth is mapped onto it
as the rollout does). Prints one JSON object.

    OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python scripts/pad_push_gap.py [--forces 0.25,0.5,0.75,1.0]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")


def tip_indices(rest: np.ndarray) -> np.ndarray:
    """Indices of the 5 % most distal vertices (largest finger y) of rest [N, 3] m."""
    return np.flatnonzero(rest[:, 1] >= np.quantile(rest[:, 1], 0.95))


def tip_travel(vertices: np.ndarray, rest: np.ndarray) -> float:
    """m the fingertip moved: mean displacement of the distal 5 % of vertices [N, 3] from rest [N, 3]."""
    tips = tip_indices(rest)
    return float(np.linalg.norm(vertices[tips].mean(0) - rest[tips].mean(0)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--forces", default="0.25,0.5,0.75,1.0", help="pad forces, N (comma-separated)")
    p.add_argument("--height", type=float, default=0.107, help="pad centre along the finger, m")
    p.add_argument("--radius", type=float, default=0.012, help="pad radius, m")
    p.add_argument("--element-size", type=float, default=8e-3, help="the world's finger mesh, m")
    p.add_argument("--gap-seed", type=int, default=0, help="the virtual hand's hidden gap seed")
    p.add_argument("--cap", action="store_true", help="the cap's side as an obstacle (a grip)")
    p.add_argument("--cap-gap", type=float, default=0.028, help="cap side from the finger axis, m")
    p.add_argument("--cap-y", default="0.088,0.100", help="cap side's extent along the finger, m")
    args = p.parse_args(argv)

    from kinesoft.control.feedback import as_numpy, estimate_frame
    from kinesoft.devices.virtual import GapConfig, draw_truth, surface_push
    from kinesoft.sim import FingerSim, SimConfig
    from kinesoft.sim.loads import Box
    from kinesoft.tasks.base import TASK_FINGER_VARIANT, task_hand
    from kinesoft.tasks.demonstrator import inward_azimuth, nominal_fingers
    from kinesoft.tasks.rollout import truth_to_estimator_mesh
    from kinesoft.view.session import resolve_estimator

    hand = task_hand()
    design = hand.fingers[0]
    est, _ = resolve_estimator("pretrained", TASK_FINGER_VARIANT)
    est_rest = as_numpy(est.rest_vertices).astype(np.float64)
    fine = FingerSim(design)
    coarse = FingerSim(design, config=SimConfig(element_size=args.element_size))
    if fine.rest_vertices.shape != est_rest.shape:
        raise SystemExit(f"the design's default mesh has {len(fine.rest_vertices)} vertices, the estimator "
                         f"{len(est_rest)}: not the estimator's mesh")
    to_est = truth_to_estimator_mesh(args.element_size, est_rest)
    truth = draw_truth(GapConfig(seed=args.gap_seed), hand,
                       np.stack([coarse.sensor_rest_length for _ in hand.fingers]))

    # Finger 0's outer side, pressed toward the hand's axis (the demonstrator's closing push); one Push for every
    # mesh (its centre on the fine mesh's surface), so each case carries the same load.
    _, mounts = nominal_fingers(args.element_size, hand)
    azimuth = inward_azimuth(mounts[0]) + math.pi
    obstacles = []
    if args.cap:
        d_in = np.array([math.sin(azimuth - math.pi), 0.0, math.cos(azimuth - math.pi)])  # toward the hand axis
        y0, y1 = (float(v) for v in args.cap_y.split(","))
        half = (0.022, 0.5 * (y1 - y0), 0.022)
        rot = np.stack([d_in, np.array([0.0, 1.0, 0.0]), np.cross(d_in, [0.0, 1.0, 0.0])], axis=1)
        centre = d_in * (args.cap_gap + half[0]) + np.array([0.0, 0.5 * (y0 + y1), 0.0])
        obstacles = [Box(center=tuple(centre), half_extents=half, rotation=rot)]
    cases = {"estimator mesh": (fine, design.material, False), "world mesh": (coarse, design.material, True),
             "world mesh, hidden material": (coarse, truth.material, True),
             "estimator mesh, hidden material": (fine, truth.material, False)}
    out: dict = {"cap": bool(args.cap), "height_m": args.height, "radius_m": args.radius,
                 "element_size_m": args.element_size,
                 "nominal_youngs_pa": design.material.youngs_modulus,
                 "hidden_youngs_pa": truth.material.youngs_modulus, "cases": {}}
    for name, (sim, material, world) in cases.items():
        sim.set_material(material)
        rows = []
        x0 = None
        for force in (float(f) for f in args.forces.split(",")):
            push = surface_push(fine.rest_vertices, fine.surface_vertices, azimuth=azimuth, height=args.height,
                                force=force, radius=args.radius)
            st = sim.solve(pushes=[push], obstacles=obstacles, x0=x0)
            x0 = st.vertices
            v_true = to_est([st.vertices])[0] if world else st.vertices
            v_est = estimate_frame(est, st.sensor_strain[None], held=0.0)[0].astype(np.float64)
            t_true, t_est = tip_travel(v_true, est_rest), tip_travel(v_est, est_rest)
            rows.append({"force_n": force, "converged": bool(st.converged),
                         "contact_force_n": round(float(np.linalg.norm(st.contact_force.sum(0))), 3)
                         if len(st.contact_force) else 0.0,
                         "strain": [round(float(s), 5) for s in st.sensor_strain],
                         "tip_travel_true_mm": round(1e3 * t_true, 2), "tip_travel_est_mm": round(1e3 * t_est, 2),
                         "tip_error_mm": round(1e3 * (t_est - t_true), 2),
                         "mean_vertex_error_mm": round(1e3 * float(np.linalg.norm(v_est - v_true, axis=1).mean()),
                                                       2)})
            print(f"[pad_push_gap] {name:32s} {force:.2f} N: tip true {rows[-1]['tip_travel_true_mm']:6.2f} "
                  f"est {rows[-1]['tip_travel_est_mm']:6.2f} mm, mean vertex error "
                  f"{rows[-1]['mean_vertex_error_mm']:.2f} mm", file=sys.stderr, flush=True)
        out["cases"][name] = rows
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
