"""Scripted kinesthetic demonstrators (issue 11, section 3): the interface every task's demonstrator implements.

A person teaching the MOE hand releases the servos, presses the soft fingers with a fingertip pad and moves the
wrist. A scripted demonstrator does the same in the virtual world: once per policy frame (10 Hz by default) it
looks at what a person would see (the object's true pose, the wrist pose, the time) and says where the wrist
goes by the end of the frame and which pushes its pad applies to each finger during it. The servos stay released
the whole episode (a kinesthetic demonstration): the fingers move only under the pushes and contact.

    demo = make_demonstrator("lid_flick", task, start_wrist=pose, fingers=rest, mounts=mounts, rng=rng)
    for k in range(frames):
        cmd = demo.command(k * frame_dt, view)        # DemoCommand(wrist [4, 4], pushes per finger)
        hand.apply_load(LoadFrame(cmd.pushes, None)); arm.move_to(cmd.wrist); hand.step(frame_dt)

The episode loop (recording through the device protocols, success detection) is `kinesoft.tasks.record`;
demonstrators only decide what the person does. A demonstrator may read the world's truth through `DemoView`
(a person sees the object); it never reads the hand's hidden gap (true material, kappa, mounts' phi).

Conventions (see `kinesoft.hand`, `kinesoft.devices.virtual`):
- finger frame: the finger's base at y = 0, its length along +y (tip at y ~ 0.114 m for MOE); pushes are
  `kinesoft.sim.Push` in the finger's REST frame (the patch moves with the material); `surface_push` builds the
  usual inward press at an azimuth and height.
- mounts: [F, 4, 4] finger -> hand frame (nominal); wrist poses: [4, 4] hand -> world, m. With the rollout's
  start pose (fingers pointing down, `kinesoft.tasks.rollout.FINGERS_DOWN`) finger +y points to world -z.
"""

from __future__ import annotations

import importlib
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from kinesoft.sim.loads import Push


@dataclass(frozen=True)
class FingerRest:
    """A finger's nominal rest geometry on the world's mesh: vertices [N, 3] m (finger frame), surface vertex
    indices [Ns]."""

    vertices: np.ndarray
    surface: np.ndarray


@dataclass(frozen=True)
class DemoView:
    """What the demonstrator sees at the start of a frame. time: s since the episode began; wrist: [4, 4] hand ->
    world (the arm's pose); object_poses: {body name: [4, 4] body -> world}; finger_vertices: F arrays [N, 3] m in
    the finger frames (the fingers as they are, which a person sees); broken: {body name: joint released};
    contact_forces: {(a, b): [3] N on a from b} (what a person feels through the object); frame_dt: s, the length
    of the frame the command will cover (1 / the recorder's frame rate)."""

    time: float
    wrist: np.ndarray
    object_poses: dict
    finger_vertices: tuple
    broken: dict
    contact_forces: dict
    frame_dt: float = 0.1


@dataclass(frozen=True)
class DemoCommand:
    """What the demonstrator does during one frame. wrist: [4, 4] hand -> world at the END of the frame (the arm
    travels to it at constant speed); pushes: one tuple of `Push` per finger (finger rest frame, N), held during the
    frame; done: the demonstrator has finished (the recorder may stop once the task also reports success)."""

    wrist: np.ndarray
    pushes: tuple[tuple[Push, ...], ...]
    done: bool = False


def inward_azimuth(mount: np.ndarray) -> float:
    """Azimuth a (rad, finger frame: direction (sin a, 0, cos a)) of the side of the finger mounted by `mount`
    ([4, 4] finger -> hand) that faces the hand's axis."""
    m = np.asarray(mount, dtype=np.float64)
    centre_in_finger = m[:3, :3].T @ (-m[:3, 3])  # the hand's origin in the finger's frame
    return math.atan2(centre_in_finger[0], centre_in_finger[2])


