"""`kinesoft bench tasks` (Table 3): the table, the targets, the orchestration and the resumable training stage.

Recording, training and rolling out for real takes hours; the orchestration is tested with quick fake stages, the
training stage on a tiny synthetic demonstration store (one epoch)."""

from __future__ import annotations

import json
import os

import pytest

from kinesoft.bench.tasks import (
    BenchTasksConfig,
    assemble,
    demo_path,
    format_table3,
    policy_is_current,
    run_bench_tasks,
    train_stage,
    variant_settings,
)


def _row(k: int, n: int) -> dict:
    return {"successes": k, "trials": n, "success_rate": k / n, "failure_reasons": {}}


def test_assemble_totals_wilson_and_targets():
    cfg = BenchTasksConfig(tasks=("lid_flick", "berry_pick"), variants=("kinesoft", "strain"), trials=20)
    rows = {("lid_flick", "kinesoft"): _row(19, 20), ("lid_flick", "strain"): _row(10, 20),
            ("berry_pick", "kinesoft"): _row(15, 20), ("berry_pick", "strain"): _row(16, 20)}
    res = assemble(cfg, rows)
    tot = res["totals"]["kinesoft"]
    assert tot["successes"] == 34 and tot["trials"] == 40
    lo, hi = tot["wilson95"]
    assert lo < 34 / 40 < hi and 0.0 <= lo and hi <= 1.0
    t = res["targets"]
    assert t["kinesoft_overall_ge_85pct"] is True  # 85 % exactly
    assert t["kinesoft_each_task_ge_70pct"] is True  # 95 % and 75 %
    assert t["kinesoft_ahead_per_task"] == {"lid_flick": True, "berry_pick": False}
    assert t["kinesoft_ahead_every_task"] is False
    rows[("berry_pick", "kinesoft")] = _row(13, 20)  # 65 %: one task below 70 %, overall 80 %
    t = assemble(cfg, rows)["targets"]
    assert not t["kinesoft_each_task_ge_70pct"] and not t["kinesoft_overall_ge_85pct"]
    text = format_table3(assemble(cfg, rows), cfg.variants)
    assert "lid_flick" in text and "19/20" in text and "total" in text


def test_config_rejects_bad_settings():
    with pytest.raises(ValueError, match="unknown variant"):
        BenchTasksConfig(variants=("kinesoft", "oracle"))
    with pytest.raises(ValueError, match="trial_seed"):
        BenchTasksConfig(demo_seed=0, trial_seed=10, demos=50)
    with pytest.raises(ValueError, match="unknown task"):
        run_bench_tasks(BenchTasksConfig(tasks=("juggling",)), stages={})


def test_orchestration_runs_every_pair_and_writes_the_table(tmp_path):
    calls: dict[str, list] = {"record": [], "train": [], "rollout": []}
    k_by_variant = {"kinesoft": 18, "strain": 9}

    def record(cfg, task):
        calls["record"].append(task)
        return {"successes": cfg.demos, "attempts": cfg.demos + 1}

    def train(cfg, task, variant):
        calls["train"].append((task, variant))
        return {"skipped": False, "train_s": 1.0}

    def rollout(cfg, task, variant):
        calls["rollout"].append((task, variant))
        k = k_by_variant[variant]
        return {**_row(k, cfg.trials), "rollout_wall_s": 2.0}

    cfg = BenchTasksConfig(tasks=("lid_flick", "berry_pick"), variants=("kinesoft", "strain"), demos=3, trials=20,
                           jobs=1, root=tmp_path / "b", progress=False)
    out = run_bench_tasks(cfg, stages={"record": record, "train": train, "rollout": rollout})
    assert calls["record"] == ["lid_flick", "berry_pick"]
    pairs = [(t, v) for t in cfg.tasks for v in cfg.variants]
    assert calls["train"] == pairs and calls["rollout"] == pairs
    assert out["totals"]["kinesoft"]["successes"] == 36 and out["totals"]["strain"]["successes"] == 18
    assert out["targets"]["kinesoft_ahead_every_task"] is True
    assert out["targets"]["kinesoft_overall_ge_85pct"] is True  # 36/40 = 90 %
    saved = json.loads((tmp_path / "b" / "table3.json").read_text())
    assert saved["tasks"]["lid_flick"]["kinesoft"]["train"]["train_s"] == 1.0
    assert "provenance" in saved


