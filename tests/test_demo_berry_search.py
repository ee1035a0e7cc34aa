"""The berry-pick demonstrator's optional search: with `search_after` set, a demonstrator whose fingers do not all
hold the berry raises the wrist at `search_speed`, and the lift starts from wherever the search got to; without
it (the default) the wrist waits at the bottom. Hand-made DemoViews, no world."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("ipctk")

from kinesoft.tasks import make_task  # noqa: E402
from kinesoft.tasks.demo_berry import BerryPickDemonstrator  # noqa: E402
from kinesoft.tasks.demonstrator import DemoView, demo_rng, nominal_fingers  # noqa: E402
from kinesoft.tasks.rollout import hand_rest_points, start_wrist_pose  # noqa: E402

ELEMENT = 8e-3


@pytest.fixture(scope="module")
def hand():
    fingers, mounts = nominal_fingers(ELEMENT)
    return fingers, mounts, hand_rest_points(ELEMENT)


def _demo(hand, **config):
    fingers, mounts, points = hand
    task = make_task("berry_pick", 3)
    cls = type("Demo", (BerryPickDemonstrator,), {"config": replace(BerryPickDemonstrator.config, **config)})
    demo = cls(task, start_wrist=start_wrist_pose(task.bodies(), points, 0.01), fingers=fingers, mounts=mounts,
               rng=demo_rng(3))
    return task, demo


def _run(task, demo, until: float, felt=lambda t: (0.0, 0.0, 0.0)):
    """Command frames from t = 0 to `until` s; returns [(t_end, wrist z)]."""
    wrist, t, out = demo.start_wrist.copy(), 0.0, []
    while t < until - 1e-9:
        f = felt(t)
        view = DemoView(time=t, wrist=wrist, object_poses={"berry": np.eye(4)},
                        finger_vertices=tuple(x.vertices for x in demo.fingers), broken={"berry": False},
                        contact_forces={("berry", f"finger{i}"): np.array([v, 0.0, 0.0]) for i, v in enumerate(f)})
        wrist = demo.command(view).wrist
        t += 0.1
        out.append((t, float(wrist[2, 3])))
    return np.array(out)


def test_without_search_the_wrist_waits_at_the_bottom(hand):
    task, demo = _demo(hand)
    z = _run(task, demo, 2.0)
    after = z[z[:, 0] > demo.t_descend + 0.1]
    assert np.allclose(after[:, 1], demo.down_z)


def test_search_raises_the_wrist_until_held_then_lifts_from_there(hand):
    task, demo = _demo(hand, search_after=0.3, search_speed=0.01)
    held_from = math.ceil(10 * (demo.t_descend + 0.6) - 1e-6) / 10  # a frame start: the grip is felt from here on
    z = _run(task, demo, 2.0, felt=lambda t: (1.0, 1.0, 1.0) if t >= held_from - 1e-9 else (0.0, 0.0, 0.0))
    searching = z[(z[:, 0] > demo.t_descend + 0.3 + 1e-9) & (z[:, 0] <= held_from + 1e-9)]
    expect = demo.down_z + 0.01 * (searching[:, 0] - demo.t_descend - 0.3)
    np.testing.assert_allclose(searching[:, 1], expect, atol=1e-9)
    assert searching[-1, 1] > demo.down_z + 0.002  # it went up while nothing held
    # held: the search stops; after lift_delay the wrist rises at lift_speed from the height the search reached
    base = demo.base_z
    assert base == pytest.approx(searching[-1, 1], abs=1e-9)
    later = z[z[:, 0] > held_from + demo.config.lift_delay + 1e-9]
    np.testing.assert_allclose(later[:, 1], base + demo.lift_speed * (later[:, 0] - held_from - demo.config.lift_delay),
                               atol=1e-9)
