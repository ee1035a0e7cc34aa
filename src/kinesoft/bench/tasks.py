"""`kinesoft bench tasks`: the paper's Table 3 on the virtual tasks (issue 12, sections 3-4).

For every task: record `demos` scripted kinesthetic demonstrations (`kinesoft record-demos`, seeds from
`demo_seed`), train every policy variant on that one store (`kinesoft train-policy`), and roll each out for `trials`
trials on the same held-out seeds (`kinesoft rollout`, seeds from `trial_seed`, object poses and properties not in
the demonstrations). Variants:

    kinesoft              the KineSoft shape policy (estimated shapes, wrist camera, wrist pose) -> ShapeController
    strain                the strain policy: raw strains in place of the shape, same network and training
                          -> StrainTrackingController
    kinesoft_no_camera    ablation: KineSoft without the wrist camera
    kinesoft_true_shape   ablation / upper bound: KineSoft trained on and fed the simulator's true vertices (what
                          estimation error costs), mapped from the world's finger mesh to the estimator's
                          (`tasks.rollout.demo_truth_map`); the shape controller tracks on the truth too

With `--calibrate` the task hand is calibrated first (kappa and phi by CMA-ES on a `kinesoft record` session of
the task world's hand, `<root>/calibration/calibration.json`), and the demonstrations are recorded and the
policies rolled out with it, as the paper calibrates before demonstrating; without, kappa = 1.

Reported per task and variant: successes / trials with the 95 % Wilson interval, failure reasons, training and
rollout wall times, policy inference ms per chunk; overall rates; the issue's targets (KineSoft >= 85 % over the
tasks and >= 70 % on each, KineSoft ahead of the strain policy on every task) as measured booleans.

It is long (hours on 2 cores: each policy trains for up to ~20 min, each trial is a few minutes of world time), so
every stage is resumable: the demonstration store resumes by episode, a policy is retrained only when its
demonstrations or training settings changed (`bench_identity.json` beside the checkpoint), and rollouts resume
trial by trial (`rollout.json`). Rerunning the same command continues where it stopped. Stages of different
(task, variant) pairs run in `jobs` worker processes, each pinned to one core with one BLAS / torch thread.

Prints one JSON object on stdout (with provenance) and the table on stderr; writes `<root>/table3.json`.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

TASK_NAMES = ("lid_flick", "berry_pick", "bottle_unscrew", "container_unlid")
VARIANTS = ("kinesoft", "strain", "kinesoft_no_camera", "kinesoft_true_shape")
RECORD_RETRIES = 3
"""Resumptions of a recording whose worker process died (the finished episodes are kept each time)."""
PAPER_TABLE3 = {"kinesoft": (99, 120), "strain": (42, 120)}
"""The paper's Table 3 totals over its six real tasks (successes, trials)."""


@dataclass
class BenchTasksConfig:
    """Table 3 on the virtual tasks: both policies (and two ablations), demonstrations, training and rollouts."""

    tasks: tuple[str, ...] = TASK_NAMES
    """Tasks to run (`kinesoft tasks` lists them)."""
    variants: tuple[str, ...] = VARIANTS
    """Policy variants (see the module doc); kinesoft and strain are Table 3, the others its ablations."""
    demos: int = 50
    """Successful demonstrations per task."""
    trials: int = 20
    """Rollout trials per task and variant (the same held-out seeds for every variant)."""
    demo_seed: int = 0
    """Task seed of the first demonstration attempt."""
    trial_seed: int = 100_000
    """Task seed of trial 0; must lie outside the demonstrations' seeds (checked by the rollout)."""
    epochs: int = 100
    """Training epochs per policy (`kinesoft train-policy --epochs`)."""
    jobs: int = 2
    """Worker processes (recording, training and rollouts), each pinned to one core."""
    root: Path = Path("runs/bench/tasks")
    """Where demonstrations (demos/<task>.zarr), checkpoints (<task>/<variant>/policy) and rollouts go."""
    progress: bool = True
    """Progress bars on stderr."""
    calibrate: bool = False
    """Calibrate the task hand first, as the paper does before demonstrating: `kinesoft record` on the task
    world's finger mesh, then `kinesoft calibrate` (CMA-ES) for the pretrained estimator, written to
    <root>/calibration/calibration.json and reused while it fits that estimator. The demonstrations are recorded
    (`record-demos --calibration`) and the policies rolled out (`rollout --calibration`) with its kappa. Off: kappa
    = 1 and R0 from the rest (the uncalibrated stores of sessions 9-11)."""

    def __post_init__(self) -> None:
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
        if self.demos < 2 or self.trials < 1 or self.epochs < 1 or self.jobs < 1:
            raise ValueError(f"need demos >= 2, trials >= 1, epochs >= 1, jobs >= 1; got {self.demos}, "
                             f"{self.trials}, {self.epochs}, {self.jobs}")
        if self.demo_seed <= self.trial_seed < self.demo_seed + 20 * self.demos:
            raise ValueError(f"trial_seed {self.trial_seed} lies where demonstration attempts draw seeds "
                             f"({self.demo_seed}..); choose one far outside it")


