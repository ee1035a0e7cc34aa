"""`kinesoft record-demos`: scripted kinesthetic demonstrations of a task, recorded as a real recording would be.

    kinesoft record-demos --task lid_flick --episodes 50 --out data/lid_flick.zarr [--jobs 2] [--seed 0]

Each episode is `kinesoft.tasks.demonstrator.run_episode` (the task randomised by its seed, the task's scripted
demonstrator pushing the released fingers and moving the wrist; it ends at the task's success, or that long after
it when the demonstrator's config sets `after_success`, which none of the shipped ones does). At every frame the
recorder reads what the device protocols give a real recording (see `kinesoft.data.demos`):

    resistance_daq [K, F, S] ohm   the K = daq_rate / frame_rate DAQ samples of the frame's window (last = resistance)
    resistance     [F, S] ohm      the latest DAQ sample at the frame's time
    strain         [F, S]          sensor model with R0 measured at rest at the episode's start (kappa = 1), as a
                                   person zeroes the hand before teaching
    vertices       [F, N, 3] m     the shipped estimator (servos released) on that strain, finger frames
    servo_angles   [F, J] rad      NaN (released), servo_released True
    wrist_pose     [4, 4] m        Arm.wrist_pose (hand -> arm base = world)
    points         [P, 3] m        the wrist camera's cloud (WristCamera, hand frame), cropped to the policy's workspace
                                   box and farthest-point sampled to P (as the policy does at run time)
    timestamp      s               the hand's clock

and apart, for evaluation only, truth/vertices [F, N_t, 3] m (the world's finger mesh), truth/object_pose [B, 4, 4]
(the task's bodies in `bodies()` order) and truth/contact_force N (the summed magnitude of the finger -> object
contact forces). The task parameters of an episode are `make_task(attrs["task"]["name"], meta/episode_seed[e])`.

Only successful episodes are stored; seeds are tried in order from --seed until --episodes are stored; every attempt
(success or failure, with the detector's reason) goes to the attempts log beside the store (`<out>.attempts.jsonl`,
i.e. data/T.attempts.jsonl), and the demonstrator's success rate with its failure reasons to the store's attributes
(`record_demos`) and `<out>.record.json`. A rerun with the same settings resumes: seeds already stored, or already
attempted and failed, are skipped. --jobs worker processes (spawned, each pinned to one core with one BLAS thread)
run episodes; the parent is the single writer and commits them in seed order; Ctrl-C stops the workers and keeps
every episode already finished.

The DAQ window on the virtual hand: the world (and with it the fingers' shape) advances once per frame
(`run_episode` steps it by a frame), so the K samples of a frame share the frame's end shape and differ by the
DAQ's noise, drift and creep. They are drawn from the virtual hand's own DAQ model at their tick times
(`VirtualDaqTap`), the stand-in for a real DAQ's sample buffer (`SerialStrainDAQ.recent`).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import signal
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.data.generate import _limit_threads_here, exit_when_orphaned, one_thread_env
from kinesoft.io import to_jsonable


@dataclass
class RecordDemosConfig:
    """Record scripted kinesthetic demonstrations of a virtual task into a kinesoft-demos store."""

    task: str = "lid_flick"
    """Task name (`kinesoft tasks` lists them); it needs a scripted demonstrator."""
    episodes: int = 50
    """Successful episodes to store (failed attempts are counted, not stored)."""
    out: Path = Path("data/lid_flick.zarr")
    """The demonstration store (zarr directory); the attempts log and the summary JSON go beside it."""
    jobs: int = 2
    """Worker processes, each pinned to one core (1: record in this process)."""
    seed: int = 0
    """First task seed; seeds are tried in order from it."""
    max_attempts: int | None = None
    """Most attempts this run (None: 3 x the episodes still missing + 10), so a failing demonstrator ends."""
    element_size: float | None = 8e-3
    """World finger mesh size [m] (8e-3: the coarse world mesh, as `kinesoft rollout`; None: the default mesh)."""
    world_dt: float = 0.05
    """World time step [s]."""
    frame_rate_hz: float = 10.0
    """Frames (policy steps) per second."""
    time_limit: float | None = None
    """Override of the task's time limit [s] (None: the task's)."""
    clearance: float = 0.01
    """Fingertips above the scene's highest point at the start [m] (as the rollout)."""
    estimator: str = "pretrained"
    """Shape estimator for the recorded vertices: "pretrained" (the shipped model of the task hand's finger,
    `TASK_FINGER_VARIANT`) or a checkpoint directory."""
    calibration: Path | None = None
    """A `kinesoft calibrate` result fitted for this estimator: its kappa converts resistance to strain (R0 is still
    zeroed at rest before each episode, as a person zeroes the hand before teaching). None: kappa = 1."""
    camera: bool = True
    """Record the wrist camera's cloud (points)."""
    points_per_frame: int = 512
    """P, camera points kept per frame (farthest-point sampled; the policy re-samples them to its own count)."""
    rest_samples: int = 40
    """DAQ samples at rest before the episode that R0 is estimated from."""
    overwrite: bool = False
    """Delete an existing store (and its attempts log) and start over."""
    progress: bool = True
    """tqdm progress bar (stderr)."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {self.jobs}")
        if self.max_attempts is not None and self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1 (or None), got {self.max_attempts}")
        if not (math.isfinite(self.frame_rate_hz) and self.frame_rate_hz > 0):
            raise ValueError(f"frame_rate_hz must be > 0 Hz, got {self.frame_rate_hz!r}")
        if not (math.isfinite(self.world_dt) and self.world_dt > 0):
            raise ValueError(f"world_dt must be > 0 s, got {self.world_dt!r}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"time_limit must be > 0 s, got {self.time_limit}")
        if self.points_per_frame < 1 or self.rest_samples < 1:
            raise ValueError("points_per_frame and rest_samples must be >= 1")


def attempts_path(out: Path) -> Path:
    """The attempts log beside a store: data/T.zarr -> data/T.attempts.jsonl."""
    return Path(out).with_suffix(".attempts.jsonl")


def summary_path(out: Path) -> Path:
    """The summary JSON beside a store: data/T.zarr -> data/T.record.json."""
    return Path(out).with_suffix(".record.json")


def recording_settings(cfg: RecordDemosConfig) -> dict[str, Any]:
    """What a recorded episode depends on (with its seed): a store resumes only with the same settings."""
    from kinesoft.tasks import make_task
    from kinesoft.tasks.demonstrator import DEMONSTRATORS, demonstrator_class

    keys = ("task", "element_size", "world_dt", "frame_rate_hz", "time_limit", "clearance", "estimator", "camera",
            "points_per_frame", "rest_samples")
    c = asdict(cfg)
    demo_cfg = getattr(demonstrator_class(cfg.task), "config", None)
    # The demonstrator's and the task's parameters too: a changed default (a deeper descent, another lip) would
    # otherwise let a resumed recording mix episodes of two demonstrators in one store.
    settings = {**{k: c[k] for k in keys}, "demonstrator": DEMONSTRATORS.get(cfg.task),
                "demonstrator_config": asdict(demo_cfg) if is_dataclass(demo_cfg) else None,
                "task_parameters": asdict(make_task(cfg.task))}
    if cfg.calibration is not None:  # absent when uncalibrated, so stores recorded before the option resume; the
        # kappa, not the file's path, is what the episodes depend on
        settings["calibration"] = {"kappa": _calibration(cfg).kappa.tolist()}
    return settings


def _calibration(cfg: RecordDemosConfig) -> Any:
    from kinesoft.align.calibration import Calibration

    return Calibration.load(cfg.calibration)


LEGACY_SETTINGS = ("demonstrator_config", "task_parameters")
"""Settings that stores and logs recorded before they existed lack: such a store still resumes (its demonstrator
and task parameters cannot be checked), as an old checkpoint keeps loading."""


def settings_differ(prev: dict[str, Any] | None, settings: dict[str, Any]) -> list[str]:
    """The names of the settings in which a stored recording (prev) and this run differ ([]: it may resume)."""
    prev = prev or {}
    now = json.loads(json.dumps(to_jsonable(settings)))
    return sorted(k for k in set(prev) | set(now)
                  if prev.get(k) != now.get(k) and not (k in LEGACY_SETTINGS and k not in prev))


# ---------------------------------------------------------------------------------------------------------------
# Per-frame measurement helpers (pure or device-level)
# ---------------------------------------------------------------------------------------------------------------


class VirtualDaqTap:
    """The DAQ sample buffer of a virtual hand: every sample the DAQ takes while the hand steps, in order.

    A real recorder reads the DAQ's buffer (`SerialStrainDAQ.recent`); the virtual hand only serves its latest
    sample, so the tap wraps the hand's `step` and, after each step, draws the samples of the ticks the step
    passed from the hand's own DAQ model (noise, drift at the tick's time, creep; the shape is the one the world
    reached in that step) and reads the last tick through the protocol (`read_resistance`).
    hand: a VirtualHand (WorldHand); capacity: samples kept (K, a frame's window)."""

    def __init__(self, hand: Any, capacity: int):
        self.hand = hand
        self.rate = float(hand.daq_rate)
        self.buffer: deque[np.ndarray] = deque(maxlen=int(capacity))
        self._step = hand.step
        hand.step = self._stepped  # the episode loop steps the hand through the tap

    def _tick(self, t: float) -> int:
        return int(math.floor(t * self.rate + 1e-9))  # the hand's own rule (VirtualHand.read_resistance)

    def _stepped(self, dt: float) -> None:
        first = self._tick(self.hand.time) + 1
        self._step(dt)
        r, t = self.hand.read_resistance()
        for i in range(first, self._tick(t)):
            self.buffer.append(self.hand._resistance_sample(i / self.rate))  # the DAQ model (virtual only)
        self.buffer.append(r)

    def rest(self, n: int) -> np.ndarray:
        """n samples [n, F, S] ohm ending with the current one, taken before anything moved (the hand at rest:
        the ticks before now carry the current, resting shape); they also fill the buffer."""
        r, t = self.hand.read_resistance()
        now = self._tick(t)
        rows = [self.hand._resistance_sample((now - i) / self.rate) for i in range(n - 1, 0, -1)] + [r]
        for x in rows:
            self.buffer.append(x)
        return np.stack(rows)

    def window(self, k: int) -> np.ndarray:
        """The last k samples [k, F, S] ohm (oldest first), NaN-padded at the front when fewer were taken."""
        rows = list(self.buffer)[-k:]
        out = np.full((k, *rows[-1].shape), np.nan)
        out[k - len(rows):] = np.stack(rows)
        return out


def object_contact_force(contact_forces: dict, bodies: list[str]) -> float:
    """Summed magnitude [N] of the contact forces the fingers exert on the task's bodies, from
    {(a, b): force on a from b [3] N}."""
    names = set(bodies)
    return float(sum(np.linalg.norm(f) for (a, b), f in contact_forces.items()
                     if a in names and b.startswith("finger")))


# ---------------------------------------------------------------------------------------------------------------
# One episode
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class EpisodeRecord:
    """One attempt: the episode's result (EpisodeResult), its frames {key: [T_e, ...]} (None when it failed) and
    the store spec it was recorded with (DemoSpec attributes, None when it failed)."""

    result: Any
    frames: dict[str, np.ndarray] | None = None
    spec_attrs: dict[str, Any] | None = None


class _EpisodeRecorder:
    """The `on_frame` hook of run_episode: reads the devices at every frame (see the module doc)."""

    def __init__(self, cfg: RecordDemosConfig, estimator: Any, settings: dict[str, Any]):
        self.cfg = cfg
        self.estimator = estimator
        self.settings = settings
        self.rows: list[dict[str, np.ndarray]] = []
        self.spec = None

    def _start(self, hand: Any) -> None:
        from kinesoft.control.feedback import StrainFeedback
        from kinesoft.data.demos import ALL_KEYS, DemoSpec
        from kinesoft.devices.virtual_world import WristCamera
        from kinesoft.policy.model import PolicyConfig
        from kinesoft.sensing import SensorModel, estimate_r0
        from kinesoft.tasks import make_task

        cfg = self.cfg
        world = hand._world_for_evaluation()  # evaluation only: the truth/ arrays
        self.bodies = [b.name for b in world.bodies]
        keys = tuple(k for k in ALL_KEYS if cfg.camera or k != "points")
        n_truth = int(np.asarray(hand.world_truth_for_evaluation().finger_vertices[0]).shape[0])
        task = {"name": cfg.task, "record": self.settings, "parameters": asdict(make_task(cfg.task)),
                "episode_parameters": "make_task(task.name, meta/episode_seed[e])"}
        self.spec = DemoSpec.for_estimator(self.estimator, hand=hand.design, keys=keys,
                                           frame_rate_hz=cfg.frame_rate_hz, daq_rate_hz=float(hand.daq_rate),
                                           points_per_frame=cfg.points_per_frame, n_truth_vertices=n_truth,
                                           n_bodies=len(self.bodies), task=task,
                                           created_by="kinesoft record-demos")
        self.k = self.spec.daq_samples_per_frame
        self.tap = VirtualDaqTap(hand, max(self.k, cfg.rest_samples))
        # A person zeroes the hand before teaching: R0 from the DAQ at rest; kappa from the calibration, else 1.
        r0 = estimate_r0(self.tap.rest(cfg.rest_samples))
        cal = self.settings.get("calibration")  # its kappa, read once for the settings (estimator checked at load)
        model = SensorModel.uncalibrated(r0) if cal is None else SensorModel(r0=r0, kappa=np.asarray(cal["kappa"]))
        self.feedback = StrainFeedback(model)
        self.camera = WristCamera(hand) if cfg.camera else None
        pc = PolicyConfig()
        self.box = (np.asarray(pc.workspace_low, float), np.asarray(pc.workspace_high, float))
        self.released_angles = np.full((self.spec.n_fingers, self.spec.n_servos), np.nan)

    def __call__(self, k: int, hand: Any, arm: Any, outcome: Any) -> None:
        from kinesoft.control.feedback import estimate_frame

        if k == 0:
            self._start(hand)
        r, t = hand.read_resistance()
        strain = self.feedback(r)
        bad = self.feedback.last_bad.copy()
        e = np.where(bad[:, None], 0.0, strain)  # the estimator never sees NaN; its output is masked instead
        v = np.asarray(estimate_frame(self.estimator, e, held=0.0), dtype=np.float64)  # servos released
        v[bad] = np.nan
        truth = hand.world_truth_for_evaluation()  # evaluation only
        row = {"timestamp": float(t), "resistance": r, "resistance_daq": self.tap.window(self.k), "strain": strain,
               "vertices": v, "servo_angles": self.released_angles, "servo_released": True,
               "wrist_pose": arm.wrist_pose(),
               "truth/vertices": np.stack(truth.finger_vertices),
               "truth/object_pose": np.stack([truth.object_poses[b] for b in self.bodies]),
               "truth/contact_force": object_contact_force(truth.contact_forces, self.bodies)}
        if self.camera is not None:
            from kinesoft.policy.geometry import prepare_cloud

            row["points"] = prepare_cloud(self.camera.capture().points, *self.box, self.cfg.points_per_frame)[0]
        self.rows.append(row)

    def frames(self) -> dict[str, np.ndarray]:
        return {key: np.stack([np.asarray(r[key], dtype=self.spec.dtype(key)) for r in self.rows])
                for key in self.spec.keys}


def record_episode(cfg: RecordDemosConfig, seed: int, estimator: Any, *, keep_failed: bool = False
                   ) -> EpisodeRecord:
    """Run and record one demonstration of cfg.task with task seed `seed` (in this process). A device or world
    error inside the episode (the demonstrator drove the wrist out of the workspace, ...) is a failed attempt with
    the error as its reason. keep_failed: return the frames of a failed attempt too (to draw it)."""
    from kinesoft.devices.protocols import CommandRangeError, DeviceError
    from kinesoft.tasks.demonstrator import EpisodeConfig, EpisodeResult, run_episode
    from kinesoft.world.world import WorldError

    ecfg = EpisodeConfig(element_size=cfg.element_size, world_dt=cfg.world_dt, frame_rate_hz=cfg.frame_rate_hz,
                         clearance=cfg.clearance, time_limit=cfg.time_limit)
    rec = _EpisodeRecorder(cfg, estimator, recording_settings(cfg))
    t0 = time.perf_counter()
    try:
        res = run_episode(cfg.task, seed, ecfg, on_frame=rec)
    except (WorldError, DeviceError, CommandRangeError) as e:
        res = EpisodeResult(seed=int(seed), success=False, reason=f"error: {type(e).__name__}: {e}",
                            frames=len(rec.rows), sim_time=float("nan"), wall_s=time.perf_counter() - t0, stats={})
    if not (res.success or (keep_failed and rec.rows)):
        return EpisodeRecord(result=res)
    return EpisodeRecord(result=res, frames=rec.frames(), spec_attrs=rec.spec.attrs())


CHEAPEST_FIRST = ("berry_pick", "lid_flick", "container_unlid", "bottle_unscrew")
"""Tasks in order of a world step's cost (one small body first)."""


def available_demonstrators(order: tuple[str, ...] = CHEAPEST_FIRST) -> list[str]:
    """The tasks of `order` whose scripted demonstrator imports (the others have not landed or are broken)."""
    from kinesoft.tasks.demonstrator import demonstrator_class

    ok = []
    for name in order:
        try:
            demonstrator_class(name)
        except (ImportError, AttributeError, ValueError):
            continue
        ok.append(name)
    return ok


def record_single(cfg: RecordDemosConfig, seed: int | None = None, *, estimator_factory: Any = None
                  ) -> EpisodeRecord:
    """One attempt of cfg.task (task seed cfg.seed, or `seed`) stored in a new store at cfg.out WHATEVER its outcome
    (flagged by its success; `kinesoft demo` draws what happened), with its attempts log. In this process."""
    from kinesoft.data.demos import DemoSpec, DemoWriter
    from kinesoft.data.store import remove_store
    from kinesoft.io import to_jsonable

    seed = cfg.seed if seed is None else int(seed)
    out = Path(cfg.out)
    if out.exists():
        remove_store(out)
    rec = record_episode(cfg, seed, _load_estimator(cfg, estimator_factory), keep_failed=True)
    episode = None
    if rec.frames is not None:
        with DemoWriter(out, spec=DemoSpec.from_attrs(rec.spec_attrs)) as w:
            episode = w.write_episode(rec.frames, seed=seed, success=bool(rec.result.success))
    settings = json.loads(json.dumps(to_jsonable(recording_settings(cfg))))
    attempts_path(out).write_text(json.dumps({"settings": settings}) + "\n" + json.dumps(to_jsonable(
        _attempt_row(rec, episode))) + "\n")
    return rec


def _attempt_row(rec: EpisodeRecord, episode: int | None) -> dict[str, Any]:
    r = rec.result
    return {"seed": int(r.seed), "success": bool(r.success), "reason": r.reason, "frames": int(r.frames),
            "sim_time": float(r.sim_time), "wall_s": round(float(r.wall_s), 3), "episode": episode}


# ---------------------------------------------------------------------------------------------------------------
# Workers
# ---------------------------------------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _load_estimator(cfg: RecordDemosConfig, factory: Any) -> Any:
    """The recording's estimator, once per process; a calibration must have been fitted for it."""
    if factory is not None:
        est = factory()
    else:
        from kinesoft.tasks.base import TASK_FINGER_VARIANT
        from kinesoft.view.session import resolve_estimator

        est = resolve_estimator(cfg.estimator, TASK_FINGER_VARIANT)[0]
    if cfg.calibration is not None:
        _calibration(cfg).check_estimator(est)
    return est


def _init_worker(cores: Any, cfg: RecordDemosConfig, registries: dict[str, Any], factory: Any, record: Any) -> None:
    """A worker: Ctrl-C left to the parent, one core, one compute thread, the parent's task and demonstrator
    registrations for cfg.task, the estimator loaded once; it exits when the parent is killed."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_when_orphaned()
    _limit_threads_here()
    core = cores.get()
    if core is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {core})
        except OSError:
            pass
    _register(cfg.task, registries)
    _WORKER.update(cfg=cfg, estimator=_load_estimator(cfg, factory), record=record)


def _worker_episode(seed: int) -> EpisodeRecord:
    return _WORKER["record"](_WORKER["cfg"], seed, _WORKER["estimator"])


def _registries(task: str) -> dict[str, Any]:
    """What a worker must see of this process's registries for `task` (tests register stand-ins)."""
    from kinesoft.tasks import TASKS
    from kinesoft.tasks.demonstrator import DEMONSTRATORS

    return {"task": TASKS.get(task), "demonstrator": DEMONSTRATORS.get(task)}


def _register(task: str, reg: dict[str, Any]) -> None:
    from kinesoft.tasks import TASKS
    from kinesoft.tasks.demonstrator import DEMONSTRATORS

    if reg.get("task") is not None:
        TASKS[task] = reg["task"]
    if reg.get("demonstrator") is not None:
        DEMONSTRATORS[task] = reg["demonstrator"]


class _Episodes:
    """Runs attempts: in this process (jobs = 1) or in a pool of pinned, spawned workers."""

    def __init__(self, cfg: RecordDemosConfig, factory: Any, record: Any):
        self.cfg = cfg
        self.record = record
        self.pool = None
        self.pending: dict[int, Any] = {}
        self.ready: dict[int, EpisodeRecord] = {}
        if cfg.jobs == 1:
            self.estimator = _load_estimator(cfg, factory)
            return
        ctx = mp.get_context("spawn")
        try:
            cores = sorted(os.sched_getaffinity(0))
        except AttributeError:  # pragma: no cover - not Linux
            cores = []
        q = ctx.Queue()
        for i in range(cfg.jobs):
            q.put(cores[i % len(cores)] if cores else None)
        with one_thread_env():  # inherited by the spawned interpreters before they import numpy
            self.pool = ctx.Pool(cfg.jobs, initializer=_init_worker,
                                 initargs=(q, cfg, _registries(cfg.task), factory, record))
            self._workers = {p.name for p in mp.active_children() if "PoolWorker" in p.name}

    @property
    def capacity(self) -> int:
        return self.cfg.jobs

    def submit(self, seed: int) -> None:
        if self.pool is None:
            self.ready[seed] = self.record(self.cfg, seed, self.estimator)
        else:
            self.pending[seed] = self.pool.apply_async(_worker_episode, (seed,))

    def collect(self, block: bool) -> dict[int, EpisodeRecord]:
        """Finished attempts since the last call {seed: record}; block: wait for at least one (if any runs)."""
        while True:
            for s in [s for s, a in self.pending.items() if a.ready()]:
                a = self.pending.pop(s)
                try:
                    self.ready[s] = a.get()
                except Exception as e:
                    raise RuntimeError(f"recording {self.cfg.task} seed {s} failed in a worker: "
                                       f"{type(e).__name__}: {e}") from e
            if self.ready or not block or not self.pending:
                out, self.ready = self.ready, {}
                return out
            self._check_workers()
            time.sleep(0.05)

    def _check_workers(self) -> None:
        """A pool replaces a worker that died (killed, out of memory, a crash in native code) but loses its
        attempt, which would then never finish: a pool worker other than the ones it started with means one died."""
        if self.pool is None:
            return
        if any(p.name not in self._workers for p in mp.active_children() if "PoolWorker" in p.name):
            raise RuntimeError(f"a recording worker process died during {self.cfg.task} seeds "
                                   f"{sorted(self.pending)} (killed or crashed); finished episodes are kept, rerun "
                                   "the same command to resume")

    def close(self) -> None:
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()
            self.pool = None


# ---------------------------------------------------------------------------------------------------------------
# The attempts log and the summary
# ---------------------------------------------------------------------------------------------------------------


def read_attempts(path: Path, settings: dict[str, Any]) -> list[dict[str, Any]]:
    """Attempts logged by earlier runs (one JSON object per line after a settings header); [] when there is no log.
    ValueError when the log was written with other settings."""
    if not path.is_file():
        return []
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        return []
    try:
        head = json.loads(lines[0])
        rows = []
        for ln in lines[1:]:
            try:
                rows.append(json.loads(ln))
            except ValueError:  # a line cut short by a kill: that attempt is simply redone
                continue
    except ValueError as e:
        raise ValueError(f"{path}: not an attempts log ({e}); delete it or use --overwrite") from e
    diff = settings_differ(head.get("settings"), settings)
    if diff:
        raise ValueError(f"{path} logs a recording with other settings ({', '.join(diff)}); use --overwrite to "
                         "start over or another --out")
    return rows


def summarise_attempts(attempts: list[dict[str, Any]]) -> dict[str, Any]:
    """{attempts, successes, success_rate, failure_reasons {kind: count}, failures [{seed, reason}]} of logged
    attempts (rates as fractions)."""
    from kinesoft.tasks.rollout import failure_kind

    n = len(attempts)
    ok = sum(bool(a["success"]) for a in attempts)
    fails = [a for a in attempts if not a["success"]]
    return {"attempts": n, "successes": ok, "success_rate": ok / n if n else float("nan"),
            "failure_reasons": dict(Counter(failure_kind(a["reason"]) for a in fails).most_common()),
            "failures": [{"seed": a["seed"], "reason": a["reason"]} for a in fails]}


@dataclass
class RecordReport:
    """What run_record_demos did: the store, its stored episodes, the summary (see the module doc)."""

    out: Path
    stored: int
    summary: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------------------
# Run
# ---------------------------------------------------------------------------------------------------------------


def _check_store_settings(path: Path, settings: dict[str, Any]) -> set[int]:
    """Seeds of the complete, successful episodes of an existing store recorded with the same settings."""
    from kinesoft.data.demos import open_demos

    ds = open_demos(path)
    task = ds.attrs.get("task") or {}
    diff = settings_differ(task.get("record"), settings)
    if task.get("name") != settings["task"] or diff:
        raise ValueError(f"{path} holds demonstrations recorded with other settings ({', '.join(diff) or 'task'}); "
                         "use --overwrite to start over or another --out")
    return {int(s) for s, c, ok in zip(ds.episode_seed, ds.episode_complete, ds.episode_success, strict=True)
            if c and ok}


def run_record_demos(cfg: RecordDemosConfig, *, estimator_factory: Any = None, record_fn: Any = None
                     ) -> RecordReport:
    """Record (or resume recording) cfg.episodes successful demonstrations (see the module doc); prints the
    demonstrator's success rate and returns the report. KeyboardInterrupt propagates after everything finished is
    written.

    estimator_factory: a module-level callable returning the shape estimator, instead of cfg.estimator (tests pass
    a quick stand-in; it must be importable by the worker processes). record_fn: a module-level stand-in for
    `record_episode(cfg, seed, estimator) -> EpisodeRecord` (tests of the pool and the writer)."""
    from tqdm import tqdm

    from kinesoft.data.demos import DemoSpec, DemoWriter, _defer_sigint
    from kinesoft.data.store import remove_store
    from kinesoft.io import to_jsonable, write_atomic
    from kinesoft.tasks import make_task
    from kinesoft.tasks.demonstrator import demonstrator_class

    make_task(cfg.task)  # an unknown task: ValueError before any work
    try:
        demonstrator_class(cfg.task)
    except ImportError as e:
        raise ValueError(f"the scripted demonstrator of {cfg.task!r} cannot be imported ({e})") from e
    out = Path(cfg.out)
    log_path, json_path = attempts_path(out), summary_path(out)
    if cfg.overwrite:
        if out.exists():
            remove_store(out)
        log_path.unlink(missing_ok=True)
        json_path.unlink(missing_ok=True)
    settings = json.loads(json.dumps(to_jsonable(recording_settings(cfg))))
    stored = _check_store_settings(out, settings) if out.exists() else set()
    attempts = read_attempts(log_path, settings)
    failed = {int(a["seed"]) for a in attempts if not a["success"]}
    attempts = [a for a in attempts if not a["success"] or int(a["seed"]) in stored]  # successes lost: redone
    need = cfg.episodes - len(stored)
    budget = cfg.max_attempts if cfg.max_attempts is not None else 3 * max(need, 0) + 10
    t_start = time.perf_counter()
    run = {"attempts": 0, "successes": 0}
    interrupted = False
    writer: DemoWriter | None = None

    def log(rec: EpisodeRecord, episode: int | None) -> None:
        row = _attempt_row(rec, episode)
        if not log_path.exists() or log_path.stat().st_size == 0:
            log_path.parent.mkdir(parents=True, exist_ok=True)
            log_path.write_text(json.dumps({"settings": settings}) + "\n")
        with log_path.open("a") as fh:
            fh.write(json.dumps(to_jsonable(row)) + "\n")
        attempts.append(row)

    def commit(rec: EpisodeRecord) -> None:
        nonlocal writer
        run["attempts"] += 1
        r = rec.result
        with _defer_sigint():  # an episode is stored and logged whole, or not at all
            if not r.success:
                log(rec, None)
                return
            if len(stored) >= cfg.episodes:
                return  # finished by a worker after the target was reached: not needed, not logged
            if writer is None:
                writer = DemoWriter(out, spec=DemoSpec.from_attrs(rec.spec_attrs), drop_incomplete_tail=True,
                                    flush_seconds=math.inf)
            e = writer.write_episode(rec.frames, seed=int(r.seed), success=True)
            stored.add(int(r.seed))
            run["successes"] += 1
            log(rec, e)

    def seeds():
        s = cfg.seed
        while True:
            if s not in stored and s not in failed:
                yield s
            s += 1

    bar = tqdm(total=cfg.episodes, initial=min(len(stored), cfg.episodes), desc=f"record-demos {cfg.task}",
               unit="episode", disable=not cfg.progress)
    runner = None
    order: list[int] = []  # seeds submitted and not yet committed, in seed order
    done: dict[int, EpisodeRecord] = {}
    try:
        if need > 0:
            runner = _Episodes(cfg, estimator_factory, record_fn if record_fn is not None else record_episode)
            gen = seeds()
            submitted = 0
            while True:
                # keep every worker busy until enough are stored (at most jobs - 1 attempts are then not needed)
                while len(order) < runner.capacity and submitted < budget and len(stored) < cfg.episodes:
                    s = next(gen)
                    order.append(s)
                    submitted += 1
                    runner.submit(s)
                if not order:
                    break
                done.update(runner.collect(block=True))
                while order and order[0] in done:  # commit in seed order
                    s = order.pop(0)
                    commit(done.pop(s))
                    bar.n = min(len(stored), cfg.episodes)
                    bar.set_postfix(attempts=run["attempts"], ok=run["successes"])
                if len(stored) >= cfg.episodes:
                    break
    except (KeyboardInterrupt, RuntimeError) as e:  # Ctrl-C, or a worker that failed or died
        interrupted = isinstance(e, KeyboardInterrupt)
        if runner is not None:
            done.update(runner.collect(block=False))
            for s in sorted(done):  # finished episodes are kept, whatever their order
                commit(done.pop(s))
        raise
    finally:
        if runner is not None:
            runner.close()
        if writer is not None:
            writer.close()
        bar.close()
        summary = {"task": cfg.task, "out": str(out), "episodes_requested": cfg.episodes,
                   "stored": len(stored), "complete": len(stored) >= cfg.episodes, "interrupted": interrupted,
                   **summarise_attempts(attempts), "attempts_log": str(log_path),
                   "this_run": {**run, "wall_s": round(time.perf_counter() - t_start, 2),
                                "budget_exhausted": need > 0 and len(stored) < cfg.episodes and not interrupted},
                   "settings": settings}
        if out.exists():
            import zarr

            zarr.open_group(str(out), mode="r+").attrs.update({"record_demos": to_jsonable(summary)})
        write_atomic(json_path, json.dumps(to_jsonable(summary), indent=1) + "\n")
    rate = summary["success_rate"]
    fails = ", ".join(f"{k} x{v}" for k, v in summary["failure_reasons"].items())
    print(f"record-demos {cfg.task}: {len(stored)}/{cfg.episodes} episodes in {out}; demonstrator success "
          f"{summary['successes']}/{summary['attempts']}"
          + (f" = {100 * rate:.1f} %" if summary["attempts"] else "")
          + (f" (failures: {fails})" if fails else "") + f"; summary {json_path}", flush=True)
    if summary["this_run"]["budget_exhausted"]:
        print(f"record-demos: stopped after {run['attempts']} attempts (max_attempts); rerun to continue", flush=True)
    return RecordReport(out=out, stored=len(stored), summary=summary)
