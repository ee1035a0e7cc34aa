"""`kinesoft teach`: record kinesthetic demonstrations (format "kinesoft-demos") with workspace feedback.

While a person bends the fingers (servos released), every frame's estimated shape is compared with the shapes the
tendons can reach (`kinesoft.control.reachability`, a servo grid precomputed on the simulator for the estimator's
mesh): per finger the distance, a green / amber / red colour in the live view (`--view`), and a warning when a
finger turns red, so the demonstrator can ease off or steer back before teaching a shape the hand cannot produce.

On the virtual hand (the default) a scripted `VirtualTeacher` stands in for the person: fingertip-pad pushes in
press-hold-release gestures from varied directions, with a drag along the finger, like
`kinesoft.devices.virtual.kinesthetic_loads`. With feedback on it reacts as a person would: a red finger makes it
press more softly and stop dragging; back in green it returns to its plan. On a real hand the recording buttons
of the view start, stop and discard episodes.

`--floor-frames K` (virtual hand) measures afterwards, on K frames per episode, the reachability floor of the
taught shapes: the smallest mean vertex distance any servo command reaches on the hand's true simulator
(`kinesoft.control.bench.reachable_floor`, the control bench's floor). Taught with feedback on vs off with the same
seeds, it says how much the feedback helps. Measured (virtual MOE hand on the estimator's mesh,
uncalibrated, no camera, 6 episodes x 3 s, seeds 100-105, 2 floor frames per episode and finger, thresholds
1 / 2 mm; shared 2-core machine): floor 2.51 mm with feedback off, 1.69 mm with it on (-33 %; per episode -0.05 to
-2.31 mm), while the taught shapes' mean deformation from rest fell from 7.96 to 5.93 mm (-26 %; floor per mm of
deformation 0.31 -> 0.28): the teacher avoids the unreachable part mostly by pressing more softly. Red
finger-frames: 21 % off, 5 % on (seeds 102-105). On the coarse 8 mm virtual hand (6 episodes, thresholds
2 / 4 mm) red was hit in 0.2 % of finger-frames and the floor moved by 0.2 %.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Annotated, Any

import numpy as np
from tyro.conf import OmitArgPrefixes

from kinesoft.control.reachability import ReachableSet, ReachThresholds
from kinesoft.view.session import SessionSpec


@dataclass
class TeacherConfig:
    """The scripted virtual teacher: per episode and finger `gestures` press-hold-release pushes with a fingertip
    pad, servos released."""

    duration: float = 3.0
    """Episode length [s] (hand time)."""
    gestures: int = 2
    """Push gestures per finger and episode."""
    push_force: tuple[float, float] = (0.8, 1.6)
    """Peak push force range [N] (a firm press: 1 N at the tip bends the MOE finger ~12 mm, ~4 mm of it beyond
    what the tendons reach)."""
    push_heights: tuple[float, float] = (0.06, 0.105)
    """Push height range along the finger [m]."""
    drag: tuple[float, float] = (0.0, 0.4)
    """Tangential drag toward the finger base [N] (a fingertip sliding as it presses)."""
    pad_radius: float = 0.012
    """Fingertip pad radius [m]."""
    ease: float = 0.7
    """Feedback: a red finger's force is multiplied by this each frame (and its drag dropped)."""
    recover: float = 0.1
    """Feedback: a green finger's force returns toward the plan by this fraction per frame."""
    min_gain: float = 0.2
    """Feedback: the softest the teacher presses, as a fraction of the plan."""


