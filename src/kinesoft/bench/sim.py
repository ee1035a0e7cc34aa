"""Simulator throughput benchmark: the dataset generator's own trajectory mode, timed.

Runs `run_simulate` into a temporary store with W pinned single-thread workers, after one untimed
warm-up solve per worker (JIT compilation, symbolic factorisation), and summarises the per-sample solve
statistics the workers report.
"""

from __future__ import annotations

import os
import platform
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.bench.common import provenance
from kinesoft.data.generate import SimulateConfig, run_simulate
from kinesoft.hand import MOE_DEFAULT_VARIANT


@dataclass
class BenchSimConfig:
    """Benchmark FingerSim in trajectory mode (warm-started samples), printing one JSON object."""

    workers: int = 2
    """Worker processes, each pinned to one core with one BLAS thread."""
    trajectories: int = 4
    """Trajectories to time (spread over the workers)."""
    steps_per_trajectory: int = SimulateConfig.steps_per_trajectory
    """Samples per trajectory (the dataset generator's default)."""
    element_size: float | None = None
    """Finger mesh size [m] (None: the variant's default mesh)."""
    variant: str | None = None
    """MOE finger variant: "solid" or "hollow" (the published cavity); None: the MOE default."""
    seed: int = 0
    solver_backend: str = "auto"
    """auto | cholmod | superlu."""
    out: Path | None = None
    """Keep the benchmark's store here (default: a temporary directory, deleted)."""


def run_bench_sim(cfg: BenchSimConfig) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-able summary (times in ms or s, throughput in samples/s)."""
    if cfg.trajectories < 1 or cfg.steps_per_trajectory < 1:
        raise ValueError("trajectories and steps_per_trajectory must be >= 1")
    with tempfile.TemporaryDirectory(prefix="kinesoft-bench-") as tmp:
        out = Path(cfg.out) if cfg.out is not None else Path(tmp) / "bench.zarr"
        sc = SimulateConfig(out=out, samples=cfg.trajectories * cfg.steps_per_trajectory,
                            steps_per_trajectory=cfg.steps_per_trajectory, workers=cfg.workers, seed=cfg.seed,
                            element_size=cfg.element_size, solver_backend=cfg.solver_backend,
                            variant=cfg.variant, overwrite=True, progress=False)
        rep = run_simulate(sc, warmup=True, quiet=True)
    if rep.interrupted:
        raise KeyboardInterrupt
    ms = rep.solve_ms
    return {
        "benchmark": "sim",
        "vertices": rep.n_vertices,
        "tets": rep.n_tets,
        "element_size": cfg.element_size,
        "variant": MOE_DEFAULT_VARIANT if cfg.variant is None else cfg.variant,
        "backend": rep.backend,
        "samples": int(rep.samples_run),
        "trajectories": int(rep.trajectories_run),
        "steps_per_trajectory": cfg.steps_per_trajectory,
        "solve_ms_median": round(float(np.median(ms)), 3) if len(ms) else None,
        "solve_ms_p90": round(float(np.percentile(ms, 90)), 3) if len(ms) else None,
        "newton_iterations_median": float(np.median(rep.iterations)) if len(ms) else None,
        "factorizations_per_sample": round(float(np.mean(rep.factorizations)), 3) if len(ms) else None,
        "converged_fraction": round(float(np.mean(rep.converged)), 4) if len(ms) else None,
        "samples_per_s": round(rep.samples_per_s, 2),
        "workers": rep.workers,
        "pinned": hasattr(os, "sched_setaffinity"),
        "blas_threads_per_worker": 1,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "startup_s": round(rep.wall_s - rep.compute_s, 2),
        "wall_s": round(rep.wall_s, 2),
        "machine": platform.machine(),
        "seed": cfg.seed,
        "provenance": provenance(),
    }