# ---------------------------------------------------------------------------------------------------------------
# Paths and identities
# ---------------------------------------------------------------------------------------------------------------


def demo_path(cfg: BenchTasksConfig, task: str) -> Path:
    return cfg.root / "demos" / f"{task}.zarr"


def policy_dir(cfg: BenchTasksConfig, task: str, variant: str) -> Path:
    return cfg.root / task / variant / "policy"


def rollout_dir(cfg: BenchTasksConfig, task: str, variant: str) -> Path:
    return cfg.root / task / variant / "rollout"


def calibration_path(cfg: BenchTasksConfig) -> Path | None:
    """The bench's calibration JSON, or None when it runs uncalibrated."""
    return cfg.root / "calibration" / "calibration.json" if cfg.calibrate else None


def variant_settings(variant: str) -> dict[str, Any]:
    """What a variant changes: policy kind, training on true vertices, camera, rollout observation."""
    return {
        "kinesoft": {"policy": "kinesoft", "truth_vertices": False, "use_camera": True, "observe": "estimated"},
        "strain": {"policy": "strain", "truth_vertices": False, "use_camera": True, "observe": "estimated"},
        "kinesoft_no_camera": {"policy": "kinesoft", "truth_vertices": False, "use_camera": False,
                               "observe": "estimated"},
        "kinesoft_true_shape": {"policy": "kinesoft", "truth_vertices": True, "use_camera": True, "observe": "true"},
    }[variant]


def store_fingerprint(path: Path) -> dict[str, Any]:
    """What a policy trained on the store depends on: episode count and a hash of the episode seeds and ends."""
    import numpy as np

    from kinesoft.data.demos import open_demos

    ds = open_demos(path)
    seeds = np.asarray(ds.episode_seed, np.int64)
    ends = np.asarray(ds.episode_ends, np.int64)
    h = hashlib.sha256(seeds.tobytes() + ends.tobytes()).hexdigest()[:16]
    return {"episodes": int(ds.n_episodes), "frames": int(ds.n_frames), "episodes_sha": h}


SHAPE_ONLY_NET_KEYS = ("shape_input", "n_components", "basis_tolerance", "max_components", "shape_state_scale")
"""PolicyConfig fields only a kinesoft (shape) policy uses; a strain policy's training does not depend on them."""


def net_config(variant: str) -> Any:
    """The PolicyConfig a variant trains with (the defaults, with its camera setting)."""
    from kinesoft.policy.model import PolicyConfig

    return PolicyConfig(use_camera=variant_settings(variant)["use_camera"])


def net_identity(variant: str, net: Any = None) -> dict[str, Any]:
    """The network settings a variant's training depends on (JSON-able; a strain policy's without the shape-only
    ones)."""
    from kinesoft.io import to_jsonable

    d = asdict(net if net is not None else net_config(variant))
    if variant_settings(variant)["policy"] != "kinesoft":
        d = {k: v for k, v in d.items() if k not in SHAPE_ONLY_NET_KEYS}
    return json.loads(json.dumps(to_jsonable(d)))


