"""Measurement side of the control loop: resistances -> corrected strains -> estimated finger shapes.

    fb = ShapeFeedback(estimator, calibration.sensor_model())
    vertices = fb(resistance)          # [F, S] ohm -> [F, N, 3] m, finger frames; NaN rows for faulty fingers

The estimator is duck-typed (anything with `predict_frame(strain [F, S]) -> [F, N, 3]` or
`predict(strain [B, F, S]) -> [B, F, N, 3]`, m, finger frames), so `kinesoft.shape` models and test stand-ins
both work.

Servo mode. Estimators with mode input (`estimator.mode_input`) also take `held`: 1.0 while the servos hold
(the software called `command_servos`), 0.0 once released (`release_servos`: kinesthetic teaching). The
software always knows it: ShapeFeedback defaults to held (the controllers command the servos), takes it from
a hand that reports `servos_held` (a hand wrapped in `ServoModeTracker` does), and is told held=0 by whatever
reads a released hand. Estimators without mode input are never passed the flag, so old checkpoints and test
stand-ins work unchanged.

A finger with any invalid reading (NaN, open circuit, implausible strain; see `kinesoft.sensing`) gets NaN
vertices / strains rather than an exception: the controllers hold that finger's command.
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


def has_mode_input(estimator: Any) -> bool:
    """True if the estimator takes the servo mode `held` (kinesoft.shape models with config.mode_input)."""
    return bool(getattr(estimator, "mode_input", False))


def estimate_frame(estimator: Any, strain: np.ndarray, held: Any = None) -> np.ndarray:
    """One frame through a shape estimator: strain [F, S] -> vertices [F, N, 3] m (numpy).

    held: servo mode, 1.0 holding / 0.0 released (scalar or [F]); passed only to estimators with mode input
    (which raise `kinesoft.shape.base.MissingModeError` without it), ignored for the others.
    """
    x = np.ascontiguousarray(strain, dtype=np.float32)
    kw = {"held": held} if held is not None and has_mode_input(estimator) else {}
    fast = getattr(estimator, "predict_frame", None)
    if callable(fast):
        return as_numpy(fast(x, **kw))
    if "held" in kw and np.ndim(held) == 1:
        kw["held"] = np.asarray(held)[None]  # per finger [F] -> [1, F] for the batch API
    return as_numpy(estimator.predict(x[None], **kw))[0]


def servo_mode(hand: Any) -> float | None:
    """1.0 / 0.0 if `hand` reports whether its servos hold (a `servos_held` attribute or property, as
    ServoModeTracker gives any hand), None if it does not say."""
    h = getattr(hand, "servos_held", None)
    if callable(h):
        h = h()
    return None if h is None else float(bool(h))


class ServoModeTracker:
    """A Hand that remembers its servo mode: `servos_held` is True after `command_servos`, False after
    `release_servos` (and `initially_held` before either); everything else is the wrapped hand's.

        hand = ServoModeTracker(open_hand(...))
        fb = ShapeFeedback(estimator, sensor_model, hand=hand)   # held follows the hand's mode each frame
    """

    def __init__(self, hand: Any, initially_held: bool = False):
        self.hand = hand
        self.servos_held = bool(initially_held)

    def command_servos(self, angles: np.ndarray) -> None:
        self.hand.command_servos(angles)
        self.servos_held = True

    def release_servos(self) -> None:
        self.hand.release_servos()
        self.servos_held = False

    def __getattr__(self, name: str) -> Any:
        if name == "hand":  # not yet set (copy / unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.hand, name)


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
    `estimator`; fingers with an invalid reading get NaN vertices (see `last_bad` [F] bool).

    Servo mode for estimators with mode input (see module doc), in this order: `held=` of the call; the mode of
    `hand` when it reports one (`servo_mode`); the attribute `held` (default 1.0: the controllers that own a
    ShapeFeedback command the servos). Code reading a released hand passes held=0.0 or sets `fb.held = 0.0`.
    """

    def __init__(self, estimator: Any, sensor_model: SensorModel, *, held: float = 1.0, hand: Any = None):
        if not 0.0 <= float(held) <= 1.0:
            raise ValueError(f"held must be 1.0 (servos holding) or 0.0 (released), got {held!r}")
        self.estimator = estimator
        self.strain = StrainFeedback(sensor_model)
        self.held = float(held)
        self.hand = hand

    @property
    def last_bad(self) -> np.ndarray:
        return self.strain.last_bad

    def current_mode(self, held: Any = None) -> Any:
        """The `held` the estimator gets now: the argument, else the hand's mode, else self.held."""
        if held is not None:
            return held
        from_hand = servo_mode(self.hand) if self.hand is not None else None
        return self.held if from_hand is None else from_hand

    def __call__(self, resistance: np.ndarray, held: Any = None) -> np.ndarray:
        """resistance [F, S] ohm, held (optional: 1.0 holding / 0.0 released, scalar or [F]) -> [F, N, 3] m."""
        e = self.strain(resistance)
        bad = self.strain.last_bad
        if bad.any():
            e = np.where(bad[:, None], 0.0, e)  # the estimator never sees NaN; its output is masked instead
        v = estimate_frame(self.estimator, e, self.current_mode(held))
        if bad.any():
            v = v.astype(np.float64, copy=True)
            v[bad] = np.nan
        return v
