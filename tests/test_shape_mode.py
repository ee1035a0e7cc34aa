"""The servo-mode input of shape models (`mode_input`, `held`): 1.0 while the servos hold, 0.0 when released.

Tiny synthetic data (no simulator): one bent-beam dataset recorded twice, once "held" and once "released" with
the same strains but another shape, so a strain-only model cannot fit both and a mode-aware one can.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from kinesoft.control.feedback import ServoModeTracker, ShapeFeedback, estimate_frame, servo_mode
from kinesoft.sensing import SensorModel
from kinesoft.shape import (
    MODEL_KINDS,
    KineSoftConfig,
    MissingModeError,
    ShapeEstimator,
    load_estimator,
    load_pretrained,
    servos_held,
    split_by_trajectory,
)
from kinesoft.shape.checkpoint import pretrained_dir
from kinesoft.shape.evaluate import BenchShapeConfig, run_bench_shape
from kinesoft.shape.samples import ShapeSamples, is_released, subset
from kinesoft.shape.synthetic import make_bent_finger_samples
from kinesoft.shape.train import TrainShapeConfig, train_model

torch.set_num_threads(1)

TINY_K = KineSoftConfig(latent_dim=32, encoder_hidden=(32, 32), basis_dim=16, pos_hidden=(32, 32))
MODE_KINDS = ("kinesoft", "mlp", "linear")  # the kinds with a mode_input config field


def _two_modes(s: ShapeSamples) -> ShapeSamples:
    """s twice: as recorded (servos holding) and "released", the same strains with the displacement mirrored
    across the finger axis in x and halved (another shape for the same strain pattern)."""
    n = len(s.sensor_strain)
    rest = np.asarray(s.rest_vertices)
    d = np.asarray(s.vertices) - rest
    released = rest + 0.5 * d * np.array([-1.0, 1.0, 1.0])
    servo = np.concatenate([np.zeros((n, 2), np.float32), np.full((n, 2), np.nan, np.float32)])
    return ShapeSamples(
        rest_vertices=rest, surface_faces=s.surface_faces, vertices=np.concatenate([s.vertices, released]),
        sensor_strain=np.concatenate([s.sensor_strain, s.sensor_strain]),
        trajectory=np.concatenate([s.trajectory, s.trajectory + 1000]),
        push_force=np.concatenate([s.push_force, s.push_force]), servo_angles=servo, design=s.design,
        design_hash=s.design_hash)


@pytest.fixture(scope="module")
def data() -> ShapeSamples:
    base = make_bent_finger_samples(n_trajectories=10, steps=10, push_fraction=0.0, n_levels=8, n_around=8,
                                    n_layers=1, seed=4)
    return _two_modes(base)


@pytest.fixture(scope="module")
def split(data):
    keep, hold = split_by_trajectory(data, 0.3, seed=1)
    return subset(data, keep), subset(data, hold)


def _cfg(tmp_path, model: str, mode: bool, **kw) -> TrainShapeConfig:
    base = dict(model=model, out=str(tmp_path / f"{model}-{mode}"), epochs=2, batch_size=32, progress=False,
                patience=0, vertices_per_step=32, strain_noise=0.0, kinesthetic_weight=1.0,
                kinesoft=dataclasses.replace(TINY_K, mode_input=mode))
    base.update(kw)
    cfg = TrainShapeConfig(**base)
    cfg.mlp.hidden = (32,)
    cfg.mlp.mode_input = mode
    cfg.linear.mode_input = mode
    return cfg


def _heldout_error_mm(model, s) -> float:
    pred = model.predict(np.asarray(s.sensor_strain, np.float32)[:, None], held=servos_held(s))[:, 0]
    return float(np.linalg.norm(pred - s.vertices, axis=-1).mean() * 1e3)


def test_servos_held_comes_from_the_stores_servo_angles(data):
    h = servos_held(data)
    assert h.dtype == np.float32 and h.shape == (len(data.sensor_strain),)
    np.testing.assert_array_equal(h, np.where(is_released(data), 0.0, 1.0))
    assert 0 < h.sum() < len(h)
    no_field = dataclasses.replace(data, servo_angles=None)  # older stores / synthetic data: all tendon-driven
    assert servos_held(no_field).min() == 1.0


def test_new_configs_default_to_mode_input_and_old_json_loads_without(split, tmp_path):
    for kind in MODE_KINDS:
        assert MODEL_KINDS[kind].config_cls().mode_input is True
    tr, _ = split
    for mode in (False, True):
        torch.manual_seed(0)
        m = ShapeEstimator.from_samples(tr, dataclasses.replace(TINY_K, mode_input=mode)).eval()  # untrained
        assert m.mode_input is mode
        d = tmp_path / f"ck-{mode}"
        m.save(str(d))
        meta = json.loads((d / "shape.json").read_text())
        assert meta["config"]["mode_input"] is mode
        if not mode:  # a checkpoint written before mode_input existed has no such key
            del meta["config"]["mode_input"]
            (d / "shape.json").write_text(json.dumps(meta))
        back = load_estimator(d)
        assert back.mode_input is mode
        x = tr.sensor_strain[:6].reshape(2, 3, -1).astype(np.float32)
        np.testing.assert_array_equal(back.predict(x, held=1.0), m.predict(x, held=1.0))


# predict(strain) of the shipped checkpoint "moe_solid" (the solid finger's; "moe" until the hollow default) on two
# frames, computed by the code before mode_input existed (commit b9414fd) for weights of this sha256: a frozen
# regression reference, not this code's own output.
SHIPPED_SHA = "e7cbc107083884d02b72231af008866f20c85b4cf718aeeb8e91487b4f8fff07"
SHIPPED_STRAIN = np.array(
    [[[-0.00674488, -0.01633452, 0.01161254, -0.00896014], [-0.03249919, 0.0027742, 0.03650167, 0.02516563],
      [-0.03904352, -0.06019969, -0.03578558, -0.01153621]],
     [[-0.10217533, -0.01968974, -0.05913912, -0.04288276], [-0.03283366, -0.02346382, 0.00303112, 0.02903262],
      [-0.01664573, 0.04166777, -0.0373579, 0.00103267]]], np.float32)
SHIPPED_MEAN_VERTEX = np.array(  # [2, 3, 3] m: mean over the 1601 vertices of each frame and finger
    [[[8.9690263386e-04, 4.2542704193e-02, 5.1621826102e-04], [6.7492901680e-03, 4.2353620859e-02, 3.5327418961e-03],
      [1.7953492289e-03, 4.1514790559e-02, -1.5354603674e-03]],
     [[1.0579363416e-03, 4.0182988000e-02, 2.4407460237e-03], [3.7285892330e-03, 4.2251452046e-02, -5.8471803272e-04],
      [-1.8217060332e-03, 4.2402427481e-02, -4.1391848214e-05]]])
SHIPPED_TIP = np.array(  # [2, 3, 3] m: the highest rest vertex
    [[[0.0049500689, 0.1219684184, 0.0022319301], [0.0238847379, 0.1205154657, 0.0123240808],
      [0.0096135242, 0.1181366369, -0.0085226055]],
     [[0.0039590988, 0.1134091094, 0.0126406131], [0.0184342787, 0.1203272715, -0.0030709279],
      [-0.0109836627, 0.1206099018, 0.0018063879]]])


def test_shipped_checkpoint_loads_strain_only_and_predicts_as_before():
    meta = json.loads((pretrained_dir("moe_solid") / "shape.json").read_text())
    if meta["weights_sha256"] != SHIPPED_SHA:
        pytest.skip("the shipped moe_solid checkpoint was retrained: regenerate the reference with the pre-mode code")
    assert "mode_input" not in meta["config"]
    m = load_pretrained("moe_solid")
    assert m.mode_input is False
    tip = int(np.argmax(m.rest_vertices[:, 1].numpy()))
    for held in (None, 0.0, 1.0):  # accepted and ignored
        y = m.predict(SHIPPED_STRAIN, held=held).astype(np.float64)
        # float32 round-off of 0.04-0.12 m coordinates is 4-8e-9 m per operation, and BLAS kernels of other CPUs
        # sum the 128-512-wide layers in other orders: 7.4e-8 m was seen on an AMD EPYC whose kernels differ from
        # the one that wrote the reference. A changed model moves them by 1e-5 m and more.
        np.testing.assert_allclose(y.mean(axis=2), SHIPPED_MEAN_VERTEX, atol=5e-7, rtol=0)
        np.testing.assert_allclose(y[:, :, tip], SHIPPED_TIP, atol=5e-7, rtol=0)
        np.testing.assert_allclose(m.predict_frame(SHIPPED_STRAIN[1], held=held)[:, tip], SHIPPED_TIP[1],
                                   atol=2e-7, rtol=0)


def _untrained(kind: str, tr: ShapeSamples, mode: bool, tmp_path):
    """A model of `kind` with random weights (gradient kinds) or fitted (closed-form kinds): enough to check
    the API without the cost of training."""
    cfg = _cfg(tmp_path, kind, mode).model_config()
    torch.manual_seed(0)
    m = MODEL_KINDS[kind].from_samples(tr, cfg)
    if m.fit_mode == "closed_form":
        m.fit(tr)
    return m.eval()


@pytest.mark.parametrize("kind", MODE_KINDS)
def test_mode_model_needs_held_and_uses_it(kind, split, tmp_path):
    tr, va = split
    m = _untrained(kind, tr, True, tmp_path)
    x = va.sensor_strain[:6].reshape(2, 3, -1).astype(np.float32)
    with pytest.raises(MissingModeError, match="held"):
        m.predict(x)
    with pytest.raises(MissingModeError, match="held"):
        m.predict_frame(x[0])
    a, b = m.predict(x, held=1.0), m.predict(x, held=0.0)
    assert np.abs(a - b).max() > 1e-5  # m: the flag changes the shape
    per_frame = m.predict(x, held=np.array([1.0, 0.0]))
    np.testing.assert_array_equal(per_frame[0], a[0])
    np.testing.assert_array_equal(per_frame[1], b[1])
    for h in (1.0, 0.0, np.array([1.0, 0.0, 1.0], np.float32)):  # fast path == batch path, per finger too
        hb = h if np.ndim(h) == 0 else h[None]
        np.testing.assert_allclose(m.predict_frame(x[0], held=h), m.predict(x[:1], held=hb)[0], atol=2e-6, rtol=0)
    with pytest.raises(ValueError, match="held must be"):
        m.predict(x, held=np.ones(5))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        m.predict_frame(x[0], held=2.0)


@pytest.mark.parametrize("kind", ["kinesoft", "linear", "probe", "cc"])
def test_model_without_mode_input_ignores_held(kind, split, tmp_path):
    tr, va = split
    m = _untrained(kind, tr, False, tmp_path)
    assert not m.mode_input
    x = va.sensor_strain[:3].astype(np.float32)
    ref = m.predict_frame(x)
    np.testing.assert_array_equal(m.predict_frame(x, held=0.0), ref)
    np.testing.assert_array_equal(m.predict(x[None], held=1.0)[0], m.predict(x[None])[0])


def test_linear_with_mode_input_fits_both_modes(split, tmp_path):
    tr, va = split
    err = {mode: {} for mode in (False, True)}
    for mode in (False, True):
        m = train_model(tr, va, _cfg(tmp_path, "linear", mode)).model
        for name, sel in (("held", servos_held(va) == 1), ("released", servos_held(va) == 0)):
            err[mode][name] = _heldout_error_mm(m, subset(va, sel))
    # The strain-only map averages two shapes per strain pattern; the per-mode map does not have to.
    for name in ("held", "released"):
        assert err[True][name] < 0.5 * err[False][name], err


def test_gradient_training_feeds_the_mode(split, tmp_path):
    tr, va = split
    errs = {}
    for mode in (False, True):
        cfg = _cfg(tmp_path, "kinesoft", mode, epochs=25, batch_size=16, lr=3e-3, vertices_per_step=0,
                   refit_output=False)
        errs[mode] = _heldout_error_mm(train_model(tr, va, cfg).model, va)
    assert errs[True] < 0.6 * errs[False], errs  # measured 2.5 vs 11.0 mm


class _Hand:
    def __init__(self):
        self.calls = []

    def command_servos(self, angles):
        self.calls.append("command")

    def release_servos(self):
        self.calls.append("release")

    n_fingers = 3


def test_shape_feedback_passes_the_hands_mode(split, tmp_path):
    tr, va = split
    m = _untrained("linear", tr, True, tmp_path)
    sm = SensorModel.uncalibrated(np.full((3, 4), 1000.0))
    e = va.sensor_strain[:3].astype(np.float64)
    r = sm.resistance(e)
    strain = sm.strain(r)
    held_v, released_v = m.predict_frame(strain, held=1.0), m.predict_frame(strain, held=0.0)
    fb = ShapeFeedback(m, sm)
    np.testing.assert_allclose(fb(r), held_v, atol=1e-7)  # default: the controller commands the servos
    np.testing.assert_allclose(fb(r, held=0.0), released_v, atol=1e-7)
    hand = ServoModeTracker(_Hand())
    assert servo_mode(hand) == 0.0 and servo_mode(object()) is None
    fb = ShapeFeedback(m, sm, hand=hand)
    np.testing.assert_allclose(fb(r), released_v, atol=1e-7)
    hand.command_servos(np.zeros((3, 2)))
    assert hand.servos_held and hand.calls == ["command"] and hand.n_fingers == 3
    np.testing.assert_allclose(fb(r), held_v, atol=1e-7)
    hand.release_servos()
    np.testing.assert_allclose(fb(r), released_v, atol=1e-7)
    with pytest.raises(MissingModeError):
        estimate_frame(m, strain)  # a mode model is never silently given a default mode by estimate_frame
    with pytest.raises(ValueError, match="held"):
        ShapeFeedback(m, sm, held=3.0)


def test_estimate_frame_keeps_duck_typed_estimators_working():
    class StandIn:  # no mode input, no held keyword
        def predict_frame(self, strain):
            return np.repeat(strain[:, None, :3], 5, axis=1)

    s = np.random.default_rng(0).normal(size=(3, 4))
    v = estimate_frame(StandIn(), s, held=0.0)
    assert v.shape == (3, 5, 3)
    np.testing.assert_allclose(v[:, 0], s[:, :3], atol=1e-6)
    sm = SensorModel.uncalibrated(np.full((3, 4), 1000.0))
    assert ShapeFeedback(StandIn(), sm, held=0.0)(sm.resistance(0.01 * s)).shape == (3, 5, 3)


def test_bench_reports_mode_ablation_and_per_mode_probes(data, tmp_path):
    cfg = BenchShapeConfig(out=str(tmp_path / "bench"), train=_cfg(tmp_path, "kinesoft", True, epochs=1,
                                                                  refit_output=False),
                           test_fraction=0.3, timing_repeats=20, ucd_max_frames=4,
                           models=("kinesoft", "kinesoft_strain_only", "probe_per_mode", "linear"))
    rep = run_bench_shape(cfg, data=data)
    res = rep["results"]
    assert set(res) == set(cfg.models)
    assert set(res["kinesoft"]) == {"tendon_only", "pushes", "kinesthetic"}  # pushes: empty in this data
    assert rep["mode_input"]["kinesoft"] is True and rep["mode_input"]["kinesoft_strain_only"] is False
    assert rep["mode_input"]["linear"] is True
    for set_name, r in res["probe_per_mode"].items():
        assert r["fitted_on"] == set_name and np.isfinite(r["vertex_mean_mm"])
    assert "kinesthetic_within_ratio_of_probe" in rep["targets"]
    assert rep["targets"]["beats_kinesoft_strain_only_kinesthetic"] in (True, False)
