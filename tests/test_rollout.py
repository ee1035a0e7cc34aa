"""Tests of kinesoft.tasks.rollout (`kinesoft rollout`): the Wilson interval and the table on known counts (pure),
a tiny policy rolled out end to end on the cheapest task in the virtual world (coarse mesh, short time limit),
filmstrips and JSON, a mismatched checkpoint, and the missing-viser message of --view."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import rigs
from kinesoft.tasks.rollout import (
    RolloutConfig,
    TrialResult,
    failure_kind,
    format_table,
    run_rollout,
    start_wrist_pose,
    summarise,
    wilson_interval,
)

ELEMENT = 1e-2  # m: the coarsest finger mesh the tests use (~250 vertices), a few ms per world step


# ---------------------------------------------------------------------------------------------------------------
# Pure functions
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k, n", [(17, 20), (0, 20), (20, 20), (1, 2), (7, 13)])
def test_wilson_interval_matches_scipy(k, n):
    from scipy.stats import binomtest

    ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(ref.low, abs=1e-9) and hi == pytest.approx(ref.high, abs=1e-9)


def test_wilson_interval_known_values_and_bad_counts():
    lo, hi = wilson_interval(17, 20)
    assert (round(lo, 4), round(hi, 4)) == (0.6396, 0.9476)  # the textbook 17/20 interval
    assert wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(0, 10)[1] == pytest.approx(1.959964**2 / (10 + 1.959964**2), rel=1e-6)
    a, b = wilson_interval(3, 11)
    c, d = wilson_interval(8, 11)
    assert (a, b) == pytest.approx((1 - d, 1 - c))  # symmetric in success / failure
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes <= trials"):
        wilson_interval(5, 4)


def test_failure_kinds_summary_and_table():
    assert failure_kind("timed out after 8.00 s (limit 8.00 s): lid at 3 deg < 60 deg") == "timed out"
    assert failure_kind("crushed: 2.31 N > 2.00 N") == "crushed"
    assert failure_kind("dropped") == "dropped"
    assert failure_kind("error: CommandRangeError: wrist outside") == "error"
    reasons = ["picked: 21 mm", "crushed: 3.0 N > 2.0 N", "timed out after 1.00 s (limit 1.00 s): x",
               "timed out after 1.00 s (limit 1.00 s): y", "picked: 25 mm"]
    res = [TrialResult(trial=i, seed=100 + i, success=r.startswith("picked"), reason=r, frames=10, sim_time_s=1.0,
                       wall_s=0.5, inference_ms=3.0) for i, r in enumerate(reasons)]
    s = summarise(res)
    assert s["trials"] == 5 and s["successes"] == 2 and s["success_rate"] == pytest.approx(0.4)
    assert s["failure_reasons"] == {"timed out": 2, "crushed": 1}
    assert s["wilson95"] == pytest.approx(list(wilson_interval(2, 5)))
    text = format_table("berry_pick", "kinesoft", res, s)
    lo, hi = wilson_interval(2, 5)
    assert f"success 2/5 = 40.0 % (95 % Wilson interval {100 * lo:.1f}-{100 * hi:.1f} %)" in text
    assert "timed out x2" in text and "crushed x1" in text
    assert len(text.splitlines()) == 2 + 5 + 2


def test_start_pose_puts_the_fingertips_above_the_scene():
    from kinesoft.tasks import make_task
    from kinesoft.tasks.rollout import hand_rest_points

    pts = hand_rest_points(ELEMENT)
    for name in ("lid_flick", "berry_pick"):
        bodies = make_task(name, 3).bodies()
        pose = start_wrist_pose(bodies, pts, clearance=0.01)
        world_pts = pts @ pose[:3, :3].T + pose[:3, 3]
        top = max(float(b.vertices()[:, 2].max()) for b in bodies)
        assert world_pts[:, 2].min() == pytest.approx(top + 0.01, abs=1e-9)
        centre = np.vstack([b.vertices() for b in bodies])[:, :2].mean(axis=0)
        np.testing.assert_allclose(pose[:2, 3], centre, atol=1e-12)
        assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3))


def test_true_vertices_follow_the_world_mesh_onto_the_estimators():
    from scipy.spatial.transform import Rotation

    from kinesoft.hand import mesh_finger
    from kinesoft.tasks.base import task_hand
    from kinesoft.tasks.rollout import truth_to_estimator_mesh

    finger = task_hand().fingers[0]  # the task world's finger
    world = mesh_finger(finger, element_size=ELEMENT).vertices
    same = truth_to_estimator_mesh(ELEMENT, world)
    np.testing.assert_allclose(same([world] * 3), np.stack([world] * 3), atol=1e-12)  # the same mesh: identity
    fine = mesh_finger(finger, element_size=8e-3).vertices  # another mesh of the same finger
    to_fine = truth_to_estimator_mesh(ELEMENT, fine)
    np.testing.assert_allclose(to_fine([world])[0], fine, atol=1e-12)  # the rest maps to the estimator's rest
    b = np.array([0.01, -0.02, 0.005])
    np.testing.assert_allclose(to_fine([world + b])[0], fine + b, atol=1e-12)  # a translation carries over
    # An affine displacement (A - I) x + b is interpolated exactly, at the point of the world mesh each estimator
    # vertex was embedded at: itself when inside, the nearest point when its finer, rounder surface pokes out.
    mesh = mesh_finger(finger, element_size=ELEMENT)
    tet, bary = mesh.locate(fine, tol=0.5 * ELEMENT)
    at = np.einsum("nj,njd->nd", bary, world[mesh.tets[tet]])
    gap = np.linalg.norm(at - fine, axis=1)
    # measured mean / max 0.31 / 2.6 mm on the hollow finger (solid: 0.39 / 2.7)
    assert gap.max() < 0.5 * ELEMENT and gap.mean() < 1e-3 and (gap < 1e-9).any()
    a = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
    moved = to_fine([world @ a.T + b, world, world @ a.T])
    np.testing.assert_allclose(moved[0], fine + at @ (a - np.eye(3)).T + b, atol=1e-12)
    np.testing.assert_allclose(moved[1], fine, atol=1e-12)
    with pytest.raises(ValueError, match="world mesh"):
        to_fine([world[:10]])


# ---------------------------------------------------------------------------------------------------------------
# End to end on the virtual world
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    yield from rigs.one_compute_thread()


@pytest.fixture(scope="module")
def stand_in():
    """A linear shape estimator on the coarse mesh (tests/rigs.py), fitted on a handful of tendon poses."""
    pytest.importorskip("ipctk")
    import rigs
    from kinesoft.sim import FingerSim, SimConfig
    from kinesoft.tasks.base import task_hand

    sim = FingerSim(task_hand().fingers[0], config=SimConfig(element_size=ELEMENT, tol_step=1e-5, tol_residual=1e-3))
    strains, verts, x0 = [], [], None
    for a in np.linspace(-1.0, 1.0, 3):
        for b in np.linspace(-1.0, 1.0, 3):
            st = sim.solve(servo_angles=np.array([a, b]), x0=x0)
            x0 = st.vertices
            strains.append(st.sensor_strain)
            verts.append(st.vertices)
    est = rigs.LinearStandIn(sim.rest_vertices.copy(), np.asarray(strains), np.asarray(verts))
    est.surface_faces = sim.surface_faces  # what the live view draws
    return est


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory, stand_in) -> Path:
    from kinesoft.policy import PolicyConfig, TrainPolicyConfig, run_train_policy
    from kinesoft.policy.synthetic import write_synthetic_demos

    d = tmp_path_factory.mktemp("rollout")
    data = write_synthetic_demos(d / "demos.zarr", episodes=2, frames=16, rest=stand_in.rest_vertices,
                                 points_per_frame=32, seed=1)
    net = PolicyConfig(down_dims=(16, 32), n_points=32, state_hidden=64, state_dim=32, point_dim=32, step_dim=32,
                       workspace_low=(-0.15, -0.15, -0.05), workspace_high=(0.15, 0.15, 0.25))
    run_train_policy(TrainPolicyConfig(data=data, out=d / "policy", epochs=2, progress=False, net=net))
    return d / "policy"


def _cfg(tmp_path: Path, ckpt: Path, **kw) -> RolloutConfig:
    from kinesoft.control import DirectionFitConfig

    quick = DirectionFitConfig(amplitudes=(0.5,), settle=0.05, samples=2, rest_samples=10, rest_settle=0.05)
    base = RolloutConfig(task="berry_pick", ckpt=ckpt, trials=2, seed=500, element_size=ELEMENT, time_limit=0.3,
                         world_dt=0.01, directions=quick, out=tmp_path / "out", progress=False)
    return replace(base, **kw)


def test_rollout_runs_end_to_end_and_writes_table_json_and_filmstrips(tmp_path, stand_in, tiny_policy, capsys):
    rep = run_rollout(_cfg(tmp_path, tiny_policy, filmstrip=True, filmstrip_panels=3), estimator=stand_in)
    out = capsys.readouterr().out
    assert len(rep.results) == 2
    assert [r.seed for r in rep.results] == [500, 501]  # held-out seeds: seed + trial
    for r in rep.results:
        # An untrained policy does not pick the berry in 0.3 s: the detector's time-out, with what was missing.
        assert not r.success and r.reason.startswith("timed out"), r.reason
        # Judged at t = 0, 0.1, 0.2, 0.3 s; the last observation, at the limit, ends the trial before acting.
        assert r.frames == 3 and r.sim_time_s == pytest.approx(0.3, abs=1e-6)
        assert "after 0.30 s (limit 0.30 s)" in r.reason
        assert r.inference_ms > 0
        png = Path(r.filmstrip)
        assert png.is_file() and png.stat().st_size > 5_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert "success 0/2 = 0.0 %" in out and "timed out x2" in out
    j = json.loads(rep.json_path.read_text())
    assert j["format"] == "kinesoft-rollout" and j["complete"] and j["task"] == "berry_pick"
    assert j["policy"]["kind"] == "kinesoft" and j["summary"]["trials"] == 2 and j["summary"]["successes"] == 0
    lo, hi = wilson_interval(0, 2)
    assert j["summary"]["wilson95"] == pytest.approx([lo, hi])
    assert {"seed", "success", "reason", "frames", "sim_time_s", "wall_s"} <= set(j["trials"][0])
    # The two trials saw different berries: the seeds changed the task.
    from kinesoft.tasks import make_task

    assert make_task("berry_pick", 500).position != make_task("berry_pick", 501).position


def test_rollout_traces_the_policy_before_its_first_trial(tmp_path, stand_in, tiny_policy, monkeypatch):
    """The first chunk traces the networks (5 s for a bottle policy, against 15-30 ms a chunk): the rollout does
    it before the trials (timings warmup_s), so no trial's inference time includes it."""
    import torch

    from kinesoft.policy import model

    calls = []
    trace, warm_up = torch.jit.trace, model.DiffusionPolicy.warm_up

    def counted_trace(*a, **k):
        calls.append("trace")
        return trace(*a, **k)

    def counted_warm_up(self):
        s = warm_up(self)
        calls.append("warmed")
        return s

    monkeypatch.setattr(torch.jit, "trace", counted_trace)
    monkeypatch.setattr(model.DiffusionPolicy, "warm_up", counted_warm_up)
    rep = run_rollout(_cfg(tmp_path, tiny_policy), estimator=stand_in)
    assert len(rep.results) == 2 and all(r.frames == 3 for r in rep.results)  # the trials ran chunks
    assert calls == ["trace", "trace", "warmed"]  # films and U-Net, both before the first trial
    assert rep.timings["warmup_s"] > 0


