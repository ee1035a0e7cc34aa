"""Virtual devices backed by the manipulation world (`kinesoft.world`): hand, wrist camera and arm.

With `kinesoft.devices.virtual`, the only place where the simulator stands in for hardware.

- `WorldHand` is a `VirtualHand` (same hidden gap: true material, kappa, phi, R0, transmission errors, noise,
  drift, creep, 400 Hz DAQ; same protocol) whose fingers live in a `World`: servo commands and demonstrator
  pushes load the FEM fingers there, and `step(dt)` advances the whole world (fingers, objects, contact) by dt.
  The fingers are placed by the TRUE mounts (phi included), like the virtual camera sees them.
- `WorldArm` is a `VirtualArm` (same workspace checks) whose poses drive the world's wrist.
- `WristCamera` is a D405-like depth camera fixed to the wrist: it renders fingers, objects and table, from
  the wrist, with the D405 noise model (`kinesoft.devices.camera.render_depth`, `noisy_depth`), and returns
  points in the hand frame like every `DepthCamera`.

Evaluation-only truth (object poses, contact forces, true finger vertices) is behind
`WorldHand._truth_for_evaluation()` / `WorldHand._world_for_evaluation()`; policy, control, shape and
calibration code must never call them (tasks and benchmarks may).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kinesoft.devices.camera import CameraIntrinsics, DepthNoise, look_at
from kinesoft.devices.virtual import SimDepthCamera, VirtualArm, VirtualArmConfig, VirtualHand, VirtualHandConfig
from kinesoft.world import RigidBody, World, WorldConfig
from kinesoft.world.world import interpolate_pose


@dataclass(frozen=True)
class WorldTruth:
    """EVALUATION ONLY: what the world holds now. object_poses: {name: [4, 4] body -> world (centre of mass)};
    contact_forces: {(a, b): force on a from b [3] N}; finger_vertices: F arrays [N, 3] m (finger frames);
    wrist: [4, 4] hand -> world; time: s; broken: {name: bool} (breakaway released)."""

    object_poses: dict
    contact_forces: dict
    finger_vertices: tuple
    wrist: np.ndarray
    time: float
    broken: dict


class WorldHand(VirtualHand):
    """The MOE hand of a `World`: the `Hand` protocol of `VirtualHand`, the physics of the world.

    >>> hand = WorldHand(VirtualHandConfig(element_size=8e-3), WorldConfig(), bodies=[cube], wrist=pose)
    >>> hand.command_servos(angles); hand.step(0.1); r, t = hand.read_resistance()

    Commands and pushes take effect in the next `step(dt)`, which runs ceil(dt / world dt) world steps.
    """

    def __init__(self, config: VirtualHandConfig | None = None, world: WorldConfig | None = None, *,
                 bodies: Sequence[RigidBody] = (), wrist: np.ndarray | None = None, statics: Sequence = ()):
        # default: the coarse 8 mm world mesh (see `kinesoft bench world` for its discretisation gap)
        super().__init__(config if config is not None else VirtualHandConfig(element_size=8e-3))
        world = world if world is not None else WorldConfig()
        self._world = World(world, fingers=self._sims, mounts=self._truth.mounts, wrist=wrist, bodies=bodies,
                            statics=statics)
        self._dirty[:] = False

    def _settle(self) -> None:
        """Finger shapes come from the world's last step (no separate solve)."""
        for f in range(self.n_fingers):
            self._vertices[f] = self._world.finger_vertices(f)
            self._strain[f] = self._sims[f].sensor_strain(self._vertices[f])
        self._dirty[:] = False

    def step(self, dt: float) -> None:
        """Advance the world (fingers, objects, contact) and the sensors by dt >= 0 s."""
        self._check_open()
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be a finite time >= 0 s, got {dt!r}")
        if dt > 0:
            w = self._world
            n = max(1, math.ceil(dt / w.config.dt - 1e-9))
            for f in range(self.n_fingers):
                servo = None if self._servo is None else self._servo[f]
                w.set_finger_load(f, tendon_displacement=self._tendon_displacement(f, servo), pushes=self._pushes[f])
            start, target = w.wrist, w.wrist_target
            for i in range(n):
                # the arm travels to its target at constant speed over the period, not in one jump
                w.set_wrist(interpolate_pose(start, target, (i + 1) / n))
                st = w.step(dt / n)
                self.stats["solves"] += 1
                self.stats["solve_seconds"] += st.seconds
                self.stats["unconverged"] += int(not st.converged)
        super().step(dt)  # _settle (from the world), then creep/drift and the clock

    def _world_for_evaluation(self) -> World:
        """EVALUATION ONLY (tasks, benchmarks, tests): the world itself, with its true object states."""
        return self._world

    def world_truth_for_evaluation(self) -> WorldTruth:
        """EVALUATION ONLY: object poses, contact forces, true finger vertices (see WorldTruth)."""
        w = self._world
        return WorldTruth(object_poses={b.name: b.matrix() for b in w.bodies}, contact_forces=w.contact_forces(),
                          finger_vertices=tuple(w.finger_vertices(f) for f in range(self.n_fingers)),
                          wrist=w.wrist, time=w.time, broken={b.name: b.broken for b in w.bodies})


class WorldArm(VirtualArm):
    """`VirtualArm` (workspace box, rigid poses) that moves the wrist of a WorldHand's world; the move takes
    effect at the hand's next step. The arm base frame is the world frame."""

    def __init__(self, hand: WorldHand, config: VirtualArmConfig | None = None):
        w = hand._world
        pose = w.wrist
        cfg = config if config is not None else VirtualArmConfig(home=tuple(pose[:3, 3]))
        super().__init__(cfg)
        self._pose = pose
        self._world = w

    def move_to(self, pose: np.ndarray) -> None:
        super().move_to(pose)  # validates (CommandRangeError outside the workspace)
        self._world.set_wrist(self._pose)


@dataclass(frozen=True)
class WristCameraConfig:
    """A depth camera fixed to the wrist. eye, target, up: its position, look-at point and up hint in the hand
    frame, m (default: on the palm rim, looking along the fingers at the space between the fingertips).
    intrinsics: D405 by default (424 x 240 keeps rendering cheap; its noise model scales with fx). noise:
    DepthNoise. seed: noise stream."""

    intrinsics: CameraIntrinsics = field(default_factory=lambda: CameraIntrinsics.realsense_d405(424, 240))
    eye: tuple[float, float, float] = (0.0, 0.065, -0.01)
    target: tuple[float, float, float] = (0.0, 0.0, 0.17)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    noise: DepthNoise = DepthNoise()
    seed: int = 0


class WristCamera(SimDepthCamera):
    """`DepthCamera` on the wrist of a WorldHand: sees fingers, objects and table; points in the hand frame."""

    def __init__(self, hand: WorldHand, config: WristCameraConfig = WristCameraConfig()):
        # camera -> hand, fixed on the wrist
        super().__init__(hand, config, look_at(config.eye, config.target, config.up), rng_salt=0xC4A)

    def _capture_labelled(self) -> tuple[np.ndarray, np.ndarray]:
        """(points [P, 3] m hand frame, component index per point [P], see World.component_names). The labels
        are ground truth: evaluation and tests only."""
        self._ensure_open()
        w = self._hand._world
        x, faces, owner = w.scene()
        wrist = w.wrist
        v = (x - wrist[:3, 3]) @ wrist[:3, :3]  # world -> hand frame
        return self._render(v, faces, owner)
