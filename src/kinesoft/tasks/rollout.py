"""`kinesoft rollout`: a trained policy on a task in the virtual world, trial after trial, with a success table.

    kinesoft rollout --task lid_flick --ckpt runs/policy/lid_flick --trials 20 [--filmstrip] [--view]

Per trial i the task is randomised with the held-out seed `seed + i` (object pose and properties drawn from the
task's ranges; keep `seed` clear of the demonstrations' seeds), its bodies are put in a `World`, and the MOE hand
(`WorldHand`, the virtual hand's hidden gap), the wrist camera and the arm are built over it. The wrist starts
with the fingers pointing down, their tips `clearance` m above the scene's highest point, centred over it
(`start_wrist_pose`; demonstrations for a task must start the same way). The policy and its controller
(kinesoft -> ShapeController on the shape estimator, strain -> StrainTrackingController) see only the device
protocols; after every observation the task's detector judges the world's truth (evaluation code may) and the
trial stops on success, failure or the time limit. A device or world error inside a trial (the policy drove the
wrist out of the arm's workspace, a finger base into an object) fails that trial with the error as its reason.

Output: a table (one row per trial, success count with its 95 % Wilson interval, failure reasons counted),
`rollout.json` in `out` (rewritten after every trial, so an interrupted run keeps what it did, and the next run
with the same settings resumes after the trials already there; `--fresh` starts over), one filmstrip PNG
per trial with `--filmstrip` (side view of the true scene at a few instants), and with `--view` every frame in
the live browser view (viser: the estimated fingers coloured by strain, the policy's next target shape as a
wireframe, the camera cloud).

`--observe true` is the bench's upper bound: the kinesoft policy sees the world's true finger vertices (carried
onto the estimator's mesh) instead of the estimate; the no-camera ablation is a policy trained with
`--net.use-camera False`, which rolls out without the wrist camera.

The actuation directions the controller needs are fitted once per run on a plain virtual hand with the same
configuration (same hidden gap) and the same estimator; R0 comes from that fit, or from `--calibration`.
"""

from __future__ import annotations

import math
import re
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from kinesoft.control.directions import DirectionFitConfig

Z95 = 1.959963984540054
"""Two-sided 95 % standard-normal quantile."""


# ---------------------------------------------------------------------------------------------------------------
# Statistics and the table (pure)
# ---------------------------------------------------------------------------------------------------------------


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a binomial success rate, fractions in [0, 1]; (0, 1) for no trials.

    Chosen over the normal ("Wald") interval because it stays inside [0, 1] and keeps its coverage at the small
    counts and extreme rates of a 20-trial bench (0/20 and 20/20 included)."""
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes} of {trials}")
    if trials == 0:
        return 0.0, 1.0
    n, p = float(trials), successes / trials
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def failure_kind(reason: str) -> str:
    """The reason without its numbers, to count failures by kind: "timed out after 8.00 s (limit 8.00 s): lid at
    3 deg" -> "timed out"; "crushed: 2.31 N > 2.00 N" -> "crushed"; "error: CommandRangeError ..." -> "error"."""
    head = reason.split(":", 1)[0]
    return re.split(r"\s+(?:after\b|\d|\()", head, maxsplit=1)[0].strip() or reason


@dataclass
class TrialResult:
    """One trial. seed: the task's randomisation seed. success; reason: the detector's (or the error's) words.
    frames: policy frames run; sim_time_s: world time at the end, s; wall_s: s; inference_ms: mean ms per chunk;
    filmstrip: PNG path or None."""

    trial: int
    seed: int
    success: bool
    reason: str
    frames: int
    sim_time_s: float
    wall_s: float
    inference_ms: float
    filmstrip: str | None = None


def summarise(results: list[TrialResult]) -> dict[str, Any]:
    """{trials, successes, success_rate, wilson95 [lo, hi], failure_reasons {kind: count}} (rates as fractions)."""
    n = len(results)
    k = sum(r.success for r in results)
    lo, hi = wilson_interval(k, n)
    reasons = Counter(failure_kind(r.reason) for r in results if not r.success)
    return {"trials": n, "successes": k, "success_rate": (k / n) if n else float("nan"), "wilson95": [lo, hi],
            "failure_reasons": dict(reasons.most_common())}