def test_rollout_resumes_after_the_trials_already_done(tmp_path, stand_in, tiny_policy, monkeypatch):
    from kinesoft.tasks import rollout as mod

    calls = []
    real = mod._trial
    monkeypatch.setattr(mod, "_trial", lambda cfg, i, *a: calls.append(i) or real(cfg, i, *a))
    first = run_rollout(_cfg(tmp_path, tiny_policy, trials=1, time_limit=0.1), estimator=stand_in)
    second = run_rollout(_cfg(tmp_path, tiny_policy, trials=2, time_limit=0.1), estimator=stand_in)
    assert calls == [0, 1]  # trial 0 was not run again
    assert second.results[0] == first.results[0] and second.results[1].seed == 501
    j = json.loads(second.json_path.read_text())
    assert j["resumed_trials"] == 1 and j["complete"] and len(j["trials"]) == 2
    with pytest.raises(ValueError, match="other settings.*time_limit"):
        run_rollout(_cfg(tmp_path, tiny_policy, trials=2, time_limit=0.2), estimator=stand_in)
    again = run_rollout(_cfg(tmp_path, tiny_policy, trials=1, time_limit=0.2, fresh=True), estimator=stand_in)
    assert calls == [0, 1, 0] and len(again.results) == 1


def test_kinesoft_policy_fed_the_true_vertices(tmp_path, stand_in, tiny_policy, monkeypatch):
    from kinesoft.control import ShapeController
    from kinesoft.policy.runner import PolicyRunner

    seen, truth, hands, tracked = [], [], [], []
    real_obs, real_update = PolicyRunner.observe, ShapeController.update

    def observe(self):
        o = real_obs(self)
        seen.append(o.measurement)
        truth.append(np.stack(self.hand.world_truth_for_evaluation().finger_vertices))
        hands.append(self.hand)
        return o

    def update(self, vertices, target):  # what the 100 Hz controller measured, against the truth of that moment
        tracked.append((np.asarray(vertices), np.stack(hands[-1].world_truth_for_evaluation().finger_vertices)))
        return real_update(self, vertices, target)

    monkeypatch.setattr(PolicyRunner, "observe", observe)
    monkeypatch.setattr(ShapeController, "update", update)
    rep = run_rollout(_cfg(tmp_path, tiny_policy, trials=1, time_limit=0.2, observe="true"), estimator=stand_in)
    assert len(seen) == 3 and rep.results[0].frames == 2
    # The stand-in is on the world's own mesh: the policy saw exactly the true vertices, not the estimate ...
    np.testing.assert_allclose(seen[-1], truth[-1], atol=1e-12)
    assert np.abs(seen[-1] - stand_in.rest_vertices).max() > 1e-4  # and they moved (the test can fail)
    # ... and so did the shape controller at every control step
    assert len(tracked) >= 10
    for measured, true in tracked:
        np.testing.assert_allclose(measured, true, atol=1e-12)
    assert np.abs(tracked[-1][0] - stand_in.rest_vertices).max() > 1e-4
    from kinesoft.policy import PolicyConfig, TrainPolicyConfig, run_train_policy
    from kinesoft.policy.synthetic import write_synthetic_demos

    d = write_synthetic_demos(tmp_path / "s.zarr", episodes=1, frames=8, rest=stand_in.rest_vertices,
                              points_per_frame=32, seed=3)
    net = PolicyConfig(down_dims=(16, 32), n_points=32, state_hidden=64, state_dim=32, point_dim=32, step_dim=32)
    run_train_policy(TrainPolicyConfig(data=d, policy="strain", out=tmp_path / "sp", epochs=1, progress=False,
                                       net=net))
    with pytest.raises(ValueError, match="strain policy"):
        run_rollout(_cfg(tmp_path, tmp_path / "sp", observe="true"), estimator=stand_in)


