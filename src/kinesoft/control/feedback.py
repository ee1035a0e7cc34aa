"""Measurement side of the control loop: resistances -> corrected strains -> estimated finger shapes.

    fb = ShapeFeedback(estimator, calibration.sensor_model())
    vertices = fb(resistance)          # [F, S] ohm -> [F, N, 3] m, finger frames; NaN rows for faulty fingers

The estimator is duck-typed (anything with `predict_frame(strain [F, S]) -> [F, N, 3]` or
`predict(strain [B, F, S]) -> [B, F, N, 3]`, m, finger frames), so `kinesoft.shape` models and test stand-ins
both work. A finger with any invalid reading (NaN, open circuit, implausible strain; see `kinesoft.sensing`)
gets NaN vertices / strains rather than an exception: the controllers hold that finger's command.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kinesoft.sensing import KAPPA_COMPRESSION, KAPPA_STRETCH, SensorModel


def as_numpy(x: Any) -> np.ndarray:
    """numpy view of an array or a (CPU or device) torch tensor."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def estimate_frame(estimator: Any, strain: np.ndarray) -> np.ndarray:
    """One frame through a shape estimator: strain [F, S] -> vertices [F, N, 3] m (numpy)."""
    x = np.ascontiguousarray(strain, dtype=np.float32)
    fast = getattr(estimator, "predict_frame", None)
    if callable(fast):
        return as_numpy(fast(x))
    return as_numpy(estimator.predict(x[None]))[0]


class StrainFeedback:
    """resistance [F, S] ohm -> corrected strain [F, S] (kappa[sign] * (sqrt(R / R0) - 1)); fingers with an
    invalid reading get a NaN row. `last_bad` [F] bool says which fingers were invalid on the last call.

    A reading is invalid exactly when `kinesoft.sensing.check_resistance` would flag it (NaN, open circuit,
    <= 0 ohm, |raw strain| > max_abs_strain); the test is inlined here because the general checker builds a
    fault list and costs ~5x more than the whole conversion in the 100 Hz loop.
    """

    def __init__(self, sensor_model: SensorModel):
        if not isinstance(sensor_model, SensorModel):
            raise TypeError(f"sensor_model must be a kinesoft.sensing.SensorModel, got {type(sensor_model).__name__}")
        self.sensor_model = sensor_model
        self.n_fingers = sensor_model.n_fingers
        self.n_sensors = sensor_model.n_sensors
        self._r0 = np.asarray(sensor_model.r0, dtype=np.float64)
        self._k_stretch = np.ascontiguousarray(sensor_model.kappa[..., KAPPA_STRETCH])
        self._k_comp = np.ascontiguousarray(sensor_model.kappa[..., KAPPA_COMPRESSION])
        self._open = float(sensor_model.open_circuit_ohm)
        self._max = float(sensor_model.max_abs_strain)
        self.last_bad = np.zeros(self.n_fingers, dtype=bool)

    def __call__(self, resistance: np.ndarray) -> np.ndarray:
        r = np.asarray(resistance, dtype=np.float64)
        if r.shape != self._r0.shape:
            raise ValueError(f"resistance must be [F, S] = {self._r0.shape} ohm, got shape {r.shape}")
        with np.errstate(all="ignore"):  # NaN/inf/negative readings are flagged below, not warned about
            raw = np.sqrt(r / self._r0) - 1.0
            ok = (r > 0.0) & (r < self._open) & (np.abs(raw) <= self._max)  # False for NaN too
        if ok.all():
            self.last_bad = np.zeros(self.n_fingers, dtype=bool)
            return raw * np.where(raw >= 0.0, self._k_stretch, self._k_comp)
        bad = ~ok.all(axis=1)
        raw = np.where(bad[:, None], 0.0, raw)
        e = raw * np.where(raw >= 0.0, self._k_stretch, self._k_comp)
        e[bad] = np.nan
        self.last_bad = bad
        return e


class ShapeFeedback:
    """resistance [F, S] ohm -> estimated vertices [F, N, 3] m (finger frames) through `sensor_model` and
    `estimator`; fingers with an invalid reading get NaN vertices (see `last_bad` [F] bool)."""

    def __init__(self, estimator: Any, sensor_model: SensorModel):
        self.estimator = estimator
        self.strain = StrainFeedback(sensor_model)

    @property
    def last_bad(self) -> np.ndarray:
        return self.strain.last_bad

    def __call__(self, resistance: np.ndarray) -> np.ndarray:
        e = self.strain(resistance)
        bad = self.strain.last_bad
        if bad.any():
            e = np.where(bad[:, None], 0.0, e)  # the estimator never sees NaN; its output is masked instead
        v = estimate_frame(self.estimator, e)
        if bad.any():
            v = v.astype(np.float64, copy=True)
            v[bad] = np.nan
        return v