class Demonstrator(ABC):
    """Base of the scripted demonstrators: one instance per episode.

    task: the episode's randomised task (a `kinesoft.tasks` dataclass); start_wrist: [4, 4] the episode's start
    pose (the rollout's `start_wrist_pose`, so demonstrations and trials start alike); fingers: F FingerRest
    (nominal, the world's mesh); mounts: [F, 4, 4] nominal finger -> hand; rng: the episode's trial-to-trial
    variation (speeds, push heights and forces, approach offsets), seeded by the recorder.
    """

    def __init__(self, task: Any, *, start_wrist: np.ndarray, fingers: Sequence[FingerRest], mounts: np.ndarray,
                 rng: np.random.Generator):
        self.task = task
        self.start_wrist = np.asarray(start_wrist, dtype=np.float64)
        self.fingers = tuple(fingers)
        self.mounts = np.asarray(mounts, dtype=np.float64)
        self.rng = rng

    @property
    def n_fingers(self) -> int:
        return len(self.fingers)

    def tip_below_wrist(self) -> float:
        """How far the lowest rest finger point lies below the wrist in the start pose's orientation, m (with the
        fingers pointing down: the fingertips' depth below the wrist; a turn about world z leaves it unchanged)."""
        rot = self.start_wrist[:3, :3]
        return -min(float((rot @ (m[:3, :3] @ fr.vertices.T + m[:3, 3:]))[2].min())
                    for fr, m in zip(self.fingers, self.mounts, strict=True))

    def no_pushes(self) -> tuple[tuple[Push, ...], ...]:
        """Pushes for a frame with the pad off every finger."""
        return tuple(() for _ in self.fingers)

    def inward_azimuth(self, f: int) -> float:
        """Azimuth a (rad, finger frame: direction (sin a, 0, cos a)) of finger f's side that faces the hand's
        axis. `surface_push(..., azimuth=a)` presses that inner side outward (opening the hand);
        `surface_push(..., azimuth=a + pi)` presses the outer side inward (closing it)."""
        return inward_azimuth(self.mounts[f])

    @property
    def after_success(self) -> float:
        """s the demonstrator goes on after the task first reports success (its config's `after_success`; 0: the
        episode ends on the success frame). A person lifting a cap does not stop the instant it clears the
        success height, and a policy learns to stop where its demonstrations end (their action chunks are padded
        with the last frame), so a demonstration that ends exactly at success may teach it to stop just short.
        Tried on the bottle (0.6 s) in session 13, its policies did worse (see `BottleDemoConfig`)."""
        return float(getattr(getattr(self, "config", None), "after_success", 0.0))

    @abstractmethod
    def command(self, view: DemoView) -> DemoCommand:
        """The frame's wrist target and pushes (see DemoCommand)."""


def nominal_fingers(element_size: float | None, hand: Any = None) -> tuple[list[FingerRest], np.ndarray]:
    """The nominal rest geometry of every finger of `hand` (default: `task_hand()`) meshed at element_size m (the
    world's mesh; None: the design default) with its outer-skin surface vertices, and the mounts [F, 4, 4] finger ->
    hand: what a demonstrator is built with (the recorder takes the same from the virtual hand)."""
    from kinesoft.data.demos import mount_matrix
    from kinesoft.hand import mesh_finger, outer_surface_faces
    from kinesoft.tasks.base import task_hand

    hand = hand if hand is not None else task_hand()
    fingers = []
    for design in hand.fingers:
        mesh = mesh_finger(design, element_size=element_size)
        fingers.append(FingerRest(np.asarray(mesh.vertices), np.unique(outer_surface_faces(design, mesh))))
    return fingers, np.stack([mount_matrix(m) for m in hand.mounts])


DEMONSTRATORS: dict[str, str] = {
    "lid_flick": "kinesoft.tasks.demo_lid:LidFlickDemonstrator",
    "berry_pick": "kinesoft.tasks.demo_berry:BerryPickDemonstrator",
    "bottle_unscrew": "kinesoft.tasks.demo_bottle:BottleUnscrewDemonstrator",
    "container_unlid": "kinesoft.tasks.demo_container:ContainerUnlidDemonstrator",
}
"""Task name -> "module:Class" of its scripted demonstrator (imported on demand)."""


def demonstrator_class(task_name: str) -> type[Demonstrator]:
    """The Demonstrator subclass of a task; ValueError for a task without one."""
    if task_name not in DEMONSTRATORS:
        raise ValueError(f"no scripted demonstrator for task {task_name!r}; have: {sorted(DEMONSTRATORS)}")
    module, name = DEMONSTRATORS[task_name].split(":")
    return getattr(importlib.import_module(module), name)


def make_demonstrator(task_name: str, task: Any, **kw: Any) -> Demonstrator:
    """A demonstrator for one episode of `task` (keyword arguments as Demonstrator)."""
    return demonstrator_class(task_name)(task, **kw)


# ---------------------------------------------------------------------------------------------------------------
# One demonstration episode (truth only; the recorder adds what the device protocols see through `on_frame`)
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeConfig:
    """How a demonstration episode runs. element_size: world finger mesh m (8e-3: the coarse world mesh, as
    `kinesoft rollout`); world_dt: world step s; frame_rate_hz: demonstrator (and policy) frame rate;
    clearance: fingertips above the scene at the start, m (as the rollout); time_limit: s (None: the task's)."""

    element_size: float | None = 8e-3
    world_dt: float = 0.05
    frame_rate_hz: float = 10.0
    clearance: float = 0.01
    time_limit: float | None = None


@dataclass(frozen=True)
class EpisodeResult:
    """success, reason (the task detector's words), frames run, sim_time s, wall_s, solver stats of the hand."""

    seed: int
    success: bool
    reason: str
    frames: int
    sim_time: float
    wall_s: float
    stats: dict