def test_a_device_error_fails_the_trial_with_its_reason(tmp_path, stand_in, tiny_policy, monkeypatch):
    from kinesoft.devices.protocols import CommandRangeError
    from kinesoft.devices.virtual_world import WorldArm

    def refuse(self, pose):
        raise CommandRangeError("wrist target outside the workspace box")

    monkeypatch.setattr(WorldArm, "move_to", refuse)
    rep = run_rollout(_cfg(tmp_path, tiny_policy, trials=1, time_limit=0.2), estimator=stand_in)
    r = rep.results[0]
    assert not r.success and r.reason == "error: CommandRangeError: wrist target outside the workspace box"
    assert r.frames == 0 and r.inference_ms > 0  # the first chunk was sampled, its first move refused
    assert rep.summary["failure_reasons"] == {"error": 1}


def test_rollout_refuses_a_checkpoint_for_another_mesh(tmp_path, stand_in):
    from kinesoft.policy import PolicyConfig, PolicyMismatchError, TrainPolicyConfig, run_train_policy
    from kinesoft.policy.synthetic import write_synthetic_demos

    other = write_synthetic_demos(tmp_path / "o.zarr", episodes=1, frames=8, n_vertices=12, points_per_frame=32)
    net = PolicyConfig(down_dims=(16, 32), n_points=32, state_hidden=64, state_dim=32, point_dim=32, step_dim=32)
    run_train_policy(TrainPolicyConfig(data=other, out=tmp_path / "w", epochs=1, progress=False, net=net))
    n = stand_in.rest_vertices.shape[0]
    with pytest.raises(PolicyMismatchError, match=f"vertices per finger 12.*has {n}"):
        run_rollout(_cfg(tmp_path, tmp_path / "w"), estimator=stand_in)
    with pytest.raises(ValueError, match="unknown task"):
        run_rollout(_cfg(tmp_path, tmp_path / "w", task="juggling"), estimator=stand_in)


