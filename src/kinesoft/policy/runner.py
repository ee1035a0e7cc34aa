"""Executing a policy on a hand, a camera and an arm, through the device protocols only (so the same code runs the
virtual hand and a real one).

At the policy rate (10 Hz), every frame:

    observe: Hand.read_resistance -> controller.measure (sensing + shape estimation: vertices [F, N, 3] m, or the
             strain policy's strains [F, S]); DepthCamera.capture -> crop + farthest-point sampling; Arm.wrist_pose
    if no actions are left: sample a chunk from the last To observations (DDIM) and keep its first Ta frames
    act:     the 100 Hz controller (ShapeController, or the strain policy's StrainTrackingController) tracks the
             target shape interpolated linearly from the previous frame's target to this one over the frame
             (kinesoft.control.run_loop); the wrist travels to the frame's target at constant speed over the same
             frame, one Arm.move_to per control step (as a demonstration's wrist moved: it reaches the target at
             the frame's end, in step with the fingers, not in the frame's first control step)

    log = rollout(policy, hand, controller, arm=arm, camera=camera, clock=clock, frames=60, on_frame=task_check)

`on_frame(k, observation, runner)` is the seam for tasks: called after each observation, it may read the world's
truth to judge success and returns True to stop. Fingers whose reading is invalid (NaN) keep their previous
observation for the policy, and the controller holds them (its own rule).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from kinesoft.control.clock import Clock, WallClock
from kinesoft.control.controllers import ShapeController, StrainTrackingController
from kinesoft.control.loop import run_loop
from kinesoft.devices.protocols import Arm, DepthCamera, Hand
from kinesoft.policy.checkpoint import check_hand
from kinesoft.policy.model import DiffusionPolicy


@dataclass(frozen=True)
class RunnerConfig:
    """seed: DDIM noise stream. action_steps: frames executed per chunk (None: the policy's). move_arm: send the
    wrist targets to the arm (False: the wrist stays, e.g. a bench without an arm). stream_wrist: move the wrist
    along the frame in one Arm.move_to per control step, reaching the frame's target at its end (True, as in the
    demonstrations), or send the frame's target once at its start (False: the arm's own motion decides; the
    virtual arm then gets there within the first control step, a frame ahead of the fingers)."""

    seed: int = 0
    action_steps: int | None = None
    move_arm: bool = True
    stream_wrist: bool = True


@dataclass
class Observation:
    """One policy frame. t: s since the rollout began. measurement: [F, N, 3] m vertices or [F, S] strains (NaN
    fingers filled from the previous frame). points: [P, 3] m prepared cloud or None. wrist: [4, 4]. in_box:
    camera points inside the workspace before sampling."""

    t: float
    measurement: np.ndarray
    points: np.ndarray | None
    wrist: np.ndarray
    in_box: int = 0


@dataclass
class RolloutLog:
    """What a rollout did, K frames. t [K] s; wrist_target [K, 4, 4] poses sent to the arm; targets [K, ...] the
    frames' shape (m) or strain targets; chunk [K] index of the chunk each frame came from; inference_s [C] s per
    chunk (encoders + DDIM); control_error [K, F] the controller's error at the end of each frame; held [K] control
    steps with a held finger; stopped: why the rollout ended early (None: it ran all frames)."""

    t: np.ndarray
    wrist_target: np.ndarray
    targets: np.ndarray
    chunk: np.ndarray
    inference_s: np.ndarray
    control_error: np.ndarray
    held: np.ndarray
    stopped: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return int(len(self.t))


class PolicyRunner:
    """A policy closed around a hand (see the module doc).

    policy: a DiffusionPolicy. hand: Hand. controller: a ShapeController built with estimator= and sensor_model=
    (kinesoft policy) or a StrainTrackingController with sensor_model= (strain policy). arm: Arm. camera:
    DepthCamera (required when the policy uses the camera). clock: WallClock (default) or a SimulatedClock that
    advances a virtual world. observe: optional replacement of controller.measure(resistance) for the policy's
    observation (ablation: the true vertices), called with the resistance [F, S] ohm.
    """

    def __init__(self, policy: DiffusionPolicy, hand: Hand, controller: Any, *, arm: Arm,
                 camera: DepthCamera | None = None, clock: Clock | None = None, config: RunnerConfig = RunnerConfig(),
                 observe: Callable[[np.ndarray], np.ndarray] | None = None):
        spec, cfg = policy.spec, policy.config
        want = ShapeController if spec.kind == "kinesoft" else StrainTrackingController
        if not isinstance(controller, want):
            raise TypeError(f"a {spec.kind} policy runs with a {want.__name__}, got {type(controller).__name__}")
        if getattr(controller, "feedback", None) is None:
            raise ValueError(f"the {want.__name__} needs its sensing (estimator=/sensor_model=) to observe the hand")
        n_vertices = None
        design = None
        if spec.kind == "kinesoft":
            est = controller.feedback.estimator
            rest = getattr(est, "rest_vertices", None)
            n_vertices = None if rest is None else int(rest.shape[0])
            design = getattr(est, "design_hash", None) or None
        check_hand(spec, design_hash=design, n_vertices=n_vertices, n_fingers=int(hand.n_fingers),
                   n_sensors=int(hand.n_sensors), source="PolicyRunner")
        if cfg.use_camera and camera is None:
            raise ValueError("this policy conditions on the wrist camera: pass camera=")
        self.policy, self.hand, self.controller, self.arm, self.camera = policy.eval(), hand, controller, arm, camera
        self.clock = clock if clock is not None else WallClock()
        self.config = config
        self.observe_fn = observe
        self.action_steps = int(config.action_steps or cfg.action_steps)
        if not 1 <= self.action_steps <= cfg.horizon:
            raise ValueError(f"action_steps must be in [1, {cfg.horizon}], got {self.action_steps}")
        self.frame_period = 1.0 / spec.frame_rate_hz
        self.control_steps = int(round(self.frame_period / controller.period))
        if self.control_steps < 1 or abs(self.control_steps * controller.period - self.frame_period) > 1e-9:
            raise ValueError(f"the policy period {self.frame_period} s must be a whole number of control periods "
                             f"({controller.period} s)")
        self.reset()

    def reset(self) -> None:
        """Forget the observation history and queued actions (a new episode)."""
        self.history: deque[Observation] = deque(maxlen=self.policy.config.obs_horizon)
        self.queue: list[tuple[np.ndarray, np.ndarray]] = []
        self.generator = torch.Generator().manual_seed(self.config.seed)
        self._prev_target: np.ndarray | None = None
        self._started = False
        self._t0 = self.clock.now()
        self.chunks = 0
        self.inference_s: list[float] = []

    def observe(self) -> Observation:
        """Read hand, camera and arm now (see the module doc)."""
        r, _ = self.hand.read_resistance()
        m = np.asarray(self.observe_fn(r) if self.observe_fn is not None else self.controller.measure(r), np.float64)
        bad = ~np.isfinite(m.reshape(m.shape[0], -1)).all(axis=1)
        if bad.any():  # the policy never sees NaN: a finger with a bad reading keeps its last observation
            prev = self.history[-1].measurement if self.history else self._neutral(m)
            m = np.where(bad.reshape(-1, *([1] * (m.ndim - 1))), prev, m)
        points, in_box = None, 0
        if self.policy.config.use_camera:
            from kinesoft.policy.geometry import prepare_cloud

            c = self.policy.config
            points, in_box = prepare_cloud(self.camera.capture().points, np.asarray(c.workspace_low),
                                           np.asarray(c.workspace_high), c.n_points)
        return Observation(t=self.clock.now() - self._t0, measurement=m, points=points,
                           wrist=np.asarray(self.arm.wrist_pose(), np.float64), in_box=in_box)

    def _neutral(self, m: np.ndarray) -> np.ndarray:
        """Stand-in for a finger never read validly: the basis mean shape, or zero strain."""
        if self.policy.spec.kind == "kinesoft":
            mean = self.policy.basis.mean.double().numpy().reshape(-1, 3)
            return np.broadcast_to(mean, m.shape)
        return np.zeros_like(m)

    def _sample(self) -> None:
        hist = list(self.history)
        hist = [hist[0]] * (self.history.maxlen - len(hist)) + hist  # pad the start by repeating the first frame
        pts = np.stack([o.points for o in hist]) if self.policy.config.use_camera else None
        a = time.perf_counter()
        out = self.policy.predict_chunk(np.stack([o.measurement for o in hist]), np.stack([o.wrist for o in hist]),
                                        pts, generator=self.generator)
        self.inference_s.append(time.perf_counter() - a)
        self.chunks += 1
        self.queue = [(out["targets"][j], out["wrist"][j]) for j in range(self.action_steps)]

    def step(self, on_observation: Callable[[Observation], bool] | None = None) -> dict[str, Any] | None:
        """One policy frame: observe, sample a chunk if needed, act for one frame period. Returns the frame's record,
        or None if on_observation(observation) asked to stop before acting."""
        obs = self.observe()
        self.history.append(obs)
        if on_observation is not None and on_observation(obs):
            return None
        if not self.queue:
            self._sample()
        target, pose = self.queue.pop(0)
        on_step = None
        if self.config.move_arm and self.config.stream_wrist:
            from kinesoft.policy.geometry import interpolate_pose

            pose_from, n = obs.wrist, self.control_steps

            def on_step(k: int, *_: Any) -> None:  # before step k's command: the wrist for the period after it
                self.arm.move_to(pose if k + 1 >= n else interpolate_pose(pose_from, pose, (k + 1) / n))
        elif self.config.move_arm:
            self.arm.move_to(pose)
        start = self._prev_target if self._prev_target is not None else obs.measurement
        span = self.frame_period

        def target_fn(t: float) -> np.ndarray:
            w = min(1.0, (t + self.controller.period) / span)  # reaches the frame's target on its last step
            return start + w * (target - start)

        log = run_loop(self.hand, self.controller, target_fn, span, clock=self.clock,
                       initial=self.controller.command if self._started else None, on_step=on_step)
        self._started = True
        self._prev_target = target
        return {"t": obs.t, "target": target, "wrist_target": pose, "chunk": self.chunks - 1,
                "error": log.error[-1], "held": int(log.held.any(axis=1).sum())}

    def run(self, frames: int, on_frame: Callable[[int, Observation, PolicyRunner], bool] | None = None
            ) -> RolloutLog:
        """Run up to `frames` policy frames; on_frame(k, observation, runner) -> True stops (task success or
        failure detected)."""
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        recs: list[dict[str, Any]] = []
        stopped = None
        for k in range(frames):
            rec = self.step(None if on_frame is None else (lambda o, k=k: on_frame(k, o, self)))
            if rec is None:
                stopped = f"on_frame stopped at frame {k}"
                break
            recs.append(rec)
        f = self.hand.n_fingers
        return RolloutLog(
            t=np.array([r["t"] for r in recs]),
            wrist_target=np.array([r["wrist_target"] for r in recs]).reshape(-1, 4, 4),
            targets=np.array([r["target"] for r in recs]),
            chunk=np.array([r["chunk"] for r in recs], dtype=np.int64),
            inference_s=np.array(self.inference_s),
            control_error=np.array([r["error"] for r in recs]).reshape(-1, f),
            held=np.array([r["held"] for r in recs], dtype=np.int64),
            stopped=stopped)


def rollout(policy: DiffusionPolicy, hand: Hand, controller: Any, *, arm: Arm, camera: DepthCamera | None = None,
            clock: Clock | None = None, frames: int, on_frame: Callable[[int, Observation, PolicyRunner], bool]
            | None = None, config: RunnerConfig = RunnerConfig(),
            observe: Callable[[np.ndarray], np.ndarray] | None = None) -> RolloutLog:
    """Build a PolicyRunner and run it for up to `frames` policy frames (see PolicyRunner.run)."""
    runner = PolicyRunner(policy, hand, controller, arm=arm, camera=camera, clock=clock, config=config,
                          observe=observe)
    return runner.run(frames, on_frame)