def training_identity(cfg: BenchTasksConfig, task: str, variant: str) -> dict[str, Any]:
    return {"task": task, "variant": variant, "settings": variant_settings(variant), "epochs": cfg.epochs,
            "data": str(demo_path(cfg, task)), "store": store_fingerprint(demo_path(cfg, task)),
            "net": net_identity(variant)}


def _legacy_identity(ident: dict[str, Any], variant: str) -> dict[str, Any]:
    """An identity written before it recorded the network settings: those were the defaults of then, when the
    shape state was scaled per component."""
    if "net" in ident:
        return ident
    from dataclasses import replace

    return {**ident, "net": net_identity(variant, replace(net_config(variant), shape_state_scale="component"))}


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def policy_is_current(cfg: BenchTasksConfig, task: str, variant: str) -> bool:
    """A trained checkpoint exists, was not interrupted, and was made from the same demonstrations and settings."""
    d = policy_dir(cfg, task, variant)
    ident = _read_json(d / "bench_identity.json")
    if ident is None or not (d / "policy.json").is_file() or _legacy_identity(ident, variant) != json.loads(
            json.dumps(training_identity(cfg, task, variant))):
        return False
    # A kinesoft policy acts on the estimator's mesh; a true-shape checkpoint made before the truth was mapped to it
    # (on the world's mesh) is not current.
    spec = (_read_json(d / "policy.json") or {}).get("spec") or {}
    if spec.get("kind") == "kinesoft":
        from kinesoft.policy.dataset import open_demo_store

        return spec.get("n_vertices") == open_demo_store(demo_path(cfg, task)).attrs.get("n_vertices")
    return True


def set_aside_stale_rollout(cfg: BenchTasksConfig, task: str, variant: str) -> Path | None:
    """After a retraining, move the variant's earlier rollout results (another policy's) aside, never deleting
    them: rollout.json -> rollout.stale-<time>.json. Returns the new path (None if there was none)."""
    p = rollout_dir(cfg, task, variant) / "rollout.json"
    if not p.is_file():
        return None
    dst = p.with_name(f"rollout.stale-{time.strftime('%Y%m%dT%H%M%S')}.json")
    p.rename(dst)
    return dst


# ---------------------------------------------------------------------------------------------------------------
# Stages (each runs in a worker process: pinned, one thread)
# ---------------------------------------------------------------------------------------------------------------


def _pin(core: int | None) -> None:
    """One compute thread in this (worker) process, pinned to `core` (None: not pinned)."""
    from kinesoft.data.generate import _limit_threads_here

    _limit_threads_here()
    if core is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {core})
        except OSError:
            pass


def calibrate_stage(cfg: BenchTasksConfig) -> dict[str, Any] | None:
    """Calibrate the task hand (see BenchTasksConfig.calibrate) unless a calibration for the recorder's estimator
    is already there; returns {path, skipped, UCD, kappa / phi errors against the hidden truth, calibrate_s}, or
    None when the bench runs uncalibrated."""
    path = calibration_path(cfg)
    if path is None:
        return None
    from kinesoft.align.calibration import Calibration, CalibrationError
    from kinesoft.align.record import RecordConfig, hidden_gap_error, record_and_calibrate
    from kinesoft.tasks.base import TASK_FINGER_VARIANT
    from kinesoft.tasks.record import RecordDemosConfig
    from kinesoft.view.session import resolve_estimator

    rdc = RecordDemosConfig(task=cfg.tasks[0])  # the recorder's defaults: its estimator and finger mesh
    est = resolve_estimator(rdc.estimator, TASK_FINGER_VARIANT)[0]
    t0 = time.perf_counter()
    skipped = path.is_file()
    if skipped:
        cal = Calibration.load(path)
        try:
            cal.check_estimator(est)
        except CalibrationError as e:
            raise CalibrationError(f"{path}: {e}; delete it to calibrate again (the stores recorded with it must "
                                   f"then be recorded again too)") from e
    else:
        # the hand the tasks run: its finger variant and world mesh (a coarser mesh strains differently per mm of
        # bending; the calibration absorbs that into kappa), the default hidden gap
        rc = RecordConfig(out=path.with_name("recording.npz"), variant=TASK_FINGER_VARIANT,
                          element_size=rdc.element_size, progress=cfg.progress)
        cal = record_and_calibrate(rc, est, path, progress=cfg.progress)
    from kinesoft.devices.virtual import VirtualHand
    from kinesoft.tasks.rollout import hand_config

    hand = VirtualHand(hand_config(rdc.element_size))
    kappa_err, phi_err = hidden_gap_error(cal, hand._truth_for_evaluation())  # evaluation only
    hand.close()
    r = cal.report
    return {"path": str(path), "skipped": skipped, "calibrate_s": time.perf_counter() - t0,
            "ucd_initial_mm": r.get("ucd_initial_mm"), "ucd_final_mm": r.get("ucd_final_mm"),
            "kappa_max_error": kappa_err, "phi_max_error_deg": phi_err}


