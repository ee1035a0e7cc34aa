"""Scripted demonstrators of bottle unscrewing and container unlidding (issue 11, section 3).

The unit tests drive a demonstrator with views from a tiny kinematic stand-in of the task (no FEM, no contact):
an ideal grip that turns or lifts the object with the wrist once the pads press, or a grip that always slips.
They check what the person does: pushes that are valid pads near the fingertips pressing the right way, a wrist
that stays in the arm's workspace and turns about the cap's axis, re-grips and retries, the end of the
demonstration, determinism per seed and variation across seeds. One real episode per task is marked slow.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinesoft.devices.virtual import VirtualArm, VirtualArmConfig
from kinesoft.tasks import make_task
from kinesoft.tasks.demo_bottle import BottleUnscrewDemonstrator
from kinesoft.tasks.demo_container import ContainerUnlidDemonstrator
from kinesoft.tasks.demonstrator import DemoView, demo_rng, make_demonstrator, nominal_fingers
from kinesoft.tasks.rollout import hand_rest_points, start_wrist_pose

ELEMENT = 8e-3
FRAME = 0.1


@pytest.fixture(scope="module")
def hand_geometry():
    """(fingers: 3 FingerRest on the 8 mm world mesh, mounts [3, 4, 4], rest points [P, 3] hand frame)."""
    fingers, mounts = nominal_fingers(ELEMENT)
    return fingers, mounts, hand_rest_points(ELEMENT)


def make(task_name, seed, geometry):
    fingers, mounts, rest = geometry
    task = make_task(task_name, seed)
    bodies = task.bodies()
    start = start_wrist_pose(bodies, rest, 0.01)
    demo = make_demonstrator(task_name, task, start_wrist=start, fingers=fingers, mounts=mounts,
                             rng=demo_rng(seed))
    return task, {b.name: b.matrix() for b in bodies}, demo


def view(t, wrist, poses, broken):
    return DemoView(time=t, wrist=wrist, object_poses={k: v.copy() for k, v in poses.items()}, finger_vertices=(),
                    broken=dict(broken), contact_forces={})


def gripping(cmd, demo, fraction=0.99):
    """True when every finger is pressed inward (+z, toward the hand axis) with >= fraction of the grip force."""
    return all(len(p) == 1 and p[0].force[2] >= fraction * demo.grip_force for p in cmd.pushes)


def check_pushes(cmd, n_fingers):
    """Pads are single broad pushes near the fingertip, 0.2-1.2 N, pressing across the finger (no pull along it
    beyond a tenth of the force)."""
    assert len(cmd.pushes) == n_fingers
    for pushes in cmd.pushes:
        assert len(pushes) <= 1
        for p in pushes:
            f = np.asarray(p.force)
            assert 0.07 <= p.center[1] <= 0.115
            assert 0.010 <= p.radius <= 0.015
            assert 0.0 < np.linalg.norm(f) <= 1.2
            assert abs(f[1]) <= 0.1 * np.linalg.norm(f)


def rz_angle(wrist, start):
    """Angle rad of the wrist's turn about world z relative to the start orientation."""
    r = wrist[:3, :3] @ start[:3, :3].T
    assert np.allclose(r[2], [0, 0, 1], atol=1e-9) and np.allclose(r[:, 2], [0, 0, 1], atol=1e-9)
    return math.atan2(r[1, 0], r[0, 0])


def run_bottle(seed, geometry, *, slips=False, frames=80):
    """Drive the bottle demonstrator with a stand-in cap that turns with the wrist while gripped (unless slips)
    and comes off after task.turns turns; returns (task, demo, commands, cap angles)."""
    task, poses, demo = make("bottle_unscrew", seed, geometry)
    arm = VirtualArm(VirtualArmConfig())
    wrist, theta, broken, held = demo.start_wrist.copy(), 0.0, False, False
    last_angle, cmds, thetas = 0.0, [], []
    cap0 = poses["cap"].copy()
    for k in range(frames):
        cmd = demo.command(view(k * FRAME, wrist, poses, {"cap": broken, "bottle": False}))
        check_pushes(cmd, 3)
        arm.move_to(cmd.wrist)  # raises outside the workspace / for a non-rigid pose
        angle = rz_angle(cmd.wrist, demo.start_wrist)
        turn = math.remainder(angle - last_angle, 2 * math.pi)
        held = gripping(cmd, demo) and not slips
        if held:
            theta += turn
            if broken:  # free and held: the cap rises with the hand
                poses["cap"][2, 3] += cmd.wrist[2, 3] - wrist[2, 3]
        if not broken:
            poses["cap"][2, 3] = cap0[2, 3] + task.pitch * theta / (2 * math.pi)
            broken = theta >= 2 * math.pi * task.turns
        last_angle, wrist = angle, cmd.wrist
        cmds.append(cmd)
        thetas.append(theta)
        if cmd.done:
            break
    return task, demo, cmds, thetas


