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

from kinesoft.data.demos import mount_matrix  # noqa: E402
from kinesoft.devices.virtual import VirtualArmConfig  # noqa: E402
from kinesoft.hand import HandDesign, mesh_finger  # noqa: E402
from kinesoft.hand.mesh import outer_surface_faces  # noqa: E402
from kinesoft.sim.loads import Push  # noqa: E402
from kinesoft.tasks import make_task  # noqa: E402
from kinesoft.tasks.demo_berry import BerryPickDemonstrator  # noqa: E402
from kinesoft.tasks.demo_lid import LidFlickDemonstrator, tip_geometry  # noqa: E402
from kinesoft.tasks.demonstrator import DemoView, FingerRest, demo_rng, make_demonstrator  # noqa: E402
from kinesoft.tasks.rollout import hand_rest_points, start_wrist_pose  # noqa: E402

ELEMENT = 8e-3  # the world's coarse finger mesh (EpisodeConfig's default)


@pytest.fixture(scope="module")
def hand():
    """(fingers: 3 FingerRest of the coarse MOE mesh, mounts [3, 4, 4], rest points in the hand frame)."""
    hd = HandDesign.moe()
    fingers = []
    for design in hd.fingers:
        mesh = mesh_finger(design, element_size=ELEMENT)
        fingers.append(FingerRest(np.asarray(mesh.vertices), np.unique(outer_surface_faces(design, mesh))))
    mounts = np.stack([mount_matrix(m) for m in hd.mounts])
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


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_lid_fingertip_goes_under_the_lip_in_front_of_the_container_and_the_others_stay_clear(seed, hand):
    task, demo = build("lid_flick", seed, hand)
    rot = demo.rot
    front = rot @ np.array([0.0, -1.0, 0.0])
    hx, hy, hz = task.container_half
    centre = np.array([*task.position, hz + 1e-4])
    # the chosen finger faces the front: its mount sits along the front direction from the wrist
    under = demo.wrist_for_tip(demo.tip_under)
    m = demo.mounts[demo.finger]
    base = to_world(under, m[:3, 3]) - under[:3, 3]
    assert np.dot(base[:2] / np.linalg.norm(base[:2]), front[:2]) > 0.999
    tip = to_world(under, m[:3, :3] @ [0.0, demo.tip_y, 0.0] + m[:3, 3])
    assert np.allclose(tip, demo.tip_under, atol=1e-9)
    ahead = np.dot(tip - centre, front) - hy  # in front of the container's face
    assert demo.tip_r < ahead < demo.tip_r + 1.5e-3
    assert ahead < task.lip  # under the lip (it reaches task.lip in front of the face)
    lid_bottom = centre[2] + hz + 1e-4
    assert lid_bottom - demo.tip_r - 1e-3 < tip[2] < lid_bottom - demo.tip_r + 1e-3  # just below the lip
    # the descent runs clear of the lip: its lowest waypoint's tip is more than a radius in front of it
    assert np.dot(demo.tip_low - centre, front) - hy - task.lip > demo.tip_r
    # the other two fingertips at the lowest point are outside the container's footprint (and the lid's)
    for f in range(demo.n_fingers):
        if f == demo.finger:
            continue
        mf = demo.mounts[f]
        p = rot.T @ (to_world(under, mf[:3, :3] @ [0.0, demo.tip_y, 0.0] + mf[:3, 3]) - centre)
        assert p[2] < hz  # beside the container, below its top: its footprint must be a radius away
        gap = math.hypot(max(abs(p[0]) - hx, 0.0), max(p[1] - hy, -p[1] - hy - task.lip, 0.0))
        assert gap > demo.tip_r + 1e-3, f"finger {f} tip {p} m (container frame) hits the container"


def test_lid_commands_follow_the_phases_and_the_lid(hand):
    task, demo = build("lid_flick", 1, hand)
    wrist, t, theta = demo.start_wrist.copy(), 0.0, 0.0
    steps = []
    for _ in range(40):
        cmd = demo.command(lid_view(task, t, wrist, theta, demo.fingers))
        assert_valid(cmd, demo)
        pressing = [f for f, p in enumerate(cmd.pushes) if p]
        if demo.phase in ("approach", "descend", "move in"):
            assert pressing == []
        else:
            assert pressing == [demo.finger]
            push = cmd.pushes[demo.finger][0]
            assert 0.4 <= np.linalg.norm(push.force) <= 0.6
            assert push.force[2] > 0  # presses the outer side toward the hand's axis (finger +z)
        if demo.phase == "arc":
            steps.append(np.linalg.norm(cmd.wrist[:3, 3] - wrist[:3, 3]))
            theta = min(theta + math.radians(5), math.radians(80))  # the lid opens as pushed
        elif demo.phase == "lift" and t > 1.3:
            theta = math.radians(10)  # the tip broke the detent
        wrist, t = cmd.wrist, t + 0.1
        if cmd.done:
            break
    assert demo.phase == "arc" and cmd.done
    assert max(steps) <= demo.config.max_step + 1e-9
    # on the arc the wrist moved up and back toward the hinge
    back = demo.rot @ np.array([0.0, 1.0, 0.0])
    assert wrist[2, 3] > demo.wrist_for_tip(demo.tip_under)[2, 3] + 0.02
    assert np.dot(wrist[:3, 3] - demo.wrist_for_tip(demo.tip_under)[:3, 3], back) > 0.01


def test_lid_angle_read_from_the_pose(hand):
    task, demo = build("lid_flick", 2, hand)
    for deg in (0.0, 10.0, 45.0, 70.0):
        view = lid_view(task, 0.0, demo.start_wrist, math.radians(deg), demo.fingers)
        assert math.degrees(demo.lid_angle(view)) == pytest.approx(deg, abs=1e-6)


def test_lid_lift_stops_rising_when_the_lid_does_not_catch(hand):
    task, demo = build("lid_flick", 4, hand)
    wrist, t = demo.start_wrist.copy(), 0.0
    for _ in range(60):
        cmd = demo.command(lid_view(task, t, wrist, 0.0, demo.fingers))
        wrist, t = cmd.wrist, t + 0.1
    assert demo.phase == "lift"
    assert wrist[2, 3] <= demo.wrist_for_tip(demo.tip_under)[2, 3] + demo.config.lift_max + 1e-9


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
    assert (d1.lift_speed, d1.height, d1.pad) != (d2.lift_speed, d2.height, d2.pad)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lid_flick", "berry_pick"])
def test_one_demonstration_succeeds_in_the_world(name):
    """One episode end to end in the IPC world (seed 0, coarse mesh, world dt 0.05 s): the task's detector
    reports success well inside its time limit."""
    from kinesoft.tasks.demonstrator import EpisodeConfig, run_episode

    r = run_episode(name, 0, EpisodeConfig(time_limit=4.0))
    assert r.success, r.reason
    assert r.sim_time <= 3.5
