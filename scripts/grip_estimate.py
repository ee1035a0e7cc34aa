"""How far off is the recorded (released-mode) shape estimate while a demonstrator grips an object?

    python scripts/grip_estimate.py --data runs/bench/tasks/demos/bottle_unscrew.zarr
    python scripts/grip_estimate.py --record bottle_unscrew --episodes 3 [--kappa true] [--pad-height 0.112,0.115]

For each episode of a demonstration store: the fingertip travel from the episode's first frame (mean of the 5 %
most distal vertices, per finger) of the recorded estimate (data/vertices) and of the simulator's truth
(truth/vertices), over the frames where the fingers touch an object (truth/contact_force > --contact N); prints
estimate - truth per finger, mm. `--record T` first records that many demonstrations of task T into a scratch
store (no camera): with `--kappa true` the recorder converts resistance with the virtual hand's hidden strain gains
(a perfect calibration) instead of kappa = 1; `--pad-height`, `--grip-force` and `--grip-depth lo,hi` override
the bottle demonstrator's pad height (m along the finger), force (N) and grip depth (m) ranges. Diagnostics only:
the hidden gains are evaluation-only truth.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")


def tip_travel(vertices: np.ndarray) -> np.ndarray:
    """[T, F] m fingertip travel from frame 0 of vertices [T, F, N, 3] m (mean of the 5 % largest-y vertices)."""
    y = vertices[0, 0, :, 1]
    tips = np.flatnonzero(y >= np.quantile(y, 0.95))
    return np.linalg.norm(vertices[:, :, tips].mean(2) - vertices[:1, :, tips].mean(2), axis=-1)


def grip_errors(store_path: Path, contact: float) -> list[dict]:
    """Per episode: seed, frames in contact, estimate - truth and truth fingertip travel per finger (mm)."""
    import zarr

    z = zarr.open(str(store_path), mode="r")
    ends = np.asarray(z["meta/episode_ends"][:])
    starts = np.r_[0, ends[:-1]]
    seeds = np.asarray(z["meta/episode_seed"][:])
    cf = np.asarray(z["truth/contact_force"][:])
    rows = []
    for e, (s, t) in enumerate(zip(starts, ends, strict=True)):
        est = tip_travel(np.asarray(z["data/vertices"][s:t], np.float64))
        true = tip_travel(np.asarray(z["truth/vertices"][s:t], np.float64))
        c = cf[s:t] > contact
        if not c.any():
            continue
        rows.append({"episode": e, "seed": int(seeds[e]), "frames_in_contact": int(c.sum()),
                     "estimate_minus_truth_mm": (1e3 * (est[c] - true[c]).mean(0)).round(2).tolist(),
                     "true_travel_mm": (1e3 * true[c].mean(0)).round(2).tolist()})
    return rows


def record(task: str, episodes: int, out: Path, kappa: str, pad_height: str, grip_force: str = "",
           grip_depth: str = "") -> None:
    """Record `episodes` demonstrations of `task` into out (replaced), optionally with the hidden kappa."""
    from kinesoft.tasks import demo_bottle
    from kinesoft.tasks import record as rec
    from kinesoft.tasks.record import RecordDemosConfig, run_record_demos

    cls = demo_bottle.BottleUnscrewDemonstrator
    for name, value in (("pad_height", pad_height), ("grip_force", grip_force), ("grip_depth", grip_depth)):
        if value:
            lo, hi = (float(v) for v in value.split(","))
            cls.config = replace(cls.config, **{name: (lo, hi)})
    if kappa == "true":
        from kinesoft.control.feedback import StrainFeedback
        from kinesoft.sensing import SensorModel

        start = rec._EpisodeRecorder._start

        def _start(self, hand):
            start(self, hand)
            k = np.asarray(hand._truth_for_evaluation().kappa)
            self.feedback = StrainFeedback(SensorModel(r0=self.feedback.sensor_model.r0, kappa=k))

        rec._EpisodeRecorder._start = _start
    shutil.rmtree(out, ignore_errors=True)
    for p in (out.with_suffix(".attempts.jsonl"), out.with_suffix(".record.json")):
        p.unlink(missing_ok=True)
    with contextlib.redirect_stdout(sys.stderr):  # the recorder's summary line; stdout is this script's JSON
        run_record_demos(RecordDemosConfig(task=task, episodes=episodes, out=out, jobs=1, camera=False,
                                           progress=False, max_attempts=episodes + 2))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, help="a demonstration store to read")
    p.add_argument("--record", default="", help="record this task first (into --out)")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--kappa", choices=("one", "true"), default="one")
    p.add_argument("--pad-height", default="", help="bottle demonstrator pad height range 'lo,hi' m")
    p.add_argument("--grip-force", default="", help="bottle demonstrator pad force range 'lo,hi' N")
    p.add_argument("--grip-depth", default="", help="bottle demonstrator grip depth range 'lo,hi' m")
    p.add_argument("--contact", type=float, default=0.1, help="N of contact force that counts as gripping")
    p.add_argument("--out", type=Path, default=Path("runs/diag/grip_estimate.zarr"))
    args = p.parse_args(argv)
    if args.record:
        record(args.record, args.episodes, args.out, args.kappa, args.pad_height, args.grip_force, args.grip_depth)
        path = args.out
    elif args.data is not None:
        path = args.data
    else:
        p.error("give --data or --record")
    rows = grip_errors(path, args.contact)
    if not rows:
        print(f"{path}: no episode touches an object", file=sys.stderr)
        return 1
    err = np.array([r["estimate_minus_truth_mm"] for r in rows])
    true = np.array([r["true_travel_mm"] for r in rows])
    summary = {"store": str(path), "episodes": len(rows), "kappa": args.kappa if args.record else "as recorded",
               "median_estimate_minus_truth_mm_per_finger": np.median(err, 0).round(2).tolist(),
               "median_true_travel_mm_per_finger": np.median(true, 0).round(2).tolist(),
               "median_overestimate_percent": float(np.round(100 * np.median(err / true), 1))}
    print(json.dumps({"summary": summary, "episodes": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
