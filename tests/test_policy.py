"""Tests of kinesoft.policy: point-cloud and pose geometry, normaliser / basis / spec / checkpoint round trips, the
networks' shapes, overfitting one demonstration, training from a demonstration store, named errors for a
mismatched or corrupt checkpoint, and a PolicyRunner end to end on a coarse virtual hand.

Training data: small synthetic stores written with kinesoft.data.demos (kinesoft.policy.synthetic). Networks are
shrunk (down_dims (16, 32), 32 points) so each training run takes seconds on one core.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import rigs
from kinesoft.policy import (
    DiffusionPolicy,
    MinMaxNormaliser,
    Policy,
    PolicyCheckpointError,
    PolicyConfig,
    PolicyMismatchError,
    PolicySpec,
    ShapeBasis,
    TrainPolicyConfig,
    apply_motion,
    crop_to_box,
    farthest_point_sample,
    load_policy,
    prepare_cloud,
    relative_motion,
    run_train_policy,
    wrist_features,
)
from kinesoft.policy.checkpoint import config_from_dict
from kinesoft.policy.network import ConditionalUnet1D, PointEncoder
from kinesoft.policy.synthetic import finger_modes, finger_rest, write_synthetic_demos
from kinesoft.policy.train import chunk_error, mean_loss, prepare

TINY = PolicyConfig(down_dims=(16, 32), n_points=32, state_hidden=64, state_dim=32, point_dim=32, step_dim=32)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    yield from rigs.one_compute_thread()


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return write_synthetic_demos(tmp_path_factory.mktemp("demos") / "d.zarr", episodes=4, frames=24, n_vertices=30,
                                 points_per_frame=48, seed=0)


# ---------------------------------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------------------------------


def test_farthest_point_sampling_spreads_and_prefixes():
    rng = np.random.default_rng(0)
    corners = np.array([[1.0, 1, 1], [-1, -1, -1], [1, -1, 1], [-1, 1, -1]])
    cloud = np.vstack([rng.normal(0, 0.01, (200, 3)), corners])  # a tight blob and four far corners
    idx = farthest_point_sample(cloud, 5)
    assert set(range(200, 204)) <= set(idx.tolist())  # all four corners are picked after the start point
    assert len(set(idx.tolist())) == 5 and idx[0] == 0
    np.testing.assert_array_equal(farthest_point_sample(cloud, 3), idx[:3])  # a prefix is itself an FPS
    # Fewer points than asked: every point, then repeated.
    np.testing.assert_array_equal(farthest_point_sample(cloud[:3], 7), [0, 1, 2, 0, 1, 2, 0])
    # against the textbook loop (distance to the nearest chosen point, argmax) on a camera-sized cloud
    big = np.random.default_rng(4).normal(0.0, 0.05, (3000, 3))
    ref, near = [17], np.linalg.norm(big - big[17], axis=1)
    for _ in range(63):
        ref.append(int(np.argmax(near)))
        near = np.minimum(near, np.linalg.norm(big - big[ref[-1]], axis=1))
    np.testing.assert_array_equal(farthest_point_sample(big, 64, start=17), ref)
    with pytest.raises(ValueError, match="at least one point"):
        farthest_point_sample(np.zeros((0, 3)), 4)


def test_crop_and_prepare_cloud():
    pts = np.array([[0.0, 0, 0.1], [0.5, 0, 0.1], [np.nan, 0, 0.1], [0.01, -0.01, 0.0], [0, 0, -0.5]])
    lo, hi = np.array([-0.1, -0.1, -0.02]), np.array([0.1, 0.1, 0.2])
    np.testing.assert_array_equal(crop_to_box(pts, lo, hi), pts[[0, 3]])
    out, inside = prepare_cloud(pts, lo, hi, 6)
    assert out.shape == (6, 3) and out.dtype == np.float32 and inside == 2
    assert np.all((out >= lo) & (out <= hi))
    empty, inside = prepare_cloud(pts[[1, 4]], lo, hi, 4)  # nothing in the box: the box centre, no crash
    assert inside == 0 and np.allclose(empty, 0.5 * (lo + hi))
    with pytest.raises(ValueError, match="low < high"):
        crop_to_box(pts, hi, lo)


def test_wrist_motion_round_trip_and_features():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    def pose(r, t):
        p = np.eye(4)
        p[:3, :3] = Rotation.from_rotvec(r).as_matrix()
        p[:3, 3] = t
        return p

    cur = pose(rng.normal(0, 0.5, 3), rng.normal(0, 0.2, 3))
    fut = np.stack([pose(rng.normal(0, 0.5, 3), rng.normal(0, 0.2, 3)) for _ in range(4)])
    m = relative_motion(cur, fut)
    assert m.shape == (4, 6)
    np.testing.assert_allclose(apply_motion(cur, m), fut, atol=1e-12)
    np.testing.assert_allclose(relative_motion(cur, cur[None]), np.zeros((1, 6)), atol=1e-12)
    # A pure translation along the current hand frame's x shows as +x whatever the wrist orientation.
    step = cur @ pose(np.zeros(3), [0.01, 0, 0])
    np.testing.assert_allclose(relative_motion(cur, step[None])[0], [0.01, 0, 0, 0, 0, 0], atol=1e-12)
    f = wrist_features(fut)
    assert f.shape == (4, 9)
    np.testing.assert_allclose(f[:, :3], fut[:, :3, 3])
    np.testing.assert_allclose(np.linalg.norm(f[:, 3:6], axis=1), 1.0)


# ---------------------------------------------------------------------------------------------------------------
# Normaliser, basis, spec
# ---------------------------------------------------------------------------------------------------------------


def test_normaliser_round_trip():
    rng = np.random.default_rng(2)
    x = rng.normal(0, 1, (100, 3)) * [1.0, 1e-2, 0.0] + [0.0, 0.4, 7.0]  # third dimension constant
    n = MinMaxNormaliser(3).fit(x)
    y = n(torch.as_tensor(x, dtype=torch.float32))
    # float32 buffers: a 2 cm range at 0.4 m is resolved to ~1e-5 of the range.
    assert torch.allclose(y[:, :2].min(0).values, torch.tensor([-1.0, -1.0]), atol=1e-4)
    assert torch.allclose(y[:, :2].max(0).values, torch.tensor([1.0, 1.0]), atol=1e-4)
    assert torch.all(y[:, 2] == 0)  # constant: shifted to 0, never divided by zero
    np.testing.assert_allclose(n.inverse(y).double().numpy(), x, rtol=1e-5, atol=1e-5)
    m = MinMaxNormaliser.from_dict(json.loads(json.dumps(n.to_dict())))
    assert torch.allclose(m(torch.as_tensor(x, dtype=torch.float32)), y)
    # A network's output in a constant dimension is not information: it comes back as the constant, while a
    # varying dimension keeps its scale (a demonstration store whose wrist never turned made a sampled 0.05 in a
    # rotation dimension 0.05 rad, and 50 mm of sideways wrist motion, before).
    noisy = y + 0.05
    back = n.inverse(noisy).double().numpy()
    np.testing.assert_allclose(back[:, 2], 7.0, rtol=1e-6)
    np.testing.assert_allclose(back[:, 0] - x[:, 0], 0.05 * (x[:, 0].max() - x[:, 0].min()) / 2, rtol=1e-3)
    with pytest.raises(ValueError, match="no finite data"):
        MinMaxNormaliser(2).fit(np.full((3, 2), np.nan))


def test_shared_scale_weighs_every_component_of_a_finger_alike():
    # Two fingers' basis coefficients (m): per-dimension min-max would magnify the 0.02 mm component 100x more
    # than the 2 mm one, so an estimate 0.1 mm off in it would land 5 ranges outside [-1, 1].
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, (200, 4)) * [2e-3, 2e-5, 1e-3, 1e-4] + [0.0, 1e-3, 0.0, -5e-4]
    n = MinMaxNormaliser(4).fit(x).share_scale(2)
    y = n(torch.as_tensor(x, dtype=torch.float32)).numpy()
    assert y.min() >= -1 - 1e-5 and y.max() <= 1 + 1e-5  # the training data still lies in [-1, 1]
    np.testing.assert_allclose(np.abs(y[:, [0, 2]]).max(0), 1.0, atol=1e-2)  # the widest ones span it
    np.testing.assert_allclose(np.abs(y[:, 1]).max(), 1e-2, rtol=0.05)  # the narrow one: its share of finger 0's
    step = torch.tensor([[1e-4, 1e-4, 1e-4, 1e-4]])  # the same 0.1 mm-ish step in every coefficient ...
    d = (n(step + torch.as_tensor(x[:1], dtype=torch.float32)) - n(torch.as_tensor(x[:1], dtype=torch.float32)))
    np.testing.assert_allclose(d.numpy()[0], [0.05, 0.05, 0.1, 0.1], rtol=1e-2)  # ... weighs alike per finger
    np.testing.assert_allclose(n.inverse(torch.as_tensor(y)).double().numpy(), x, atol=1e-8)
    with pytest.raises(ValueError, match="equal groups"):
        MinMaxNormaliser(4).share_scale(3)


def test_shape_basis_fits_the_modes_and_reconstructs_held_out_shapes():
    rng = np.random.default_rng(3)
    rest = finger_rest(50)
    modes = finger_modes(rest)
    amp = rng.uniform(-1, 1, (300, 2))
    amp = np.hstack([amp, (amp**2).sum(1, keepdims=True)])
    v = rest + np.einsum("km,mnc->knc", amp, modes)
    b = ShapeBasis.fit(v[:200], tolerance=1e-6)
    assert b.n_components == 3  # three modes: the automatic K finds exactly them
    assert b.error(v[200:]) < 1e-7  # held out, m (float32 buffers: ~1e-9 m rounding)
    c = b.encode_np(v[200:203])
    assert c.shape == (3, 3)
    np.testing.assert_allclose(b.decode_np(c), v[200:203], atol=1e-7)
    dv = v[201] - v[200]
    np.testing.assert_allclose(b.decode_np(b.encode_change_np(dv), change=True), dv, atol=1e-7)
    two = ShapeBasis.fit(v[:200], n_components=2)
    assert two.error(v[200:]) > 1e-5  # dropping a mode costs accuracy: the error measure can fail
    with pytest.raises(ValueError, match="vertices must be"):
        b.encode_np(v[:, :10])


def _spec(kind="kinesoft", n=30, k=4) -> PolicySpec:
    return PolicySpec(kind=kind, n_fingers=3, n_sensors=4, n_vertices=n, n_components=k if kind == "kinesoft" else 0,
                      design_hash="abc", mounts=tuple(tuple(np.eye(4).ravel()) for _ in range(3)))


def test_spec_and_config_round_trip():
    s = _spec()
    assert PolicySpec.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    layout = s.layout(PolicyConfig())
    assert layout["observation"]["state"]["vertices"] == [3, 30, 3]
    assert layout["action"]["horizon"] == 16 and layout["action"]["executed"] == 8
    c = replace(TINY, use_camera=False)
    from dataclasses import asdict

    assert config_from_dict(json.loads(json.dumps(asdict(c)))) == c
    with pytest.raises(PolicyCheckpointError, match="does not know"):
        config_from_dict({**asdict(c), "future_knob": 1})
    # A checkpoint from before the shape-state option was fitted per component, and says so when loaded.
    old = {k: v for k, v in asdict(c).items() if k != "shape_state_scale"}
    assert config_from_dict(json.loads(json.dumps(old))).shape_state_scale == "component"
    assert PolicyConfig().shape_state_scale == "finger"
    with pytest.raises(ValueError, match="shape_state_scale"):
        PolicyConfig(shape_state_scale="sensor")
    with pytest.raises(ValueError, match="multiple of"):
        PolicyConfig(horizon=10, down_dims=(8, 16, 32))
    with pytest.raises(ValueError, match="kind"):
        replace(s, kind="joint")


# ---------------------------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------------------------


def test_module_shapes():
    torch.manual_seed(0)
    enc = PointEncoder(64)
    p = torch.randn(2, 2, 50, 3)
    out = enc(p)
    assert out.shape == (2, 2, 64)
    assert torch.allclose(enc(p[:, :, torch.randperm(50)]), out, atol=1e-5)  # order does not matter
    assert torch.allclose(enc(torch.cat([p, p[:, :, :7]], dim=2)), out, atol=1e-5)  # nor duplicates
    unet = ConditionalUnet1D(action_dim=18, cond_dim=40, down_dims=(16, 32, 64), groups=8, step_dim=32)
    a = torch.randn(3, 16, 18)
    assert unet(a, torch.tensor([0, 5, 99]), torch.randn(3, 40)).shape == (3, 16, 18)
    with pytest.raises(ValueError, match="multiple of 4"):
        unet(torch.randn(1, 10, 18), torch.tensor([1]), torch.randn(1, 40))
    for kind, dstate in (("kinesoft", 3 * 4), ("strain", 3 * 4)):
        pol = DiffusionPolicy(TINY, _spec(kind))
        assert pol.action_dim == dstate + 6
        assert pol.cond_dim == 2 * (TINY.state_dim + 9 + TINY.point_dim)
        assert pol.state_in == (3 * 4)


def test_traced_inference_gives_the_eager_samples_and_follows_weight_changes():
    torch.manual_seed(0)
    pol = DiffusionPolicy(TINY, _spec("kinesoft")).eval()
    batch = {"state": torch.rand(1, TINY.obs_horizon, pol.state_in) * 2 - 1,
             "wrist": torch.rand(1, TINY.obs_horizon, 9) * 2 - 1,
             "points": torch.rand(1, TINY.obs_horizon, TINY.n_points, 3) * 2 - 1}

    def draw(traced: bool) -> torch.Tensor:
        pol.trace_inference = traced
        return pol.sample(batch, torch.Generator().manual_seed(3))

    eager = draw(False)
    assert pol.inference_modules(batch)[1] == pol.unet.denoise
    assert torch.allclose(draw(True), eager, atol=1e-5)
    assert isinstance(pol.inference_modules(batch)[1], torch.jit.ScriptModule)
    with torch.no_grad():  # an in-place weight update (as EMA makes) must not leave a stale trace behind
        for q in pol.unet.parameters():
            q.mul_(0.5)
    assert torch.allclose(draw(True), draw(False), atol=1e-5)
    assert not torch.allclose(draw(True), eager, atol=1e-3)
    with torch.no_grad():  # nor may new normaliser statistics (frozen into the observation trace)
        pol.state_norm.high.mul_(2.0)
    assert torch.allclose(draw(True), draw(False), atol=1e-5)
    copy = __import__("copy").deepcopy(pol)  # as EMA copies a model: the traces stay behind
    assert "_traced" not in copy.__dict__ and torch.allclose(copy.sample(batch, torch.Generator().manual_seed(3)),
                                                             draw(True), atol=1e-5)
    draw(True)
    pol.double().float()  # a dtype round trip swaps the tensors behind the parameters: the traces go too
    assert "_traced" not in pol.__dict__ and torch.allclose(draw(True), draw(False), atol=1e-5)
    pol.train()
    assert pol.inference_modules(batch)[1] == pol.unet.denoise  # training runs the modules themselves


def _reference_sample(policy: DiffusionPolicy, batch: dict[str, torch.Tensor], seed: int) -> torch.Tensor:
    """DDIM sampling as the policy ran it before the FiLM parameters were hoisted out of the loop: the U-Net's
    forward(a_k, k, cond) at every step (eager) and DDIMScheduler.step with the tensor step."""
    _, ddim = policy.schedulers()
    with torch.no_grad():
        cond = policy.condition(batch)
        a = torch.randn((cond.shape[0], policy.config.horizon, policy.action_dim),
                        generator=torch.Generator().manual_seed(seed))
        for k in ddim.timesteps:
            a = ddim.step(policy.unet(a, k.expand(cond.shape[0]), cond), k, a).prev_sample
    return a


def test_shipped_policy_samples_the_reference_chain():
    """The shipped berry_pick policy: sample() (traced and eager, batch 1 and a batch of two different
    observations) gives the chunks of the plain per-step sampler to float rounding, for the same seed."""
    from kinesoft.policy.checkpoint import pretrained_policy_dir
    from kinesoft.policy.synthetic import synthetic_observation

    pol = Policy.load(pretrained_policy_dir("berry_pick")).eval()
    obs = [synthetic_observation(pol, np.random.default_rng(s)) for s in (0, 1)]
    m, poses, points = (np.stack(x) for x in zip(*obs, strict=True))
    batch = pol.normalise_batch(pol.state_of(m), poses, points)
    one = {k: v[:1] for k, v in batch.items()}
    for traced in (True, False):
        pol.trace_inference = traced
        for b, seed in ((one, 0), (one, 1), (batch, 2)):
            ref = _reference_sample(pol, b, seed)
            got = pol.sample(b, torch.Generator().manual_seed(seed))
            assert got.shape == ref.shape and (got - ref).abs().max() < 1e-5, (traced, seed)
    assert not torch.allclose(ref[0], ref[1], atol=1e-3)  # the two observations give two chunks
    # predict_chunk: the same chunk in physical units, decoded relative to the last frame.
    pol.trace_inference = True
    out = pol.predict_chunk(m[0], poses[0], points[0], generator=torch.Generator().manual_seed(5))
    a = pol.action_norm.inverse(_reference_sample(pol, one, 5))[0].double().numpy()
    assert np.abs(out["actions"] - a).max() < 1e-6
    d = pol.spec.state_dim
    change = pol.basis.decode_np(out["actions"][:, :d].reshape(len(a), 3, -1), change=True)
    assert np.abs(out["targets"] - (m[0][-1][None] + change)).max() < 1e-12  # m


# ---------------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------------


def test_policy_overfits_one_demonstration(tmp_path):
    data = write_synthetic_demos(tmp_path / "one.zarr", episodes=1, frames=12, n_vertices=30, points_per_frame=32,
                                 seed=5)
    cfg = TrainPolicyConfig(data=data, out=tmp_path / "ck", epochs=300, batch_size=12, lr=3e-3, warmup_steps=20,
                            val_fraction=0.0, progress=False, net=TINY)
    res = run_train_policy(cfg)
    h = res.summary["history"]["train"]
    _, prep, _ = prepare(cfg)
    final = mean_loss(res.policy, prep, prep.train, seed=2)  # the EMA weights that were saved
    assert final < 0.02 and final < 0.05 * h[0], (h[0], h[-1], final)  # near zero, from ~0.5 (random denoiser)
    err = chunk_error(res.policy, prep, prep.train, seed=3)
    f = res.policy.spec.n_fingers
    change = res.policy.basis.decode_np(prep.actions_raw[..., :-6].reshape(*prep.actions_raw.shape[:2], f, -1),
                                        change=True)
    change_mm = 1e3 * float(np.linalg.norm(change, axis=-1).mean())
    print("overfit: loss", h[0], "->", final, "chunk error", err, "chunk change", change_mm, "mm")
    # Stated tolerance: DDIM (10 steps) reproduces the demonstrated chunks to <= 0.15 RMS in normalised units (the
    # actions span [-1, 1]) and the vertex changes to <= 15 % of their mean size (~4 mm here).
    assert err["normalised_rms"] < 0.15, err
    assert err["vertex_mm"] < 0.15 * change_mm, (err, change_mm)
    untrained = DiffusionPolicy(TINY, res.policy.spec)
    untrained.load_state_dict(res.policy.state_dict())
    for p_ in untrained.unet.parameters():
        p_.data.normal_(0, 0.02)  # same data, random denoiser: the same check fails
    assert chunk_error(untrained, prep, prep.train, seed=3)["normalised_rms"] > 0.3


@pytest.mark.parametrize("kind", ["kinesoft", "strain"])
def test_train_policy_writes_a_loadable_checkpoint(tmp_path, store, kind):
    out = tmp_path / kind
    res = run_train_policy(TrainPolicyConfig(data=store, policy=kind, out=out, epochs=3, batch_size=32,
                                             val_every=1, progress=False, net=TINY))
    s = res.summary
    assert (out / "policy.json").is_file() and (out / "policy.safetensors").is_file()
    assert (out / "loss.png").stat().st_size > 5_000
    assert s["episodes_val"] == [3] and s["episodes_train"] == [0, 1, 2]
    assert s["samples_train"] == 3 * 24 and s["samples_val"] == 24
    assert len(s["history"]["val"]) == 3 and np.all(np.isfinite(s["history"]["val"]))
    assert s["inference_1thread"]["median_s"] > 0
    if kind == "kinesoft":
        b = s["basis"]
        assert b["held_out"] and b["components"] >= 3
        # The shape state: one half-range per finger (TINY keeps the default "finger" scaling).
        half = (0.5 * (res.policy.state_norm.high - res.policy.state_norm.low)).reshape(3, -1)
        assert torch.allclose(half, half[:, :1].expand_as(half))
        assert b["change_mean_mm"] <= 0.1 and b["shape_mean_mm"] <= 0.1  # the target, held out
    meta = json.loads((out / "policy.json").read_text())
    assert meta["format"] == "kinesoft-policy" and meta["spec"]["kind"] == kind
    assert meta["spec"]["design_hash"] == "synthetic" and meta["spec"]["n_vertices"] == 30
    pol = Policy.load(out, design_hash="synthetic", n_vertices=30, n_fingers=3, n_sensors=4)
    # Same weights, same normalisers, same basis: the loaded policy samples the same chunk as the trained one.
    frames = _frames(store, kind)
    a = res.policy.predict_chunk(*frames, generator=torch.Generator().manual_seed(4))
    b = pol.predict_chunk(*frames, generator=torch.Generator().manual_seed(4))
    np.testing.assert_allclose(a["actions"], b["actions"], rtol=1e-5, atol=1e-7)
    n_t = 30 if kind == "kinesoft" else 4
    assert a["targets"].shape == (16, 3, n_t) + ((3,) if kind == "kinesoft" else ())
    assert a["wrist"].shape == (16, 4, 4) and np.all(np.isfinite(a["targets"]))


def _frames(store: Path, kind: str):
    from kinesoft.data.demos import open_demos

    ep = open_demos(store).episode(0)
    meas = ep["vertices"][3:5] if kind == "kinesoft" else ep["strain"][3:5]
    pts = np.stack([prepare_cloud(p, np.array(TINY.workspace_low), np.array(TINY.workspace_high), TINY.n_points)[0]
                    for p in ep["points"][3:5]])
    return meas, ep["wrist_pose"][3:5], pts


@pytest.fixture(scope="module")
def trained(tmp_path_factory, store) -> Path:
    out = tmp_path_factory.mktemp("ck") / "kinesoft"
    run_train_policy(TrainPolicyConfig(data=store, out=out, epochs=1, progress=False, net=TINY))
    return out


def test_mismatched_or_corrupt_checkpoint_raises_named_errors(tmp_path, trained):
    import shutil

    with pytest.raises(PolicyMismatchError, match="finger design hash"):
        load_policy(trained, design_hash="another-hand")
    with pytest.raises(PolicyMismatchError, match="vertices per finger 30.*has 1601"):
        load_policy(trained, n_vertices=1601)
    with pytest.raises(PolicyMismatchError, match="fingers"):
        load_policy(trained, n_fingers=2)
    bad = tmp_path / "bad"
    shutil.copytree(trained, bad)
    w = bad / "policy.safetensors"
    w.write_bytes(w.read_bytes()[:-100])
    with pytest.raises(PolicyCheckpointError, match="checksum"):
        load_policy(bad)
    meta = json.loads((trained / "policy.json").read_text())
    (bad / "policy.json").write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(PolicyCheckpointError, match="format_version 99"):
        load_policy(bad)
    (bad / "policy.json").write_text("{not json")
    with pytest.raises(PolicyCheckpointError, match="not valid JSON"):
        load_policy(bad)
    with pytest.raises(PolicyCheckpointError, match="not found"):
        load_policy(tmp_path / "nowhere")


def test_train_policy_rejects_a_store_without_what_it_needs(tmp_path):
    from kinesoft.data.demos import DemoSpec, DemoWriter
    from kinesoft.data.store import DatasetError

    spec = DemoSpec(n_vertices=5, keys=("timestamp", "vertices", "wrist_pose"), design_hash="x")
    with DemoWriter(tmp_path / "nocam.zarr", spec=spec) as w:
        w.write_episode({"timestamp": np.arange(3) * 0.1, "vertices": np.zeros((3, 3, 5, 3)),
                         "wrist_pose": np.tile(np.eye(4), (3, 1, 1))}, success=True)
    with pytest.raises(DatasetError, match="points"):
        run_train_policy(TrainPolicyConfig(data=tmp_path / "nocam.zarr", out=tmp_path / "o", progress=False,
                                           net=TINY))
    with pytest.raises(DatasetError):
        run_train_policy(TrainPolicyConfig(data=tmp_path / "missing.zarr", out=tmp_path / "o", progress=False))


def test_true_shape_training_needs_and_uses_the_map_from_the_world_mesh(tmp_path):
    # A recording's truth/vertices are on the world's (coarser) finger mesh, its estimates on the estimator's, which
    # the policy acts on and the rollout observes the truth on: training on the raw truth made a checkpoint the
    # rollout refused (422 vertices per finger against 5307).
    from kinesoft.policy.dataset import DemoDataError

    data = write_synthetic_demos(tmp_path / "d.zarr", episodes=3, frames=20, n_vertices=20, points_per_frame=32,
                                 truth_every=2)
    cfg = TrainPolicyConfig(data=data, out=tmp_path / "ck", epochs=1, progress=False, net=TINY, truth_vertices=True)
    with pytest.raises(DemoDataError, match="world's finger mesh"):
        prepare(cfg)
    rest = finger_rest(20)
    coarse = rest[::2]
    nearest = np.argmin(np.linalg.norm(rest[:, None] - coarse[None], axis=-1), axis=1)
    calls = []

    def to_estimator(frame):  # [F, 10, 3] -> [F, 20, 3]: each vertex moves with its nearest coarse vertex
        calls.append(frame.shape)
        return rest[None] + (np.asarray(frame) - coarse[None])[:, nearest]

    policy, prep, info = prepare(cfg, to_estimator)
    assert policy.spec.n_vertices == 20 and info["key"] == "truth/vertices"
    assert len(calls) == info["frames"] and calls[0] == (3, 10, 3)


def test_cli_train_policy(tmp_path, store, capsys):
    from kinesoft import cli

    cfg = cli.parse(["train-policy", "--data", str(tmp_path / "T.zarr"), "--policy", "strain", "--out",
                     str(tmp_path / "p"), "--epochs", "2"])
    assert isinstance(cfg, TrainPolicyConfig) and cfg.policy == "strain" and cfg.epochs == 2
    assert cli.main(["train-policy", "--data", str(store), "--out", str(tmp_path / "k"), "--epochs", "1",
                     "--no-progress", "--net.n-points", "32"]) == 0
    out = capsys.readouterr().out
    assert "checkpoint:" in out and "ms/chunk on one thread" in out and "components/finger" in out
    assert load_policy(tmp_path / "k").config.n_points == 32


def test_policy_does_not_import_the_simulator():
    code = ("import sys, kinesoft.policy; "
            "bad = [m for m in sys.modules if m.startswith(('kinesoft.sim', 'kinesoft.world', "
            "'kinesoft.devices.virtual'))]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------------------------------------------------------
# PolicyRunner on a coarse virtual hand
# ---------------------------------------------------------------------------------------------------------------

ELEMENT = 1e-2  # m: ~250-vertex finger meshes, a few ms per solve


@pytest.fixture(scope="module")
def virtual_rig():
    return rigs.virtual_rig(ELEMENT, n_servo0=4)


@pytest.mark.parametrize("kind", ["kinesoft", "strain"])
def test_policy_runner_end_to_end_on_the_virtual_hand(tmp_path, virtual_rig, kind):
    from kinesoft.control import (
        ShapeController,
        ShapeControllerConfig,
        StrainControllerConfig,
        StrainTrackingController,
        default_gain_for,
        default_strain_gain_for,
    )
    from kinesoft.devices.camera import CameraIntrinsics
    from kinesoft.devices.virtual import CameraConfig, VirtualArm, VirtualDepthCamera
    from kinesoft.policy import PolicyRunner, RunnerConfig
    from kinesoft.sensing import SensorModel

    hand, clock, est, dirs = virtual_rig
    data = write_synthetic_demos(tmp_path / "d.zarr", episodes=2, frames=20, rest=est.rest_vertices,
                                 points_per_frame=32, seed=1)
    net = replace(TINY, workspace_low=(-0.15, -0.15, -0.05), workspace_high=(0.15, 0.15, 0.25))
    res = run_train_policy(TrainPolicyConfig(data=data, policy=kind, out=tmp_path / "p", epochs=2, progress=False,
                                             net=net))
    policy = Policy.load(res.out)
    sm = SensorModel.uncalibrated(np.asarray(dirs.report["r0"]))
    if kind == "kinesoft":
        ctl = ShapeController(dirs, hand.servo_limits, ShapeControllerConfig(k_p=default_gain_for(dirs, 0.5)),
                              estimator=est, sensor_model=sm)
    else:
        ctl = StrainTrackingController(dirs.strain_jacobian, hand.servo_limits,
                                       StrainControllerConfig(k_s=default_strain_gain_for(dirs.strain_jacobian)),
                                       sensor_model=sm)
    camera = VirtualDepthCamera(hand, CameraConfig(intrinsics=CameraIntrinsics.from_fov(160, 120, 70.0)))
    arm = VirtualArm()
    seen = []
    runner = PolicyRunner(policy, hand, ctl, arm=arm, camera=camera, clock=clock, config=RunnerConfig(seed=0))
    t0 = clock.now()
    log = runner.run(10, on_frame=lambda k, obs, r: seen.append((k, obs.in_box)) and False)
    assert log.frames == 10 and log.stopped is None
    assert clock.now() - t0 == pytest.approx(1.0)  # 10 frames at 10 Hz, 100 control steps
    np.testing.assert_array_equal(log.chunk, [0] * 8 + [1] * 2)  # 8 actions executed per chunk
    assert len(log.inference_s) == 2 and np.all(log.inference_s > 0)
    n_t = (est.rest_vertices.shape[0], 3) if kind == "kinesoft" else (4,)
    assert log.targets.shape == (10, 3, *n_t) and np.all(np.isfinite(log.targets))
    np.testing.assert_allclose(arm.wrist_pose(), log.wrist_target[-1])  # the wrist went where the policy said
    assert [k for k, _ in seen] == list(range(10)) and all(n > 0 for _, n in seen)  # the camera saw the fingers
    assert np.all(np.isfinite(log.control_error))
    # A stop request from the task ends the rollout before acting.
    runner.reset()
    log2 = runner.run(5, on_frame=lambda k, obs, r: k == 2)
    assert log2.frames == 2 and log2.stopped == "on_frame stopped at frame 2"
    # The runner refuses a policy trained for another mesh than the estimator's.
    other = write_synthetic_demos(tmp_path / "o.zarr", episodes=1, frames=8, n_vertices=12, points_per_frame=32)
    if kind == "kinesoft":
        wrong = run_train_policy(TrainPolicyConfig(data=other, out=tmp_path / "w", epochs=1, progress=False,
                                                   net=net)).policy
        with pytest.raises(PolicyMismatchError, match="vertices per finger"):
            PolicyRunner(wrong, hand, ctl, arm=arm, camera=camera, clock=clock)
    with pytest.raises(ValueError, match="camera"):
        PolicyRunner(policy, hand, ctl, arm=arm, camera=None, clock=clock)


def test_interrupted_training_still_saves_the_checkpoint(tmp_path, store, monkeypatch):
    calls = {"n": 0}
    real = DiffusionPolicy.loss

    def loss(self, batch, generator=None):
        calls["n"] += 1
        if calls["n"] == 5 and self.training:  # Ctrl-C in the middle of the second epoch
            raise KeyboardInterrupt
        return real(self, batch, generator)

    monkeypatch.setattr(DiffusionPolicy, "loss", loss)
    out = tmp_path / "int"
    with pytest.raises(KeyboardInterrupt, match="checkpoint of epoch 1 saved"):
        run_train_policy(TrainPolicyConfig(data=store, out=out, epochs=5, batch_size=32, progress=False, net=TINY,
                                           val_every=10))
    pol = load_policy(out)
    assert pol.training_summary["interrupted"] and pol.training_summary["epochs_run"] == 1
