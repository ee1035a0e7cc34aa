"""`kinesoft bench control`: tracking error of the shape-conditioned controller and of the strain-tracking baseline
on kinesthetic references recorded on the virtual hand, and the loop's estimation + control step time.

Returns one JSON-able dict (the CLI prints it as one JSON object). Targets (KineSoft paper: 3.29 vs 6.20 mm):
shape-controller error <= 0.55 x the baseline's and <= 3 mm; step <= 1 ms. The session is the one of
`kinesoft track` (see `kinesoft.control.track`): the virtual hand on the estimator's training mesh, calibrated
first like a user would (record + CMA-ES), directions fitted, a kinesthetic reference recorded and replayed by
both controllers. Nothing is written outside a temporary folder unless `work` is set.

Besides the mean vertex distance, each controller's mean vertex *offset* is split into the bending plane (what
tendons and the shape controller act on) and the finger axis: tendons shorten a finger as they bend it and a
demonstrator's push does not, a part of the error no servo command removes.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.control.track import SessionConfig, run_session, single_thread

TARGET_RATIO = 0.55
TARGET_ERROR_MM = 3.0
TARGET_STEP_US = 1000.0


@dataclass
class BenchControlConfig(SessionConfig):
    """Benchmark shape tracking on the virtual hand (shape controller vs strain baseline), printing one JSON
    object: tracking errors (mm, mean and std over steps and fingers), error ratio, step time (us)."""

    estimator: str = "pretrained"
    """Shape estimator: "pretrained" (the shipped "moe" model, the default: the JSON names it and its weights'
    hash), a checkpoint directory, or "probe" (a cubic-probe stand-in for quick runs)."""
    out: Path | None = None
    """Also write the JSON here."""
    floor_frames: int = 0
    """Also search, on this many reference frames (evenly spread), for the servo angles that bring each finger
    closest to the reference on the hidden true simulator: the error no tendon command can go below
    (Nelder-Mead; ~20 s per frame and finger on the default mesh; 0: skip)."""


def _error_block(summary: dict[str, Any]) -> dict[str, Any]:
    keys = ("error_mm_mean", "error_mm_std", "error_mm_per_finger", "error_mm_max", "mean_offset_bending_plane_mm",
            "mean_offset_axial_mm", "held_steps", "saturated_fraction")
    out = {k: summary[k] for k in keys if k in summary}
    out["loop_step_us"] = summary["step_us"]
    return out


def reachable_floor(session: Any, n_frames: int) -> dict[str, Any]:
    """EVALUATION ONLY. For n_frames reference frames (evenly spread, the rest frame excluded) and every finger,
    the smallest mean vertex distance (mm) to the reference's true shape that any servo command reaches on the
    virtual hand's true simulator (Nelder-Mead over the J servo angles from 0, within the limits)."""
    from scipy.optimize import minimize

    hand, ref = session.hand, session.reference
    lim = hand.servo_limits
    frames = np.unique(np.linspace(1, len(ref.t) - 1, n_frames).round().astype(int))
    j = lim.low.shape[1]
    simplex = np.vstack([np.zeros(j), 0.4 * np.eye(j)])  # 0.4 rad steps: larger than the tendon slack
    floor, deform = [], []
    for i in frames:
        target = ref.true_vertices[i]
        for f in range(hand.n_fingers):
            def cost(u: np.ndarray, f: int = f, target: np.ndarray = target) -> float:
                v = hand._shape_at_servos(f, np.clip(u, lim.low[f], lim.high[f]))
                return float(np.linalg.norm(v - target[f], axis=1).mean())

            r = minimize(cost, np.zeros(j), method="Nelder-Mead",
                         options={"xatol": 5e-3, "fatol": 1e-6, "maxfev": 60, "initial_simplex": simplex})
            floor.append(1e3 * r.fun)
            deform.append(1e3 * float(np.linalg.norm(target[f] - ref.true_vertices[0, f], axis=1).mean()))
    return {"frames": frames.tolist(), "floor_mm_mean": float(np.mean(floor)),
            "reference_deformation_mm_mean": float(np.mean(deform)), "floor_mm": floor}


def run_bench_control(cfg: BenchControlConfig) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-able summary (errors in mm, times in us or s)."""
    import time

    from kinesoft.bench.common import checkpoint_hash, provenance

    t0 = time.perf_counter()
    floor = None
    with tempfile.TemporaryDirectory(prefix="kinesoft-bench-control-") as tmp, single_thread():
        work = Path(cfg.work) if cfg.work is not None else Path(tmp)
        session, _, s = run_session(cfg, work)
        if cfg.floor_frames > 0:
            floor = reachable_floor(session, cfg.floor_frames)
    shape, strain = s["shape_controller"], s["strain_baseline"]
    ratio = s["error_ratio"]
    step = s["step_us"]["shape"]["median"]
    return {
        "benchmark": "control",
        "shape_controller": _error_block(shape),
        "strain_baseline": _error_block(strain),
        "error_ratio": ratio,
        "step_us": s["step_us"],
        "targets": {
            "error_ratio_max": TARGET_RATIO, "error_ratio_met": ratio is not None and ratio <= TARGET_RATIO,
            "shape_error_max_mm": TARGET_ERROR_MM, "shape_error_met": shape["error_mm_mean"] <= TARGET_ERROR_MM,
            "step_max_us": TARGET_STEP_US, "step_met": step <= TARGET_STEP_US,
        },
        "reference": s["reference"],
        "reachable_floor": floor,
        "gains": s["gains"], "loop_gain": s["loop_gain"], "gains_mm_per_rad": s["gains_mm_per_rad"],
        "estimator": s["estimator"], "calibrated": s["calibrated"],
        "estimator_checkpoint_hash": checkpoint_hash(s["estimator"]["checkpoint"])
        if isinstance(s["estimator"], dict) and s["estimator"].get("checkpoint") else None,
        "n_estimator_vertices": s["n_estimator_vertices"], "n_sim_vertices": s["n_sim_vertices"],
        "rate_hz": cfg.rate_hz, "weighting": cfg.weighting,
        "timings_s": s["timings_s"], "wall_s": s["wall_s"],
        "provenance": provenance(t0),
    }