def demo_rng(seed: int) -> np.random.Generator:
    """The demonstrator's variation stream of episode `seed` (independent of the task's randomisation)."""
    return np.random.default_rng([int(seed), 0xDE30])


def past_success(outcome: Any, time: float, first_success: float | None, after_success: float, *,
                 last_frame: bool = False) -> tuple[Any, float | None]:
    """The episode's verdict at one frame given the detector's `outcome` (a `kinesoft.tasks.base.Outcome`) at
    world time `time` s, when the demonstrator goes on `after_success` s past the first success (at
    `first_success` s, None before it). Returns (outcome, first_success). Before that time is up a success is
    not yet the end (done False) unless this is the last frame; a frame after the first success that is no
    longer one ends the episode as a failure ("lost after success: <reason>")."""
    if outcome.success and first_success is None:
        first_success = float(time)
    if first_success is None:
        return outcome, None
    if not outcome.success:
        return replace(outcome, done=True, reason=f"lost after success: {outcome.reason}"), first_success
    if time - first_success < after_success - 1e-6 and not last_frame:
        return replace(outcome, done=False), first_success
    return outcome, first_success


def run_episode(task_name: str, seed: int, config: EpisodeConfig = EpisodeConfig(), *, on_frame=None,
                hand_config=None) -> EpisodeResult:
    """Run one scripted demonstration of `task_name` with task seed `seed` in a fresh world.

    Per frame k (t = k / frame_rate_hz): the task's detector judges the world; `on_frame(k, hand, arm, outcome)`
    is called (the recorder reads the device protocols there); the episode ends on the detector's verdict or at
    the time limit, except that after the first success it goes on for the demonstrator's `after_success` s
    (`past_success`); otherwise the demonstrator's command is applied (servos released, pushes, wrist target)
    and the world advances one frame. hand_config: a VirtualHandConfig (default: the virtual MOE hand at
    config.element_size, with its hidden gap)."""
    import time as _time

    from kinesoft.data.demos import mount_matrix
    from kinesoft.devices.virtual import LoadFrame, VirtualHandConfig
    from kinesoft.devices.virtual_world import WorldArm, WorldHand
    from kinesoft.tasks import make_task
    from kinesoft.tasks.base import task_hand, timed_out
    from kinesoft.tasks.rollout import _evaluator, hand_rest_points, start_wrist_pose
    from kinesoft.world import WorldConfig

    t_wall = _time.perf_counter()
    task = make_task(task_name, seed)
    if config.time_limit is not None:
        task = replace(task, time_limit=config.time_limit)
    bodies = task.bodies()
    start = start_wrist_pose(bodies, hand_rest_points(config.element_size), config.clearance)
    hcfg = hand_config if hand_config is not None else VirtualHandConfig(hand=task_hand(),
                                                                          element_size=config.element_size)
    hand = WorldHand(hcfg, WorldConfig(dt=config.world_dt), bodies=bodies, wrist=start)
    try:
        arm = WorldArm(hand)
        world = hand._world_for_evaluation()  # the demonstrator sees the object, as a person does
        mounts = np.stack([mount_matrix(m) for m in hcfg.hand.mounts])
        fingers = [FingerRest(*(np.asarray(a) for a in hand._rest_geometry(f))) for f in range(hand.n_fingers)]
        demo = make_demonstrator(task_name, task, start_wrist=start, fingers=fingers, mounts=mounts,
                                 rng=demo_rng(seed))
        evaluate = _evaluator(task)
        frame_dt = 1.0 / config.frame_rate_hz
        frames = int(math.ceil(task.time_limit * config.frame_rate_hz - 1e-6)) + 1
        hand.release_servos()
        outcome = None
        k = 0
        first_success: float | None = None
        for k in range(frames):
            outcome, first_success = past_success(evaluate(world), float(world.time), first_success,
                                                  demo.after_success, last_frame=k == frames - 1)
            if not outcome.done and k == frames - 1:
                outcome = timed_out(world.time, task.time_limit, outcome.reason)
            if on_frame is not None:
                on_frame(k, hand, arm, outcome)
            if outcome.done:
                break
            truth = hand.world_truth_for_evaluation()
            view = DemoView(time=world.time, wrist=arm.wrist_pose(), object_poses=truth.object_poses,
                            finger_vertices=truth.finger_vertices, broken=truth.broken,
                            contact_forces=truth.contact_forces, frame_dt=frame_dt)
            cmd = demo.command(view)
            hand.apply_load(LoadFrame(pushes=cmd.pushes, servo_angles=None))
            arm.move_to(cmd.wrist)
            hand.step(frame_dt)
        return EpisodeResult(seed=int(seed), success=bool(outcome.success), reason=outcome.reason, frames=k + 1,
                             sim_time=float(world.time), wall_s=_time.perf_counter() - t_wall,
                             stats=dict(hand.stats))
    finally:
        hand.close()
