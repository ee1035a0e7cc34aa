"""Success rate of a task's scripted kinesthetic demonstrator over a range of seeds (issue 11, section 3).

    python scripts/demo_success.py --task lid_flick --seeds 0:20 [--jobs 2] [--world-dt 0.05] [--out f.jsonl]

Runs `kinesoft.tasks.demonstrator.run_episode` once per seed (truth only, no recording), prints one JSON line
per episode as it finishes (seed, success, reason, frames, sim_time s, wall_s), then a summary line: success
count and rate with its 95 % Wilson interval, failure reasons by kind, mean sim time and mean wall time per
episode (and the machine's load average, since wall time depends on it). An episode that raises (a world
error, a wrist target outside the arm's workspace) counts as a failure with the error as its reason.
Each episode runs in its own single-threaded Python process (OMP/BLAS threads 1; --jobs 2 uses two cores), so
a crash inside a native library (ipctk has segfaulted intermittently in this world) fails that episode only,
with the signal as its reason.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def parse_seeds(text: str) -> list[int]:
    """"0:20" -> 0..19; "3,5,8" -> [3, 5, 8]; "7" -> [7]."""
    if ":" in text:
        lo, hi = (int(x) for x in text.split(":"))
        if hi <= lo:
            raise argparse.ArgumentTypeError(f"empty seed range {text!r}")
        return list(range(lo, hi))
    return [int(x) for x in text.split(",") if x.strip()]


def one_episode(task: str, seed: int, world_dt: float, element_size: float | None,
                time_limit: float | None = None) -> dict:
    """One demonstration episode as a JSON-able dict (errors become failures naming the error)."""
    from kinesoft.tasks.demonstrator import EpisodeConfig, run_episode

    t0 = time.perf_counter()
    try:
        r = run_episode(task, seed, EpisodeConfig(world_dt=world_dt, element_size=element_size,
                                                 time_limit=time_limit))
        return {"task": task, "seed": seed, "success": r.success, "reason": r.reason, "frames": r.frames,
                "sim_time": round(r.sim_time, 3), "wall_s": round(r.wall_s, 1),
                "unconverged": int(r.stats.get("unconverged", 0))}
    except Exception as e:  # noqa: BLE001 - a failed episode is a result here, not a crash of the sweep
        return {"task": task, "seed": seed, "success": False, "reason": f"error: {type(e).__name__}: {e}",
                "frames": 0, "sim_time": 0.0, "wall_s": round(time.perf_counter() - t0, 1), "unconverged": 0}


def isolated_episode(task: str, seed: int, world_dt: float, element_size: float | None,
                     time_limit: float | None = None) -> dict:
    """one_episode in a fresh Python process (this script with --one); a dead process is a failed episode."""
    t0 = time.perf_counter()
    cmd = [sys.executable, __file__, "--task", task, "--seeds", str(seed), "--world-dt", str(world_dt),
           "--element-size", str(element_size or 0), "--one"]
    if time_limit is not None:
        cmd += ["--time-limit", str(time_limit)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode == 0 and lines:
        return json.loads(lines[-1])
    why = f"signal {-proc.returncode}" if proc.returncode < 0 else f"exit {proc.returncode}"
    tail = proc.stderr.strip().splitlines()[-1:] or [""]
    return {"task": task, "seed": seed, "success": False, "reason": f"error: worker died ({why}) {tail[0]}",
            "frames": 0, "sim_time": 0.0, "wall_s": round(time.perf_counter() - t0, 1), "unconverged": 0}


def summary(task: str, rows: list[dict]) -> dict:
    """{task, episodes, successes, success_rate, wilson95, failure_reasons, mean_sim_time_s, mean_wall_s, load}."""
    from collections import Counter

    from kinesoft.tasks.rollout import failure_kind, wilson_interval

    n = len(rows)
    k = sum(r["success"] for r in rows)
    lo, hi = wilson_interval(k, n)
    reasons = Counter(failure_kind(r["reason"]) for r in rows if not r["success"])
    mean = (lambda key: round(sum(r[key] for r in rows) / n, 2)) if n else (lambda key: float("nan"))
    return {"summary": task, "episodes": n, "successes": k, "success_rate": round(k / n, 3) if n else None,
            "wilson95": [round(lo, 3), round(hi, 3)], "failure_reasons": dict(reasons.most_common()),
            "failed_seeds": [r["seed"] for r in rows if not r["success"]],
            "mean_sim_time_s": mean("sim_time"), "mean_wall_s": mean("wall_s"),
            "load_average": [round(x, 2) for x in os.getloadavg()]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help="task name (kinesoft tasks lists them)")
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("0:20"), help="a:b (b excluded) or a,b,c")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (one core each)")
    p.add_argument("--world-dt", type=float, default=0.05, help="world step s")
    p.add_argument("--element-size", type=float, default=8e-3, help="world finger mesh size m (0: default mesh)")
    p.add_argument("--time-limit", type=float, default=None, help="override the task's time limit s")
    p.add_argument("--out", default=None, help="also append the JSON lines to this file")
    p.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # internal: one seed, in-process
    a = p.parse_args(argv)
    element_size = a.element_size if a.element_size > 0 else None
    if a.one:
        print(json.dumps(one_episode(a.task, a.seeds[0], a.world_dt, element_size, a.time_limit)), flush=True)
        return 0
    from kinesoft.tasks.demonstrator import DEMONSTRATORS

    if a.task not in DEMONSTRATORS:
        p.error(f"no demonstrator for task {a.task!r}; have {sorted(DEMONSTRATORS)}")
    rows: list[dict] = []

    def emit(obj: dict) -> None:
        line = json.dumps(obj)
        print(line, flush=True)
        if a.out:
            with open(a.out, "a") as fh:
                fh.write(line + "\n")

    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:  # threads that each wait on one process
        futs = [pool.submit(isolated_episode, a.task, s, a.world_dt, element_size, a.time_limit) for s in a.seeds]
        for fut in as_completed(futs):
            rows.append(fut.result())
            emit(rows[-1])
    rows.sort(key=lambda r: r["seed"])
    emit(summary(a.task, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