def format_table(task: str, kind: str, results: list[TrialResult], summary: dict[str, Any]) -> str:
    """The success table as text (one row per trial, then the count, interval and failure reasons)."""
    rows = [f"rollout: {task}, {kind} policy, {summary['trials']} trial(s)",
            f"{'trial':>5} {'seed':>8} {'result':>7} {'frames':>6} {'sim s':>6} {'wall s':>7}  reason"]
    for r in results:
        rows.append(f"{r.trial:>5} {r.seed:>8} {'success' if r.success else 'fail':>7} {r.frames:>6} "
                    f"{r.sim_time_s:>6.2f} {r.wall_s:>7.1f}  {r.reason}")
    lo, hi = summary["wilson95"]
    rate = summary["success_rate"]
    rows.append(f"success {summary['successes']}/{summary['trials']} = "
                f"{100 * rate:.1f} % (95 % Wilson interval {100 * lo:.1f}-{100 * hi:.1f} %)")
    if summary["failure_reasons"]:
        rows.append("failures: " + ", ".join(f"{k} x{v}" for k, v in summary["failure_reasons"].items()))
    return "\n".join(rows)


# ---------------------------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class RolloutConfig:
    """Roll out a trained policy on a virtual task: success table with failure reasons, JSON, filmstrips."""

    task: str = "lid_flick"
    """Task name (`kinesoft tasks` lists them)."""
    ckpt: Path = Path("runs/policy/lid_flick")
    """Policy checkpoint directory (`kinesoft train-policy`), or "pretrained": the policy shipped for this task
    (kinesoft/assets/policy/<task>/)."""
    trials: int = 20
    """Trials, each on its own held-out seed."""
    seed: int = 100_000
    """Task seed of trial 0 (trial i uses seed + i); keep it clear of the demonstrations' seeds."""
    element_size: float | None = 8e-3
    """The world's finger mesh size [m] (8e-3: the coarse world mesh; None: the default mesh)."""
    estimator: str = "pretrained"
    """Shape estimator: "pretrained" (the shipped model of the task hand's finger, `TASK_FINGER_VARIANT`) or a
    checkpoint directory."""
    calibration: Path | None = None
    """Calibration JSON for the estimator (None: R0 measured at rest on the virtual hand, kappa = 1, phi = 0)."""
    time_limit: float | None = None
    """Override of the task's time limit [s] (None: the task's)."""
    world_dt: float = 0.01
    """World time step [s] (the controller's 100 Hz period, or a divisor of it)."""
    clearance: float = 0.01
    """Fingertips above the scene's highest point at the start [m]."""
    policy_seed: int = 0
    """DDIM noise stream of the policy (the same in every trial)."""
    observe: Literal["estimated", "true"] = "estimated"
    """The kinesoft policy's shape input: the estimate, or the true vertices on the estimator's mesh (an ablation:
    what estimation error costs). The controller always tracks on the estimate."""
    directions: DirectionFitConfig = field(default_factory=DirectionFitConfig)
    """How the actuation directions are fitted (once per run, on a virtual hand of the same configuration)."""
    loop_gain: float = 0.5
    """Controller gain as a fraction of the stable step (kinesoft.control.default_gain_for)."""
    servo_limit: float | None = None
    """A what-if of the hand: every servo's range |theta| <= servo_limit rad instead of the design's (None: the
    design's 1.5 rad, with which no MOE finger surface comes within 10 mm of the hand's axis: a 10 mm berry is out
    of the tendons' reach; 2.0 rad: 3-4 mm, 2.5 rad: 0.4-1.7 mm)."""
    out: Path = Path("runs/rollout")
    """Folder for rollout.json and the filmstrips."""
    filmstrip: bool = False
    """Write one PNG per trial (side view of the true scene at a few instants)."""
    filmstrip_panels: int = 6
    """Instants per filmstrip."""
    view: bool = False
    """Show every frame in the live browser view (needs viser: pip install 'kinesoft[view]')."""
    host: str = "127.0.0.1"
    """Live view host."""
    port: int = 8080
    """Live view port (0: any free port)."""
    progress: bool = True
    """Progress bar over trials (stderr)."""
    fresh: bool = False
    """Start over instead of resuming the trials already in out/rollout.json (a resume needs the same settings)."""

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"time_limit must be > 0 s, got {self.time_limit}")
        if self.filmstrip_panels < 1:
            raise ValueError(f"filmstrip_panels must be >= 1, got {self.filmstrip_panels}")


