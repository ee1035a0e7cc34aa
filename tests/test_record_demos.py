"""kinesoft.tasks.record (`kinesoft record-demos`): scripted demonstrations recorded through the device protocols
into a kinesoft-demos store, with a stand-in task (its verdict decided by the seed) and a stand-in demonstrator
registered here, a quick linear estimator, the coarsest world mesh and a 0.3 s time limit: only successes stored,
failures logged with their reasons, resume by episode, the DAQ window, the worker pool, train-policy reads it."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from kinesoft.data.demos import ALL_KEYS, open_demos
from kinesoft.tasks.base import Outcome
from kinesoft.tasks.demonstrator import DemoCommand, Demonstrator
from kinesoft.tasks.lid import LidFlickTask
from kinesoft.tasks.record import (
    RecordDemosConfig,
    VirtualDaqTap,
    attempts_path,
    object_contact_force,
    run_record_demos,
    summary_path,
)

ELEMENT = 1e-2  # m: the coarsest world finger mesh (~250 vertices per finger)
TASK = "standin_lid"
N_EST = 30  # vertices of the stand-in estimator's mesh


@dataclass(frozen=True)
class StandInTask(LidFlickTask):
    """The lid scene; its detector ends every episode at 0.1 s (2 frames), failing seeds = 1 (mod 3)."""

    name: str = TASK
    seed: int = -1
    time_limit: float = 0.3

    def randomise(self, seed: int) -> StandInTask:
        return replace(super().randomise(seed), seed=int(seed))

    def evaluate(self, world) -> Outcome:
        if world.time < 0.1 - 1e-9:
            return Outcome(False, False, "in progress")
        if self.seed % 3 == 1:
            return Outcome(True, False, f"dropped: stand-in failure of seed {self.seed}")
        return Outcome(True, True, "stand-in success")


class StandInDemonstrator(Demonstrator):
    """Presses finger 0 inward with 0.4 N and moves the wrist up 1 mm per frame."""

    def command(self, view) -> DemoCommand:
        from kinesoft.devices.virtual import surface_push

        rest = self.fingers[0]
        push = surface_push(rest.vertices, rest.surface, self.inward_azimuth(0) + math.pi, 0.08, 0.4)
        wrist = np.array(view.wrist, dtype=float)
        wrist[2, 3] += 1e-3
        return DemoCommand(wrist=wrist, pushes=((push,), (), ()))


class TinyEstimator:
    """strain [F, S] -> [F, N_EST, 3] m: a fixed linear map around a fixed rest (a quick stand-in)."""

    kind = "tiny-stand-in"
    n_vertices = N_EST
    design_hash = "tiny"

    def __init__(self):
        rng = np.random.default_rng(0)
        self.rest_vertices = rng.uniform(-0.01, 0.1, (N_EST, 3))
        self.w = rng.normal(0.0, 0.05, (4, N_EST, 3))

    def predict_frame(self, strain):
        return self.rest_vertices + np.einsum("fs,snd->fnd", np.asarray(strain, np.float64), self.w)


def tiny_estimator() -> TinyEstimator:
    return TinyEstimator()


@pytest.fixture
def registered(monkeypatch):
    from kinesoft.tasks import TASKS
    from kinesoft.tasks.demonstrator import DEMONSTRATORS

    monkeypatch.setitem(TASKS, TASK, StandInTask)
    monkeypatch.setitem(DEMONSTRATORS, TASK, f"{__name__}:StandInDemonstrator")


def _cfg(tmp_path: Path, **kw) -> RecordDemosConfig:
    base = dict(task=TASK, episodes=2, out=tmp_path / "demos.zarr", jobs=1, seed=0, element_size=ELEMENT,
                points_per_frame=32, progress=False)
    base.update(kw)
    return RecordDemosConfig(**base)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A store of 2 episodes (seeds 0 and 2; seed 1 fails), recorded in this process."""
    from kinesoft.tasks import TASKS
    from kinesoft.tasks.demonstrator import DEMONSTRATORS

    mp = pytest.MonkeyPatch()
    mp.setitem(TASKS, TASK, StandInTask)
    mp.setitem(DEMONSTRATORS, TASK, f"{__name__}:StandInDemonstrator")
    try:
        cfg = _cfg(tmp_path_factory.mktemp("rec"))
        rep = run_record_demos(cfg, estimator_factory=tiny_estimator)
    finally:
        mp.undo()
    return cfg, rep


