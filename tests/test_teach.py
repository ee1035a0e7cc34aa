"""`kinesoft teach` on the virtual hand: a valid demonstration store, Ctrl-C keeps the episode (flagged), the
virtual teacher reacts to the feedback."""

from __future__ import annotations

import numpy as np
import pytest

from kinesoft.data.demos import open_demos
from kinesoft.view.session import SessionSpec
from kinesoft.view.teach import TeachConfig, TeacherConfig, VirtualTeacher, run_teach


def _cfg(out, **kw) -> TeachConfig:
    # coarse virtual hand (8 mm mesh), no camera, half-second episodes: seconds, not minutes
    base = dict(out=out, episodes=1, session=SessionSpec(element_size=8e-3, camera=False),
                teacher=TeacherConfig(duration=0.5), progress=False)
    base.update(kw)
    return TeachConfig(**base)


def test_teach_writes_a_valid_store(tmp_path):
    out = tmp_path / "t.zarr"
    rep = run_teach(_cfg(out, floor_frames=1))
    ds = open_demos(out)
    assert rep.episodes == [0] and rep.incomplete == [] and ds.n_episodes == 1 and ds.n_frames == 5
    assert ds.episode_complete.tolist() == [True] and ds.episode_seed.tolist() == [0]
    ep = ds.episode(0)
    assert "truth/vertices" in ep and "points" not in ep
    from kinesoft.hand import FingerDesign, mesh_finger

    n = mesh_finger(FingerDesign.moe()).n_vertices  # the shipped estimator's mesh: the default finger's
    assert ep["vertices"].shape == (5, 3, n, 3) and np.isfinite(ep["vertices"]).all()
    assert ep["truth/vertices"].shape[2] == ds.attrs["n_truth_vertices"] < n  # the coarse simulation mesh
    np.testing.assert_allclose(np.diff(ep["timestamp"]), 0.1, atol=1e-6)  # 10 Hz frames
    assert ep["resistance_daq"].shape == (5, 40, 3, 4) and np.isfinite(ep["resistance_daq"]).all()
    np.testing.assert_allclose(ep["resistance_daq"][:, -1], ep["resistance"], rtol=1e-6)
    assert ep["servo_released"].all() and np.isnan(ep["servo_angles"]).all()
    assert np.isfinite(ep["strain"]).all() and np.abs(ep["strain"]).max() > 1e-4  # the teacher bent the fingers
    assert ds.attrs["task"]["feedback"] is True and ds.attrs["estimator"]["design_hash"]
    assert abs(sum(rep.levels.values()) - 1.0) < 1e-9 and rep.distance_mm_mean > 0
    # the floor search starts at servos 0 (the finger at rest), so it can only end at or below the deformation
    fl = rep.floor
    assert fl["frames_per_episode"] == 1 and len(fl["per_episode"]) == 1
    assert 0.0 <= fl["floor_mm_mean"] <= fl["deformation_mm_mean"] + 1e-9 and fl["deformation_mm_mean"] > 0.05


def test_ctrl_c_mid_teach_keeps_the_episode_flagged_and_resumes(tmp_path):
    out = tmp_path / "t.zarr"

    def interrupt(e: int, i: int) -> None:
        if e == 1 and i == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_teach(_cfg(out, episodes=3, flush_seconds=60.0), on_frame=interrupt)
    ds = open_demos(out)
    assert ds.episode_ends.tolist() == [5, 8] and ds.incomplete_episodes() == [1]
    assert ds.episode_seed.tolist() == [0, 1]
    # the next run reports and keeps it, and records the episodes still missing (seed 1 again, then 2)
    rep = run_teach(_cfg(out, episodes=3))
    ds = open_demos(out)
    assert rep.episodes == [2, 3] and ds.episode_seed.tolist() == [0, 1, 1, 2]
    assert ds.incomplete_episodes() == [1] and ds.complete_seeds() == {0, 1, 2}


def test_virtual_teacher_eases_off_on_red():
    from kinesoft.devices.virtual import VirtualHand, VirtualHandConfig

    hand = VirtualHand(VirtualHandConfig(element_size=8e-3))
    t = VirtualTeacher(hand, TeacherConfig(duration=2.0, drag=(0.2, 0.3)), seed=3)
    mid = 0.5  # a second into the first gesture's hold
    before = [np.linalg.norm(p[0].force) for p in t.loads(mid).pushes]
    t.react(np.array([2, 0, 1]))  # finger 0 red, 1 green, 2 amber
    after = [np.linalg.norm(p[0].force) for p in t.loads(mid).pushes]
    assert after[0] < 0.75 * before[0]  # eased off, and without the drag
    assert abs(t.loads(mid).pushes[0][0].force[1]) < 1e-12
    assert after[1] == pytest.approx(before[1]) and after[2] == pytest.approx(before[2])
    for _ in range(40):
        t.react(np.array([0, 0, 0]))
    assert t.gain[0] > 0.95 and t.drag_on[0]
    t.start(3)
    np.testing.assert_allclose([np.linalg.norm(p[0].force) for p in t.loads(mid).pushes], before)


def test_view_runs_on_the_virtual_hand(tmp_path):
    pytest.importorskip("viser")
    from kinesoft.view.run import ViewConfig, run_view

    rep = run_view(ViewConfig(session=SessionSpec(element_size=8e-3, points_per_frame=64), duration=0.25, port=0))
    assert rep["frames"] == 3


def test_calibrate_and_track_view_hooks():
    pytest.importorskip("viser")
    from types import SimpleNamespace

    from kinesoft.hand import HandDesign
    from kinesoft.shape import load_pretrained
    from kinesoft.view.hooks import calibration_view, play_tracking

    est = load_pretrained("moe")
    r0 = np.full((3, 4), 1e4)
    rec = SimpleNamespace(resistance=np.stack([r0, r0 * 1.01]), r0=r0, timestamps=np.array([0.0, 0.1]),
                          points=[np.zeros((5, 3)), np.ones((5, 3)) * 0.05])
    view, cb = calibration_view(rec, est, HandDesign.moe(), fit_phi=True, port=0)
    try:
        x = np.zeros((3, 9))
        x[:, -1] = np.radians(10.0)  # phi = 10 deg on every finger
        cb(1, x.ravel(), 0.5)
        assert all(h is not None for h in view.fingers) and view.cloud is not None
        nominal = HandDesign.moe().mounts[0].rotation
        assert not np.allclose(view.mounts[0, :3, :3], nominal)  # the view follows the search's phi
    finally:
        view.close()
    ref_v = np.stack([est.rest_vertices.numpy()] * 3)[None].repeat(2, axis=0)
    reference = SimpleNamespace(shape_at=lambda t: ref_v[0])
    log = SimpleNamespace(t=np.array([0.0, 0.01]), command=np.zeros((2, 3, 2)))
    res = SimpleNamespace(achieved=ref_v, log=log, error=np.zeros((2, 3)))
    play_tracking(SimpleNamespace(estimator=est, reference=reference), {"shape": res}, port=0, speed=100.0)