@dataclass
class RolloutReport:
    """What run_rollout did: results per trial, the summary (see `summarise`), the table text, the JSON path."""

    results: list[TrialResult]
    summary: dict[str, Any]
    table: str
    json_path: Path
    timings: dict[str, float]


# ---------------------------------------------------------------------------------------------------------------
# The scene
# ---------------------------------------------------------------------------------------------------------------

FINGERS_DOWN = np.diag([1.0, -1.0, -1.0])
"""Wrist rotation with the fingers pointing down at the table (as `kinesoft bench world`)."""


def start_wrist_pose(bodies: list, finger_points: np.ndarray, clearance: float = 0.01) -> np.ndarray:
    """The wrist pose [4, 4] (hand -> world, m) a trial starts from: fingers down, centred over the bodies, the
    lowest finger point `clearance` m above their highest vertex. finger_points: [P, 3] m rest finger points in
    the hand frame."""
    if bodies:
        v = np.vstack([b.vertices() for b in bodies])
        centre_xy, top = v[:, :2].mean(axis=0), float(v[:, 2].max())
    else:
        centre_xy, top = np.zeros(2), 0.0
    low = float((np.asarray(finger_points) @ FINGERS_DOWN.T)[:, 2].min())  # lowest finger point below the wrist
    pose = np.eye(4)
    pose[:3, :3] = FINGERS_DOWN
    pose[:3, 3] = (*centre_xy, top + clearance - low)
    return pose


def hand_rest_points(element_size: float | None) -> np.ndarray:
    """The task hand's rest finger vertices in the hand frame, [F * N, 3] m (nominal mounts; `task_hand`)."""
    from kinesoft.data.demos import mount_matrix
    from kinesoft.hand import mesh_finger
    from kinesoft.tasks.base import task_hand

    hd = task_hand()
    pts = []
    for design, mount in zip(hd.fingers, hd.mounts, strict=True):
        m = mount_matrix(mount)
        pts.append(mesh_finger(design, element_size=element_size).vertices @ m[:3, :3].T + m[:3, 3])
    return np.vstack(pts)


def hand_config(element_size: float | None, servo_limit: float | None = None) -> Any:
    """The virtual MOE hand a rollout runs (VirtualHandConfig of `task_hand()` at element_size m), its servo range
    widened or narrowed to |theta| <= servo_limit rad when given (None: the design's)."""
    from kinesoft.devices.virtual import VirtualHandConfig
    from kinesoft.tasks.base import task_hand

    cfg = VirtualHandConfig(hand=task_hand(), element_size=element_size)
    if servo_limit is None:
        return cfg
    if not (math.isfinite(servo_limit) and servo_limit > 0):
        raise ValueError(f"servo_limit must be > 0 rad, got {servo_limit!r}")
    fingers = tuple(replace(fd, servo_limit=float(servo_limit)) for fd in cfg.hand.fingers)
    return replace(cfg, hand=replace(cfg.hand, fingers=fingers))


def truth_to_estimator_mesh(element_size: float | None, estimator_rest: np.ndarray
                            ) -> Callable[[Any], np.ndarray]:
    """A map from the world's true finger vertices (F arrays [N_w, 3] m, finger frames, on the task hand's finger
    meshed at element_size) to the estimator's mesh ([F, N, 3] m): each estimator rest vertex is embedded
    (barycentric) in the world mesh's rest tets and moves with their interpolated displacement (exact for an affine
    displacement of a tet), so the rest maps to the estimator's rest exactly. Estimator vertices a little outside the
    coarser world mesh (its surface cuts corners) take the displacement at the nearest point of it (up to half an
    element away; the solid MOE estimator's mesh in the 8 mm world mesh: 0.23 mm mean, 2.5 mm worst)."""
    from kinesoft.hand import mesh_finger
    from kinesoft.tasks.base import task_hand

    mesh = mesh_finger(task_hand().fingers[0], element_size=element_size)
    tol = 0.5 * (element_size if element_size is not None else 4e-3)
    rest = np.asarray(estimator_rest, np.float64)
    tet, bary = mesh.locate(rest, tol=tol)
    corners = mesh.tets[tet]  # [N, 4] world-mesh vertex indices per estimator vertex
    rest_world = mesh.vertices

    def to_estimator(finger_vertices: Any) -> np.ndarray:
        v = [np.asarray(x, np.float64) for x in finger_vertices]
        if any(x.shape != mesh.vertices.shape for x in v):
            raise ValueError(f"true finger vertices must be {mesh.vertices.shape} (the world mesh at "
                             f"element_size={element_size}), got {[x.shape for x in v]}")
        return np.stack([rest + np.einsum("nj,njd->nd", bary, (x - rest_world)[corners]) for x in v])

    return to_estimator


