"""Scripted kinesthetic demonstrators of lid flicking and berry picking (kinesoft.tasks.demo_lid / demo_berry).

Fast tests drive the demonstrators with hand-made DemoViews (no world): geometry of the waypoints, pushes, the
wrist inside the arm's workspace, force feedback, determinism per seed and variation across seeds. One short
episode per task in the real world is marked slow.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("ipctk")

from kinesoft.devices.virtual import VirtualArmConfig  # noqa: E402
from kinesoft.sim.loads import Push  # noqa: E402
from kinesoft.tasks import make_task  # noqa: E402
from kinesoft.tasks.demo_berry import BerryPickDemonstrator  # noqa: E402
from kinesoft.tasks.demo_lid import LidFlickDemonstrator, tip_geometry  # noqa: E402
from kinesoft.tasks.demonstrator import DemoView, demo_rng, make_demonstrator, nominal_fingers  # noqa: E402
from kinesoft.tasks.rollout import hand_rest_points, start_wrist_pose  # noqa: E402
from kinesoft.world.bodies import rotvec_matrix  # noqa: E402

ELEMENT = 8e-3  # the world's coarse finger mesh (EpisodeConfig's default)


@pytest.fixture(scope="module")
def hand():
    """(fingers: 3 FingerRest of the coarse MOE mesh, mounts [3, 4, 4], rest points in the hand frame)."""
    fingers, mounts = nominal_fingers(ELEMENT)
    return fingers, mounts, hand_rest_points(ELEMENT)


def build(name, seed, hand):
    fingers, mounts, points = hand
    task = make_task(name, seed)
    start = start_wrist_pose(task.bodies(), points, 0.01)
    demo = make_demonstrator(name, task, start_wrist=start, fingers=fingers, mounts=mounts, rng=demo_rng(seed))
    return task, demo


def to_world(pose: np.ndarray, p: np.ndarray) -> np.ndarray:
    return pose[:3, :3] @ p + pose[:3, 3]


def assert_valid(cmd, demo):
    """A proper wrist pose inside the arm's workspace; one tuple of Push per finger, each on the surface."""
    arm = VirtualArmConfig()
    w = cmd.wrist
    assert w.shape == (4, 4)
    assert np.allclose(w[:3, :3].T @ w[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(w[:3, :3]) > 0
    assert np.all(w[:3, 3] >= arm.workspace_low) and np.all(w[:3, 3] <= arm.workspace_high)
    assert len(cmd.pushes) == demo.n_fingers
    for f, pushes in enumerate(cmd.pushes):
        rest = demo.fingers[f]
        for p in pushes:
            assert isinstance(p, Push)
            d = np.linalg.norm(rest.vertices[rest.surface] - np.asarray(p.center), axis=1).min()
            assert d < 1e-9, "a pad is centred on a surface vertex"
            assert 0.07 <= p.center[1] <= 0.11 and 0.01 <= p.radius <= 0.015  # broad pad on the tip region


def lid_view(task, time, wrist, theta, fingers):
    """What the lid demonstrator sees with the lid open theta rad (its pose from the task's own hinge)."""
    lid = task.bodies()[1]
    lid.joint.theta = theta
    return DemoView(time=time, wrist=wrist, object_poses={"lid": lid.matrix()},
                    finger_vertices=tuple(f.vertices for f in fingers), broken={"lid": False}, contact_forces={})


def test_tip_geometry_of_the_moe_finger(hand):
    y, r = tip_geometry(hand[0][0].vertices, hand[0][0].surface)
    assert y == pytest.approx(0.114, abs=1.5e-3) and r == pytest.approx(0.00875, abs=1e-3)


def finger_world(demo, pose, f):
    """[N, 3] m: finger f's rest vertices in the world with the wrist at `pose` (rigid, nominal mount)."""
    m = demo.mounts[f]
    return (demo.fingers[f].vertices @ m[:3, :3].T + m[:3, 3]) @ pose[:3, :3].T + pose[:3, 3]


def box_distance(p, lo, hi):
    """[N] m: distance of points p [N, 3] to the box lo..hi [3] (0 inside)."""
    return np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1)


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_lid_fingers_approach_without_touching_anything_and_the_tip_ends_under_the_lip(seed, hand):
    """Along the four approach legs (sampled) no finger vertex comes within 1 mm of the container, the lid or the
    table; at the insert the lifting fingertip is in front of the container's face, under the lip."""
    from kinesoft.world.world import interpolate_pose

    task, demo = build("lid_flick", seed, hand)
    hx, hy, hz = task.container_half
    gap, t = 1e-4, task.lid_thickness
    container = (np.array([-hx, -hy, -hz]), np.array([hx, hy, hz]))  # container frame (origin at its centre)
    lid = (np.array([-hx, -hy - task.lip, hz + gap]), np.array([hx, hy, hz + gap + t]))
    legs = [(demo.start_wrist, demo.forward), (demo.forward, demo.high_turned),
            (demo.high_turned, demo.pre_insert), (demo.pre_insert, demo.insert)]
    for a, b in legs:
        for s_ in np.linspace(0.0, 1.0, 11):
            pose = interpolate_pose(a, b, s_)
            for f in range(demo.n_fingers):
                w = finger_world(demo, pose, f)
                assert w[:, 2].min() > 1e-3, "a finger reaches the table"
                c = (w - demo.centre) @ demo.rot  # container frame
                assert box_distance(c, *container).min() > 1e-3
                assert box_distance(c, *lid).min() > 1e-3
    # the lifting fingertip at the insert: its centre r + face_gap in front of the container's face, under the lip
    m = demo.mounts[demo.finger]
    tip = to_world(demo.insert, m[:3, :3] @ [0.0, demo.tip_y, 0.0] + m[:3, 3])
    tc = demo.rot.T @ (tip - demo.centre)
    assert -tc[1] - hy == pytest.approx(demo.tip_r + demo.face_gap, abs=1e-9)
    assert -tc[1] - hy < task.lip - 2e-3  # at least 2 mm of lip over the tip's centre
    assert hz + gap - (tc[2] + demo.tip_r) == pytest.approx(demo.under_clear, abs=1e-9)
    # the fingers point at the container (hand +z along the container's +y, pitched down)
    axis = demo.rot.T @ demo.insert[:3, 2]
    assert axis[1] > 0.95 and axis[2] < 0 and abs(axis[0]) < 1e-9


def test_lid_open_phase_rides_on_the_lid_ahead_of_it_at_a_bounded_rate(hand):
    task, demo = build("lid_flick", 1, hand)
    wrist, t, theta = demo.start_wrist.copy(), 0.0, 0.0
    m = demo.mounts[demo.finger]
    tip_local = m[:3, :3] @ [0.0, demo.tip_y, 0.0] + m[:3, 3]
    turns = []
    for _ in range(60):
        cmd = demo.command(lid_view(task, t, wrist, theta, demo.fingers))
        assert_valid(cmd, demo)
        pressing = [f for f, p in enumerate(cmd.pushes) if p]
        if demo.phase != "open":
            assert pressing == [] and not cmd.done
        else:
            assert pressing == [demo.finger]
            push = cmd.pushes[demo.finger][0]
            assert 0.3 <= np.linalg.norm(push.force) <= 0.5
            assert push.force[2] > 0  # presses the outer side toward the hand's axis (finger +z): up
            turns.append(demo.turned)
            assert demo.turned <= theta + demo.lead + 1e-9
            # riding: the lifting fingertip sits where the insert put it, in the lid's (turned) frame
            tip = to_world(cmd.wrist, tip_local)
            r = rotvec_matrix(demo.hinge_axis * demo.turned)
            back = r.T @ (tip - demo.pivot) + demo.pivot
            want = to_world(demo.insert, tip_local) + [0.0, 0.0, demo.press_in]
            assert np.allclose(back, want, atol=1e-9)
            theta = min(demo.turned, math.radians(75))  # the lid follows the hand
        wrist, t = cmd.wrist, t + 0.1
        if cmd.done:
            break
    assert cmd.done and theta >= task.open_angle
    steps = np.diff([0.0, *turns])
    assert steps.max() <= demo.open_rate * 0.1 + 1e-9 and steps.min() > 0


def test_lid_hand_stops_turning_at_its_limit(hand):
    task, demo = build("lid_flick", 4, hand)
    wrist, t = demo.start_wrist.copy(), 0.0
    for _ in range(80):
        cmd = demo.command(lid_view(task, t, wrist, math.radians(140), demo.fingers))  # seen far open
        assert_valid(cmd, demo)
        wrist, t = cmd.wrist, t + 0.1
    assert demo.turned == pytest.approx(demo.config.open_limit)


def test_lid_angle_read_from_the_pose(hand):
    task, demo = build("lid_flick", 2, hand)
    for deg in (0.0, 10.0, 45.0, 70.0):
        view = lid_view(task, 0.0, demo.start_wrist, math.radians(deg), demo.fingers)
        assert math.degrees(demo.lid_angle(view)) == pytest.approx(deg, abs=1e-6)


def berry_view(task, time, wrist, forces, fingers):
    return DemoView(time=time, wrist=wrist, object_poses={"berry": np.eye(4)},
                    finger_vertices=tuple(f.vertices for f in fingers), broken={"berry": False},
                    contact_forces={("berry", f"finger{f}"): np.array([v, 0.0, 0.0]) for f, v in enumerate(forces)})


def test_berry_descends_around_the_berry_then_closes_by_feel_and_lifts_once_held(hand):
    task, demo = build("berry_pick", 5, hand)
    wrist, t = demo.start_wrist.copy(), 0.0
    while t + 0.1 <= demo.t_descend + 1e-9:
        cmd = demo.command(berry_view(task, t, wrist, [0, 0, 0], demo.fingers))
        assert_valid(cmd, demo)
        assert all(p == () for p in cmd.pushes)
        wrist, t = cmd.wrist, t + 0.1
    # the first closing frame finishes the descent; nothing felt yet: every pad's force rises, the wrist holds
    before = []
    for _ in range(4):
        cmd = demo.command(berry_view(task, t, wrist, [0, 0, 0], demo.fingers))
        assert_valid(cmd, demo)
        before.append([np.linalg.norm(p[0].force) for p in cmd.pushes])
        if len(before) > 1:
            assert cmd.wrist[2, 3] == pytest.approx(wrist[2, 3])
        wrist, t = cmd.wrist, t + 0.1
    assert np.allclose(wrist[:2, 3], task.position[:2])
    # fingers straight down: every rest tip centre sits `below` under the berry's centre, around it
    for f in range(3):
        m = demo.mounts[f]
        tip = to_world(wrist, m[:3, :3] @ [0.0, demo.tip_y, 0.0] + m[:3, 3])
        assert tip[2] == pytest.approx(task.position[2] - demo.below, abs=1e-9)
        assert np.linalg.norm(tip[:2] - task.position[:2]) == pytest.approx(0.05, abs=1e-3)
    assert np.all(np.diff(before, axis=0) > 0)
    assert demo.held_at is None
    # two fingers hold, one does not: still no lift, the third keeps closing
    cmd = demo.command(berry_view(task, t, wrist, [demo.grip, demo.grip, 0.0], demo.fingers))
    f2 = [np.linalg.norm(p[0].force) for p in cmd.pushes]
    assert f2[2] > before[-1][2] and f2[0] == pytest.approx(before[-1][0]) and demo.held_at is None
    wrist, t = cmd.wrist, t + 0.1
    # all three hold: the lift starts after the delay, the wrist rises
    z0 = wrist[2, 3]
    for _ in range(6):
        cmd = demo.command(berry_view(task, t, wrist, [demo.grip * 1.2] * 3, demo.fingers))
        assert_valid(cmd, demo)
        wrist, t = cmd.wrist, t + 0.1
    assert demo.held_at is not None and wrist[2, 3] > z0 + 0.01
    # squeezing too hard (over twice the grip) eases that finger's pad
    p_before = demo.push.copy()
    demo.command(berry_view(task, t, wrist, [3 * demo.grip, demo.grip, demo.grip], demo.fingers))
    assert demo.push[0] < p_before[0] and demo.push[1] == pytest.approx(p_before[1])


def test_berry_pads_never_exceed_max_push(hand):
    task, demo = build("berry_pick", 6, hand)
    wrist, t = demo.start_wrist.copy(), 0.0
    for _ in range(60):
        cmd = demo.command(berry_view(task, t, wrist, [0, 0, 0], demo.fingers))
        assert_valid(cmd, demo)
        wrist, t = cmd.wrist, t + 0.1
    assert np.allclose(demo.push, demo.config.max_push)


@pytest.mark.parametrize("name", ["lid_flick", "berry_pick"])
def test_demonstrators_are_deterministic_per_seed_and_vary_across_seeds(name, hand):
    def trace(seed):
        task, demo = build(name, seed, hand)
        wrist, t, out = demo.start_wrist.copy(), 0.0, []
        for _ in range(15):
            view = (lid_view(task, t, wrist, 0.0, demo.fingers) if name == "lid_flick"
                    else berry_view(task, t, wrist, [0.1, 0.1, 0.1], demo.fingers))
            cmd = demo.command(view)
            forces = [np.linalg.norm(p[0].force) if p else 0.0 for p in cmd.pushes]
            out.append(np.concatenate([cmd.wrist[:3, 3], forces]))
            wrist, t = cmd.wrist, t + 0.1
        return np.array(out)

    a, b, c = trace(11), trace(11), trace(12)
    assert np.array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    # the variation is the demonstrator's own, not only the task's: same task, another demo stream
    task, _ = build(name, 11, hand)
    fingers, mounts, points = hand
    start = start_wrist_pose(task.bodies(), points, 0.01)
    cls = LidFlickDemonstrator if name == "lid_flick" else BerryPickDemonstrator
    d1 = cls(task, start_wrist=start, fingers=fingers, mounts=mounts, rng=demo_rng(11))
    d2 = cls(task, start_wrist=start, fingers=fingers, mounts=mounts, rng=demo_rng(99))
    assert (d1.height, d1.pad) != (d2.height, d2.pad)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lid_flick", "berry_pick"])
def test_one_demonstration_succeeds_in_the_world(name):
    """One episode end to end in the IPC world (seed 0, coarse mesh, world dt 0.05 s): the task's detector
    reports success well inside its time limit."""
    from kinesoft.tasks.demonstrator import EpisodeConfig, run_episode

    r = run_episode(name, 0, EpisodeConfig(time_limit=4.0))
    assert r.success, r.reason
    assert r.sim_time <= 3.5