# ---------------------------------------------------------------------------------------------------------------
# Pieces
# ---------------------------------------------------------------------------------------------------------------


def test_daq_tap_collects_every_sample_of_a_frame():
    from kinesoft.devices.virtual import VirtualHand, VirtualHandConfig

    hand = VirtualHand(VirtualHandConfig(element_size=ELEMENT))
    tap = VirtualDaqTap(hand, 40)
    rest = tap.rest(40)
    assert rest.shape == (40, 3, 4)
    assert np.ptp(rest, axis=0).max() > 0  # 40 independent noisy samples, not one repeated
    hand.step(0.1)  # 40 DAQ ticks at 400 Hz
    r, t = hand.read_resistance()
    w = tap.window(40)
    assert np.array_equal(w[-1], r) and np.isclose(t, 0.1)
    assert len({tuple(x.ravel()) for x in w}) == 40
    # noise around the same rest shape: the window and the rest agree to a few noise sigmas (0.2 % each)
    assert np.allclose(w.mean(axis=0), rest.mean(axis=0), rtol=3e-3)
    assert np.isnan(tap.window(45)[:5]).all() and np.array_equal(tap.window(45)[5:], w)  # NaN-padded in front
    hand.close()


def test_object_contact_force_sums_the_fingers_on_the_objects():
    forces = {("lid", "finger0"): np.array([0.0, 0.0, 3.0]), ("finger0", "lid"): np.array([0.0, 0.0, -3.0]),
              ("lid", "finger2"): np.array([4.0, 0.0, 0.0]), ("lid", "table"): np.array([0.0, 0.0, 9.0]),
              ("container", "finger1"): np.array([0.0, 1.0, 0.0])}
    assert object_contact_force(forces, ["container", "lid"]) == pytest.approx(8.0)
    assert object_contact_force({}, ["lid"]) == 0.0


# ---------------------------------------------------------------------------------------------------------------
# Recording
# ---------------------------------------------------------------------------------------------------------------