def demo_truth_map(data: Path | str) -> Callable[[Any], np.ndarray] | None:
    """For training on a demonstration store's true vertices (the true-shape ablation): the map from one frame's
    truth/vertices ([F, N_w, 3] m on the world's finger mesh of the recording) to [F, N, 3] m on the mesh of the
    estimator that recorded data/vertices, the mesh the policy acts on and the rollout observes the truth on
    (`truth_to_estimator_mesh`). None when the store's two meshes have the same vertex count (nothing to map)."""
    from kinesoft.control.feedback import as_numpy
    from kinesoft.policy.dataset import DemoDataError, open_demo_store
    from kinesoft.tasks.base import TASK_FINGER_VARIANT
    from kinesoft.view.session import resolve_estimator

    store = open_demo_store(data)
    n_est, n_true = store.attrs.get("n_vertices"), store.attrs.get("n_truth_vertices")
    if n_est == n_true:
        return None
    settings = (store.attrs.get("task") or {}).get("record") or {}
    if "element_size" not in settings or "estimator" not in settings:
        raise DemoDataError(f"{data}: the store does not say which world mesh (element_size) and estimator "
                            "recorded it (attrs task.record), so its true vertices cannot be mapped")
    est, _ = resolve_estimator(str(settings["estimator"]), TASK_FINGER_VARIANT)
    rest = as_numpy(est.rest_vertices)
    if int(rest.shape[0]) != int(n_est):
        raise DemoDataError(f"{data}: recorded with {n_est} estimator vertices per finger, but estimator "
                            f"{settings['estimator']!r} has {rest.shape[0]} now")
    return truth_to_estimator_mesh(settings["element_size"], rest)


def _evaluator(task: Any) -> Callable[[Any], Any]:
    """task.evaluate(world), with the peak finger force carried over frames for tasks that judge it (berry)."""
    if not hasattr(task, "max_finger_force"):
        return task.evaluate
    peak = [0.0]

    def evaluate(world):
        peak[0] = max(peak[0], task.max_finger_force(world))
        return task.evaluate(world, peak_force=peak[0])

    return evaluate


# ---------------------------------------------------------------------------------------------------------------
# Run
# ---------------------------------------------------------------------------------------------------------------


def _estimator(cfg: RolloutConfig) -> tuple[Any, dict[str, Any]]:
    from kinesoft.tasks.base import TASK_FINGER_VARIANT
    from kinesoft.view.session import resolve_estimator

    return resolve_estimator(cfg.estimator, TASK_FINGER_VARIANT)


