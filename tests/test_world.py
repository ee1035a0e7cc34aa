"""Physics of kinesoft.world against closed forms: friction on an incline, a pinch, a detent, joints, breakaway,
FEM fingers closing on an object; no surface interpenetration anywhere (ipctk's exact test, every step)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("ipctk")

from kinesoft.world import (  # noqa: E402
    Breakaway,
    Detent,
    FixedJoint,
    HingeJoint,
    PrismaticJoint,
    RigidBody,
    ScrewJoint,
    SurfaceMesh,
    World,
    WorldConfig,
    WorldError,
    box_mesh,
    cylinder_mesh,
)
from kinesoft.world.bodies import rotvec_matrix  # noqa: E402

G = 9.81


def run(world: World, steps: int, check=True) -> list:
    """Step `steps` times; after every step assert no interpenetration (and a positive gap)."""
    out = []
    for _ in range(steps):
        st = world.step()
        if check:
            assert not world.has_intersections(), f"surfaces interpenetrate at t = {world.time} s"
            assert world.min_distance() > 0.0
        out.append(st)
    return out


def incline_world(mu: float, angle_deg: float = 30.0):
    """A 2 cm block (40 g) resting on a fixed slab tilted by angle about y (downhill = +x' along the slab)."""
    rot = rotvec_matrix([0.0, math.radians(angle_deg), 0.0])  # slab frame -> world; slab top normal = rot @ z
    slab = box_mesh([0.2, 0.1, 0.01])
    slab_v = (slab.vertices - [0, 0, 0.01]) @ rot.T  # top face through the origin
    h = 0.01
    block = RigidBody("block", box_mesh([h, h, h]), mass=0.04, rotation=rot,
                      position=rot @ np.array([0.0, 0.0, h + 5e-5]), friction=mu)
    cfg = WorldConfig(dt=0.01, table=None, eps_v=1e-3)
    world = World(cfg, bodies=[block], statics=[("slab", SurfaceMesh(slab_v, slab.faces), mu)])
    downhill = rot @ np.array([-1.0, 0.0, 0.0])  # gravity's component along the slab points to -x' tilted down
    downhill = downhill if downhill[2] < 0 else -downhill
    return world, block, downhill


def test_block_on_30_degree_incline_sticks_at_mu_07():
    world, block, downhill = incline_world(0.7)
    start = block.pose()[1].copy()
    run(world, 30)
    slid = float((block.pose()[1] - start) @ downhill)
    # Smoothed friction lets a stuck contact creep below eps_v (1 mm/s): at most 0.3 mm in 0.3 s.
    assert abs(slid) < 3e-4, f"block slid {slid * 1e3:.3f} mm at mu = 0.7 > tan 30"
    assert float(block.velocity @ downhill) < 1e-3


def test_block_on_30_degree_incline_slides_at_mu_04_with_analytic_acceleration():
    world, block, downhill = incline_world(0.4)
    run(world, 10)
    v1, t1 = float(block.velocity @ downhill), world.time
    run(world, 20)
    v2, t2 = float(block.velocity @ downhill), world.time
    a = (v2 - v1) / (t2 - t1)
    expected = G * (math.sin(math.radians(30)) - 0.4 * math.cos(math.radians(30)))  # 1.507 m/s^2
    # Tolerance: IPC's smoothing (eps_v = 1 mm/s) is negligible at ~0.3 m/s sliding; the barrier's normal force
    # and implicit Euler agree with the closed form to ~1 %; 3 % stated.
    assert a == pytest.approx(expected, rel=0.03)


def pinch_world(normal_force: float, mu: float = 0.5):
    """A 50 g cylinder (axis z, r 15 mm) held only by two rigid pads pressed from +-x by normal_force N each on
    prismatic joints; gravity -z, no table."""
    r = 0.015
    cyl = RigidBody("cylinder", cylinder_mesh(r, 0.02, 16), mass=0.05, friction=mu)
    gap = 5e-5
    pads = []
    for side in (-1.0, 1.0):
        pad = RigidBody(f"pad{int(side)}", box_mesh([0.005, 0.015, 0.015]), mass=0.02, friction=mu,
                        position=(side * (r + 0.005 + gap), 0.0, 0.0),
                        joint=PrismaticJoint(axis=(1.0, 0.0, 0.0), drive=-side * normal_force))
        pads.append(pad)
    world = World(WorldConfig(dt=0.01, table=None, eps_v=1e-3), bodies=[cyl, *pads])
    return world, cyl


def test_pinch_holds_a_50g_cylinder_when_friction_exceeds_its_weight_share():
    # mu F_n = 0.5 * 0.8 = 0.40 N per pad > m g / 2 = 0.245 N
    world, cyl = pinch_world(0.8)
    run(world, 20)
    drop = -float(cyl.pose()[1][2])
    assert drop < 5e-4, f"cylinder dropped {drop * 1e3:.2f} mm although mu F_n > m g / 2"
    assert abs(cyl.velocity[2]) < 2e-3


def test_pinch_lets_the_cylinder_slip_when_friction_is_short_of_its_weight_share():
    # mu F_n = 0.5 * 0.3 = 0.15 N per pad < 0.245 N: it slides down with a = g - 2 mu F_n / m = 3.81 m/s^2
    world, cyl = pinch_world(0.3)
    run(world, 3)  # the pads settle on it first
    v1, t1 = cyl.velocity[2], world.time
    run(world, 7)  # (after ~35 mm it leaves the pads and falls freely)
    a = -(cyl.velocity[2] - v1) / (world.time - t1)
    assert a == pytest.approx(G - 2 * 0.5 * 0.3 / 0.05, rel=0.03)


def lid_world(torque: float, detent_torque: float = 0.01):
    """A 40 x 40 x 4 mm lid hinged about world x at its edge, a detent at 0 holding up to detent_torque N m, a
    constant opening torque; no gravity (so the closed form is the detent alone)."""
    hinge = HingeJoint(axis=(1.0, 0.0, 0.0), pivot=(0.0, -0.02, 0.0), detent=Detent(torque=detent_torque),
                       drive=torque, damping=2e-4)
    lid = RigidBody("lid", box_mesh([0.02, 0.02, 0.002]), mass=0.02, joint=hinge, position=(0.0, 0.0, 0.0))
    world = World(WorldConfig(dt=0.01, table=None, gravity=(0.0, 0.0, 0.0)), bodies=[lid])
    return world, hinge


def test_hinged_lid_stays_shut_below_its_detent_torque():
    world, hinge = lid_world(0.9 * 0.01)
    run(world, 40)
    assert abs(hinge.theta) < hinge.detent.width, f"lid opened to {math.degrees(hinge.theta):.1f} deg"


def test_hinged_lid_opens_past_60_degrees_above_its_detent_torque():
    world, hinge = lid_world(1.1 * 0.01)
    run(world, 40)
    assert hinge.theta > math.radians(60), f"lid only reached {math.degrees(hinge.theta):.1f} deg"


def test_screw_cap_advances_by_its_pitch_and_comes_free_after_one_turn():
    pitch = 0.004
    screw = ScrewJoint(axis=(0.0, 0.0, 1.0), pivot=(0.0, 0.0, 0.0), drive=2e-3, pitch=pitch,
                       release_angle=2 * math.pi, damping=1e-4)
    cap = RigidBody("cap", cylinder_mesh(0.015, 0.005, 12), mass=0.01, joint=screw)
    world = World(WorldConfig(dt=0.01, table=None, gravity=(0.0, 0.0, 0.0)), bodies=[cap])
    z0 = cap.pose()[1][2]
    while not cap.broken and world.time < 3.0:
        run(world, 1, check=False)
        if not cap.broken:  # on the thread: axial travel = pitch * turns
            assert cap.pose()[1][2] - z0 == pytest.approx(pitch * screw.theta / (2 * math.pi), abs=1e-9)
    assert cap.broken, "the cap never came off its thread"
    assert cap.pose()[1][2] - z0 == pytest.approx(pitch, rel=0.05)


@pytest.mark.parametrize("pull, breaks", [(0.5, False), (2.0, True)])
def test_breakaway_lets_go_only_above_its_force(pull, breaks):
    berry = RigidBody("berry", box_mesh([0.005] * 3), mass=0.005, joint=FixedJoint(breakaway=Breakaway(max_force=1.0)))
    berry.external_force = np.array([0.0, 0.0, pull])
    world = World(WorldConfig(dt=0.01, table=None, gravity=(0.0, 0.0, 0.0)), bodies=[berry])
    run(world, 5, check=False)
    assert berry.broken == breaks
    if breaks:
        assert berry.velocity[2] > 0  # free, pulled away
    else:
        assert np.allclose(berry.pose()[1], 0.0)


def test_free_body_falls_with_g_and_comes_to_rest_on_the_table():
    cube = RigidBody("cube", box_mesh([0.01] * 3), density=500.0, position=(0.0, 0.0, 0.03))
    world = World(WorldConfig(dt=0.01), bodies=[cube])
    run(world, 5)
    assert cube.velocity[2] == pytest.approx(-G * world.time, rel=1e-6)  # implicit Euler: exact for constant g
    run(world, 30)
    z = cube.pose()[1][2]
    assert 0.01 < z < 0.01 + 2e-4  # resting within the barrier's reach dhat of the table
    assert abs(cube.velocity[2]) < 1e-3


def test_initial_interpenetration_is_refused():
    cube = RigidBody("cube", box_mesh([0.01] * 3), position=(0.0, 0.0, 0.005))  # half inside the table
    with pytest.raises(WorldError, match="intersecting"):
        World(WorldConfig(), bodies=[cube])


@pytest.fixture(scope="module")
def coarse_hand():
    from kinesoft.hand import HandDesign
    from kinesoft.sim import FingerSim, SimConfig

    hd = HandDesign.moe()
    return hd, [FingerSim(fd, config=SimConfig(element_size=8e-3)) for fd in hd.fingers]


def test_fem_fingers_close_on_a_cylinder_without_interpenetration(coarse_hand):
    """The three coarse FEM fingers (quasi-static) on a wrist pointing down close their tendons around a 50 g
    cylinder on the table: they touch it, push it no further than their contact allows, never pass through."""
    hd, sims = coarse_hand
    for s in sims:
        s.solver.invalidate()
    length = float(sims[0].rest_vertices[:, 1].max())
    wrist = np.eye(4)
    wrist[:3, :3] = np.diag([1.0, -1.0, -1.0])  # hand +z (along the fingers) -> world -z
    wrist[:3, 3] = (0.0, 0.0, length + 0.02)
    cyl = RigidBody("cyl", cylinder_mesh(0.02, 0.03, 16), mass=0.05, position=(0.0, 0.0, 0.0301))
    world = World(WorldConfig(dt=0.05), fingers=sims, mounts=hd.mounts, wrist=wrist, bodies=[cyl])
    for i in range(8):
        for k, s in enumerate(sims):
            world.set_finger_load(k, tendon_displacement=s.servo_to_tendon_displacement([0.15 * (i + 1), 0.0]))
        st = run(world, 1)[0]
        assert st.converged
    forces = world.contact_forces()
    touching = [k for k in range(3) if np.linalg.norm(forces.get((f"finger{k}", "cyl"), np.zeros(3))) > 1e-3]
    assert len(touching) == 3, f"fingers touching the cylinder: {touching}; forces {forces}"
    # the cylinder stays on the table (resting within dhat of it, pushed down by no more than the barrier allows)
    assert forces[("cyl", "table")][2] > 0
    assert 0.03 < cyl.pose()[1][2] < 0.03 + 2e-4 + 1e-4
    assert world.tendon_tension(0).max() > 0


def test_wrist_moves_the_fingers_rigidly(coarse_hand):
    hd, sims = coarse_hand
    world = World(WorldConfig(dt=0.01, table=None, gravity=(0.0, 0.0, 0.0)), fingers=sims, mounts=hd.mounts)
    before = world.surface_positions()
    pose = np.eye(4)
    pose[:3, :3] = rotvec_matrix([0.0, 0.0, 0.3])
    pose[:3, 3] = (0.01, 0.02, 0.03)
    world.set_wrist(pose)
    world.step()
    after = world.surface_positions()
    assert np.allclose(after, before @ pose[:3, :3].T + pose[:3, 3], atol=1e-6)


def test_world_devices_serve_the_protocols_and_see_the_object():
    from kinesoft.devices import Arm, DepthCamera, Hand
    from kinesoft.devices.virtual import VirtualHandConfig
    from kinesoft.devices.virtual_world import WorldArm, WorldHand, WristCamera

    wrist = np.eye(4)
    wrist[:3, :3] = np.diag([1.0, -1.0, -1.0])
    wrist[:3, 3] = (0.0, 0.0, 0.15)
    cube = RigidBody("cube", box_mesh([0.012] * 3), mass=0.03, position=(0.0, 0.0, 0.0121))
    hand = WorldHand(VirtualHandConfig(element_size=8e-3), WorldConfig(dt=0.05), bodies=[cube], wrist=wrist)
    arm, cam = WorldArm(hand), WristCamera(hand)
    assert isinstance(hand, Hand) and isinstance(cam, DepthCamera) and isinstance(arm, Arm)
    r0, _ = hand.read_resistance()
    hand.command_servos(np.tile([0.6, 0.0], (3, 1)))
    hand.step(0.1)
    r1, t1 = hand.read_resistance()
    assert t1 == pytest.approx(0.1)
    assert np.abs(r1 / r0 - 1).max() > 0.01  # the tendons bent the fingers: the sensors see it
    points, label = cam._capture_labelled()
    names = hand._world_for_evaluation().component_names()
    seen = {names[i] for i in np.unique(label)}
    assert "cube" in seen and "table" in seen, seen
    assert cam.capture().points.shape[1] == 3
    # the arm moves the wrist (and the camera with it): the table recedes in the hand frame
    up = wrist.copy()
    up[2, 3] += 0.05
    arm.move_to(up)
    hand.step(0.05)
    assert np.allclose(arm.wrist_pose(), up)
    truth = hand.world_truth_for_evaluation()
    assert truth.object_poses["cube"][2, 3] == pytest.approx(0.012, abs=3e-4)
    pts2, lab2 = cam._capture_labelled()
    table = names.index("table")
    assert pts2[lab2 == table][:, 2].mean() > points[label == table][:, 2].mean() + 0.04


def test_bench_world_reports_one_json_object():
    import json

    from kinesoft.world.bench import BenchWorldConfig, run_bench_world

    out = run_bench_world(BenchWorldConfig(seconds=0.2, dt=0.1, substeps=1, fine_dt=None, gap=False, one_core=False))
    json.dumps(out)
    assert out["steps"] == 2 and out["seconds_per_simulated_second"] > 0
    assert out["finger_vertices"] > 100 and out["contact_vertices"] > 3 * 100
    assert not out["intersections"]


@pytest.mark.parametrize("pull, breaks", [(0.0, False), (3.0, True)])
def test_breakaway_counts_friction_drag(pull, breaks):
    """A welded block pressed from below by a slab with 1 N: the weld carries ~1 N normal. Dragging the slab
    sideways adds mu N = 0.8 N of friction; the weld (limit 1.15 N) breaks only when friction is counted."""
    block = RigidBody("block", box_mesh([0.01] * 3), mass=0.001, friction=0.8,
                      joint=FixedJoint(breakaway=Breakaway(max_force=1.15)))
    slab = RigidBody("slab", box_mesh([0.03, 0.03, 0.005]), mass=0.05, friction=0.8,
                     position=(0.0, 0.0, -0.01 - 0.005 - 1e-4))
    slab.external_force = np.array([pull, 0.0, 1.0])
    world = World(WorldConfig(dt=0.01, table=None, gravity=(0.0, 0.0, 0.0)), bodies=[block, slab])
    run(world, 8)
    assert block.broken == breaks


def test_world_hand_kinesthetic_push_bends_a_released_finger():
    from kinesoft.devices.virtual import LoadFrame, VirtualHandConfig, surface_push
    from kinesoft.devices.virtual_world import WorldHand

    hand = WorldHand(VirtualHandConfig(element_size=8e-3), WorldConfig(dt=0.05, table=None, gravity=(0.0, 0.0, 0.0)))
    rest, surf = hand._rest_geometry(0)
    push = surface_push(rest, surf, azimuth=0.0, height=0.1, force=0.5)
    hand.apply_load(LoadFrame(pushes=((push,), (), ()), servo_angles=None))
    hand.step(0.05)
    v = hand._truth_for_evaluation().vertices
    tip = rest[:, 1] > rest[:, 1].max() - 2e-3
    assert np.linalg.norm((v[0][tip] - rest[tip]).mean(axis=0)) > 5e-3  # pushed finger bends (> 5 mm at the tip)
    assert np.abs(v[1] - hand._rest_geometry(1)[0]).max() < 1e-6  # the others stay put (no gravity here)


def test_warm_start_reaches_the_same_steps_in_fewer_newton_iterations():
    """Starting Newton from the extrapolated step (bodies' inertial prediction, fingers' shape velocity) changes
    where it starts, not the minimum it finds: the sliding block ends at the same velocity with fewer iterations."""
    results = {}
    for warm in (False, True):
        world, block, downhill = incline_world(0.4)
        world = World(replace(world.config, warm_start=warm), bodies=world.bodies, statics=world.statics)
        stats = run(world, 15)
        results[warm] = (float(block.velocity @ downhill), sum(s.iterations for s in stats),
                         sum(s.warm_started for s in stats))
    (v_cold, it_cold, n_cold), (v_warm, it_warm, n_warm) = results[False], results[True]
    assert n_cold == 0 and n_warm >= 10  # the guess is taken on nearly every step once the block moves
    # the same implicit-Euler steps, to Newton's tolerance: a vertex error of tol_step is tol_step / dt of velocity
    assert v_warm == pytest.approx(v_cold, abs=world.config.tol_step / world.config.dt)
    assert it_warm < 0.8 * it_cold, (it_warm, it_cold)


def test_bench_world_reports_warmup_steady_state_and_the_controller_rate_apart():
    from kinesoft.world.bench import BenchWorldConfig, run_bench_world

    out = run_bench_world(BenchWorldConfig(seconds=0.1, dt=0.05, substeps=1, fine_dt=0.025, servo=0.2, gap=False,
                                           one_core=False))
    assert out["steps"] == 2 and out["fine"]["steps"] == 4
    assert out["dt"] == pytest.approx(0.05) and out["fine"]["dt"] == pytest.approx(0.025)
    assert out["warmup_s"] > 0
    for run_ in (out, out["fine"]):
        assert run_["newton_iterations_max"] >= run_["newton_iterations_mean"] >= 1
        assert run_["friction_solves_mean"] >= 1
        # the figure is the steps' own time: wall time per step times steps per simulated second
        assert run_["seconds_per_simulated_second"] == pytest.approx(run_["step_ms_mean"] / 1e3 / run_["dt"],
                                                                     rel=1e-6)
    with pytest.raises(ValueError, match="fine_dt"):
        run_bench_world(BenchWorldConfig(dt=0.05, fine_dt=0.1, gap=False, one_core=False))


def test_ccd_is_skipped_only_for_moves_too_short_to_reach_any_surface():
    """World._clear (the CCD skip) must say True only where CCD finds the whole move free: a cube resting
    0.1 mm above the table may move 0.015 mm down without a check, not 0.15 mm (which would pass through)."""
    cube = RigidBody("cube", box_mesh([0.01] * 3), density=500.0, position=(0.0, 0.0, 0.0101))
    world = World(WorldConfig(dt=0.01), bodies=[cube])
    x0 = world.surface_positions()
    coll = world._collisions(x0)
    gap = world.min_distance()
    assert 0 < gap < world.config.dhat
    cube_rows = world.vertex_owner == 0
    for drop, clear in ((0.15 * gap, True), (1.5 * gap, False)):
        x1 = x0.copy()
        x1[cube_rows, 2] -= drop
        assert world._clear(x0, x1, coll) == clear
        assert (world._ccd(x0, x1) >= 1.0) == clear  # the short move is free; the long one is not
