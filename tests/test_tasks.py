"""Tasks: seeded randomisation, the scenes they build, success detectors with reasons (no fingers needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("ipctk")

from kinesoft.tasks import TASKS, BerryPickTask, LidFlickTask, make_task, run_tasks  # noqa: E402
from kinesoft.world import World, WorldConfig  # noqa: E402


def test_randomisation_is_seeded_and_varies():
    for name in TASKS:
        a, b, c = make_task(name, 3), make_task(name, 3), make_task(name, 4)
        assert a == b
        assert a != c
    with pytest.raises(ValueError, match="unknown task"):
        make_task("juggling")


def test_tasks_listing_names_every_task_with_its_time_limit():
    listing = run_tasks(None)
    assert {t["name"] for t in listing} == set(TASKS)
    assert all(t["time_limit"] > 0 for t in listing)


def test_lid_flick_detector_success_when_the_lid_is_driven_open_and_timeout_otherwise():
    task = LidFlickTask().randomise(0)
    world = World(WorldConfig(dt=0.02), bodies=task.bodies())
    assert not world.has_intersections()
    lid = world.body("lid")
    lid.joint.drive = 1.5 * task.detent_torque + 0.5 * task.lid_mass * 9.81 * task.container_half[1] * 2
    out = task.evaluate(world)
    while not out.done:
        world.step()
        out = task.evaluate(world)
    assert out.success, out.reason
    assert task.lid_angle(world) >= math.radians(60)
    assert not world.has_intersections()

    shut = World(WorldConfig(dt=0.05), bodies=task.bodies())
    t = task.__class__(time_limit=0.2)
    while not (out := t.evaluate(shut)).done:
        shut.step()
    assert not out.success and "timed out" in out.reason
    assert abs(t.lid_angle(shut)) < math.radians(5)  # gravity and the detent keep it shut


def test_berry_stays_on_its_stem_under_its_weight_and_is_picked_when_pulled_off_and_lifted():
    task = BerryPickTask().randomise(1)
    world = World(WorldConfig(dt=0.02), bodies=task.bodies())
    berry = world.body("berry")
    for _ in range(5):
        world.step()
    assert not berry.broken  # its weight (~0.04 N) is far below the stem force
    berry.external_force = np.array([0.0, 0.0, 2.0 * task.stem_break_force + task.mass * 9.81])
    out = task.evaluate(world)
    while not out.done:
        world.step()
        out = task.evaluate(world)
        if berry.broken:
            berry.external_force = np.array([0.0, 0.0, 1.2 * task.mass * 9.81])  # a gentle lift after the snap
    assert out.success, out.reason


def test_berry_is_crushed_by_a_force_above_its_limit():
    task = BerryPickTask()
    world = World(WorldConfig(dt=0.02), bodies=task.bodies())
    out = task.evaluate(world, peak_force=task.crush_force * 1.5)
    assert out.done and not out.success and out.reason.startswith("crushed")


def test_kinesoft_tasks_cli_lists_them(capsys):
    from kinesoft.cli import parse, run

    assert run(parse(["tasks"])) == 0
    text = capsys.readouterr().out
    assert all(name in text for name in TASKS)


def test_bottle_cap_comes_off_after_one_turn_and_is_picked_when_lifted():
    from kinesoft.tasks import BottleUnscrewTask

    task = BottleUnscrewTask().randomise(2)
    world = World(WorldConfig(dt=0.02), bodies=task.bodies())
    assert not world.has_intersections()
    cap = world.body("cap")
    cap.joint.drive = 3e-3  # N m, unscrewing
    out = task.evaluate(world)
    while not out.done:
        world.step()
        out = task.evaluate(world)
        if cap.broken:
            cap.external_force = np.array([0.0, 0.0, 2.0 * task.cap_mass * 9.81])  # lift it off
    assert out.success, out.reason
    assert not world.has_intersections()


def test_container_unlid_succeeds_on_a_pull_above_the_snap_force_and_fails_when_the_container_slips():
    from kinesoft.tasks import ContainerUnlidTask

    task = ContainerUnlidTask().randomise(0)
    world = World(WorldConfig(dt=0.02), bodies=task.bodies())
    lid = world.body("lid")
    lid.external_force = np.array([0.0, 0.0, 1.5 * task.snap_force])
    out = task.evaluate(world)
    while not out.done:
        world.step()
        out = task.evaluate(world)
    assert out.success, out.reason

    world = World(WorldConfig(dt=0.02), bodies=task.bodies())
    world.body("container").external_force = np.array([2.0, 0.0, 0.0])  # > mu (m_c + m_l) g = 0.94 N: it slides
    while not (out := task.evaluate(world)).done:
        world.step()
    assert not out.success and "slipped" in out.reason


@pytest.mark.parametrize("name", sorted(TASKS))
def test_at_the_time_limit_every_detector_names_what_is_missing_even_a_rounding_error_short(name):
    # 1200 steps of 0.01 s sum to 11.99999999999997 s: the detector must still call it the limit, with the unmet
    # goal in the reason (it used to say "in progress", which told nothing about how far the task got).
    task = make_task(name, 0)
    world = World(WorldConfig(dt=0.01), bodies=task.bodies())
    clock = 0.0
    for _ in range(int(round(task.time_limit / 0.01))):
        clock += 0.01
    assert clock != task.time_limit  # the rounding this test is about
    world.time = clock
    out = task.evaluate(world)
    assert out.done and not out.success and out.reason.startswith("timed out"), out.reason
    assert "in progress" not in out.reason, out.reason
    world.time = task.time_limit - 0.01  # a step short is not the limit
    assert not task.evaluate(world).done