def run_rollout(cfg: RolloutConfig, *, estimator: Any = None) -> RolloutReport:
    """Run cfg.trials trials (see the module doc); prints the table and returns the report.

    estimator: a shape estimator object to use instead of cfg.estimator (tests pass a quick stand-in); it needs
    `rest_vertices` [N, 3] m and `predict_frame(strain [F, S]) -> [F, N, 3] m`."""
    from kinesoft.align import Calibration
    from kinesoft.control import SimulatedClock, fit_actuation_directions
    from kinesoft.devices.virtual import VirtualHand
    from kinesoft.io import to_jsonable, write_atomic
    from kinesoft.policy import Policy
    from kinesoft.policy.checkpoint import read_policy_meta
    from kinesoft.tasks import make_task

    make_task(cfg.task)  # unknown name: ValueError before any work
    if cfg.view:
        from kinesoft.view.live import require_viser

        require_viser()  # a missing viser fails now, with the install command, not after the direction fit
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if estimator is not None:
        est, est_info = estimator, {"kind": getattr(estimator, "kind", type(estimator).__name__)}
    else:
        est, est_info = _estimator(cfg)
    from kinesoft.control.feedback import as_numpy

    rest = as_numpy(est.rest_vertices)
    if str(cfg.ckpt) == "pretrained":
        from kinesoft.policy import pretrained_policy_dir

        cfg = replace(cfg, ckpt=pretrained_policy_dir(cfg.task))
    n_fingers, n_sensors = 3, 4  # the MOE hand's; the policy must match them (PolicyMismatchError otherwise)
    policy = Policy.load(cfg.ckpt, design_hash=getattr(est, "design_hash", None) or None,
                         n_vertices=int(rest.shape[0]), n_fingers=n_fingers, n_sensors=n_sensors)
    kind = policy.spec.kind
    if cfg.observe == "true" and kind != "kinesoft":
        raise ValueError(f"observe='true' feeds true vertices to a kinesoft policy; {cfg.ckpt} is a {kind} policy")
    meta = read_policy_meta(cfg.ckpt)
    demos = check_held_out(meta, cfg.task, range(cfg.seed, cfg.seed + cfg.trials))
    cal = Calibration.load(cfg.calibration) if cfg.calibration is not None else None
    json_path = cfg.out / "rollout.json"
    identity = run_identity(cfg, meta, est_info)
    results = [] if cfg.fresh else previous_trials(json_path, identity, cfg.trials)
    timings["load_s"] = time.perf_counter() - t0
    if len(results) < cfg.trials:
        # The first chunk traces the networks (seconds); a trial's mean inference time is the chunks' own without.
        timings["warmup_s"] = policy.eval().warm_up()

    # Directions once per run, on a plain virtual hand of the same configuration (same hidden gap, no objects).
    t0 = time.perf_counter()
    hand_cfg = hand_config(cfg.element_size, cfg.servo_limit)
    fit_hand = VirtualHand(hand_cfg)
    dirs = fit_actuation_directions(fit_hand, est, cal, config=cfg.directions,
                                    clock=SimulatedClock(fit_hand.step, fit_hand.time))
    fit_hand.close()
    sensor_model = cal.sensor_model() if cal is not None else _uncalibrated(dirs.report["r0"])
    timings["directions_s"] = time.perf_counter() - t0

    view = _open_view(cfg, est) if cfg.view else None
    finger_points = hand_rest_points(cfg.element_size)
    cfg.out.mkdir(parents=True, exist_ok=True)
    header = {"format": "kinesoft-rollout", "format_version": 1, "task": cfg.task, "policy": {
        "kind": kind, "checkpoint": str(cfg.ckpt), "spec": meta.get("spec"), "demonstrations": demos},
        "estimator": est_info, "config": to_jsonable(asdict(cfg)), "calibrated": cal is not None,
        "identity": identity, "resumed_trials": len(results)}
    from tqdm import tqdm

    try:
        for i in tqdm(range(len(results), cfg.trials), desc=f"rollout {cfg.task}", unit="trial",
                      disable=not cfg.progress, initial=len(results), total=cfg.trials):
            res = _trial(cfg, i, policy, est, dirs, sensor_model, hand_cfg, finger_points, view)
            results.append(res)
            summary = summarise(results)
            write_atomic(json_path, _json({**header, "trials": [asdict(r) for r in results], "summary": summary,
                                           "timings": timings, "complete": len(results) == cfg.trials}))
    finally:
        if view is not None:
            view.close()
    summary = summarise(results)
    table = format_table(cfg.task, kind, results, summary)
    print(table, flush=True)
    print(f"results: {json_path}", flush=True)
    return RolloutReport(results=results, summary=summary, table=table, json_path=json_path, timings=timings)