class VirtualTeacher:
    """A demonstrator for the virtual hand (uses its virtual-only `apply_load`); see the module doc."""

    def __init__(self, hand: Any, cfg: TeacherConfig | None = None, seed: int = 0):
        self.hand = hand
        self.cfg = cfg if cfg is not None else TeacherConfig()
        self.start(seed)

    def start(self, seed: int) -> None:
        """Plan a new episode from `seed` (the same seed gives the same plan)."""
        c = self.cfg
        rng = np.random.default_rng([seed, 0x7EAC])
        f_count, g = self.hand.n_fingers, max(1, c.gestures)
        self.plan = [[(rng.uniform(0, 2 * math.pi), rng.uniform(-0.4, 0.4), rng.uniform(*c.push_heights),
                       rng.uniform(*c.push_force), rng.uniform(*c.drag)) for _ in range(g)] for _ in range(f_count)]
        self.gain = np.ones(f_count)
        self.drag_on = np.ones(f_count, dtype=bool)
        self.eased_frames = 0

    def loads(self, t: float):
        """The LoadFrame at episode time t [s]: pushes per finger, servos released."""
        from kinesoft.control.track import gesture_envelope
        from kinesoft.devices.virtual import LoadFrame, surface_push

        c = self.cfg
        g = len(self.plan[0])
        span = c.duration / g
        k = min(int(t // span), g - 1)
        p = (t - k * span) / span
        env = float(gesture_envelope(p))
        pushes = []
        for f in range(self.hand.n_fingers):
            az, drift, height, force, drag = self.plan[f][k]
            if env <= 1e-3:
                pushes.append(())
                continue
            rest, surf = self.hand._rest_geometry(f)  # nominal geometry: what a person sees
            scale = env * self.gain[f]
            pushes.append((surface_push(rest, surf, az + drift * (p - 0.5), height, force * scale, c.pad_radius,
                                        tangential=drag * scale * float(self.drag_on[f])),))
        return LoadFrame(pushes=tuple(pushes), servo_angles=None)

    def apply(self, t: float) -> None:
        self.hand.apply_load(self.loads(t))

    def react(self, level: np.ndarray) -> None:
        """Feedback per finger (0 green, 1 amber, 2 red, -1 unknown): ease off and stop dragging on red, hold on
        amber, return to the plan on green."""
        c = self.cfg
        for f, lv in enumerate(np.asarray(level)):
            if lv == 2:
                self.gain[f] = max(c.min_gain, self.gain[f] * c.ease)
                self.drag_on[f] = False
                self.eased_frames += 1
            elif lv == 0:
                self.gain[f] = min(1.0, self.gain[f] + c.recover * (1.0 - self.gain[f]) + 1e-12)
                if self.gain[f] > 0.95:
                    self.drag_on[f] = True


@dataclass
class TeachConfig:
    """Record kinesthetic demonstrations with the live view and workspace feedback (virtual hand by default)."""

    out: Path = Path("data/teach.zarr")
    """Demonstration store (kinesoft-demos zarr); an existing one is appended to (resumed by episode seed)."""
    episodes: int = 5
    """Episodes to record."""
    session: Annotated[SessionSpec, OmitArgPrefixes] = field(default_factory=SessionSpec)
    """Hand, estimator, calibration, rates (flags without a prefix: --config hand.toml, --estimator, ...)."""
    feedback: bool = True
    """Workspace feedback: finger colours, warnings, and (virtual teacher) the reaction to them."""
    view: bool = False
    """Serve the live view (viser) while teaching."""
    host: str = "127.0.0.1"
    port: int = 8080
    seed: int = 0
    """Episode e gets task seed seed + e (the virtual teacher's plan)."""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    thresholds: ReachThresholds = field(default_factory=ReachThresholds)
    """Feedback colour thresholds (green below green_m, red from red_m) [m]."""
    max_duration: float = 60.0
    """Real hand: an episode ends at Stop or after this many seconds."""
    truth: bool = True
    """Virtual hand: also store the simulator's true vertices (truth/vertices, evaluation only)."""
    floor_frames: int = 0
    """Virtual hand: afterwards, measure the reachability floor on this many frames per episode (0: skip;
    ~10 s per frame on the default mesh)."""
    overwrite: bool = False
    flush_seconds: float = 2.0
    progress: bool = True


@dataclass
class TeachReport:
    """What run_teach did: the store, the episodes written now, incomplete ones found, feedback statistics
    (fraction of finger-frames per level, mean estimated distance mm) and the floor (or None)."""

    path: Path
    episodes: list[int]
    incomplete: list[int]
    levels: dict[str, float]
    distance_mm_mean: float
    floor: dict[str, Any] | None
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["path"] = str(self.path)
        return d


def reachable_for(estimator: Any, spec: str, cache: Path = Path("runs/reachable"),
                  thresholds: ReachThresholds | None = None) -> ReachableSet:
    """The reachable set of an estimator: the shipped one for "pretrained", else built on first use (minutes) and
    cached under `cache`/<weights hash>/."""
    from kinesoft.control.reachability import pretrained_reach_dir

    thresholds = thresholds if thresholds is not None else ReachThresholds()
    if spec == "pretrained" and (pretrained_reach_dir("moe") / "reachable.json").is_file():
        reach = ReachableSet.pretrained("moe", thresholds)
    else:
        from kinesoft.align.calibration import estimator_ref
        from kinesoft.data.reachable import ReachableConfig, run_reachable

        key = (estimator_ref(estimator).get("weights_sha256") or "unknown")[:16]
        folder = cache / key
        if not (folder / "reachable.json").is_file():
            print(f"building the reachable set for estimator {spec!r} into {folder} (once; a few minutes)", flush=True)
            run_reachable(ReachableConfig(out=folder, estimator=spec))
        reach = ReachableSet.load(folder, thresholds)
    reach.check_estimator(estimator)
    return reach


def _spec_for(session: Any, cfg: TeachConfig, n_truth: int | None):
    from kinesoft.data.demos import DATA_KEYS, DemoSpec
    from kinesoft.hand import HandDesign

    keys = [k for k in DATA_KEYS if k != "points" or session.camera is not None]
    if n_truth is not None:
        keys.append("truth/vertices")
    task = {"name": "kinesthetic-teaching", "feedback": cfg.feedback,
            "teacher": asdict(cfg.teacher) if session.virtual else "person",
            "thresholds_m": asdict(cfg.thresholds)}
    return DemoSpec.for_estimator(session.estimator, hand=HandDesign.moe(), keys=tuple(keys),
                                  frame_rate_hz=session.spec.frame_rate_hz, daq_rate_hz=session.daq_rate_hz,
                                  points_per_frame=session.spec.points_per_frame, n_truth_vertices=n_truth,
                                  task=task, created_by="kinesoft teach")


def _frame_dict(fr: Any, spec: Any, truth: np.ndarray | None, released: bool, servo: np.ndarray | None):
    f, j = spec.n_fingers, spec.n_servos
    d = {"timestamp": fr.timestamp, "resistance": fr.resistance, "resistance_daq": fr.resistance_daq,
         "strain": fr.strain, "vertices": fr.vertices,
         "servo_angles": np.full((f, j), np.nan) if released or servo is None else servo,
         "servo_released": released, "wrist_pose": fr.wrist_pose}
    if "points" in spec.keys:
        d["points"] = fr.points
    if truth is not None:
        d["truth/vertices"] = truth
    return d


def run_teach(cfg: TeachConfig, on_frame: Callable[[int, int], None] | None = None) -> TeachReport:
    """Teach cfg.episodes episodes into cfg.out (see module doc). on_frame(episode, frame) is called after each
    frame is buffered (a hook for tests and GUIs; an exception it raises ends the run like Ctrl-C would).
    KeyboardInterrupt propagates after the open episode is written, flagged incomplete."""
    from tqdm import tqdm

    from kinesoft.control.track import single_thread
    from kinesoft.data.demos import DemoWriter, open_demos
    from kinesoft.devices.virtual import LoadFrame
    from kinesoft.view.live import ViewStatus
    from kinesoft.view.session import make_view, open_session

    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    t_wall = time.perf_counter()
    written: list[int] = []
    counts = np.zeros(4)  # finger-frames per level: green, amber, red, unknown
    dist_sum, dist_n = 0.0, 0
    view = None
    with single_thread(), open_session(cfg.session) as s:
        if not s.virtual and not cfg.view:
            raise ValueError("teaching on a real hand needs --view (its buttons start and stop the episodes)")
        reach = reachable_for(s.estimator, cfg.session.estimator, thresholds=cfg.thresholds)
        truth0 = s.truth_vertices() if (s.virtual and cfg.truth) else None
        spec = _spec_for(s, cfg, None if truth0 is None else truth0.shape[1])
        if cfg.view:
            view = make_view(s, host=cfg.host, port=cfg.port, colour_by="reach" if cfg.feedback else "strain",
                             title="kinesoft teach")
            print(f"kinesoft teach: live view at {view.url}", flush=True)
        teacher = VirtualTeacher(s.hand, cfg.teacher, seed=cfg.seed) if s.virtual else None
        n_frames = max(1, int(round(cfg.teacher.duration * spec.frame_rate_hz)))
        try:
            with DemoWriter(cfg.out, spec=spec, overwrite=cfg.overwrite, flush_seconds=cfg.flush_seconds) as w:
                if w.reopened_incomplete:
                    print(f"note: {cfg.out} holds incomplete episode(s) {w.reopened_incomplete} from an interrupted "
                          "run (kept, flagged; new episodes are appended)", flush=True)
                done = open_demos(cfg.out).complete_seeds()
                bar = tqdm(range(cfg.episodes), desc="teach", unit="episode", disable=not cfg.progress)
                for e in bar:
                    seed = cfg.seed + e
                    if seed in done:
                        continue  # resumed: this episode is already in the store
                    while True:  # repeats an episode the demonstrator discards
                        outcome = _episode(s, w, spec, view, teacher, reach, cfg, seed, n_frames, e, on_frame, bar,
                                           LoadFrame, ViewStatus)
                        counts += outcome["counts"]
                        dist_sum += outcome["dist_sum"]
                        dist_n += outcome["dist_n"]
                        if outcome["kept"]:
                            written.append(outcome["index"])
                            break
            floor = None
            if cfg.floor_frames > 0 and s.virtual and written:
                floor = teach_floor(s.hand, cfg.out, written, cfg.floor_frames, progress=cfg.progress)
        finally:
            if view is not None:
                view.close()
    ds = open_demos(cfg.out)
    total = max(1.0, counts.sum())
    levels = {name: float(c / total) for name, c in zip(("green", "amber", "red", "unknown"), counts, strict=True)}
    return TeachReport(path=Path(cfg.out), episodes=written, incomplete=ds.incomplete_episodes(), levels=levels,
                       distance_mm_mean=1e3 * dist_sum / max(1, dist_n), floor=floor,
                       wall_s=time.perf_counter() - t_wall)


def _episode(s, w, spec, view, teacher, reach, cfg, seed, n_frames, e, on_frame, bar, LoadFrame, ViewStatus):
    """Record one episode; returns {"kept", "index", "counts", "dist_sum", "dist_n"}."""
    counts = np.zeros(4)
    dist_sum, dist_n = 0.0, 0
    f_count = s.hand.n_fingers
    if teacher is not None:
        teacher.start(seed)
        # start from rest: nothing pressing, servos released, the finger settled
        s.hand.apply_load(LoadFrame(pushes=tuple(() for _ in range(f_count)), servo_angles=None))
        s.clock.wait_until(s.clock.now() + 0.3)
    else:
        _wait_for_start(s, view, ViewStatus, e)
    s.hand.release_servos()
    w.begin_episode(seed=seed)
    was_red = np.zeros(f_count, dtype=bool)
    i = 0
    t_start, w_start = s.clock.now(), time.perf_counter()
    while True:
        if teacher is not None:
            if i >= n_frames:
                break
            teacher.apply(i / spec.frame_rate_hz)
        elif s.clock.now() - t_start > cfg.max_duration:
            break
        fr = s.read_frame()
        r = reach.assess(fr.vertices)
        lv = r.level
        counts += np.bincount(np.where(lv < 0, 3, lv), minlength=4)
        ok = np.isfinite(r.distance)
        dist_sum += float(r.distance[ok].sum())
        dist_n += int(ok.sum())
        if cfg.feedback:
            red = lv == 2
            if np.any(red & ~was_red):
                msg = ", ".join(f"finger {f} {1e3 * r.distance[f]:.1f} mm" for f in np.flatnonzero(red & ~was_red))
                bar.write(f"warning: outside the tendon-reachable shapes ({msg}); ease off / steer back")
                if view is not None:
                    view.notify("Out of reach", msg)
            was_red = red
            if teacher is not None:
                teacher.react(lv)
        truth = s.truth_vertices() if "truth/vertices" in spec.keys else None
        w.append(_frame_dict(fr, spec, truth, released=True, servo=None))
        i += 1
        if view is not None:
            view.update(fr.vertices, strain=fr.strain, points=fr.points,
                        status=ViewStatus(time_s=fr.timestamp, sensor_bad=np.isnan(fr.strain), reach=r if
                                          cfg.feedback else None,
                                          recording=f"episode {w.n_episodes} (seed {seed}): {w.episode_frames} "
                                                    "frames"))
            if teacher is not None:  # a person watching sees the virtual hand at real speed
                time.sleep(max(0.0, (s.clock.now() - t_start) - (time.perf_counter() - w_start)))
            ev = view.events()
            if "discard" in ev:
                w.discard_episode()
                bar.write(f"episode seed {seed} discarded; recording it again")
                return {"kept": False, "index": -1, "counts": counts, "dist_sum": dist_sum, "dist_n": dist_n}
            if "stop" in ev:
                break
        if on_frame is not None:
            on_frame(e, i - 1)
    index = w.end_episode(success=True)
    return {"kept": index >= 0, "index": index, "counts": counts, "dist_sum": dist_sum, "dist_n": dist_n}


def _wait_for_start(s, view, ViewStatus, e: int) -> None:
    """Real hand: show the hand live until the demonstrator presses Start."""
    print(f"episode {e}: press 'Start episode' in the view ({view.url}) when ready", flush=True)
    while True:
        fr = s.read_frame()
        view.update(fr.vertices, strain=fr.strain, points=fr.points,
                    status=ViewStatus(time_s=fr.timestamp, sensor_bad=np.isnan(fr.strain),
                                      recording=f"ready for episode {e}: press Start"))
        if "start" in view.events():
            return


def teach_floor(hand: Any, path: Path, episodes: list[int], frames_per_episode: int,
                progress: bool = True) -> dict[str, Any]:
    """EVALUATION ONLY (virtual hand). The control bench's reachability floor (`reachable_floor`: Nelder-Mead
    over the servo angles on the hand's true simulator) of the taught shapes (truth/vertices) of `episodes`,
    on frames_per_episode frames each (evenly spread). Returns mean floor (mm), mean true deformation from
    rest (mm), and the values per episode."""
    from tqdm import tqdm

    from kinesoft.control.bench import reachable_floor
    from kinesoft.data.demos import open_demos

    ds = open_demos(path)
    if "truth/vertices" not in ds.keys:
        raise ValueError(f"{path}: no truth/vertices (recorded without --truth or on a real hand): no floor")
    rest = np.stack([hand._rest_geometry(f)[0] for f in range(hand.n_fingers)])
    per_ep = []
    for e in tqdm(episodes, desc="floor", unit="episode", disable=not progress):
        tv = ds.episode(e, keys=("truth/vertices",))["truth/vertices"].astype(np.float64)
        # K frames at the middles of K equal spans (not the ends, where a gesture starts from rest), behind the
        # rest shape as frame 0: reachable_floor then scores exactly these and measures deformation from rest.
        sel = np.unique(((np.arange(frames_per_episode) + 0.5) * len(tv) / frames_per_episode).astype(int))
        ref = SimpleNamespace(t=np.arange(len(sel) + 1, dtype=float),
                              true_vertices=np.concatenate([rest[None], tv[sel]]))
        r = reachable_floor(SimpleNamespace(hand=hand, reference=ref), len(sel))
        per_ep.append({"episode": int(e), "floor_mm": r["floor_mm_mean"],
                       "deformation_mm": r["reference_deformation_mm_mean"]})
    return {"floor_mm_mean": float(np.mean([p["floor_mm"] for p in per_ep])),
            "deformation_mm_mean": float(np.mean([p["deformation_mm"] for p in per_ep])),
            "frames_per_episode": frames_per_episode, "per_episode": per_ep}


def summary_json(rep: TeachReport) -> str:
    return json.dumps(rep.to_dict(), default=str)