def _synthetic_bench(tmp_path, variants=("kinesoft",)) -> BenchTasksConfig:
    """A one-epoch bench over lid_flick with a tiny synthetic demonstration store in place of the recording."""
    from kinesoft.policy.synthetic import write_synthetic_demos

    cfg = BenchTasksConfig(tasks=("lid_flick",), variants=variants, demos=3, epochs=1, jobs=1, root=tmp_path / "b",
                           progress=False)
    path = demo_path(cfg, "lid_flick")
    path.parent.mkdir(parents=True)
    write_synthetic_demos(path, episodes=3, frames=20, n_vertices=20, points_per_frame=32)
    return cfg


def test_train_stage_is_resumable_and_retrains_on_new_demonstrations(tmp_path):
    from kinesoft.policy.synthetic import write_synthetic_demos

    cfg = _synthetic_bench(tmp_path)
    path = demo_path(cfg, "lid_flick")
    assert not policy_is_current(cfg, "lid_flick", "kinesoft")
    first = train_stage(cfg, "lid_flick", "kinesoft")
    assert first["skipped"] is False and first["train_s"] > 0
    assert policy_is_current(cfg, "lid_flick", "kinesoft")
    assert train_stage(cfg, "lid_flick", "kinesoft")["skipped"] is True
    # other demonstrations (another seed): the checkpoint is stale and trains again
    write_synthetic_demos(path, episodes=3, frames=20, n_vertices=20, points_per_frame=32, seed=5)
    assert not policy_is_current(cfg, "lid_flick", "kinesoft")
    # other settings (epochs): stale too
    write_synthetic_demos(path, episodes=3, frames=20, n_vertices=20, points_per_frame=32)
    cfg2 = BenchTasksConfig(tasks=cfg.tasks, variants=cfg.variants, demos=3, epochs=2, root=cfg.root)
    assert not policy_is_current(cfg2, "lid_flick", "kinesoft")


def test_a_shape_checkpoint_on_another_mesh_than_the_estimates_is_not_current(tmp_path):
    # the true-shape ablation's checkpoints from before its truth was mapped to the estimator's mesh
    from kinesoft.bench.tasks import policy_dir

    cfg = _synthetic_bench(tmp_path)
    train_stage(cfg, "lid_flick", "kinesoft")
    assert policy_is_current(cfg, "lid_flick", "kinesoft")
    meta_path = policy_dir(cfg, "lid_flick", "kinesoft") / "policy.json"
    meta = json.loads(meta_path.read_text())
    meta["spec"]["n_vertices"] = 10
    meta_path.write_text(json.dumps(meta))
    assert not policy_is_current(cfg, "lid_flick", "kinesoft")


def test_variants_differ_in_what_they_say():
    s = {v: variant_settings(v) for v in ("kinesoft", "strain", "kinesoft_no_camera", "kinesoft_true_shape")}
    assert s["strain"]["policy"] == "strain" and s["kinesoft"]["policy"] == "kinesoft"
    assert s["kinesoft_no_camera"]["use_camera"] is False and s["kinesoft"]["use_camera"] is True
    assert s["kinesoft_true_shape"]["truth_vertices"] and s["kinesoft_true_shape"]["observe"] == "true"
    assert len({json.dumps(v, sort_keys=True) for v in s.values()}) == 4


def test_network_settings_decide_currency_and_a_retraining_sets_old_trials_aside(tmp_path):
    from kinesoft.bench.tasks import policy_dir, rollout_dir

    cfg = _synthetic_bench(tmp_path, ("kinesoft", "strain"))
    for v in ("kinesoft", "strain"):
        train_stage(cfg, "lid_flick", v)
        ident_path = policy_dir(cfg, "lid_flick", v) / "bench_identity.json"
        ident = json.loads(ident_path.read_text())
        assert ident["net"]["use_camera"] is True
        assert ("shape_state_scale" in ident["net"]) == (v == "kinesoft")  # a strain policy does not use it
        # An identity from before the network settings were recorded was trained with the shape state scaled
        # per component: stale for the shape policy (retrained with today's per-finger scale), current for the
        # strain policy, whose training that setting never touched.
        ident_path.write_text(json.dumps({k: x for k, x in ident.items() if k != "net"}))
        assert policy_is_current(cfg, "lid_flick", v) is (v == "strain")
    # Trials of the old kinesoft policy are kept, set aside, when it is retrained (a resume would refuse them).
    old = rollout_dir(cfg, "lid_flick", "kinesoft") / "rollout.json"
    old.parent.mkdir(parents=True)
    old.write_text('{"trials": ["old"]}')
    assert train_stage(cfg, "lid_flick", "kinesoft")["skipped"] is False
    assert not old.exists()
    kept = list(old.parent.glob("rollout.stale-*.json"))
    assert len(kept) == 1 and json.loads(kept[0].read_text()) == {"trials": ["old"]}
    assert policy_is_current(cfg, "lid_flick", "kinesoft")


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2 if hasattr(os, "sched_getaffinity") else True,
                    reason="needs two cores to tell the workers' pinning apart")