def test_rollout_seeds_must_be_held_out_from_the_demonstrations(tmp_path, stand_in, tiny_policy):
    # The tiny policy's synthetic store recorded episodes on seeds 1000 and 1001.
    with pytest.raises(ValueError, match=r"rollout seeds \[1001\] were demonstration seeds.*not held out"):
        run_rollout(_cfg(tmp_path, tiny_policy, seed=1001), estimator=stand_in)


def test_held_out_check_names_another_task_and_tolerates_a_missing_store(tmp_path):
    from kinesoft.data.demos import DemoSpec, DemoWriter
    from kinesoft.policy import PolicyMismatchError
    from kinesoft.tasks.rollout import check_held_out

    spec = DemoSpec(n_vertices=5, keys=("timestamp", "vertices"), design_hash="x", task={"name": "lid_flick"})
    with DemoWriter(tmp_path / "lid.zarr", spec=spec) as w:
        for seed in (3, 4):
            w.write_episode({"timestamp": np.arange(2) * 0.1, "vertices": np.zeros((2, 3, 5, 3))}, seed=seed,
                            success=True)
    meta = {"training": {"data": str(tmp_path / "lid.zarr")}}
    assert check_held_out(meta, "lid_flick", range(10, 12)) == {"path": str(tmp_path / "lid.zarr"),
                                                               "task": "lid_flick", "seeds": [3, 4]}
    with pytest.raises(ValueError, match=r"\[4\].*not held out"):
        check_held_out(meta, "lid_flick", range(4, 6))
    with pytest.raises(PolicyMismatchError, match="task 'lid_flick'.*not 'berry_pick'"):
        check_held_out(meta, "berry_pick", range(10, 12))
    assert check_held_out({"training": {"data": str(tmp_path / "gone.zarr")}}, "lid_flick", range(4, 6)) is None


