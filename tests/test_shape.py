"""Tests of kinesoft.shape on tiny synthetic bent-beam datasets (no simulator needed); ~seconds each."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from kinesoft.shape import (
    MODEL_KINDS,
    CheckpointError,
    DesignMismatchError,
    KineSoftConfig,
    PretrainedNotFoundError,
    ShapeEstimator,
    load_estimator,
    split_by_trajectory,
)
from kinesoft.shape.baselines import ConstantCurvature, cc_deform
from kinesoft.shape.evaluate import BenchShapeConfig, EvalShapeConfig, run_bench_shape, run_eval_shape
from kinesoft.shape.metrics import one_way_chamfer, surface_points, tip_error, ucd_mm, vertex_errors
from kinesoft.shape.samples import ShapeSamples, subset
from kinesoft.shape.synthetic import make_bent_finger_samples
from kinesoft.shape.train import TrainShapeConfig, run_train_shape, train_model

torch.set_num_threads(1)

TINY_K = KineSoftConfig(latent_dim=32, encoder_hidden=(32,), basis_dim=16, pos_hidden=(32, 32))


@pytest.fixture(scope="module")
def samples() -> ShapeSamples:
    # 10 trajectories x 10 steps, N = 8 levels x (1 + 8) = 72 vertices, half the trajectories pushed.
    return make_bent_finger_samples(n_trajectories=10, steps=10, n_levels=8, n_around=8, n_layers=1, seed=3)


@pytest.fixture(scope="module")
def split(samples):
    keep, hold = split_by_trajectory(samples, 0.3, seed=0)
    return subset(samples, keep), subset(samples, hold)


def _cfg(tmp_path, model="kinesoft", **kw) -> TrainShapeConfig:
    base = dict(model=model, out=str(tmp_path / model), epochs=3, batch_size=32, progress=False, patience=0,
                vertices_per_step=32, kinesoft=TINY_K)
    base.update(kw)
    cfg = TrainShapeConfig(**base)
    cfg.mlp.hidden = (32,)
    cfg.deepsoro.encoder_hidden = (32,)
    cfg.deepsoro.fold_hidden = (16,)
    cfg.deepsoro.max_grid = 6
    cfg.cc.calib_samples = 16
    return cfg


_MODELS: dict[str, object] = {}


def _model(kind, split, tmp_path):
    """One briefly trained model per kind, shared by the tests that only read it."""
    if kind not in _MODELS:
        tr, va = split
        _MODELS[kind] = train_model(tr, va, _cfg(tmp_path, kind, epochs=1)).model
    return _MODELS[kind]


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
def test_output_shapes_and_finite(kind, split, tmp_path):
    m = _model(kind, split, tmp_path)
    x = split[1].sensor_strain[:6].reshape(2, 3, -1)
    y = m.predict(x, held=1.0)
    n = m.n_outputs
    assert isinstance(y, np.ndarray) and y.dtype == np.float32
    assert y.shape == (2, 3, n, 3)
    assert np.isfinite(y).all()
    yt = m.predict(torch.as_tensor(x), held=1.0)
    assert isinstance(yt, torch.Tensor) and tuple(yt.shape) == (2, 3, n, 3)
    with pytest.raises(ValueError, match="strain must be"):
        m.predict(x[0], held=1.0)  # [F, S] is the frame API, not the batch one


def _forward(m, x: np.ndarray, held: float) -> np.ndarray:
    """The differentiable path (what training fits): x [B, S] -> [B, N, 3] m."""
    with torch.no_grad():
        return m(torch.as_tensor(x), torch.full((len(x),), held) if m.mode_input else None).numpy()


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
def test_fast_path_equals_batch_path(kind, split, tmp_path):
    m = _model(kind, split, tmp_path)
    x = split[1].sensor_strain[:3].astype(np.float32)
    a = m.predict_frame(x, held=1.0)
    b = m.predict(x[None], held=1.0)[0]
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, atol=2e-6, rtol=0)  # m; float32 round-off of folded weights
    # Both run the cached inference path: it must equal the differentiable forward pass, also over chunks.
    np.testing.assert_allclose(a, _forward(m, x, 1.0), atol=2e-6, rtol=0)
    xs = split[1].sensor_strain[:12].astype(np.float32)
    np.testing.assert_allclose(m.predict(xs.reshape(4, 3, -1), held=1.0, chunk=5).reshape(12, -1, 3),
                               _forward(m, xs, 1.0), atol=2e-6, rtol=0)
    # A row subset: the same points, decoded alone.
    rows = np.array([m.n_outputs - 1, 0, 5, 5, 2])
    full = m.predict(xs.reshape(4, 3, -1), held=1.0)
    np.testing.assert_allclose(m.predict(xs.reshape(4, 3, -1), held=1.0, chunk=5, rows=rows), full[:, :, rows],
                               atol=2e-6, rtol=0)
    with pytest.raises(ValueError, match="rows must index"):
        m.predict(xs.reshape(4, 3, -1), held=1.0, rows=[m.n_outputs])


def test_fast_path_pointwise_decoder_and_cache_invalidation(split):
    tr, _ = split
    cfg = KineSoftConfig(latent_dim=16, encoder_hidden=(16,), decoder="pointwise", decoder_hidden=(8, 8),
                         pos_hidden=(8,), mode_split=False)  # one network: its own cache (a split's: test_shape_split)
    torch.manual_seed(0)
    m = ShapeEstimator.from_samples(tr, cfg).eval()
    x = tr.sensor_strain[:3].astype(np.float32)
    np.testing.assert_allclose(m.predict_frame(x, held=1.0), _forward(m, x, 1.0), atol=2e-6, rtol=0)
    before = m.predict_frame(x, held=1.0).copy()
    with torch.no_grad():
        m.dec_z.weight.mul_(2.0)  # in-place change must invalidate the precomputed cache
    after = m.predict_frame(x, held=1.0)
    assert not np.allclose(before, after)
    np.testing.assert_allclose(after, _forward(m, x, 1.0), atol=2e-6, rtol=0)
    np.testing.assert_allclose(m.predict(x[None], held=1.0)[0], after, atol=2e-6, rtol=0)
    rows = np.array([3, 1, 4])
    np.testing.assert_allclose(m.predict(x[None], held=1.0, rows=rows)[0], after[:, rows], atol=2e-6, rtol=0)
    with torch.no_grad():
        m.dec_z.weight.mul_(0.5)  # the rows' slice of the cache follows the weights too
    np.testing.assert_allclose(m.predict(x[None], held=1.0, rows=rows)[0], before[:, rows], atol=2e-6, rtol=0)


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
def test_save_load_roundtrip_identical(kind, split, tmp_path):
    m = _model(kind, split, tmp_path)
    x = split[1].sensor_strain[:6].reshape(2, 3, -1)
    m.save(str(tmp_path / "ck"))
    m2 = load_estimator(tmp_path / "ck", design=split[0])
    assert type(m2) is type(m) and m2.kind == kind
    np.testing.assert_array_equal(m2.predict(x, held=1.0), m.predict(x, held=1.0))
    np.testing.assert_array_equal(m2.predict_frame(x[0], held=1.0), m.predict_frame(x[0], held=1.0))
    meta = json.loads((tmp_path / "ck" / "shape.json").read_text())
    assert np.asarray(meta["rest_vertices"]).shape == (split[0].rest_vertices.shape[0], 3)
    assert meta["design_hash"] == split[0].design_hash


def test_training_is_deterministic_for_a_seed(samples, tmp_path):
    r1 = run_train_shape(_cfg(tmp_path / "a", epochs=4), data=samples)
    r2 = run_train_shape(_cfg(tmp_path / "b", epochs=4), data=samples)
    r3 = run_train_shape(_cfg(tmp_path / "c", epochs=4, seed=1), data=samples)
    s1, s2, s3 = r1.model.state_dict(), r2.model.state_dict(), r3.model.state_dict()
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert r1.summary["best_val_error_mm"] == r2.summary["best_val_error_mm"]
    assert not all(torch.equal(s1[k], s3[k]) for k in s1 if s1[k].dtype.is_floating_point)
    assert (tmp_path / "a" / "kinesoft" / "loss_curve.png").is_file()


def test_resume_continues_to_the_same_result(samples, tmp_path):
    full = run_train_shape(_cfg(tmp_path / "full", epochs=6), data=samples)
    part = run_train_shape(_cfg(tmp_path / "part", epochs=6, max_epochs_per_run=2), data=samples)
    assert part.summary["epochs_run"] == 2
    assert not (tmp_path / "part" / "kinesoft" / "shape.json").exists()
    done = run_train_shape(_cfg(tmp_path / "part", epochs=6), data=samples)  # same out: continues
    assert done.summary["epochs_run"] == 6
    a, b = full.model.state_dict(), done.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(RuntimeError, match="different run"):
        run_train_shape(_cfg(tmp_path / "part", epochs=6, lr=1e-4), data=samples)


def test_trained_model_beats_mean_shape_on_heldout_trajectories(split, tmp_path):
    tr, te = split
    cfg = _cfg(tmp_path, epochs=60, batch_size=16, lr=3e-3, vertices_per_step=0)
    m = train_model(tr, te, cfg).model
    assert not set(np.unique(tr.trajectory)) & set(np.unique(te.trajectory))
    pred = m.predict(te.sensor_strain[:, None], held=1.0)[:, 0]
    err = vertex_errors(pred, te.vertices).mean()
    mean_shape = np.broadcast_to(tr.vertices.mean(axis=0), te.vertices.shape)
    err0 = vertex_errors(mean_shape, te.vertices).mean()
    assert err < 0.3 * err0, (err, err0)


def test_design_hash_mismatch_is_reported(split, tmp_path):
    m = _model("linear", split, tmp_path)
    m.save(str(tmp_path / "ck"))
    load_estimator(tmp_path / "ck", design=split[0])  # same design: fine
    other = subset(split[0], np.arange(4))
    other.design_hash = "0123456789abcdef"
    with pytest.raises(DesignMismatchError, match="finger design"):
        load_estimator(tmp_path / "ck", design=other)
    with pytest.raises(DesignMismatchError, match="0123456789abcdef"):
        load_estimator(tmp_path / "ck", design="0123456789abcdef")
    with pytest.raises(DesignMismatchError, match="finger design"):
        run_eval_shape(EvalShapeConfig(ckpts=(str(tmp_path / "ck"),), timing=False), data=other)


def test_corrupt_checkpoint_errors_name_file_and_problem(split, tmp_path):
    m = _model("kinesoft", split, tmp_path)
    d = tmp_path / "ck"
    m.save(str(d))
    w = d / "shape.safetensors"
    blob = w.read_bytes()
    w.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match=r"shape\.safetensors.*checksum"):
        load_estimator(d)
    w.write_bytes(blob)
    load_estimator(d)
    meta = (d / "shape.json").read_text()
    (d / "shape.json").write_text(meta[:100])
    with pytest.raises(CheckpointError, match=r"shape\.json.*not valid JSON"):
        load_estimator(d)
    bad = json.loads(meta)
    bad["config"]["basis_dim"] = 7  # JSON config no longer matches the weights
    (d / "shape.json").write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="do not match"):
        load_estimator(d)
    bad = json.loads(meta)
    bad["format_version"] = 99
    (d / "shape.json").write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="format_version"):
        load_estimator(d)
    with pytest.raises(CheckpointError, match="not found"):
        load_estimator(tmp_path / "nowhere")


def test_pretrained_missing_asset_is_a_clear_error():
    with pytest.raises(PretrainedNotFoundError, match="no-such-model"):
        ShapeEstimator.pretrained("no-such-model")


def test_ucd_on_a_plane():
    g = np.linspace(0.0, 0.01, 11)
    plane = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    pred = np.concatenate([plane, np.zeros((len(plane), 1))], 1)  # z = 0 grid, 1 mm spacing
    h = 0.0003
    obs = pred[::7] + np.array([0.0, 0.0, h])  # above grid nodes: nearest is the node below, at h
    np.testing.assert_allclose(one_way_chamfer(obs, pred), [h], rtol=1e-12)
    np.testing.assert_allclose(one_way_chamfer(obs, pred, squared=True), [h**2], rtol=1e-12)
    # Observations between nodes: vertices-only target overestimates, densified surface recovers h.
    faces = []
    for i in range(10):
        for j in range(10):
            a, b, c, d = i * 11 + j, (i + 1) * 11 + j, (i + 1) * 11 + j + 1, i * 11 + j + 1
            faces += [[a, b, c], [a, c, d]]
    faces = np.asarray(faces)
    mid = surface_points(pred, faces, level=1)[len(pred):] + np.array([0, 0, h])  # triangle centroids, lifted
    coarse = ucd_mm(mid[None], pred[None], np.zeros((0, 3), np.int64), pred_is_mesh=False)[0]
    fine = one_way_chamfer(mid, surface_points(pred, faces, level=1))[0] * 1e3
    assert coarse > 0.4 and fine == pytest.approx(h * 1e3, rel=1e-9)
    pts = surface_points(pred[None], faces, level=3)
    assert pts.shape == (1, len(pred) + len(faces) * 9, 3) and np.allclose(pts[..., 2], 0.0)


def test_vertex_and_tip_errors():
    rest = np.array([[0, 0, 0], [0, 0.05, 0], [0, 0.1, 0.001]], float)
    true = np.stack([rest, rest + 0.001])
    pred = true + np.array([0.0, 0.0, 0.002])
    np.testing.assert_allclose(vertex_errors(pred, true), 0.002)
    np.testing.assert_allclose(tip_error(pred, true, rest, k=1), 0.002)
    pred2 = true.copy()
    pred2[:, 2] += [0.003, 0, 0]
    np.testing.assert_allclose(tip_error(pred2, true, rest, k=2), 0.0015)


def test_constant_curvature_is_exact_on_its_own_model(samples):
    s = subset(samples, np.arange(20))
    m = ConstantCurvature.from_samples(s)
    m.config.calibrate = False
    rng = np.random.default_rng(0)
    eps = rng.uniform(-0.02, 0.0, 20)
    kappa = rng.uniform(-10, 10, (20, 2))
    offs = m.sensor_offset.double().numpy()
    strain = eps[:, None] - kappa @ offs.T  # the sensor strain model the baseline assumes
    true = cc_deform(m.rest_vertices.double(), torch.as_tensor(eps), torch.as_tensor(kappa), m.calib[2].double())
    pred = m.predict(strain[:, None].astype(np.float32))[:, 0]
    np.testing.assert_allclose(pred, true.numpy(), atol=2e-6)
    # Geometry: an axis point at arc length L lies on the circle of radius 1/kappa around the centre.
    k = torch.tensor([[8.0, 0.0]], dtype=torch.float64)
    pt = cc_deform(torch.tensor([[0.0, 0.1, 0.0]], dtype=torch.float64), torch.zeros(1), k, 0.0)[0, 0]
    centre = torch.tensor([1 / 8.0, 0.0, 0.0], dtype=torch.float64)
    assert float(torch.linalg.norm(pt - centre)) == pytest.approx(1 / 8.0, rel=1e-12)
    assert float(pt[1]) == pytest.approx(math.sin(0.8) / 8.0, rel=1e-12)


def test_split_never_splits_a_trajectory(samples):
    keep, hold = split_by_trajectory(samples, 0.25, seed=5)
    assert keep.any() and hold.any() and not (keep & hold).any()
    assert not set(samples.trajectory[keep]) & set(samples.trajectory[hold])


def test_bench_and_eval_pipeline(samples, tmp_path):
    cfg = BenchShapeConfig(out=str(tmp_path / "bench"), train=_cfg(tmp_path, epochs=2), test_fraction=0.3,
                           timing_repeats=20, ucd_max_frames=8)
    rep = run_bench_shape(cfg, data=samples)
    assert set(rep["results"]) == set(cfg.models)
    for kind, sets in rep["results"].items():
        assert set(sets) == {"tendon_only", "pushes"}
        for r in sets.values():
            assert r["infer_us"] > 0 and np.isfinite(r["ucd_mm"])
            assert np.isfinite(r["vertex_mean_mm"]) == (kind != "deepsoro")
    assert (tmp_path / "bench" / "bench.json").is_file()
    assert "all_pass" in rep["targets"]
    ev = run_eval_shape(EvalShapeConfig(ckpts=(str(tmp_path / "bench" / "linear"),), timing=False,
                                        out=str(tmp_path / "eval.json")), data=samples)
    assert {r["set"] for r in ev["results"]} == {"all", "tendon_only", "pushes"}
    assert (tmp_path / "eval.json").is_file()


def test_push_weight_zero_equals_fitting_without_pushed_samples(split):
    tr, _ = split
    pushed = np.linalg.norm(tr.push_force, axis=1) > 0
    assert pushed.any() and (~pushed).any()
    a = MODEL_KINDS["linear"].from_samples(tr)
    a.fit(tr, sample_weight=np.where(pushed, 0.0, 1.0))
    b = MODEL_KINDS["linear"].from_samples(tr)  # same normaliser, fitted on the unpushed subset only
    b.fit(subset(tr, ~pushed))
    np.testing.assert_allclose(a.weight.numpy(), b.weight.numpy(), rtol=1e-4, atol=1e-9)
    c = MODEL_KINDS["linear"].from_samples(tr)
    c.fit(tr)
    assert not np.allclose(a.weight.numpy(), c.weight.numpy(), rtol=1e-3, atol=1e-9)


def test_sample_weights_tell_tendon_held_pushes_from_kinesthetic_samples(split):
    import dataclasses

    from kinesoft.shape.samples import is_released
    from kinesoft.shape.train import TrainShapeConfig, sample_weights

    tr, _ = split
    n = len(tr.sensor_strain)
    servo = np.zeros((n, 2), np.float32)
    servo[: n // 3] = np.nan  # the first third released (kinesthetic)
    s = dataclasses.replace(subset(tr, np.arange(n)), servo_angles=servo)
    released, pushed = is_released(s), np.linalg.norm(s.push_force, axis=1) > 0
    assert released.sum() == n // 3 and is_released(subset(s, np.arange(n // 3))).all()
    w = sample_weights(s, TrainShapeConfig(push_weight=0.25, kinesthetic_weight=0.5))
    np.testing.assert_array_equal(w[released], 0.5)
    np.testing.assert_array_equal(w[~released & pushed], 0.25)
    np.testing.assert_array_equal(w[~released & ~pushed], 1.0)
    assert not is_released(tr).any()  # no servo_angles field at all: nothing is released


def test_eval_reports_kinesthetic_samples_as_their_own_set(samples, tmp_path):
    import dataclasses

    n = len(samples.sensor_strain)
    pushed = np.linalg.norm(samples.push_force, axis=1) > 0
    servo = np.zeros((n, 2), np.float32)
    servo[pushed & (samples.trajectory % 2 == 1)] = np.nan  # some of the pushed ones were kinesthetic
    s = dataclasses.replace(subset(samples, np.arange(n)), servo_angles=servo)
    assert np.isnan(servo).any()
    res = run_train_shape(_cfg(tmp_path, model="linear", val_fraction=0.3), data=s)
    ev = run_eval_shape(EvalShapeConfig(ckpts=(str(res.out),), timing=False, split="all",
                                        out=str(tmp_path / "eval.json")), data=s)
    n_by_set = {r["set"]: r["n_samples"] for r in ev["results"]}
    released = int(np.isnan(servo).any(axis=1).sum())
    assert n_by_set == {"all": n, "tendon_only": int((~pushed).sum()), "pushes": int(pushed.sum()) - released,
                        "kinesthetic": released}


def test_refit_output_never_worsens_the_fit(split, tmp_path):
    tr, va = split
    m = train_model(tr, va, _cfg(tmp_path, epochs=5, refit_output=False)).model
    info = m.refit_output(tr)
    assert info["error_after"] <= info["error_before"]
    assert info["error_after"] < 0.9 * info["error_before"]  # a few Adam epochs are far from the LS optimum


def test_eval_holdout_uses_only_unseen_trajectories(samples, tmp_path):
    res = run_train_shape(_cfg(tmp_path, model="linear", val_fraction=0.3), data=samples)
    used = set(res.summary["train_trajectories"]) | set(res.summary["val_trajectories"])
    ev = run_eval_shape(EvalShapeConfig(ckpts=(str(res.out),), timing=False, out=str(tmp_path / "e.json")),
                        data=samples)
    row = next(r for r in ev["results"] if r["set"] == "all")
    assert row["holdout"] and row["n_samples"] == int(np.sum(~np.isin(samples.trajectory, list(used))))
    other = make_bent_finger_samples(n_trajectories=3, steps=4, n_levels=8, n_around=8, n_layers=1, seed=9)
    ev2 = run_eval_shape(EvalShapeConfig(ckpts=(str(res.out),), timing=False, out=str(tmp_path / "e2.json")),
                         data=other)  # another dataset of the same design: used whole
    row2 = next(r for r in ev2["results"] if r["set"] == "all")
    assert not row2["holdout"] and row2["n_samples"] == len(other)


def test_plateau_schedule_stops_on_convergence_not_on_the_cap(split, tmp_path):
    tr, va = split
    # A constant learning rate this small makes no progress: the plateau rule must halve it and stop after
    # `patience` epochs without a relative improvement of min_delta, far below the cap.
    cfg = _cfg(tmp_path, "mlp", epochs=500, lr=1e-9, lr_final=1e-12, lr_schedule="plateau", patience=4,
               lr_patience=1, min_delta=1e-3)
    s = train_model(tr, va, cfg).summary
    assert s["stopped_early"] and not s["hit_epoch_cap"]
    assert s["epochs_run"] <= 6  # the first epoch sets the best, then 4 without improvement (+1 of slack)
    assert s["final_lr"] < 1e-9  # halved at least once
    capped = train_model(tr, va, _cfg(tmp_path / "cap", "mlp", epochs=2, lr_schedule="plateau", patience=50)).summary
    assert capped["hit_epoch_cap"] and not capped["stopped_early"]
    with pytest.raises(ValueError, match="lr_schedule"):
        train_model(tr, va, _cfg(tmp_path / "bad", "mlp", lr_schedule="step"))


def test_validation_error_is_weighted_like_the_loss(split, tmp_path):
    from kinesoft.shape.train import validation_error

    tr, va = split
    m = _model("linear", split, tmp_path)
    pushed = np.linalg.norm(va.push_force, axis=1) > 0
    assert pushed.any() and (~pushed).any()
    w = np.where(pushed, 0.0, 1.0)
    weighted = validation_error(m, va, weights=w)
    assert weighted == pytest.approx(validation_error(m, subset(va, ~pushed)), rel=1e-6)
    assert validation_error(m, va, weights=np.zeros(len(w))) == pytest.approx(validation_error(m, va), rel=1e-9)
    assert weighted != pytest.approx(validation_error(m, va), rel=1e-3)  # the pushed frames do differ