def test_bottle_demonstrator_grips_turns_counter_clockwise_about_the_cap_and_lifts_it(hand_geometry):
    task, demo, cmds, thetas = run_bottle(0, hand_geometry)
    assert cmds[-1].done, "the demonstration never finished"
    axis = make_task("bottle_unscrew", 0).bodies()[1].matrix()[:2, 3]
    start = demo.start_wrist
    assert all(np.allclose(c.wrist[:2, 3], axis, atol=1e-9) for c in cmds)  # the wrist turns about the cap axis
    angles = np.unwrap([rz_angle(c.wrist, start) for c in cmds])
    assert np.all(np.diff(angles) >= -1e-12)  # an ideal grip never needs turning back
    assert angles[-1] >= 2 * math.pi * task.turns - 1e-9  # counter-clockwise seen from above, a full turn
    # it first goes down (fingertips around the cap), only then presses
    first_grip = next(k for k, c in enumerate(cmds) if any(c.pushes))
    assert cmds[first_grip].wrist[2, 3] < start[2, 3] - 0.015
    assert not any(any(c.pushes) for c in cmds[:first_grip])
    # pads press inward (the outer side, toward the hand axis) while turning
    turning = [c for c, d in zip(cmds[1:], np.diff(angles), strict=True) if d > 0]
    assert turning and all(gripping(c, demo) for c in turning)
    # off the thread, the hand rises with the cap more than the task's lift, gripping
    off = next(k for k, th in enumerate(thetas) if th >= 2 * math.pi * task.turns)
    assert cmds[-1].wrist[2, 3] - cmds[off].wrist[2, 3] >= task.lift
    assert gripping(cmds[-1], demo)
    # slowly, from the frame it sees the cap free: no still, closed hand but the one after the press
    assert demo.config.settle_time == 0.0
    assert 0.0 < cmds[off + 1].wrist[2, 3] - cmds[off].wrist[2, 3] <= demo.config.lift_speed[1] * FRAME + 1e-9


def test_bottle_demonstrator_can_hold_still_before_the_lift(hand_geometry, monkeypatch):
    from dataclasses import replace

    monkeypatch.setattr(BottleUnscrewDemonstrator, "config",
                        replace(BottleUnscrewDemonstrator.config, settle_time=0.5))
    task, demo, cmds, thetas = run_bottle(0, hand_geometry)
    assert cmds[-1].done
    off = next(k for k, th in enumerate(thetas) if th >= 2 * math.pi * task.turns)
    z_off = cmds[off].wrist[2, 3]
    rise = next(k for k in range(off + 1, len(cmds)) if cmds[k].wrist[2, 3] > z_off + 1e-9)
    assert (rise - off - 1) * FRAME >= 0.5 - 1e-9
    assert all(gripping(c, demo) and np.allclose(c.wrist, cmds[off].wrist) for c in cmds[off + 1:rise])
    assert len(cmds) * FRAME <= 0.5 * task.time_limit  # a short demonstration


def test_bottle_demonstrator_regrips_when_the_cap_slips(hand_geometry):
    task, demo, cmds, thetas = run_bottle(1, hand_geometry, slips=True, frames=60)
    assert max(thetas) == 0.0 and not cmds[-1].done
    angles = np.unwrap([rz_angle(c.wrist, demo.start_wrist) for c in cmds])
    # turned up to its turn per grip, let go, turned back with the pads off, pressed again
    back = int(np.argmax(np.diff(angles) < -1e-9))
    assert back > 0 and angles[back] >= demo.turn_per_grip - 1e-6
    assert not any(cmds[back + 1].pushes)
    again = [k for k in range(back + 1, len(cmds)) if gripping(cmds[k], demo)]
    assert again, "never gripped again"
    assert angles[again[0]] == pytest.approx(0.0, abs=1e-9)  # back where the first grip closed