def test_pool_workers_each_hold_their_own_core():
    """Every worker of the stage pool keeps one core of its own for all its jobs, so two workers never share one
    (pinned per job, the even-numbered jobs all went to core 0)."""
    from kinesoft.bench.tasks import _pool_map, worker_affinity

    got = _pool_map(worker_affinity, [(None, "t", f"v{i}") for i in range(6)], jobs=2)
    by_pid: dict[int, set] = {}
    for pid, aff, watched in got:
        assert watched  # it ends itself if the bench is killed, rather than rolling out on as an orphan
        assert len(aff) == 1
        by_pid.setdefault(pid, set()).add(aff[0])
    assert all(len(c) == 1 for c in by_pid.values())  # a worker stays on its core
    if len(by_pid) == 2:
        assert len(set.union(*by_pid.values())) == 2  # and the two workers are on different ones


def test_the_calibrate_stage_runs_first_and_its_result_is_in_the_table(tmp_path):
    from kinesoft.bench.tasks import calibration_path

    order: list[str] = []
    cfg = BenchTasksConfig(tasks=("lid_flick",), variants=("kinesoft",), demos=3, trials=2, jobs=1,
                           root=tmp_path / "b", progress=False, calibrate=True)
    assert calibration_path(cfg) == tmp_path / "b" / "calibration" / "calibration.json"
    assert calibration_path(BenchTasksConfig(root=tmp_path / "b")) is None  # off by default: kappa = 1

    def calibrate(c):
        order.append("calibrate")
        return {"path": str(calibration_path(c)), "skipped": False}

    def record(c, task):
        order.append("record")
        return {}

    out = run_bench_tasks(cfg, stages={"calibrate": calibrate, "record": record,
                                       "train": lambda c, t, v: {"train_s": 1.0},
                                       "rollout": lambda c, t, v: _row(1, c.trials)})
    assert order == ["calibrate", "record"]
    assert out["calibration"]["path"].endswith("calibration.json")
    assert "calibrate_s" in out["timings"]


def test_the_calibrate_stage_reuses_a_calibration_for_its_estimator_and_refuses_another(tmp_path):
    import numpy as np

    from kinesoft.align.calibration import Calibration, CalibrationError, estimator_ref
    from kinesoft.bench.tasks import calibrate_stage, calibration_path
    from kinesoft.tasks.base import TASK_FINGER_VARIANT
    from kinesoft.view.session import resolve_estimator

    cfg = BenchTasksConfig(tasks=("lid_flick",), root=tmp_path / "b", progress=False, calibrate=True)
    est = resolve_estimator("pretrained", TASK_FINGER_VARIANT)[0]
    path = calibration_path(cfg)
    path.parent.mkdir(parents=True)
    cal = Calibration(kappa=np.ones((3, 4, 2)), phi=np.zeros(3), r0=np.full((3, 4), 1e3),
                      estimator=estimator_ref(est), report={"ucd_initial_mm": 1.0, "ucd_final_mm": 0.5})
    cal.save(path)
    res = calibrate_stage(cfg)  # no recording, no CMA-ES: the one there fits
    assert res["skipped"] is True and res["ucd_final_mm"] == 0.5
    assert res["kappa_max_error"] > 0.0  # kappa = 1 against the virtual hand's hidden gains
    other = dict(cal.estimator, weights_sha256="0" * 64)
    Calibration(kappa=cal.kappa, phi=cal.phi, r0=cal.r0, estimator=other).save(path)
    with pytest.raises(CalibrationError, match="delete it"):
        calibrate_stage(cfg)
    assert calibrate_stage(BenchTasksConfig(root=tmp_path / "c")) is None
