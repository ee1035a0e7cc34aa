"""Sensor model: resistance <-> strain with the sign-dependent kappa, fault detection, R0 estimation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kinesoft.sensing import (
    FaultKind,
    SensorFaultError,
    SensorModel,
    apply_kappa,
    check_resistance,
    estimate_r0,
    raw_strain,
    remove_kappa,
    resistance_from_raw_strain,
)

F, S = 3, 4


def _kappa(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0.8, 1.25, (F, S, 2))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(1e-4, 0.3))
def test_round_trip_resistance_strain_with_kappa(seed, scale):
    rng = np.random.default_rng(seed)
    strain = rng.uniform(-scale, scale, (5, F, S))  # both signs
    model = SensorModel(r0=rng.uniform(5e3, 5e4, (F, S)), kappa=_kappa(rng))
    r = model.resistance(strain)
    assert np.all(r > 0)
    np.testing.assert_allclose(model.strain(r), strain, rtol=1e-10, atol=1e-13)
    # The incompressible-cylinder law itself: R / R0 = (L / L0)^2.
    np.testing.assert_allclose(raw_strain(resistance_from_raw_strain(strain, model.r0), model.r0), strain, atol=1e-13)


def test_kappa_is_sign_dependent():
    kappa = np.ones((F, S, 2))
    kappa[1, 2] = (2.0, 3.0)  # stretch, compression
    raw = np.zeros((2, F, S))
    raw[0, 1, 2], raw[1, 1, 2] = 0.1, -0.1
    out = apply_kappa(raw, kappa)
    assert out[0, 1, 2] == pytest.approx(0.2)
    assert out[1, 1, 2] == pytest.approx(-0.3)
    np.testing.assert_allclose(remove_kappa(out, kappa), raw)
    # Paper appendix: sqrt(R / R0) - 1 = (L - L0) / L0, e.g. a 10 % stretch is a 21 % resistance rise.
    assert raw_strain(np.full((1, 1), 1.21e4), np.full((1, 1), 1e4))[0, 0] == pytest.approx(0.1)


def test_invalid_resistances_are_flagged_with_finger_and_sensor():
    r0 = np.full((F, S), 1e4)
    r = np.full((4, F, S), 1.1e4)
    r[2, 1, 3] = np.nan
    r[0, 0, 0] = np.inf
    r[1, 2, 1] = 0.0
    r[3, 0, 2] = -5.0
    r[3, 2, 3] = 1e9  # open circuit (above the DAQ rail)
    r[1, 1, 0] = 1e6  # 100 x R0: a 900 % strain is not a deformation
    rep = check_resistance(r, r0)
    kinds = {(f.frame, f.finger, f.sensor): f.kind for f in rep.faults}
    assert kinds == {
        ((2,), 1, 3): FaultKind.NAN,
        ((0,), 0, 0): FaultKind.OPEN_CIRCUIT,
        ((1,), 2, 1): FaultKind.NON_POSITIVE,
        ((3,), 0, 2): FaultKind.NON_POSITIVE,
        ((3,), 2, 3): FaultKind.OPEN_CIRCUIT,
        ((1,), 1, 0): FaultKind.OUT_OF_RANGE,
    }
    assert rep.ok.tolist() == [False, False, False, False]
    assert rep.bad.sum() == 6 and not rep
    with pytest.raises(SensorFaultError, match="finger 1 sensor 3: nan") as e:
        raw_strain(r, r0)
    assert len(e.value.faults) == 6
    # A single clean frame passes; a single bad one names its finger and sensor.
    assert check_resistance(r[0, 1:], r0[1:]).ok.item()
    with pytest.raises(SensorFaultError, match="finger 0 sensor 0: open_circuit"):
        SensorModel.uncalibrated(r0).strain(r[0])


def test_r0_from_rest_recording():
    rng = np.random.default_rng(0)
    r0 = rng.uniform(5e3, 5e4, (F, S))
    rest = r0 * (1 + 0.002 * rng.standard_normal((200, F, S)))
    rest[17, 2, 1] *= 1.05  # one spike: the median ignores it
    est = estimate_r0(rest)
    np.testing.assert_allclose(est, r0, rtol=1e-3)
    moving = rest.copy()
    moving[100:, 0, 2] *= 1.1  # someone touched finger 0 halfway through
    with pytest.raises(ValueError, match="finger 0 sensor 2"):
        estimate_r0(moving)
    broken = rest.copy()
    broken[5, 1, 1] = np.nan
    with pytest.raises(SensorFaultError, match="finger 1 sensor 1"):
        estimate_r0(broken)


def test_sensor_model_validates_its_parameters():
    with pytest.raises(ValueError, match=r"\[F, S, 2\]"):
        SensorModel(r0=np.ones((F, S)), kappa=np.ones((F, S)))
    with pytest.raises(ValueError, match="> 0"):
        SensorModel(r0=np.ones((F, S)), kappa=-np.ones((F, S, 2)))
    with pytest.raises(ValueError, match="r0"):
        SensorModel(r0=np.zeros((F, S)), kappa=np.ones((F, S, 2)))
    with pytest.raises(ValueError, match="r0 must be"):
        raw_strain(np.ones((2, F, S)), np.ones((F, S + 1)))