def record_stage(cfg: BenchTasksConfig, task: str) -> dict[str, Any]:
    """Record (or finish recording) the task's demonstrations; returns the recorder's summary."""
    from kinesoft.tasks.record import RecordDemosConfig, run_record_demos

    rcfg = RecordDemosConfig(task=task, episodes=cfg.demos, out=demo_path(cfg, task), jobs=cfg.jobs,
                             seed=cfg.demo_seed, progress=cfg.progress, calibration=calibration_path(cfg))
    for attempt in range(RECORD_RETRIES + 1):
        try:
            return run_record_demos(rcfg).summary
        except RuntimeError as e:  # a worker died (ipctk has crashed natively, rarely and not repeatably)
            if "died" not in str(e) or attempt == RECORD_RETRIES:
                raise
            print(f"[bench tasks] {e}; resuming ({attempt + 1}/{RECORD_RETRIES})", file=sys.stderr, flush=True)
    raise AssertionError("unreachable")


def train_stage(cfg: BenchTasksConfig, task: str, variant: str) -> dict[str, Any]:
    """Train one variant's policy unless a current checkpoint exists; returns {train_s, skipped, summary keys}."""
    if policy_is_current(cfg, task, variant):
        meta = _read_json(policy_dir(cfg, task, variant) / "policy.json") or {}
        tr = meta.get("training") or {}
        return {"skipped": True, "train_s": tr.get("train_s"), "epochs_run": tr.get("epochs_run"),
                "basis_error": tr.get("basis_error"), "inference_1thread": tr.get("inference_1thread")}
    from kinesoft.policy.train import TrainPolicyConfig, run_train_policy

    s = variant_settings(variant)
    out = policy_dir(cfg, task, variant)
    truth_map = None
    if s["truth_vertices"]:  # the true vertices of the world's mesh, mapped to the estimator's mesh the policy acts on
        from kinesoft.tasks.rollout import demo_truth_map

        truth_map = demo_truth_map(demo_path(cfg, task))
    res = run_train_policy(TrainPolicyConfig(data=demo_path(cfg, task), policy=s["policy"], out=out,
                                             epochs=cfg.epochs, truth_vertices=s["truth_vertices"],
                                             progress=cfg.progress, net=net_config(variant)), truth_map)
    (out / "bench_identity.json").write_text(json.dumps(training_identity(cfg, task, variant), indent=1) + "\n")
    stale = set_aside_stale_rollout(cfg, task, variant)
    if stale is not None:
        print(f"[bench tasks] {task}/{variant} retrained: its earlier trials moved to {stale}", file=sys.stderr,
              flush=True)
    sm = res.summary
    return {"skipped": False, "train_s": sm.get("train_s"), "epochs_run": sm.get("epochs_run"),
            "basis_error": sm.get("basis_error"), "inference_1thread": sm.get("inference_1thread")}


def rollout_stage(cfg: BenchTasksConfig, task: str, variant: str) -> dict[str, Any]:
    """Roll one variant out on the held-out seeds (resuming trials already in its rollout.json)."""
    from kinesoft.tasks.rollout import RolloutConfig, run_rollout

    s = variant_settings(variant)
    rep = run_rollout(RolloutConfig(task=task, ckpt=policy_dir(cfg, task, variant), trials=cfg.trials,
                                    seed=cfg.trial_seed, observe=s["observe"], out=rollout_dir(cfg, task, variant),
                                    calibration=calibration_path(cfg), progress=cfg.progress))
    import numpy as np

    inf = [r.inference_ms for r in rep.results if np.isfinite(r.inference_ms)]
    return {**rep.summary, "rollout_wall_s": float(sum(r.wall_s for r in rep.results)),
            "inference_ms_median": float(np.median(inf)) if inf else None, "timings": rep.timings}