def check_held_out(meta: dict[str, Any], task: str, seeds: Any) -> dict[str, Any] | None:
    """The policy's demonstrations, checked against this rollout: ValueError when any rollout seed is one a
    demonstration was recorded on (not held out), PolicyMismatchError when they show another registered task.
    Returns {path, task, seeds} of the store named in the checkpoint, or None when it is not on this machine
    (then nothing can be checked)."""
    from kinesoft.data.demos import open_demos
    from kinesoft.data.store import DatasetError
    from kinesoft.policy import PolicyMismatchError
    from kinesoft.tasks import TASKS

    path = (meta.get("training") or {}).get("data")
    if not path or not Path(path).exists():
        return None
    try:
        ds = open_demos(path)
    except DatasetError:
        return None
    shown = (ds.attrs.get("task") or {}).get("name")
    if shown in TASKS and shown != task:
        raise PolicyMismatchError(f"the policy was trained on demonstrations of task {shown!r} ({path}), not "
                                  f"{task!r}; train one on this task's demonstrations")
    demo_seeds = {int(x) for x in np.asarray(ds.episode_seed) if int(x) >= 0}
    clash = sorted(demo_seeds.intersection(int(x) for x in seeds))
    if clash:
        raise ValueError(f"rollout seeds {clash[:5]}{'...' if len(clash) > 5 else ''} were demonstration seeds of "
                         f"{path}: not held out; choose --seed outside {min(demo_seeds)}..{max(demo_seeds)}")
    return {"path": str(path), "task": shown, "seeds": sorted(demo_seeds)}


RESULT_KEYS = ("task", "seed", "element_size", "estimator", "calibration", "time_limit", "world_dt", "clearance",
               "policy_seed", "observe", "directions", "loop_gain")
"""The settings a trial's result depends on (with the policy's weights and the estimator): a rollout resumes only
onto results made with the same ones."""


def run_identity(cfg: RolloutConfig, meta: dict[str, Any], est_info: dict[str, Any]) -> dict[str, Any]:
    """What a trial's result depends on: RESULT_KEYS of cfg, the policy weights' sha256, the estimator."""
    import json

    from kinesoft.io import to_jsonable

    c = asdict(cfg)
    ident = {**{k: c[k] for k in RESULT_KEYS}, "policy_weights_sha256": meta.get("weights_sha256"),
             "estimator_info": est_info}
    if cfg.servo_limit is not None:  # only when set, so results made before the option resume as they were
        ident["servo_limit"] = cfg.servo_limit
    if cfg.observe == "true":  # the controller tracks on the truth as well (before: on the estimate), not resumable
        ident["controller_observes"] = "true"
    return json.loads(json.dumps(to_jsonable(ident)))  # as it reads back from the file (tuples -> lists)


def previous_trials(path: Path, identity: dict[str, Any], trials: int) -> list[TrialResult]:
    """The first `trials` results of an earlier run in `path` made with the same identity (resume); [] when there is
    none. ValueError naming the differing settings when the file is another run's (use --fresh or another --out)."""
    import json

    if not path.is_file():
        return []
    try:
        old = json.loads(path.read_text())
        prev, rows = old["identity"], old["trials"]
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a readable rollout result ({e}); use --fresh or another --out") from e
    if prev != identity:
        diff = sorted(k for k in set(prev) | set(identity) if prev.get(k) != identity.get(k))
        raise ValueError(f"{path} holds a rollout with other settings ({', '.join(diff)}); use --fresh to start "
                         "over or another --out")
    return [TrialResult(**r) for r in rows[:trials]]


def _json(obj: Any) -> str:
    import json

    from kinesoft.io import to_jsonable

    return json.dumps(to_jsonable(obj), indent=1) + "\n"


def _uncalibrated(r0: Any):
    from kinesoft.sensing import SensorModel

    return SensorModel.uncalibrated(np.asarray(r0, dtype=np.float64))


def _controller(kind: str, dirs: Any, limits: Any, est: Any, sensor_model: Any, loop_gain: float):
    from kinesoft.control import (
        ShapeController,
        ShapeControllerConfig,
        StrainControllerConfig,
        StrainTrackingController,
        default_gain_for,
        default_strain_gain_for,
    )

    if kind == "kinesoft":
        return ShapeController(dirs, limits, ShapeControllerConfig(k_p=default_gain_for(dirs, loop_gain)),
                               estimator=est, sensor_model=sensor_model)
    return StrainTrackingController(dirs.strain_jacobian, limits,
                                    StrainControllerConfig(k_s=default_strain_gain_for(dirs.strain_jacobian,
                                                                                       loop_gain)),
                                    sensor_model=sensor_model)