def run_container(seed, geometry, *, snap_rise=None, frames=70):
    """Drive the container demonstrator with a stand-in lid that rises with the wrist once gripped and lets go
    after the wrist rose snap_rise m while gripping (None: it never comes off, the grip slips)."""
    task, poses, demo = make("container_unlid", seed, geometry)
    arm = VirtualArm(VirtualArmConfig())
    wrist, broken, grip_z = demo.start_wrist.copy(), False, None
    cmds = []
    for k in range(frames):
        cmd = demo.command(view(k * FRAME, wrist, poses, {"lid": broken, "container": False}))
        check_pushes(cmd, 3)
        arm.move_to(cmd.wrist)
        assert np.allclose(cmd.wrist[:3, :3], demo.start_wrist[:3, :3])  # straight up and down
        assert np.allclose(cmd.wrist[:2, 3], demo.start_wrist[:2, 3])
        held = gripping(cmd, demo)
        if held and grip_z is None:
            grip_z = cmd.wrist[2, 3]
        if not held:
            grip_z = None
        if held and snap_rise is not None and grip_z is not None and cmd.wrist[2, 3] - grip_z >= snap_rise:
            broken = True
        if broken and held:
            poses["lid"][2, 3] += cmd.wrist[2, 3] - wrist[2, 3]
        wrist = cmd.wrist
        cmds.append(cmd)
        if cmd.done:
            break
    return task, demo, cmds, poses


def test_container_demonstrator_spreads_lowers_around_the_rim_grips_and_lifts_the_lid_clear(hand_geometry):
    task, demo, cmds, poses = run_container(0, hand_geometry, snap_rise=0.004)
    assert cmds[-1].done
    lid0 = make_task("container_unlid", 0).bodies()[1].matrix()[2, 3]
    assert poses["lid"][2, 3] - lid0 >= task.clear
    # the first pads spread the fingers (inner side pressed outward, -z), and the hand goes down spread
    first = next(c for c in cmds if any(c.pushes))
    assert all(p[0].force[2] < 0 for p in first.pushes)
    grip = next(k for k, c in enumerate(cmds) if gripping(c, demo))
    grip_z = cmds[grip].wrist[2, 3]
    lowering = [c for c in cmds[:grip] if grip_z + 1e-9 < c.wrist[2, 3] < demo.start_wrist[2, 3] - 1e-9]
    assert lowering and all(p and p[0].force[2] < 0 for c in lowering for p in c.pushes)
    # at the grip, the straight fingertips' lowest point is level with the rim: between a tip radius below the
    # lid's bottom face and its top face
    low = cmds[grip].wrist[2, 3] - demo.tip_depth
    lid_top, lid_bottom = lid0 + task.lid_half[2], lid0 - task.lid_half[2]
    assert lid_bottom - demo.tip_radius - 0.004 <= low <= lid_top
    assert 0.007 <= demo.tip_radius <= 0.011  # the MOE hemispherical tip (8.75 mm) on the 8 mm mesh
    # lifting only while gripping
    z = [c.wrist[2, 3] for c in cmds]
    assert all(gripping(cmds[k + 1], demo) for k in range(grip, len(cmds) - 1) if z[k + 1] > z[k])
    assert len(cmds) * FRAME <= 0.5 * task.time_limit


def test_container_demonstrator_opens_goes_back_and_grips_harder_when_the_grip_slips(hand_geometry):
    task, demo, cmds, _ = run_container(3, hand_geometry, snap_rise=None, frames=60)
    assert not cmds[-1].done and demo.retries >= 1
    inward = [max(p[0].force[2] for p in c.pushes) if all(c.pushes) else 0.0 for c in cmds]
    grips = [f for f in inward if f > 0]
    assert max(grips) > min(grips) * 1.1  # the retry presses harder
    assert max(grips) <= demo.config.max_grip_force + 1e-9
    fresh = make("container_unlid", 3, hand_geometry)[2]
    assert fresh.pad_height < demo.pad_height <= demo.config.max_pad_height  # and nearer the fingertip
    z = np.array([c.wrist[2, 3] for c in cmds])
    lift = int(np.argmax(np.diff(z) > 0))  # the first frame it lifts from
    assert lift > 0 and inward[lift] > 0
    assert z[lift:].max() - z[lift] >= demo.config.retry_rise - 1e-9
    assert (np.diff(z[lift:]) < 0).any()  # it went back down


@pytest.mark.parametrize("name,cls", [("bottle_unscrew", BottleUnscrewDemonstrator),
                                      ("container_unlid", ContainerUnlidDemonstrator)])