# ---------------------------------------------------------------------------------------------------------------
# The table
# ---------------------------------------------------------------------------------------------------------------


def assemble(cfg: BenchTasksConfig, rows: dict[tuple[str, str], dict[str, Any]]) -> dict[str, Any]:
    """Table 3 from {(task, variant): {successes, trials, ..., train_s, rollout_wall_s}}: per-task rows, totals per
    variant with Wilson intervals, and the issue's targets evaluated on what was measured."""
    from kinesoft.tasks.rollout import wilson_interval

    table: dict[str, Any] = {}
    for task in cfg.tasks:
        table[task] = {v: rows[(task, v)] for v in cfg.variants if (task, v) in rows}
    totals = {}
    for v in cfg.variants:
        got = [rows[(t, v)] for t in cfg.tasks if (t, v) in rows]
        k, n = sum(int(r["successes"]) for r in got), sum(int(r["trials"]) for r in got)
        lo, hi = wilson_interval(k, n)
        totals[v] = {"successes": k, "trials": n, "success_rate": k / n if n else None, "wilson95": [lo, hi],
                     "tasks": len(got)}
    targets: dict[str, Any] = {}
    if "kinesoft" in totals and totals["kinesoft"]["trials"]:
        rates = {t: table[t]["kinesoft"]["success_rate"] for t in cfg.tasks if "kinesoft" in table[t]}
        targets["kinesoft_overall_ge_85pct"] = totals["kinesoft"]["success_rate"] >= 0.85
        targets["kinesoft_each_task_ge_70pct"] = all(r >= 0.70 for r in rates.values())
        if "strain" in cfg.variants:
            ahead = {t: table[t]["kinesoft"]["success_rate"] > table[t]["strain"]["success_rate"]
                     for t in cfg.tasks if "kinesoft" in table[t] and "strain" in table[t]}
            targets["kinesoft_ahead_per_task"] = ahead
            targets["kinesoft_ahead_every_task"] = bool(ahead) and all(ahead.values())
        targets["complete"] = all(len(table[t]) == len(cfg.variants) for t in cfg.tasks)
    return {"tasks": table, "totals": totals, "targets": targets,
            "paper_table3": {k: {"successes": s, "trials": n, "success_rate": s / n}
                             for k, (s, n) in PAPER_TABLE3.items()}}


def format_table3(result: dict[str, Any], variants: Sequence[str]) -> str:
    """Table 3 as text: one row per task, successes/trials per variant, then totals with Wilson intervals."""
    head = f"{'task':<17}" + "".join(f"{v:>22}" for v in variants)
    lines = ["Table 3 (virtual tasks): successes / trials", head]
    for task, row in result["tasks"].items():
        cells = []
        for v in variants:
            r = row.get(v)
            cells.append(f"{r['successes']:>3}/{r['trials']:<3} ({100 * r['success_rate']:5.1f} %)" if r else "-")
        lines.append(f"{task:<17}" + "".join(f"{c:>22}" for c in cells))
    cells = []
    for v in variants:
        t = result["totals"][v]
        if t["trials"]:
            lo, hi = t["wilson95"]
            cells.append(f"{t['successes']}/{t['trials']} [{100 * lo:.0f}-{100 * hi:.0f} %]")
        else:
            cells.append("-")
    lines.append(f"{'total (95 % CI)':<17}" + "".join(f"{c:>22}" for c in cells))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# Orchestration
# ---------------------------------------------------------------------------------------------------------------