def _trial(cfg: RolloutConfig, i: int, policy: Any, est: Any, dirs: Any, sensor_model: Any, hand_cfg: Any,
           finger_points: np.ndarray, view: Any) -> TrialResult:
    from kinesoft.devices.virtual_world import WorldHand
    from kinesoft.tasks import make_task
    from kinesoft.world import WorldConfig

    seed = cfg.seed + i
    task = make_task(cfg.task, seed)
    if cfg.time_limit is not None:
        task = replace(task, time_limit=cfg.time_limit)
    bodies = task.bodies()
    hand = WorldHand(hand_cfg, WorldConfig(dt=cfg.world_dt), bodies=bodies,
                     wrist=start_wrist_pose(bodies, finger_points, cfg.clearance))
    try:
        return _run_trial(cfg, i, seed, task, policy, hand, est, dirs, sensor_model, view)
    finally:  # whatever ends the trial (Ctrl-C included), the hand's world is released
        hand.close()


def _run_trial(cfg: RolloutConfig, i: int, seed: int, task: Any, policy: Any, hand: Any, est: Any, dirs: Any,
               sensor_model: Any, view: Any) -> TrialResult:
    from kinesoft.control import SimulatedClock
    from kinesoft.devices.protocols import CommandRangeError, DeviceError
    from kinesoft.devices.virtual_world import WorldArm, WristCamera
    from kinesoft.policy import RunnerConfig, rollout
    from kinesoft.tasks.base import timed_out
    from kinesoft.world.world import WorldError

    world = hand._world_for_evaluation()  # evaluation only: the detector and the filmstrip read it
    arm = WorldArm(hand)
    camera = WristCamera(hand) if policy.config.use_camera else None
    clock = SimulatedClock(hand.step, hand.time)
    ctl = _controller(policy.spec.kind, dirs, hand.servo_limits, est, sensor_model, cfg.loop_gain)
    evaluate = _evaluator(task)
    # Observations at t = 0, 1/rate, ..., the time limit: the last one is judged at the limit (the detectors allow
    # for the world's clock, a sum of steps, landing a rounding error short of it; the wrap below is the fallback).
    frames = int(math.ceil(task.time_limit * policy.spec.frame_rate_hz - 1e-6)) + 1
    outcome: list[Any] = [None]
    shots: list[tuple[float, np.ndarray]] = []
    seen: dict[str, Any] = {"observed": 0, "runner": None}  # what is left to report when a trial ends in an error

    def on_frame(k: int, obs: Any, runner: Any) -> bool:
        seen["observed"], seen["runner"] = k + 1, runner
        out = evaluate(world)
        if not out.done and k == frames - 1:
            out = timed_out(world.time, task.time_limit, out.reason)
        outcome[0] = out
        if cfg.filmstrip:
            shots.append((world.time, world.scene()[0].copy()))
        if view is not None:
            _show(view, obs, runner, sensor_model, est, hand, f"trial {i} (seed {seed}): {out.reason}")
        return bool(out.done)

    t0 = time.perf_counter()
    observe = None
    if cfg.observe == "true":  # the ablation: evaluation-only truth in place of the estimate
        from kinesoft.control.feedback import as_numpy

        to_est = truth_to_estimator_mesh(cfg.element_size, as_numpy(est.rest_vertices))
        fingers = range(hand.n_fingers)
        observe = lambda _r: to_est([world.finger_vertices(f) for f in fingers])  # noqa: E731
        # The shape controller measures the truth too. Tracking the policy's true-shape targets on the estimate
        # turned the estimate's error into a control error at every step (the lid policy, as good as KineSoft's
        # open loop, opened 0 of 2 lids that way): perfect estimation means perfect everywhere.
        ctl.measure = observe
    log = None
    try:
        log = rollout(policy, hand, ctl, arm=arm, camera=camera, clock=clock, frames=frames, on_frame=on_frame,
                      config=RunnerConfig(seed=cfg.policy_seed), observe=observe)
        out = outcome[0]
        success, reason = bool(out.done and out.success), out.reason  # the last observation always decides
    except (WorldError, DeviceError, CommandRangeError) as e:  # the policy drove the scene where it cannot go
        success, reason = False, f"error: {type(e).__name__}: {e}"
    wall = time.perf_counter() - t0
    film = None
    if cfg.filmstrip and shots:
        _, faces, owner = world.scene()
        film = str(write_filmstrip(cfg.out / f"trial{i:03d}_seed{seed}.png", shots, faces, owner,
                                   world.component_names(), panels=cfg.filmstrip_panels,
                                   title=f"{cfg.task} seed {seed}: {'success' if success else 'fail'}: {reason}"))
    runner = seen["runner"]
    inf = np.asarray(runner.inference_s if runner is not None and runner.inference_s else [np.nan])
    frames_run = log.frames if log is not None else max(0, seen["observed"] - 1)  # the frame that failed: not run
    return TrialResult(trial=i, seed=seed, success=success, reason=reason, frames=int(frames_run),
                       sim_time_s=float(world.time), wall_s=wall, inference_ms=float(1e3 * np.mean(inf)),
                       filmstrip=film)


