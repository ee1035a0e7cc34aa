"""The mode-split KineSoft estimator (`KineSoftConfig.mode_split`): one estimator per servo mode, chosen by `held`.

Tiny synthetic data (no simulator), as in test_shape_mode: one bent-beam dataset recorded "held" and again
"released" with the same strains and another shape.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from kinesoft.shape import KineSoftConfig, MissingModeError, ShapeEstimator, load_estimator, servos_held
from kinesoft.shape.samples import ShapeSamples, is_released, split_by_trajectory, subset
from kinesoft.shape.synthetic import make_bent_finger_samples
from kinesoft.shape.train import TrainShapeConfig, train_model
from test_shape_mode import _two_modes as two_modes

torch.set_num_threads(1)

TINY = KineSoftConfig(latent_dim=16, encoder_hidden=(16,), basis_dim=8, pos_hidden=(16,), pos_fourier=2)


def _two_modes(s: ShapeSamples, released_shift: float = 0.0) -> ShapeSamples:
    """test_shape_mode's two-mode data (the released copy: same strains, displacement mirrored in x and halved)
    with every released vertex moved by released_shift m along z."""
    d = two_modes(s)
    v = np.array(d.vertices, copy=True)
    v[is_released(d)] += np.array([0.0, 0.0, released_shift])
    return dataclasses.replace(d, vertices=v)


@pytest.fixture(scope="module")
def base() -> ShapeSamples:
    return make_bent_finger_samples(n_trajectories=8, steps=8, push_fraction=0.0, n_levels=6, n_around=6,
                                    n_layers=1, seed=4)


def _splits(s: ShapeSamples):
    keep, hold = split_by_trajectory(s, 0.3, seed=1)
    return subset(s, keep), subset(s, hold)


def _cfg(tmp_path, name: str, **kw) -> TrainShapeConfig:
    base = dict(model="kinesoft", out=str(tmp_path / name), epochs=3, batch_size=16, progress=False, patience=0,
                vertices_per_step=32, strain_noise=0.0, kinesthetic_weight=1.0, kinesoft=TINY)
    base.update(kw)
    return TrainShapeConfig(**base)


def _untrained(tr: ShapeSamples) -> ShapeEstimator:
    torch.manual_seed(0)
    return ShapeEstimator.from_samples(tr, TINY).eval()


def test_new_kinesoft_configs_split_by_mode(base):
    assert KineSoftConfig().mode_split is True and KineSoftConfig().mode_input is True
    tr, _ = _splits(_two_modes(base))
    m = _untrained(tr)
    assert m.mode_input and m.branches is not None and len(m.branches) == 2
    assert not any(b.mode_input or b.branches is not None for b in m.branches)  # two strain-only estimators
    # Without mode input there is nothing to split on: one strain-only network.
    one = ShapeEstimator.from_samples(tr, dataclasses.replace(TINY, mode_input=False))
    assert one.branches is None and not one.mode_input


def test_held_selects_the_branch(base):
    tr, va = _splits(_two_modes(base))
    m = _untrained(tr)
    x = np.asarray(va.sensor_strain[:6], np.float32).reshape(2, 3, -1)
    with pytest.raises(MissingModeError, match="held"):
        m.predict(x)
    with pytest.raises(MissingModeError, match="held"):
        m.predict_frame(x[0])
    released, holding = m.branches
    for h, branch in ((1.0, holding), (0.0, released)):
        np.testing.assert_array_equal(m.predict(x, held=h), branch.predict(x))
        np.testing.assert_array_equal(m.predict_frame(x[0], held=h), branch.predict_frame(x[0]))
    a, b = m.predict(x, held=1.0), m.predict(x, held=0.0)
    assert np.abs(a - b).max() > 1e-5  # m: two different networks
    per_frame = m.predict(x, held=np.array([1.0, 0.0]))  # a batch of mixed modes: each frame from its branch
    np.testing.assert_array_equal(per_frame[0], a[0])
    np.testing.assert_array_equal(per_frame[1], b[1])
    per_finger = m.predict_frame(x[0], held=np.array([1.0, 0.0, 1.0], np.float32))
    np.testing.assert_allclose(per_finger[1], m.predict_frame(x[0], held=0.0)[1], atol=2e-6, rtol=0)
    np.testing.assert_allclose(per_finger[2], m.predict_frame(x[0], held=1.0)[2], atol=2e-6, rtol=0)
    half = m.predict(x, held=0.5)  # in between: the two outputs blended linearly
    np.testing.assert_allclose(half, 0.5 * (a + b), atol=1e-7, rtol=0)
    rows = np.array([7, 0, 3])  # a row subset takes each frame from its branch too
    np.testing.assert_allclose(m.predict(x, held=np.array([1.0, 0.0]), rows=rows), per_frame[:, :, rows],
                               atol=2e-6, rtol=0)


def test_fast_path_cache_follows_a_branchs_weights(base):
    tr, va = _splits(_two_modes(base))
    m = _untrained(tr)
    x = np.asarray(va.sensor_strain[:3], np.float32)
    before_held, before_rel = m.predict_frame(x, held=1.0).copy(), m.predict_frame(x, held=0.0).copy()
    with torch.no_grad():
        m.branches[1].coef.weight.mul_(2.0)  # in-place change of the held branch only
    assert not np.allclose(m.predict_frame(x, held=1.0), before_held)
    np.testing.assert_allclose(m.predict_frame(x, held=1.0), m.predict(x[None], held=1.0)[0], atol=2e-6, rtol=0)
    np.testing.assert_array_equal(m.predict_frame(x, held=0.0), before_rel)


def test_each_branch_is_trained_on_its_own_mode_only(base, tmp_path):
    """Changing the released frames' shapes must leave the held branch bit-identical (same seed, one thread)
    and change the released branch: neither branch sees the other mode's frames."""
    models = {}
    for shift in (0.0, 0.004):
        tr, va = _splits(_two_modes(base, released_shift=shift))
        models[shift] = train_model(tr, va, _cfg(tmp_path, f"split-{shift}")).model
    a, b = models[0.0], models[0.004]
    for (k, ta), tb in zip(a.branches[1].state_dict().items(), b.branches[1].state_dict().values(), strict=True):
        assert torch.equal(ta, tb), k
    diff = max(float((ta - tb).abs().max()) for ta, tb in zip(a.branches[0].state_dict().values(),
                                                               b.branches[0].state_dict().values(), strict=True))
    assert diff > 1e-4
    log = json.loads((tmp_path / "split-0.0" / "train_log.json").read_text())["summary"]
    assert set(log["branches"]) == {"held", "released"}
    for name in ("held", "released"):  # each branch: its own resume file and loss curve
        assert (tmp_path / "split-0.0" / name / "loss_curve.png").is_file()