def test_demonstrators_are_deterministic_per_seed_and_vary_across_seeds(hand_geometry, name, cls):
    def trace(seed):
        _, poses, demo = make(name, seed, hand_geometry)
        assert isinstance(demo, cls)
        out = []
        wrist = demo.start_wrist
        for k in range(25):
            cmd = demo.command(view(k * FRAME, wrist, poses, {}))
            wrist = cmd.wrist
            out.append(np.concatenate([cmd.wrist.ravel()] + [np.r_[p[0].center, p[0].force, p[0].radius]
                                                               for p in cmd.pushes if p]))
        return out

    a, b, c = trace(5), trace(5), trace(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert any(x.shape != y.shape or not np.allclose(x, y) for x, y in zip(a, c, strict=True))


def test_an_episode_goes_on_for_after_success_and_fails_if_the_success_is_lost():
    from kinesoft.tasks.base import Outcome
    from kinesoft.tasks.demonstrator import past_success

    ok, going = Outcome(True, True, "cap off, 10.2 mm up"), Outcome(False, False, "in progress")
    dropped = Outcome(False, False, "cap off, 4.0 mm up")
    # 0 s: the success frame ends the episode, as before the option
    assert past_success(ok, 1.0, None, 0.0) == (ok, 1.0)
    assert past_success(going, 0.9, None, 0.6) == (going, None)
    # 0.6 s: not done at 1.0 (first success) or 1.5, done at 1.6 (the world clock's rounding allowed)
    out, first = past_success(ok, 1.0, None, 0.6)
    assert (out.done, out.success, first) == (False, True, 1.0)
    out, first = past_success(ok, 1.5, first, 0.6)
    assert (out.done, first) == (False, 1.0)
    assert past_success(ok, 1.0 + 0.6 - 1e-9, first, 0.6) == (ok, 1.0)
    # the last frame ends it, a success
    assert past_success(ok, 1.2, 1.0, 0.6, last_frame=True) == (ok, 1.0)
    # the cap dropped after the success: a failure that says so
    out, _ = past_success(dropped, 1.3, 1.0, 0.6)
    assert (out.done, out.success) == (True, False)
    assert out.reason == "lost after success: cap off, 4.0 mm up"


def bottle_config_with_after_success(seconds: float):
    """The bottle demonstrator's default config plus an after_success field (none of the shipped ones has it)."""
    from dataclasses import make_dataclass

    base = type(BottleUnscrewDemonstrator.config)
    return make_dataclass("WithAfterSuccess", [("after_success", float, seconds)], bases=(base,), frozen=True)()


def test_a_demonstrator_goes_on_past_success_only_when_its_config_says_so(hand_geometry, monkeypatch):
    """after_success comes from the demonstrator's config (none sets it by default, so the stores recorded
    before it keep their settings)."""
    from kinesoft.tasks.demonstrator import DEMONSTRATORS

    assert {name: make(name, 0, hand_geometry)[2].after_success for name in DEMONSTRATORS} == {
        name: 0.0 for name in DEMONSTRATORS}
    monkeypatch.setattr(BottleUnscrewDemonstrator, "config", bottle_config_with_after_success(0.6))
    assert make("bottle_unscrew", 0, hand_geometry)[2].after_success == 0.6


@pytest.mark.slow
@pytest.mark.parametrize("name", ["bottle_unscrew", "container_unlid"])
def test_one_demonstration_episode_succeeds(name, monkeypatch):
    """Seed 0 end to end: success well inside the time limit. The bottle's demonstrator, given an after_success
    of 0.6 s, goes on lifting for that long after the success frame, the cap held (the episode would fail
    otherwise)."""
    from kinesoft.tasks.demonstrator import EpisodeConfig, demonstrator_class, run_episode

    pytest.importorskip("ipctk")
    if name == "bottle_unscrew":
        monkeypatch.setattr(BottleUnscrewDemonstrator, "config", bottle_config_with_after_success(0.6))
    seen = []
    result = run_episode(name, 0, EpisodeConfig(), on_frame=lambda k, hand, arm, o: seen.append(
        (float(hand._world_for_evaluation().time), o.success, float(arm.wrist_pose()[2, 3]))))
    assert result.success, result.reason
    after = getattr(demonstrator_class(name).config, "after_success", 0.0)
    first = next(t for t, s, _ in seen if s)
    assert seen[-1][0] - first == pytest.approx(after, abs=1e-6)
    assert all(s for t, s, _ in seen if t >= first)
    if after > 0:  # the wrist kept rising past the success
        z_first = next(z for t, s, z in seen if s)
        assert seen[-1][2] - z_first > 0.004
    assert result.sim_time <= 4.0 + after


def test_container_lid_stays_snapped_on_untouched_and_its_snap_is_within_a_soft_grip():
    """The lid starts clear of the container by more than the barrier's reach: untouched, the snap holds it
    (at 0.1 mm the barrier popped it off in the first step); snap forces stay within what three soft fingers pull
    (<= 1.3 N, see ContainerUnlidTask)."""
    pytest.importorskip("ipctk")
    from kinesoft.world import World, WorldConfig

    for seed in (0, 17):
        task = make_task("container_unlid", seed)
        assert 0.6 <= task.snap_force <= 1.3
        world = World(WorldConfig(dt=0.05), bodies=task.bodies())
        for _ in range(6):
            world.step()
        assert not world.body("lid").broken
        assert not task.evaluate(world).done