# ---------------------------------------------------------------------------------------------------------------
# Filmstrip and live view
# ---------------------------------------------------------------------------------------------------------------


def write_filmstrip(path: Path, shots: list[tuple[float, np.ndarray]], faces: np.ndarray, owner: np.ndarray,
                    names: list[str], *, title: str = "", panels: int = 6) -> Path:
    """A PNG of `panels` instants, evenly spaced over shots [(time s, scene vertices [V, 3] m world)]: the scene's
    triangles seen from the side (world x-z, painter's order along +y), fingers blue, objects orange, table
    grey. faces [K, 3], owner [K] component index into names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    idx = np.unique(np.linspace(0, len(shots) - 1, min(panels, len(shots))).round().astype(int))
    is_table = np.array([names[o] == "table" for o in owner])
    is_finger = np.array([names[o].startswith("finger") for o in owner])
    colour = np.where(is_finger[:, None], [[0.3, 0.55, 0.9]], np.where(is_table[:, None], [[0.8, 0.8, 0.8]],
                                                                       [[0.95, 0.55, 0.2]]))
    # Limits from the hand and the objects over all shown instants (the table is much wider than the scene).
    keep = np.unique(faces[~is_table])
    allx = np.vstack([shots[j][1][keep] for j in idx])
    lo, hi = allx.min(axis=0) - 0.01, allx.max(axis=0) + 0.01
    fig, axes = plt.subplots(1, len(idx), figsize=(2.4 * len(idx), 3.2), squeeze=False)
    for ax, j in zip(axes[0], idx, strict=True):
        t, x = shots[j]
        tri = x[faces]  # [K, 3, 3]
        order = np.argsort(-tri[:, :, 1].mean(axis=1))  # far (large y) first
        ax.add_collection(PolyCollection(tri[order][:, :, [0, 2]], facecolors=colour[order], edgecolors="none"))
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(min(lo[2], -0.002), hi[2])
        ax.set_aspect("equal")
        ax.set_title(f"t = {t:.1f} s", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title[:110], fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _open_view(cfg: RolloutConfig, est: Any):
    from kinesoft.control.feedback import as_numpy
    from kinesoft.data.demos import mount_matrix
    from kinesoft.tasks.base import task_hand
    from kinesoft.view.live import LiveView

    faces = getattr(est, "surface_faces", None)
    if faces is None:
        raise ValueError(f"--view needs an estimator with surface_faces to draw; {type(est).__name__} has none")
    hd = task_hand()
    view = LiveView(as_numpy(faces).astype(np.int64), np.stack([mount_matrix(m) for m in hd.mounts]),
                    rest_vertices=as_numpy(est.rest_vertices), sensor_paths_rest=hd.fingers[0].sensors,
                    host=cfg.host, port=cfg.port, title="kinesoft rollout", recording_controls=False)
    print(f"rollout view: {view.url}", flush=True)
    return view


def _show(view: Any, obs: Any, runner: Any, sensor_model: Any, est: Any, hand: Any, note: str) -> None:
    """One frame to the live view: estimated fingers (the kinesoft policy's observation, or the estimator on the
    strains for the strain policy), strain colours, the next target shape (kinesoft policy), the cloud."""
    from kinesoft.control.feedback import estimate_frame
    from kinesoft.view.live import ViewStatus

    r, _ = hand.read_resistance()
    strain = sensor_model.strain(r)
    if runner.policy.spec.kind == "kinesoft":
        verts = obs.measurement
        target = runner.queue[0][0] if runner.queue else None
    else:
        verts = estimate_frame(est, np.nan_to_num(strain), 1.0)  # the controller holds the servos
        target = None
    view.update(verts, strain=strain, points=obs.points, targets=target,
                status=ViewStatus(time_s=obs.t, servo_angles=runner.controller.command, servo_released=False,
                                  note=note))
