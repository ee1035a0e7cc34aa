"""Shape-conditioned controller (KineSoft paper, "Shape-conditioned Controller") and the strain-tracking baseline
(paper appendix "Baselines"), both incremental servo controllers behind one safety layer (`ServoGuard`).

ShapeController, per finger f with servos (2f, 2f+1) in the paper's numbering:

    e_n      = P (V_target,n - V_n)                  P: projection on the bending plane, (x, z) of the finger frame
    delta_u  = k_p * sum_n w_n e_n . [d_f0, d_f1]    [J] rad per control step;  u <- clip(u + delta_u)

The paper sums over vertices with equal weights; we use a weighted *mean* (w >= 0, sum_n w_n = 1, uniform by
default), so k_p does not depend on the mesh resolution and means "rad of servo per m of mean vertex error per
step". Uniform weights already favour the fingertip implicitly (distal vertices move more, paper "Limitations");
`weights` makes that explicit (fingertip or contact-region weighting) and the directions are then re-fitted for
the same weighted mean.

StrainTrackingController (baseline): the same law on the corrected-strain error, projected on the unit columns
of the fitted strain-per-servo Jacobian J [F, S, J]:

    delta_u = k_s * Jhat^T (s_target - s)            Jhat[:, :, j] = J[:, :, j] / |J[:, :, j]|

whose fixed point (J^T e = 0) is the least-squares strain match, i.e. the best a strain tracker can do with two
servos for four sensors.

Both controllers apply, always: position limits of the hand, a rate limit (max_rate rad/s at the loop period),
and a hold of the last command for any finger whose measurement, target or update is not finite (flagged in the
output). Gains are validated at construction: non-finite, <= 0, or beyond the stability bound of the fitted
plant (loop gain >= 2 per step: the incremental loop would oscillate or diverge) is a ValueError.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinesoft.control.directions import BENDING_AXES, ActuationDirections, normalised_weights
from kinesoft.control.feedback import ShapeFeedback, StrainFeedback
from kinesoft.control.limits import ServoGuard, check_positive
from kinesoft.devices.protocols import ServoLimits
from kinesoft.sensing import SensorModel

# Per-step loop gain bound of an incremental (integrating) controller: e <- (1 - k g) e converges for 0 < k g < 2.
STABLE_LOOP_GAIN = 2.0


@dataclass(frozen=True)
class ShapeControllerConfig:
    """k_p: rad per m of (weighted mean) bending-plane vertex error, per control step. The default with the MOE
    plant (~4-5 mm/rad mean displacement) closes ~0.35 of the error per step (~25 ms time constant
    at 100 Hz. max_rate: rad/s servo speed limit (MOE servos do ~6 rad/s unloaded; 4 leaves margin).
    period: s, the control period (100 Hz in the paper)."""

    k_p: float = 80.0
    max_rate: float = 4.0
    period: float = 0.01


@dataclass(frozen=True)
class StrainControllerConfig:
    """k_s: rad per unit strain error (projected on the unit Jacobian columns), per control step. max_rate,
    period: as ShapeControllerConfig."""

    k_s: float = 6.0
    max_rate: float = 4.0
    period: float = 0.01


@dataclass
class ControlOutput:
    """One control step. command: [F, J] rad, what to send (always within the limits). delta: [F, J] rad applied
    this step. held: [F] bool, fingers that kept their last command because their measurement, target or update
    was not finite. saturated: [F, J] bool, a rate or position limit cut the requested change. error: [F] the
    magnitude of the projected error (ShapeController: |mean bending-plane error| m; strain: RMS strain error),
    NaN where held."""

    command: np.ndarray
    delta: np.ndarray
    held: np.ndarray
    saturated: np.ndarray
    error: np.ndarray

    @property
    def any_held(self) -> bool:
        return bool(np.any(self.held))


def _loop_gain(projection: np.ndarray, plant: np.ndarray) -> float:
    """Largest |eigenvalue| over fingers of projection^T plant: projection, plant [F, M, J]."""
    m = np.einsum("fmi,fmj->fij", projection, plant)
    return float(np.max(np.abs(np.linalg.eigvals(m))))


class _Incremental:
    """Common part: limits, rate, hold, reset."""

    def __init__(self, limits: ServoLimits, max_rate: float, period: float):
        self.guard = ServoGuard(limits, max_rate, period)
        self.period = self.guard.period
        self.n_fingers, self.n_servos = self.guard.shape
        self.hold_count = np.zeros(self.n_fingers, dtype=np.int64)  # consecutive held steps per finger

    @property
    def command(self) -> np.ndarray:
        """Last command [F, J] rad."""
        return self.guard.command

    def reset(self, command: np.ndarray | None = None) -> np.ndarray:
        """Start from `command` [F, J] rad (None: 0), clipped into the limits; returns it."""
        self.hold_count[:] = 0
        return self.guard.reset(command)

    def step(self, resistance: np.ndarray, target: np.ndarray) -> ControlOutput:
        """measure + update: resistance [F, S] ohm and the target of the subclass's `update` (vertices
        [F, N, 3] m for ShapeController, strain [F, S] for StrainTrackingController)."""
        return self.update(self.measure(resistance), target)

    def _finish(self, delta: np.ndarray, invalid: np.ndarray, err: np.ndarray) -> ControlOutput:
        res = self.guard.apply(delta, hold=invalid)
        if res.held.any():
            self.hold_count = np.where(res.held, self.hold_count + 1, 0)
            err = np.where(res.held, np.nan, err)
        else:
            self.hold_count[:] = 0
        return ControlOutput(command=res.command, delta=res.delta, held=res.held, saturated=res.saturated, error=err)


class ShapeController(_Incremental):
    """KineSoft shape-conditioned controller on F fingers x J servos (see module doc).

    directions: fitted ActuationDirections (F, J and, for weights, N must match). limits: the hand's
    ServoLimits [F, J] rad. config: gains and limits. weights: per-vertex weights [N] or [F, N] (None: uniform
    mean). estimator, sensor_model: only needed for `measure` / `step` (resistance in); `update` takes shapes.
    """

    def __init__(self, directions: ActuationDirections, limits: ServoLimits,
                 config: ShapeControllerConfig = ShapeControllerConfig(), *, weights: np.ndarray | None = None,
                 estimator: Any = None, sensor_model: SensorModel | None = None):
        self.config = config
        self.k_p = check_positive("k_p", config.k_p, "rad/m per step")
        super().__init__(limits, config.max_rate, config.period)
        if (directions.n_fingers, directions.n_servos) != (self.n_fingers, self.n_servos):
            raise ValueError(f"directions are for F={directions.n_fingers}, J={directions.n_servos} but the limits "
                             f"for F={self.n_fingers}, J={self.n_servos}")
        self._raw_weights = weights
        self.directions = directions.weighted(weights) if weights is not None else directions
        self._d = np.ascontiguousarray(self.directions.directions.transpose(0, 2, 1))  # [F, 2 (x, z), J]
        self.loop_gain = self.k_p * _loop_gain(self._d, self.directions.plant().transpose(0, 2, 1))
        if self.loop_gain >= STABLE_LOOP_GAIN:
            bound = STABLE_LOOP_GAIN * self.k_p / self.loop_gain
            raise ValueError(f"k_p = {self.k_p:.4g} rad/m per step is unstable with the fitted plant (loop gain "
                             f"{self.loop_gain:.3g} >= {STABLE_LOOP_GAIN}); use k_p < {bound:.4g}")
        self._w: np.ndarray | None = None  # [F, 1, N] normalised, built on first use (N known from the shapes)
        if estimator is not None:
            directions.check_estimator(estimator)  # directions belong to the estimator they were fitted with
            rest = getattr(estimator, "rest_vertices", None)
            n_dir = directions.n_vertices
            if rest is not None and n_dir is not None and int(rest.shape[0]) != n_dir:
                raise ValueError(f"directions were fitted on a {n_dir}-vertex estimator mesh, this estimator has "
                                 f"{int(rest.shape[0])} vertices; refit the directions")
        self.feedback = ShapeFeedback(estimator, sensor_model) if (estimator is not None
                                                                   and sensor_model is not None) else None

    def _weights(self, n_vertices: int) -> np.ndarray:
        if self._w is None or self._w.shape[2] != n_vertices:
            self._w = normalised_weights(self._raw_weights, self.n_fingers, n_vertices)[:, None, :]  # [F, 1, N]
        return self._w

    def _mean_error(self, vertices: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Weighted mean of target - vertices, [F, 3] m (all three components: a NaN anywhere shows)."""
        v = np.asarray(vertices)  # float32 from an estimator is fine: matmul accumulates into float64 below
        t = np.asarray(target)
        if v.ndim != 3 or v.shape[0] != self.n_fingers or v.shape[2] != 3 or t.shape != v.shape:
            raise ValueError(f"vertices and target must both be [F, N, 3] m with F={self.n_fingers}, got "
                             f"{v.shape} and {t.shape}")
        w = self._weights(v.shape[1])
        # The weighted mean is linear: mean(t) - mean(v) == mean(t - v), as two batched [1, N] x [N, 3] products
        # instead of an [F, N, 3] difference. A NaN/inf coordinate poisons its finger's mean (IEEE 0 * NaN = NaN
        # even at zero weight), so any broken estimate or target is held.
        return (np.matmul(w, t) - np.matmul(w, v))[:, 0, :]

    def projected_error(self, vertices: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Weighted mean bending-plane error [F, 2] m (x, z) of target - vertices, both [F, N, 3] m."""
        with np.errstate(all="ignore"):
            return self._mean_error(vertices, target)[:, BENDING_AXES]

    def update(self, vertices: np.ndarray, target: np.ndarray) -> ControlOutput:
        """One step from estimated vertices [F, N, 3] m and target vertices [F, N, 3] m (finger frames)."""
        with np.errstate(all="ignore"):  # inf/NaN inputs propagate and are held, never raised or warned
            e3 = self._mean_error(vertices, target)  # [F, 3]
            e = e3[:, BENDING_AXES]
            delta = self.k_p * np.matmul(e[:, None, :], self._d)[:, 0, :]  # [F, J]
            err = np.hypot(e[:, 0], e[:, 1])
            # Non-finite anywhere in a finger's estimate or target, or an overflowing update: hold that finger.
            invalid = ~(np.isfinite(e3).all(axis=1) & np.isfinite(delta).all(axis=1))
        return self._finish(delta, invalid, err)

    def measure(self, resistance: np.ndarray) -> np.ndarray:
        """resistance [F, S] ohm -> estimated vertices [F, N, 3] m (NaN for fingers with invalid readings)."""
        if self.feedback is None:
            raise ValueError("measure() needs the controller built with estimator= and sensor_model=")
        return self.feedback(resistance)


class StrainTrackingController(_Incremental):
    """Strain-tracking baseline on F fingers x J servos (see module doc).

    strain_jacobian: [F, S, J] strain per rad (ActuationDirections.strain_jacobian). limits: the hand's
    ServoLimits. sensor_model: needed only for `measure` / `step` (resistance in).
    """

    def __init__(self, strain_jacobian: np.ndarray, limits: ServoLimits,
                 config: StrainControllerConfig = StrainControllerConfig(), *,
                 sensor_model: SensorModel | None = None):
        self.config = config
        self.k_s = check_positive("k_s", config.k_s, "rad per unit strain per step")
        super().__init__(limits, config.max_rate, config.period)
        jac = np.asarray(strain_jacobian, dtype=np.float64)
        if jac.ndim != 3 or jac.shape[0] != self.n_fingers or jac.shape[2] != self.n_servos:
            raise ValueError(f"strain_jacobian must be [F, S, J] with F={self.n_fingers}, J={self.n_servos}, got "
                             f"{jac.shape}")
        norm = np.linalg.norm(jac, axis=1, keepdims=True)  # [F, 1, J]
        if not (np.all(np.isfinite(jac)) and np.all(norm > 0)):
            raise ValueError("strain_jacobian must be finite with no all-zero column (a servo no sensor sees)")
        self.n_sensors = int(jac.shape[1])
        self.jacobian = jac
        self._jhat = jac / norm
        self.loop_gain = self.k_s * _loop_gain(self._jhat, jac)
        if self.loop_gain >= STABLE_LOOP_GAIN:
            bound = STABLE_LOOP_GAIN * self.k_s / self.loop_gain
            raise ValueError(f"k_s = {self.k_s:.4g} per step is unstable with the fitted strain Jacobian (loop gain "
                             f"{self.loop_gain:.3g} >= {STABLE_LOOP_GAIN}); use k_s < {bound:.4g}")
        self.feedback = StrainFeedback(sensor_model) if sensor_model is not None else None

    def update(self, strain: np.ndarray, target: np.ndarray) -> ControlOutput:
        """One step from corrected strain [F, S] and target strain [F, S]."""
        s = np.asarray(strain, dtype=np.float64)
        t = np.asarray(target, dtype=np.float64)
        if s.shape != (self.n_fingers, self.n_sensors) or t.shape != s.shape:
            raise ValueError(f"strain and target must both be [F, S] = {(self.n_fingers, self.n_sensors)}, got "
                             f"{s.shape} and {t.shape}")
        with np.errstate(all="ignore"):
            e = t - s
            delta = self.k_s * np.einsum("fs,fsj->fj", e, self._jhat)
            err = np.sqrt(np.mean(e**2, axis=1))
        invalid = ~np.all(np.isfinite(e), axis=1) | ~np.all(np.isfinite(delta), axis=1)
        return self._finish(delta, invalid, err)

    def measure(self, resistance: np.ndarray) -> np.ndarray:
        """resistance [F, S] ohm -> corrected strain [F, S] (NaN rows for fingers with invalid readings)."""
        if self.feedback is None:
            raise ValueError("measure() needs the controller built with sensor_model=")
        return self.feedback(resistance)


def _check_loop_gain(loop_gain: float) -> float:
    if not (math.isfinite(loop_gain) and 0 < loop_gain < STABLE_LOOP_GAIN):
        raise ValueError(f"loop_gain must be in (0, {STABLE_LOOP_GAIN}), got {loop_gain!r}")
    return float(loop_gain)


def default_gain_for(directions: ActuationDirections, loop_gain: float = 0.5, weights: np.ndarray | None = None
                     ) -> float:
    """k_p rad/m per step giving the fitted plant (the most responsive finger) a per-step loop gain `loop_gain`
    (0 < . < 2; 0.5 halves the error every step before rate limits). weights: as ShapeController's."""
    g = _check_loop_gain(loop_gain)
    d = directions.weighted(weights)
    return g / _loop_gain(d.directions.transpose(0, 2, 1), d.plant().transpose(0, 2, 1))


def default_strain_gain_for(strain_jacobian: np.ndarray, loop_gain: float = 0.5) -> float:
    """k_s per step giving the fitted strain Jacobian [F, S, J] a per-step loop gain `loop_gain` (0 < . < 2)."""
    g = _check_loop_gain(loop_gain)
    jac = np.asarray(strain_jacobian, dtype=np.float64)
    return g / _loop_gain(jac / np.linalg.norm(jac, axis=1, keepdims=True), jac)