def test_split_fits_both_modes_better_than_one_shared_network(base, tmp_path):
    data = _two_modes(base)
    tr, va = _splits(data)
    err = {}
    for split in (True, False):
        cfg = _cfg(tmp_path, f"fit-{split}", epochs=60, kinesoft=dataclasses.replace(TINY, mode_split=split))
        m = train_model(tr, va, cfg).model
        pred = m.predict(np.asarray(va.sensor_strain, np.float32)[:, None], held=servos_held(va))[:, 0]
        err[split] = float(np.linalg.norm(pred - va.vertices, axis=-1).mean())
    assert err[True] < err[False], err


def test_checkpoint_roundtrip_and_old_json_loads_as_one_network(base, tmp_path):
    tr, va = _splits(_two_modes(base))
    m = _untrained(tr)
    x = np.asarray(va.sensor_strain[:6], np.float32).reshape(2, 3, -1)
    m.save(str(tmp_path / "ck"))
    back = load_estimator(tmp_path / "ck")
    assert back.branches is not None
    for h in (1.0, 0.0):
        np.testing.assert_array_equal(back.predict(x, held=h), m.predict(x, held=h))
        np.testing.assert_array_equal(back.predict_frame(x[0], held=h), m.predict_frame(x[0], held=h))
    # A mode-input checkpoint written before mode_split existed is one network and loads as one.
    torch.manual_seed(0)
    one = ShapeEstimator.from_samples(tr, dataclasses.replace(TINY, mode_split=False)).eval()
    one.save(str(tmp_path / "old"))
    jp = tmp_path / "old" / "shape.json"
    meta = json.loads(jp.read_text())
    del meta["config"]["mode_split"]
    jp.write_text(json.dumps(meta))
    old = load_estimator(tmp_path / "old")
    assert old.branches is None and old.mode_input
    np.testing.assert_array_equal(old.predict(x, held=1.0), one.predict(x, held=1.0))


def test_data_of_one_mode_train_one_network(base, tmp_path, capsys):
    tr, va = _splits(base)  # servos held throughout
    r = train_model(tr, va, _cfg(tmp_path, "one-mode", epochs=1))
    assert r.model.branches is None and r.model.mode_input
    assert "only servo-held frames" in capsys.readouterr().err
    assert json.loads((tmp_path / "one-mode" / "shape.json").read_text())["config"]["mode_split"] is False