def test_only_successes_are_stored_with_every_key_and_failures_are_counted(recorded, registered):
    from kinesoft.tasks import make_task

    cfg, rep = recorded
    ds = open_demos(cfg.out)
    assert ds.n_episodes == 2 and ds.episode_seed.tolist() == [0, 2]  # seed 1 failed: counted, not stored
    assert ds.episode_success.all() and ds.episode_complete.all()
    assert set(ds.keys) == set(ALL_KEYS)
    spec = ds.spec
    assert spec.daq_samples_per_frame == 40 and spec.n_vertices == N_EST and spec.n_bodies == 2
    ep = ds.episode(1)
    assert np.allclose(ep["timestamp"], [0.0, 0.1])
    assert np.array_equal(ep["resistance_daq"][:, -1], ep["resistance"])  # the window ends at the frame's sample
    assert np.isfinite(ep["resistance_daq"]).all()
    assert np.abs(ep["strain"][0]).max() < 0.01  # R0 measured at rest: the first frame reads ~0 strain
    assert np.abs(ep["strain"][1]).max() > 1e-3  # the push bends finger 0
    assert np.isnan(ep["servo_angles"]).all() and ep["servo_released"].all()
    assert ep["wrist_pose"][1, 2, 3] - ep["wrist_pose"][0, 2, 3] == pytest.approx(1e-3, abs=1e-6)
    assert ep["points"].shape == (2, 32, 3) and np.isfinite(ep["points"]).all()
    # the stored vertices are the estimator's on the stored strains (servos released)
    est = tiny_estimator()
    assert np.allclose(ep["vertices"][1], est.predict_frame(ep["strain"][1]), atol=1e-6)
    # truth apart; the episode's task is rebuilt from the store's task name and the episode's seed
    task = make_task(ds.attrs["task"]["name"], int(ds.episode_seed[1]))
    lid = next(b for b in task.bodies() if b.name == "lid")
    assert np.allclose(ep["truth/object_pose"][0, 1, :3, 3], lid.matrix()[:3, 3], atol=1e-4)
    assert ep["truth/vertices"].shape[:2] == (2, 3) and (ep["truth/contact_force"] >= 0).all()
    # the demonstrator's success rate: attributes, JSON beside the store, attempts log
    s = ds.attrs["record_demos"]
    assert s["attempts"] == 3 and s["successes"] == 2 and s["success_rate"] == pytest.approx(2 / 3)
    assert s["failure_reasons"] == {"dropped": 1} and s["failures"][0]["seed"] == 1
    assert json.loads(summary_path(cfg.out).read_text())["success_rate"] == pytest.approx(2 / 3)
    rows = [json.loads(x) for x in attempts_path(cfg.out).read_text().splitlines()]
    assert "settings" in rows[0] and [r["seed"] for r in rows[1:]] == [0, 1, 2]
    assert [r["episode"] for r in rows[1:]] == [0, None, 1]
    assert rep.stored == 2 and rep.summary["complete"]


def test_a_rerun_resumes_by_episode_and_refuses_other_settings(recorded, registered, tmp_path):
    import shutil

    cfg, _ = recorded
    out = tmp_path / "demos.zarr"
    shutil.copytree(cfg.out, out)
    shutil.copy(attempts_path(cfg.out), attempts_path(out))
    again = run_record_demos(replace(cfg, out=out), estimator_factory=tiny_estimator)
    assert again.summary["this_run"]["attempts"] == 0 and again.stored == 2  # nothing left to do
    more = run_record_demos(replace(cfg, out=out, episodes=3), estimator_factory=tiny_estimator)
    # seeds 0 and 2 stored, 1 failed: only seed 3 is new
    assert more.summary["this_run"]["attempts"] == 1 and open_demos(out).episode_seed.tolist() == [0, 2, 3]
    assert more.summary["attempts"] == 4 and more.summary["successes"] == 3
    with pytest.raises(ValueError, match="points_per_frame"):
        run_record_demos(replace(cfg, out=out, episodes=4, points_per_frame=16), estimator_factory=tiny_estimator)
    fresh = run_record_demos(replace(cfg, out=out, episodes=1, points_per_frame=16, overwrite=True),
                             estimator_factory=tiny_estimator, record_fn=quick_episode)
    assert fresh.stored == 1 and open_demos(out).spec.points_per_frame == 16


def test_a_changed_demonstrator_or_task_default_is_refused_but_old_stores_resume(recorded, registered, tmp_path):
    import dataclasses
    import json
    import shutil

    from kinesoft.tasks.record import recording_settings, settings_differ

    cfg, _ = recorded
    out = tmp_path / "demos.zarr"
    shutil.copytree(cfg.out, out)
    shutil.copy(attempts_path(cfg.out), attempts_path(out))

    @dataclasses.dataclass(frozen=True)
    class DeeperPress:
        below: float = 0.02

    with pytest.MonkeyPatch.context() as mp, pytest.raises(ValueError, match="demonstrator_config"):
        mp.setattr(StandInDemonstrator, "config", DeeperPress(), raising=False)
        run_record_demos(replace(cfg, out=out), estimator_factory=tiny_estimator)
    # a store and log written before these settings were recorded lack them: they still resume
    now = json.loads(json.dumps(recording_settings(cfg), default=str))
    old = {k: v for k, v in now.items() if k not in ("demonstrator_config", "task_parameters")}
    assert settings_differ(old, now) == []
    assert settings_differ({**now, "task_parameters": {"radius": 1.0}}, now) == ["task_parameters"]