def test_strain_policy_rolls_out_with_the_view(tmp_path, stand_in, monkeypatch):
    """The strain policy (StrainTrackingController) end to end, every frame pushed to a real LiveView."""
    pytest.importorskip("viser")
    from kinesoft.policy import PolicyConfig, TrainPolicyConfig, run_train_policy
    from kinesoft.policy.synthetic import write_synthetic_demos
    from kinesoft.view.live import LiveView

    data = write_synthetic_demos(tmp_path / "d.zarr", episodes=2, frames=16, rest=stand_in.rest_vertices,
                                 points_per_frame=32, seed=2)
    net = PolicyConfig(down_dims=(16, 32), n_points=32, state_hidden=64, state_dim=32, point_dim=32, step_dim=32,
                       use_camera=False)
    run_train_policy(TrainPolicyConfig(data=data, policy="strain", out=tmp_path / "p", epochs=1, progress=False,
                                       net=net))
    shown = []
    real = LiveView.update

    def update(self, vertices, **kw):
        shown.append((np.asarray(vertices).shape, kw["strain"].shape, kw["targets"], kw["status"].note))
        return real(self, vertices, **kw)

    monkeypatch.setattr(LiveView, "update", update)
    rep = run_rollout(_cfg(tmp_path, tmp_path / "p", trials=1, time_limit=0.2, view=True, port=0),
                      estimator=stand_in)
    n = stand_in.rest_vertices.shape[0]
    assert rep.results[0].frames == 2 and not rep.results[0].success
    assert len(shown) == 3  # every observation, t = 0, 0.1, 0.2 s
    assert all(v == (3, n, 3) and e == (3, 4) and t is None for v, e, t, _ in shown)  # estimated shapes, no targets
    assert "trial 0 (seed 500)" in shown[-1][3] and "timed out" in shown[-1][3]


def test_view_without_viser_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'kinesoft\[view\]'"):
        run_rollout(_cfg(tmp_path, tmp_path / "never-read", view=True))


def test_cli_parses_rollout(tmp_path):
    from kinesoft import cli

    cfg = cli.parse(["rollout", "--task", "lid_flick", "--ckpt", str(tmp_path / "p"), "--trials", "3",
                     "--filmstrip", "--view"])
    assert isinstance(cfg, RolloutConfig)
    assert cfg.task == "lid_flick" and cfg.trials == 3 and cfg.filmstrip and cfg.view
