"""`kinesoft bench policy`: times the shipped policy's chunk on one core and reports it against the budget."""

from __future__ import annotations

import numpy as np
import pytest

from kinesoft.bench.policy import BenchPolicyConfig, run_bench_policy, synthetic_observation


def test_bench_policy_times_the_shipped_policy():
    out = run_bench_policy(BenchPolicyConfig(repeats=2, warmup=1, one_core=False))
    assert out["kind"] == "kinesoft" and out["inference_steps"] == 10 and out["repeats"] == 2
    assert 0 < out["chunk_ms_median"] <= out["chunk_ms_max"]
    assert 0 < out["chunk_cpu_ms_median"]
    # The parts of one chunk are each less than the chunk: films once, ten U-Net passes and ten DDIM steps.
    for part in ("films_ms_median", "unet_pass_ms_median", "ddim_step_ms_median"):
        assert 0 < out[part] < out["chunk_ms_max"], part
    assert out["targets"]["met"] == (out["chunk_ms_median"] <= 30.0)


def test_synthetic_observation_has_the_checkpoints_shapes():
    from kinesoft.policy import Policy
    from kinesoft.policy.checkpoint import pretrained_policy_dir

    policy = Policy.load(pretrained_policy_dir("berry_pick"))
    m, poses, points = synthetic_observation(policy, np.random.default_rng(0))
    spec, cfg = policy.spec, policy.config
    assert m.shape == (cfg.obs_horizon, spec.n_fingers, spec.n_vertices, 3)
    assert poses.shape == (cfg.obs_horizon, 4, 4) and points.shape == (cfg.obs_horizon, cfg.n_points, 3)
    out = policy.predict_chunk(m, poses, points)
    assert np.isfinite(out["actions"]).all()


def test_bench_policy_refuses_no_repeats():
    with pytest.raises(ValueError, match="repeats"):
        run_bench_policy(BenchPolicyConfig(repeats=0))
