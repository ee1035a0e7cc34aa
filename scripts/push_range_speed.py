"""Does the push range make hollow-finger dataset generation slow? (issue 10, section 2)

The generator's push forces (`SimulateConfig.push_force`, `kinesthetic_push_force`) were chosen on the solid
finger, which the hollow one out-bends by ~1.4x at the same force. This times `kinesoft simulate`'s
per-trajectory code path (`data.generate.TrajectoryRunner`) on the hollow finger with the default ranges and
with both ranges scaled by 1 / 1.4 (the same deflections as on the solid finger), on quadratic 6 mm and linear
2.3 mm meshes, trajectories alternating in one process with one BLAS thread (so load hits all alike).

    OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python scripts/push_range_speed.py --trajectories 6

Prints one JSON object: per run samples/s on one core, median and per-trajectory seconds (50 samples each).
Result in docs/convergence.md ("Push range").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kinesoft.data.generate import SimulateConfig, TrajectoryRunner
from kinesoft.hand import FingerDesign
from kinesoft.sim import FingerSim, SimConfig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=6)
    ap.add_argument("--scale", type=float, default=1 / 1.4, help="factor on both push force ranges")
    args = ap.parse_args(argv)
    base = SimulateConfig(out=Path(tempfile.gettempdir()) / "unused.zarr")
    scaled = dataclasses.replace(
        base, push_force=tuple(args.scale * f for f in base.push_force),
        kinesthetic_push_force=tuple(args.scale * f for f in base.kinesthetic_push_force))
    design = FingerDesign.moe("hollow")
    runners = {}
    for mesh, (h, order) in {"quadratic 6 mm": (6e-3, 2), "linear 2.3 mm": (None, 1)}.items():
        sim = FingerSim(design, config=SimConfig(element_size=h, element_order=order))
        for name, cfg in (("default", base), ("scaled", scaled)):
            runners[f"{mesh}, {name} push range"] = TrajectoryRunner(cfg, design, sim)
    next(iter(runners.values())).run(base.seed, 10_000)  # warm-up: numba compilation
    seconds: dict[str, list[float]] = {k: [] for k in runners}
    for r in range(args.trajectories):
        for k, runner in runners.items():
            t0 = time.perf_counter()
            runner.run(base.seed, r)
            seconds[k].append(time.perf_counter() - t0)
        print(r, {k: round(v[-1], 1) for k, v in seconds.items()}, file=sys.stderr, flush=True)
    n = base.steps_per_trajectory
    print(json.dumps({k: {"samples_per_s_per_core": n * len(v) / sum(v), "median_trajectory_s": float(np.median(v)),
                          "trajectory_s": [round(x, 2) for x in v]} for k, v in seconds.items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