def test_ctrl_c_keeps_the_finished_episodes(registered, tmp_path):
    calls = []

    def interrupted_at_seed_2(cfg, seed, estimator):
        calls.append(seed)
        if seed == 2:
            raise KeyboardInterrupt
        return quick_episode(cfg, seed, estimator)

    cfg = _cfg(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        run_record_demos(cfg, estimator_factory=tiny_estimator, record_fn=interrupted_at_seed_2)
    ds = open_demos(cfg.out)
    assert ds.episode_seed.tolist() == [0] and ds.attrs["record_demos"]["interrupted"]
    assert ds.episode_complete.all()
    calls.clear()
    rep = run_record_demos(cfg, estimator_factory=tiny_estimator,
                           record_fn=lambda c, s, e: calls.append(s) or quick_episode(c, s, e))
    assert calls == [2] and rep.stored == 2  # seed 0 kept, seed 1 known to fail: only seed 2 is run


def quick_episode(cfg, seed, estimator):
    """A stand-in for record_episode without physics (runs in the workers): 3 frames of random data, failing seeds
    = 1 (mod 3); the reason reports the worker's core and thread settings."""
    import os

    from kinesoft.data.demos import DemoSpec
    from kinesoft.tasks.demonstrator import EpisodeResult
    from kinesoft.tasks.record import EpisodeRecord, recording_settings

    where = f"cores {sorted(os.sched_getaffinity(0))} omp {os.environ.get('OMP_NUM_THREADS')}"
    ok = seed % 3 != 1
    res = EpisodeResult(seed=seed, success=ok, reason=("done: " if ok else "dropped: ") + where, frames=3,
                        sim_time=0.2, wall_s=0.0, stats={})
    if not ok:
        return EpisodeRecord(result=res)
    spec = DemoSpec(n_vertices=estimator.n_vertices, n_bodies=2, points_per_frame=cfg.points_per_frame,
                    keys=ALL_KEYS, task={"name": cfg.task, "record": recording_settings(cfg)})
    rng = np.random.default_rng(seed)
    frames = {k: rng.normal(size=(3, *spec.frame_shape(k))) for k in spec.keys}
    frames["timestamp"] = np.arange(3) * 0.1 + seed  # tells the episodes apart
    return EpisodeRecord(result=res, frames=frames, spec_attrs=spec.attrs())


def test_worker_processes_run_the_attempts_and_the_parent_stores_them_in_seed_order(registered, tmp_path):
    import os

    cfg = _cfg(tmp_path, episodes=4, jobs=2)
    rep = run_record_demos(cfg, estimator_factory=tiny_estimator, record_fn=quick_episode)
    ds = open_demos(cfg.out)
    assert ds.episode_seed.tolist() == [0, 2, 3, 5]  # 4 successes, seeds 1 and 4 failed
    assert [float(ds.episode(e)["timestamp"][0]) for e in range(4)] == [0.0, 2.0, 3.0, 5.0]
    assert rep.summary["attempts"] == 6 and rep.summary["failure_reasons"] == {"dropped": 2}
    rows = [json.loads(x) for x in attempts_path(cfg.out).read_text().splitlines()[1:]]
    assert [r["seed"] for r in rows] == [0, 1, 2, 3, 4, 5]
    cores = sorted(os.sched_getaffinity(0))
    seen = {r["reason"].split(": ", 1)[1] for r in rows}
    assert all(x.endswith("omp 1") for x in seen)  # one BLAS thread in every worker
    if len(cores) > 1:  # each worker pinned to one core
        assert all(x.startswith("cores [") and x.count(",") == 0 for x in seen)


def dies_at_seed_0(cfg, seed, estimator):
    import os

    if seed == 0:
        os._exit(3)  # a worker killed mid-episode (out of memory, a native crash)
    return quick_episode(cfg, seed, estimator)


def test_a_worker_that_dies_stops_the_run_instead_of_hanging(registered, tmp_path):
    cfg = _cfg(tmp_path, episodes=2, jobs=2)
    with pytest.raises(RuntimeError, match=r"worker process died .* seeds \[0"):
        run_record_demos(cfg, estimator_factory=tiny_estimator, record_fn=dies_at_seed_0)
    s = json.loads(summary_path(cfg.out).read_text())
    assert s["stored"] == 0 and s["attempts"] <= 1  # seed 1 may have failed (logged) before the death was seen


def test_unknown_task_or_missing_demonstrator_is_a_clear_error(tmp_path, monkeypatch):
    from kinesoft.tasks.demonstrator import DEMONSTRATORS

    with pytest.raises(ValueError, match="unknown task"):
        run_record_demos(_cfg(tmp_path, task="juggling"))
    monkeypatch.setitem(DEMONSTRATORS, "lid_flick", "kinesoft.tasks.no_such_module:Nobody")
    with pytest.raises(ValueError, match="cannot be imported"):
        run_record_demos(_cfg(tmp_path, task="lid_flick"))
    with pytest.raises(ValueError, match="episodes"):
        RecordDemosConfig(episodes=0)


def test_train_policy_reads_a_recorded_store(recorded, tmp_path):
    from kinesoft.policy.model import PolicyConfig
    from kinesoft.policy.train import TrainPolicyConfig, prepare

    cfg, _ = recorded
    tiny = PolicyConfig(down_dims=(16, 32), n_points=16, state_hidden=64, state_dim=32, point_dim=32, step_dim=32)
    for kind in ("kinesoft", "strain"):
        _, prep, info = prepare(TrainPolicyConfig(data=cfg.out, policy=kind, out=tmp_path / kind, net=tiny))
        assert info["frames"] == 4 and info["episodes_used"] == [0, 1]
        assert prep.points is not None and tuple(prep.points.shape[1:]) == (16, 3)
        assert np.isfinite(prep.actions_raw).all() and len(prep.train) + len(prep.val) == 4


# ---------------------------------------------------------------------------------------------------------------
# show-demo
# ---------------------------------------------------------------------------------------------------------------


def test_show_demo_rebuilds_the_scene_from_the_store_and_draws_it(recorded, registered, tmp_path, monkeypatch):
    import kinesoft.tasks.show as show
    from kinesoft.tasks import make_task

    cfg, _ = recorded
    scene = show.load_scene(cfg.out, -1)
    assert "seed 2" in scene.title and "success: stand-in success" in scene.title  # verdict from the attempts log
    lid = next(b for b in make_task(TASK, 2).bodies() if b.name == "lid")
    k = scene.names.index("lid")
    drawn = np.unique(scene.faces[scene.owner == k])
    assert np.allclose(np.sort(scene.verts[0][drawn], axis=0), np.sort(lid.vertices(), axis=0), atol=2e-4)
    assert scene.points is not None and scene.points.shape == (2, 32, 3) and np.allclose(scene.times, [0.0, 0.1])
    monkeypatch.setattr(show, "ffmpeg_available", lambda: False)
    res = show.run_show_demo(show.ShowDemoConfig(data=cfg.out, episode=0, out=tmp_path / "d.png", mp4=True))
    assert Path(res["png"]).stat().st_size > 5_000 and res["mp4"] is None and "ffmpeg" in res["mp4_note"]
    with pytest.raises(IndexError):
        show.load_scene(cfg.out, 5)


def test_a_single_attempt_is_stored_whatever_its_outcome_for_the_demo(registered, tmp_path, monkeypatch):
    from kinesoft.tasks.demonstrator import DEMONSTRATORS
    from kinesoft.tasks.record import available_demonstrators, record_single
    from kinesoft.tasks.show import load_scene

    monkeypatch.setitem(DEMONSTRATORS, "lid_flick", "kinesoft.tasks.no_such_module:Nobody")
    assert available_demonstrators((TASK, "lid_flick")) == [TASK]  # the missing one is left out
    rec = record_single(_cfg(tmp_path), seed=1, estimator_factory=tiny_estimator)  # seed 1 fails
    ds = open_demos(tmp_path / "demos.zarr")
    assert not rec.result.success and ds.n_episodes == 1 and not ds.episode_success[0]
    assert "fail: dropped: stand-in failure of seed 1" in load_scene(tmp_path / "demos.zarr", 0).title


def test_a_worker_exits_when_its_parent_is_killed(tmp_path):
    """A record-demos pool worker ends itself when the parent dies by SIGKILL (no time to stop its pool), instead of
    computing episodes nobody reads: exit_when_orphaned, which _init_worker starts."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    ready = tmp_path / "watching"
    child = ("from kinesoft.data.generate import exit_when_orphaned; import time; exit_when_orphaned(0.05); "
             f"open({str(ready)!r}, 'w').close(); time.sleep(60)")
    parent = (f"import subprocess, sys, time; p = subprocess.Popen([sys.executable, '-c', {child!r}]); "
              "print(p.pid, flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    pid = int(proc.stdout.readline())

    def alive() -> bool:
        try:
            return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()  # a zombie has exited
        except OSError:
            return False

    deadline = time.monotonic() + 60.0
    while not ready.exists() and time.monotonic() < deadline:  # the worker has started its watch
        time.sleep(0.05)
    assert ready.exists() and alive()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    deadline = time.monotonic() + 10.0
    while alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    gone = not alive()
    if not gone:
        os.kill(pid, signal.SIGKILL)
    assert gone, "the orphaned worker kept running"


def test_a_calibration_converts_the_strains_and_belongs_to_the_store_settings(recorded, registered, tmp_path):
    # record-demos --calibration: the calibration's kappa scales the strains (R0 still zeroed at rest), the stored
    # vertices are the estimator's on those strains, and a store recorded otherwise does not resume with it.
    import shutil

    from kinesoft.align.calibration import Calibration

    cfg, _ = recorded
    cal_path = tmp_path / "cal.json"
    kappa = np.full((3, 4, 2), 1.0)
    kappa[..., 0], kappa[..., 1] = 1.5, 0.5  # stretch read 1.5x, compression 0.5x
    Calibration(kappa=kappa, phi=np.zeros(3), r0=np.full((3, 4), 100.0)).save(cal_path)
    out = tmp_path / "cal.zarr"
    run_record_demos(replace(cfg, out=out, episodes=1, calibration=cal_path), estimator_factory=tiny_estimator)
    plain, cal = open_demos(cfg.out).episode(0), open_demos(out).episode(0)  # both seed 0
    s0, s1 = plain["strain"][1], cal["strain"][1]
    assert np.abs(s0).max() > 1e-3
    expect = np.where(s0 >= 0, 1.5 * s0, 0.5 * s0)
    assert np.allclose(s1, expect, rtol=0.05, atol=2e-5), (s1, expect)
    assert np.allclose(cal["vertices"][1], tiny_estimator().predict_frame(s1), atol=1e-6)
    assert open_demos(out).attrs["task"]["record"]["calibration"]["kappa"] == kappa.tolist()
    # the uncalibrated store refuses to resume with the calibration, and the other way round
    other = tmp_path / "plain.zarr"
    shutil.copytree(cfg.out, other)
    shutil.copy(attempts_path(cfg.out), attempts_path(other))
    with pytest.raises(ValueError, match="calibration"):
        run_record_demos(replace(cfg, out=other, episodes=3, calibration=cal_path), estimator_factory=tiny_estimator)
    with pytest.raises(ValueError, match="calibration"):
        run_record_demos(replace(cfg, out=out, episodes=2), estimator_factory=tiny_estimator)