def _claim_core(cores: Any) -> None:
    """Pool-worker initialiser: take one core from the shared queue and pin this process to it for its life (one
    compute thread). Pinning per job instead put every job of one parity, and so both workers, on one core once
    the other parity's jobs had finished (measured: both rollout workers at 50 % on core 0). The worker ends itself
    when the bench process is killed (it used to go on with its rollout, an orphan nobody reads from, next to the
    rerun's own workers); what it finished is on disk, and the rerun resumes there."""
    from kinesoft.data.generate import exit_when_orphaned

    exit_when_orphaned()
    _pin(cores.get())


def _pool_map(fn: Callable, jobs_args: list[tuple], jobs: int) -> list[Any]:
    """fn(*args) for each args, in `jobs` spawned worker processes, each pinned to its own core (of this
    process's, round robin) with one compute thread for its life; inline (the caller's settings) for jobs=1."""
    if jobs <= 1 or len(jobs_args) <= 1:
        return [fn(*a) for a in jobs_args]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
    ctx = mp.get_context("spawn")
    out: list[Any] = [None] * len(jobs_args)
    with ctx.Manager() as manager:
        queue = manager.Queue()
        for w in range(jobs):
            queue.put(cores[w % len(cores)])
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_claim_core,
                                 initargs=(queue,)) as ex:
            futs = {ex.submit(fn, *a): i for i, a in enumerate(jobs_args)}
            for fut, i in futs.items():
                out[i] = fut.result()
    return out


def worker_affinity(cfg: Any, task: str, variant: str) -> tuple[int, list[int], bool]:
    """A stage that reports where and how it ran: (pid, sorted CPU affinity, whether the orphan watch runs). For
    checking the pool's workers."""
    import threading

    time.sleep(0.2)  # long enough that every worker gets a job
    watched = any(t.name == "kinesoft-orphan-watch" for t in threading.enumerate())
    return os.getpid(), sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [], watched


def run_bench_tasks(cfg: BenchTasksConfig, *, stages: dict[str, Callable] | None = None) -> dict[str, Any]:
    """Run (or resume) the whole bench and return its JSON-able result (see the module doc).

    stages: replacements for record_stage / train_stage / rollout_stage (tests inject quick fakes)."""
    from kinesoft.bench.common import provenance
    from kinesoft.tasks import TASKS

    unknown = [t for t in cfg.tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; known: {sorted(TASKS)}")
    st = {"calibrate": calibrate_stage, "record": record_stage, "train": train_stage, "rollout": rollout_stage,
          **(stages or {})}
    t0 = time.perf_counter()
    cfg.root.mkdir(parents=True, exist_ok=True)
    timings: dict[str, Any] = {}
    t = time.perf_counter()
    calibration = st["calibrate"](cfg)
    timings["calibrate_s"] = time.perf_counter() - t
    demos = {}
    for task in cfg.tasks:  # the recorder is itself parallel over cfg.jobs
        t = time.perf_counter()
        demos[task] = st["record"](cfg, task)
        timings[f"record_{task}_s"] = time.perf_counter() - t
    pairs = [(t, v) for t in cfg.tasks for v in cfg.variants]
    t = time.perf_counter()
    trained = dict(zip(pairs, _pool_map(st["train"], [(cfg, *p) for p in pairs], cfg.jobs), strict=True))
    timings["train_all_s"] = time.perf_counter() - t
    t = time.perf_counter()
    rolled = dict(zip(pairs, _pool_map(st["rollout"], [(cfg, *p) for p in pairs], cfg.jobs), strict=True))
    timings["rollout_all_s"] = time.perf_counter() - t
    rows = {p: {**rolled[p], "train": trained[p]} for p in pairs}
    result = assemble(cfg, rows)
    from kinesoft.io import to_jsonable

    out = {"benchmark": "tasks", **result, "calibration": calibration, "demonstrations": demos, "timings": timings,
           "config": to_jsonable(asdict(cfg)), "provenance": provenance(t0)}
    print(format_table3(result, cfg.variants), file=sys.stderr, flush=True)
    (cfg.root / "table3.json").write_text(json.dumps(to_jsonable(out), indent=1) + "\n")
    return to_jsonable(out)


__all__ = ["BenchTasksConfig", "TASK_NAMES", "VARIANTS", "assemble", "format_table3", "run_bench_tasks",
           "variant_settings"]
