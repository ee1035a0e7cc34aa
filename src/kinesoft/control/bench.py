"""`kinesoft bench control`: tracking error of the shape-conditioned controller and of the strain-tracking baseline
on kinesthetic references recorded on the virtual hand, and the loop's estimation + control step time.

Returns one JSON-able dict (the CLI prints it as one JSON object). One session (the one of `kinesoft track`, see
`kinesoft.control.track`: the virtual hand on the estimator's training mesh, calibrated first like a user would
(record + CMA-ES), directions fitted) records two reference sets and replays each with both controllers:

- "in_workspace": a demonstrator who knows the finger's workspace pushes the released fingers toward shapes the
  tendons can make (`kinesoft.control.workspace_demo`; the paper's demonstrators did). The targets are measured
  on this set: shape-controller error <= 0.55 x the baseline's and <= 3 mm (KineSoft paper: 3.29 vs 6.20 mm),
  reachability floor <= 25 % of the reference's mean deformation; step <= 1 ms.
- "free": today's demonstrator, random push directions and heights (`track.demonstrator_loads`), much of it
  beyond the tendons' reach.

Per set: each controller's mean vertex distance and its mean vertex *offset* split into the bending plane (what
tendons and the shape controller act on) and the finger axis (tendons shorten a finger as they bend it and a
push does not, a part of the error no servo command removes); the reachability floor on `floor_frames` frames;
the reference's mean deformation (mean vertex displacement from rest) on those frames and on all; the ratio.
Nothing is written outside a temporary folder unless `work` is set.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.control.track import SessionConfig, single_thread

TARGET_RATIO = 0.55
TARGET_ERROR_MM = 3.0
TARGET_STEP_US = 1000.0


TARGET_FLOOR_FRACTION = 0.25
SETS = ("in_workspace", "free")


@dataclass
class BenchControlConfig(SessionConfig):
    """Benchmark shape tracking on the virtual hand (shape controller vs strain baseline) on two reference sets,
    in_workspace and free, printing one JSON object: per set tracking errors (mm, mean and std over steps and
    fingers, bending-plane and axial parts), error ratio, reachability floor and deformation; step time (us)."""

    estimator: str = "pretrained"
    """Shape estimator: "pretrained" (the shipped "moe" model, the default: the JSON names it and its weights'
    hash), a checkpoint directory, or "probe" (a cubic-probe stand-in for quick runs)."""
    out: Path | None = None
    """Also write the JSON here (the CLI does)."""
    floor_frames: int = 4
    """Search, on this many reference frames per set (the middles of equal spans; 4 of the default 41 land on
    the two gestures' rise and fall, none at rest), for the servo angles that bring
    each finger closest to the reference on the hidden true simulator: the error no tendon command can go below
    (Nelder-Mead from the best of rest, the shape controller's command at that frame and, in_workspace, the
    drawn servo angles; 0: skip)."""
    floor_evals: int = 40
    """Simulator solves per floor search (frame and finger)."""
    sets: tuple[str, ...] = SETS
    """Reference sets to run, of in_workspace, free."""


def _error_block(summary: dict[str, Any]) -> dict[str, Any]:
    keys = ("error_mm_mean", "error_mm_std", "error_mm_per_finger", "error_mm_max", "mean_offset_bending_plane_mm",
            "mean_offset_axial_mm", "held_steps", "saturated_fraction")
    out = {k: summary[k] for k in keys if k in summary}
    out["loop_step_us"] = summary["step_us"]
    return out


def floor_frames_of(n_reference: int, n_frames: int) -> np.ndarray:
    """Frame indices [<= n_frames] of a reference of n_reference frames (frame 0 the rest): one per equal span
    of frames 1..n_reference-1, at its middle (so n_frames = n_reference - 1 takes every frame but the rest)."""
    if n_reference < 2 or n_frames < 1:
        raise ValueError(f"need a reference of >= 2 frames and n_frames >= 1, got {n_reference}, {n_frames}")
    mid = np.floor((np.arange(n_frames) + 0.5) * (n_reference - 1) / n_frames).astype(int)
    return np.unique(np.clip(1 + mid, 1, n_reference - 1))


def reachable_floor(session: Any, n_frames: int, *, starts: np.ndarray | None = None,
                    max_evals: int = 60) -> dict[str, Any]:
    """EVALUATION ONLY. For n_frames reference frames (`floor_frames_of`) and every finger, the smallest mean
    vertex distance (mm) to the reference's true shape that any servo command reaches on the virtual hand's true
    simulator: Nelder-Mead over the J servo angles within the limits, `max_evals` solves (warm-started), from
    the best of rest and starts [n_frames, K, F, J] rad (other candidate commands per frame, e.g. the shape
    controller's). Also the reference's mean deformation (mean vertex displacement from rest) on those frames."""
    from scipy.optimize import minimize

    from kinesoft.control.workspace_demo import true_shape

    hand, ref = session.hand, session.reference
    lim = hand.servo_limits
    frames = floor_frames_of(len(ref.t), n_frames)
    j = lim.low.shape[1]
    simplex_step = 0.4  # rad: larger than the tendon slack
    floor, deform, solves = [], [], 0
    for n, i in enumerate(frames):
        target = ref.true_vertices[i]
        for f in range(hand.n_fingers):
            def cost(u: np.ndarray, f: int = f, target: np.ndarray = target,
                     warm: dict = {"x": None}) -> float:  # noqa: B006 (one warm start per search, on purpose)
                nonlocal solves
                solves += 1
                v = true_shape(hand, f, servo=np.clip(u, lim.low[f], lim.high[f]), x0=warm["x"])
                warm["x"] = v
                return float(np.linalg.norm(v - target[f], axis=1).mean())

            cands = [np.zeros(j)]
            if starts is not None:
                cands += [np.clip(np.asarray(s, float), lim.low[f], lim.high[f]) for s in starts[n, :, f]]
            costs = [cost(c) for c in cands]
            x0 = cands[int(np.argmin(costs))]
            step = np.where(x0 + simplex_step <= lim.high[f], simplex_step, -simplex_step)
            simplex = np.vstack([x0, x0 + np.diag(step)])
            r = minimize(cost, x0, method="Nelder-Mead",
                         options={"xatol": 5e-3, "fatol": 1e-6, "maxfev": max(1, max_evals - len(cands)),
                                  "initial_simplex": simplex})
            floor.append(1e3 * min(float(r.fun), min(costs)))
            deform.append(1e3 * float(np.linalg.norm(target[f] - ref.true_vertices[0, f], axis=1).mean()))
    mean_floor, mean_deform = float(np.mean(floor)), float(np.mean(deform))
    return {"frames": frames.tolist(), "floor_mm_mean": mean_floor, "reference_deformation_mm_mean": mean_deform,
            "floor_fraction_of_deformation": mean_floor / mean_deform if mean_deform > 0 else None,
            "floor_mm": floor, "solves": solves}


def _floor_starts(session: Any, results: dict[str, Any], n_frames: int) -> np.ndarray:
    """[n, K, F, J] rad candidate starts of the floor search per floor frame: the shape controller's command at
    that frame's time and, for an in-workspace reference, the drawn servo angles that made its target."""
    ref = session.reference
    frames = floor_frames_of(len(ref.t), n_frames)
    log = results["shape"].log
    out = []
    for i in frames:
        k = int(np.argmin(np.abs(log.t - ref.t[i])))
        cand = [log.command[k]]
        if "servo_targets" in ref.meta:
            cand.append(np.asarray(ref.meta["servo_targets"])[i])
        out.append(np.stack(cand))
    return np.stack(out)


def _set_block(block: dict[str, Any], floor: dict[str, Any] | None) -> dict[str, Any]:
    shape, strain = block["shape_controller"], block["strain_baseline"]
    ratio = block["error_ratio"]
    step = block["step_us"]["shape"]["median"]
    frac = None if floor is None else floor["floor_fraction_of_deformation"]
    return {
        "shape_controller": _error_block(shape), "strain_baseline": _error_block(strain), "error_ratio": ratio,
        "reference": block["reference"], "reachable_floor": floor,
        "step_us": block["step_us"], "gains": block["gains"], "loop_gain": block["loop_gain"],
        "targets": {
            "error_ratio_max": TARGET_RATIO, "error_ratio_met": ratio is not None and ratio <= TARGET_RATIO,
            "shape_error_max_mm": TARGET_ERROR_MM, "shape_error_met": shape["error_mm_mean"] <= TARGET_ERROR_MM,
            "step_max_us": TARGET_STEP_US, "step_met": step <= TARGET_STEP_US,
            "floor_fraction_max": TARGET_FLOOR_FRACTION,
            "floor_met": None if frac is None else bool(frac <= TARGET_FLOOR_FRACTION),
        },
    }


def run_bench_control(cfg: BenchControlConfig) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-able summary (errors in mm, times in us or s)."""
    import time

    from kinesoft.bench.common import checkpoint_hash, provenance
    from kinesoft.control.track import prepare_session, record_demonstration, replay_both, session_summary

    unknown = [s for s in cfg.sets if s not in SETS]
    if unknown or not cfg.sets:
        raise ValueError(f"sets must be a non-empty selection of {SETS}, got {cfg.sets!r}")
    t0 = time.perf_counter()
    sets: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="kinesoft-bench-control-") as tmp, single_thread():
        work = Path(cfg.work) if cfg.work is not None else Path(tmp)
        session = prepare_session(cfg, work)
        for name in cfg.sets:
            record_demonstration(session, cfg, name)
            results, block = replay_both(session, cfg)
            floor = None
            if cfg.floor_frames > 0:
                t1 = time.perf_counter()
                floor = reachable_floor(session, cfg.floor_frames, max_evals=cfg.floor_evals,
                                        starts=_floor_starts(session, results, cfg.floor_frames))
                session.timings[f"floor_{name}_s"] = time.perf_counter() - t1
            sets[name] = _set_block(block, floor)
        shared = session_summary(session, cfg)
    main = sets.get("in_workspace") or sets[cfg.sets[0]]
    out = {
        "benchmark": "control",
        "sets": sets,
        "targets_on": "in_workspace" if "in_workspace" in sets else cfg.sets[0],
        "targets": main["targets"],
        "estimator": shared["estimator"], "calibrated": shared["calibrated"],
        "estimator_checkpoint_hash": checkpoint_hash(shared["estimator"]["checkpoint"])
        if isinstance(shared["estimator"], dict) and shared["estimator"].get("checkpoint") else None,
        "directions": shared["directions"], "gains_mm_per_rad": shared["gains_mm_per_rad"],
        "directions_fit_s": shared["timings_s"].get("directions_s"),
        "n_estimator_vertices": shared["n_estimator_vertices"], "n_sim_vertices": shared["n_sim_vertices"],
        "rate_hz": cfg.rate_hz, "weighting": cfg.weighting, "floor_frames": cfg.floor_frames,
        "calibration": shared["calibration"], "sim": shared["sim"],
        "timings_s": shared["timings_s"], "wall_s": time.perf_counter() - t0,
        "provenance": provenance(t0),
    }
    return out
