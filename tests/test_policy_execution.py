"""How PolicyRunner executes a chunk: the wrist moves in step with the fingers over each frame (as the
demonstrations' wrist did), and a chunk's actions reach the hand in their frames' order.

The runner is driven on a coarse virtual hand with its chunk source replaced by fixed actions (no network
inference), so only the execution path is under test.
"""

from __future__ import annotations

import numpy as np
import pytest

import rigs
from kinesoft.policy import DiffusionPolicy, PolicyConfig, PolicySpec
from kinesoft.policy.geometry import interpolate_pose

ELEMENT = 1e-2  # m: ~250-vertex finger meshes, a few ms per solve


def test_interpolate_pose_is_constant_speed_between_the_ends():
    from scipy.spatial.transform import Rotation

    a = np.eye(4)
    a[:3, 3] = (0.01, 0.02, 0.2)
    b = np.eye(4)
    b[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.6]).as_matrix()
    b[:3, 3] = (0.03, 0.02, 0.1)
    np.testing.assert_allclose(interpolate_pose(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(a, b, 1.0), b, atol=1e-12)
    mid = interpolate_pose(a, b, 0.25)
    np.testing.assert_allclose(mid[:3, 3], (0.015, 0.02, 0.175), atol=1e-12)
    assert Rotation.from_matrix(mid[:3, :3]).as_rotvec() == pytest.approx([0.0, 0.0, 0.15], abs=1e-9)


class RecordingArm:
    """An Arm that keeps every move_to with the hand's time."""

    def __init__(self, hand, pose):
        self.hand, self.pose, self.moves = hand, np.array(pose, float), []

    def wrist_pose(self):
        return self.pose.copy()

    def move_to(self, pose):
        self.pose = np.array(pose, float)
        self.moves.append((self.hand.time, self.pose.copy()))


@pytest.fixture(scope="module")
def rig():
    gen = rigs.one_compute_thread()
    next(gen)
    yield rigs.virtual_rig(ELEMENT, n_servo0=3)
    next(gen, None)


def _runner(rig, stream: bool):
    from kinesoft.control import ShapeController, ShapeControllerConfig, default_gain_for
    from kinesoft.policy import PolicyRunner, RunnerConfig
    from kinesoft.sensing import SensorModel

    hand, clock, est, dirs = rig
    n = int(est.rest_vertices.shape[0])
    spec = PolicySpec(kind="kinesoft", n_fingers=3, n_sensors=4, n_vertices=n, n_components=2, design_hash="")
    policy = DiffusionPolicy(PolicyConfig(use_camera=False, down_dims=(16, 32), state_hidden=16, state_dim=8,
                                          step_dim=16), spec)
    ctl = ShapeController(dirs, hand.servo_limits, ShapeControllerConfig(k_p=default_gain_for(dirs, 0.5)),
                          estimator=est, sensor_model=SensorModel.uncalibrated(np.asarray(dirs.report["r0"])))
    start = np.eye(4)
    start[:3, 3] = (0.0, 0.0, 0.3)
    arm = RecordingArm(hand, start)
    runner = PolicyRunner(policy, hand, ctl, arm=arm, clock=clock, config=RunnerConfig(stream_wrist=stream))
    return runner, arm, start


def _fixed_chunks(runner, step_z: float):
    """Replace DDIM: every chunk holds the observed shape and lowers the wrist by step_z m per frame."""

    def sample():
        obs = runner.history[-1]
        poses = []
        for j in range(runner.action_steps):
            p = obs.wrist.copy()
            p[2, 3] -= step_z * (j + 1)
            poses.append(p)
        runner.queue = [(obs.measurement, p) for p in poses]
        runner.chunks += 1

    runner._sample = sample


def test_wrist_moves_with_the_fingers_over_each_frame(rig):
    runner, arm, start = _runner(rig, stream=True)
    _fixed_chunks(runner, 0.008)
    t0 = runner.clock.now()
    runner.run(2)
    steps = runner.control_steps
    assert len(arm.moves) == 2 * steps  # one move per control step
    z = np.array([p[2, 3] for _, p in arm.moves])
    t = np.array([tt for tt, _ in arm.moves]) - t0
    # Frame k's step i puts the wrist (i + 1) / steps of the way through the frame's 8 mm, at constant speed, so the
    # wrist ends each frame on its target, as the fingers reach theirs.
    expect = start[2, 3] - 0.008 * (np.arange(1, 2 * steps + 1) / steps)
    np.testing.assert_allclose(z, expect, atol=1e-12)
    np.testing.assert_allclose(t, np.arange(2 * steps) * runner.controller.period, atol=1e-9)
    np.testing.assert_allclose(arm.wrist_pose()[2, 3], start[2, 3] - 0.016, atol=1e-12)


def test_unstreamed_wrist_is_sent_once_per_frame(rig):
    runner, arm, start = _runner(rig, stream=False)
    _fixed_chunks(runner, 0.008)
    runner.run(2)
    assert len(arm.moves) == 2
    np.testing.assert_allclose([p[2, 3] for _, p in arm.moves], start[2, 3] - np.array([0.008, 0.016]), atol=1e-12)


def test_rollout_hand_config_widens_the_servo_range_only_when_asked():
    from kinesoft.tasks.base import task_hand
    from kinesoft.tasks.rollout import RolloutConfig, hand_config, run_identity

    default = hand_config(8e-3)
    design = task_hand()  # the task world's hand (TASK_FINGER_VARIANT)
    assert [fd.design_hash() for fd in default.hand.fingers] == [fd.design_hash() for fd in design.fingers]
    assert [fd.servo_limit for fd in default.hand.fingers] == [fd.servo_limit for fd in design.fingers]
    wide = hand_config(8e-3, 2.5)
    assert [fd.servo_limit for fd in wide.hand.fingers] == [2.5] * 3 != [fd.servo_limit for fd in design.fingers]
    assert wide.element_size == 8e-3
    for a, b in zip(wide.hand.mounts, design.mounts, strict=True):
        np.testing.assert_allclose(a.translation, b.translation)
    assert [fd.name for fd in wide.hand.fingers] == [fd.name for fd in design.fingers]
    with pytest.raises(ValueError, match="servo_limit"):
        hand_config(8e-3, -1.0)
    # Results made before the option existed keep resuming: the identity names servo_limit only when it is set.
    meta, est = {"weights_sha256": "x"}, {"kind": "stand-in"}
    assert "servo_limit" not in run_identity(RolloutConfig(task="berry_pick"), meta, est)
    assert run_identity(RolloutConfig(task="berry_pick", servo_limit=2.5), meta, est)["servo_limit"] == 2.5
