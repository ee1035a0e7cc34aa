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

import os
import platform
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kinesoft.control.track import SessionConfig, run_session, single_thread

TARGET_RATIO = 0.55
TARGET_ERROR_MM = 3.0
TARGET_STEP_US = 1000.0


@dataclass
class BenchControlConfig(SessionConfig):
    """Benchmark shape tracking on the virtual hand (shape controller vs strain baseline), printing one JSON
    object: tracking errors (mm, mean and std over steps and fingers), error ratio, step time (us)."""

    out: Path | None = None
    """Also write the JSON here."""


def _error_block(summary: dict[str, Any]) -> dict[str, Any]:
    keys = ("error_mm_mean", "error_mm_std", "error_mm_per_finger", "error_mm_max", "mean_offset_bending_plane_mm",
            "mean_offset_axial_mm", "held_steps", "saturated_fraction")
    out = {k: summary[k] for k in keys if k in summary}
    out["loop_step_us"] = summary["step_us"]
    return out


def run_bench_control(cfg: BenchControlConfig) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-able summary (errors in mm, times in us or s)."""
    with tempfile.TemporaryDirectory(prefix="kinesoft-bench-control-") as tmp, single_thread():
        work = Path(cfg.work) if cfg.work is not None else Path(tmp)
        _, _, s = run_session(cfg, work)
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
        "gains": s["gains"], "loop_gain": s["loop_gain"], "gains_mm_per_rad": s["gains_mm_per_rad"],
        "estimator": s["estimator"], "calibrated": s["calibrated"],
        "n_estimator_vertices": s["n_estimator_vertices"], "n_sim_vertices": s["n_sim_vertices"],
        "rate_hz": cfg.rate_hz, "weighting": cfg.weighting,
        "timings_s": s["timings_s"], "wall_s": s["wall_s"],
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
                    "load_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None},
    }
