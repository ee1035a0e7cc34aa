"""Actuation directions of the shape-conditioned controller (KineSoft paper, "Shape-conditioned Controller").

For each finger f and servo j, d_fj is the unit 2-D direction, in the finger's bending plane (the plane
perpendicular to the finger axis y of the finger frame, components (x, z)), of the mean vertex displacement per
unit servo angle. It is fitted on the hand itself: each servo is stepped to +/- angles around a shared rest through
the `Hand` protocol and the shapes are *estimated* from the resistances (sensing -> calibrated strain ->
estimator), exactly the signal the controller later sees, so a biased estimator or a miswired servo shows up in
the directions rather than in the tracking.

The same sweep also gives the strain-per-servo Jacobian [F, S, J] that the strain-tracking baseline uses.

File format (JSON, format "kinesoft-actuation", version 1), conventionally `actuation.json` beside the
calibration (`actuation_path_for`): directions [F, J, 2] (-, (x, z)), gains [F, J] m/rad, strain_jacobian
[F, S, J] 1/rad, optional vertex_jacobian [F, N, J, 2] m/rad (for re-weighting), the estimator's identity,
the calibration's fingerprint and a fit report.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.control.clock import Clock, WallClock
from kinesoft.control.feedback import ShapeFeedback
from kinesoft.devices.protocols import Hand
from kinesoft.io import read_versioned_json, to_jsonable, write_atomic
from kinesoft.sensing import SensorModel, estimate_r0

ACTUATION_FORMAT = "kinesoft-actuation"
ACTUATION_VERSION = 1
ACTUATION_FILENAME = "actuation.json"
BENDING_AXES = (0, 2)  # finger-frame x and z: the bending plane perpendicular to the finger axis y


class ActuationError(ValueError):
    """Actuation directions cannot be fitted (a servo that moves nothing) or a file is invalid."""


def actuation_path_for(calibration_path: str | os.PathLike) -> Path:
    """Where the actuation directions of a calibration live: `actuation.json` in the calibration's folder."""
    return Path(calibration_path).with_name(ACTUATION_FILENAME)


def calibration_fingerprint(calibration: Any) -> dict[str, Any] | None:
    """Identity of a kinesoft.align.Calibration (sha256 of kappa, phi, r0), or None."""
    if calibration is None:
        return None
    h = hashlib.sha256()
    for name in ("kappa", "phi", "r0"):
        h.update(np.ascontiguousarray(np.asarray(getattr(calibration, name), dtype=np.float64)).tobytes())
    return {"sha256": h.hexdigest(), "estimator": dict(getattr(calibration, "estimator", {}) or {})}


def normalised_weights(weights: np.ndarray | None, n_fingers: int, n_vertices: int) -> np.ndarray:
    """Per-vertex weights [F, N] summing to 1 per finger. None: uniform (the paper's equal weighting, as a mean
    so that gains do not depend on the mesh size). Accepts [N] (shared by all fingers) or [F, N]; weights must
    be finite, >= 0 and not all zero on any finger."""
    if weights is None:
        return np.full((n_fingers, n_vertices), 1.0 / n_vertices)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape == (n_vertices,):
        w = np.broadcast_to(w, (n_fingers, n_vertices))
    if w.shape != (n_fingers, n_vertices):
        raise ValueError(f"vertex weights must be [N] = ({n_vertices},) or [F, N] = ({n_fingers}, {n_vertices}), "
                         f"got shape {w.shape}")
    if not (np.all(np.isfinite(w)) and np.all(w >= 0)):
        raise ValueError("vertex weights must be finite and >= 0")
    total = w.sum(axis=1)
    if np.any(total <= 0):
        raise ValueError(f"vertex weights of finger(s) {np.flatnonzero(total <= 0).tolist()} are all zero")
    return w / total[:, None]


@dataclass
class ActuationDirections:
    """Fitted actuation of a hand (shapes with F fingers, J servos per finger, S sensors, N estimator vertices).

    directions: [F, J, 2] unit vectors (x, z) in each finger's bending plane: where servo j moves the mean vertex
        for a positive angle. gains: [F, J] m/rad, the size of that mean displacement per rad. strain_jacobian:
        [F, S, J] corrected strain per rad (the strain-tracking baseline's map). vertex_jacobian: [F, N, J, 2]
        m/rad per-vertex bending-plane displacement per rad, or None (needed only to re-weight directions).
    estimator: identity of the estimator the shapes came from (`kinesoft.align.estimator_ref`). calibration:
        fingerprint of the calibration used (None: uncalibrated, R0 measured at rest). report: fit quality
        (r2 [F, J], amplitudes rad, settle s, samples) and anything else worth keeping.
    """

    directions: np.ndarray
    gains: np.ndarray
    strain_jacobian: np.ndarray
    vertex_jacobian: np.ndarray | None = None
    estimator: dict[str, Any] = field(default_factory=dict)
    calibration: dict[str, Any] | None = None
    report: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.directions = np.asarray(self.directions, dtype=np.float64)
        self.gains = np.asarray(self.gains, dtype=np.float64)
        self.strain_jacobian = np.asarray(self.strain_jacobian, dtype=np.float64)
        d = self.directions
        if d.ndim != 3 or d.shape[2] != 2:
            raise ActuationError(f"directions must be [F, J, 2] (x, z), got shape {d.shape}")
        f, j = d.shape[:2]
        if self.gains.shape != (f, j):
            raise ActuationError(f"gains must be [F, J] = {(f, j)} m/rad, got shape {self.gains.shape}")
        sj = self.strain_jacobian.shape
        if len(sj) != 3 or sj[0] != f or sj[2] != j:
            raise ActuationError(f"strain_jacobian must be [F, S, J] with F={f}, J={j}, got {sj}")
        if not (np.all(np.isfinite(d)) and np.allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)):
            raise ActuationError("directions must be finite unit vectors")
        if not (np.all(np.isfinite(self.gains)) and np.all(self.gains > 0)):
            raise ActuationError("gains must be finite and > 0 m/rad")
        if not np.all(np.isfinite(self.strain_jacobian)):
            raise ActuationError("strain_jacobian must be finite")
        if self.vertex_jacobian is not None:
            vj = np.asarray(self.vertex_jacobian, dtype=np.float64)
            if vj.ndim != 4 or vj.shape[0] != f or vj.shape[2:] != (j, 2):
                raise ActuationError(f"vertex_jacobian must be [F, N, J, 2] with F={f}, J={j}, got {vj.shape}")
            self.vertex_jacobian = vj

    @property
    def n_fingers(self) -> int:
        return int(self.directions.shape[0])

    @property
    def n_servos(self) -> int:
        return int(self.directions.shape[1])

    @property
    def n_sensors(self) -> int:
        return int(self.strain_jacobian.shape[1])

    @property
    def n_vertices(self) -> int | None:
        """N of the estimator mesh, when the vertex Jacobian is stored."""
        return None if self.vertex_jacobian is None else int(self.vertex_jacobian.shape[1])

    def plant(self) -> np.ndarray:
        """[F, J, 2] m/rad: mean bending-plane displacement per rad of each servo (gains * directions)."""
        return self.gains[..., None] * self.directions

    def weighted(self, weights: np.ndarray | None) -> ActuationDirections:
        """The directions and gains of the weighted mean displacement sum_n w_n v_n instead of the plain mean
        (weights [N] or [F, N], normalised; needs vertex_jacobian). None returns self."""
        if weights is None:
            return self
        if self.vertex_jacobian is None:
            raise ActuationError("re-weighting needs the vertex Jacobian: fit with store_vertex_jacobian=True")
        w = normalised_weights(weights, self.n_fingers, int(self.vertex_jacobian.shape[1]))
        g = np.einsum("fn,fnjc->fjc", w, self.vertex_jacobian)
        norm = np.linalg.norm(g, axis=-1)
        if np.any(norm <= 0):
            raise ActuationError("these weights select vertices that no servo moves")
        return ActuationDirections(directions=g / norm[..., None], gains=norm, strain_jacobian=self.strain_jacobian,
                                   vertex_jacobian=self.vertex_jacobian, estimator=self.estimator,
                                   calibration=self.calibration, report={**self.report, "weighted": True})

    def check_estimator(self, estimator: Any) -> None:
        """Raise ActuationError if `estimator` is not the one these directions were fitted with (by design hash
        and weight checksum, where both sides know them) or its mesh size differs."""
        from kinesoft.align import estimator_ref

        mine, theirs = self.estimator, estimator_ref(estimator)
        for key in ("design_hash", "weights_sha256"):
            if mine.get(key) and theirs.get(key) and mine[key] != theirs[key]:
                raise ActuationError(f"actuation directions were fitted with estimator {key} {mine[key][:12]}..., "
                                     f"this estimator has {theirs[key][:12]}...; refit the directions")

    # -- persistence ----------------------------------------------------------------------------------------------
    def to_json(self) -> str:
        d = {
            "format": ACTUATION_FORMAT, "format_version": ACTUATION_VERSION,
            "units": {"directions": "- (unit, finger-frame x, z)", "gains": "m/rad", "strain_jacobian": "1/rad",
                      "vertex_jacobian": "m/rad"},
            "axes": {"directions": ["finger", "servo", "x|z"], "strain_jacobian": ["finger", "sensor", "servo"],
                     "vertex_jacobian": ["finger", "vertex", "servo", "x|z"]},
            "directions": self.directions.tolist(), "gains": self.gains.tolist(),
            "strain_jacobian": self.strain_jacobian.tolist(),
            "vertex_jacobian": None if self.vertex_jacobian is None else np.round(self.vertex_jacobian, 9).tolist(),
            "estimator": self.estimator, "calibration": self.calibration, "report": to_jsonable(self.report),
        }
        return json.dumps(d, allow_nan=True)  # like the calibration file: a NaN fit quality stays readable

    @classmethod
    def from_json(cls, text: str) -> ActuationDirections:
        d = read_versioned_json(text, ACTUATION_FORMAT, ACTUATION_VERSION, ActuationError, "actuation file")
        vj = d.get("vertex_jacobian")
        return cls(directions=np.asarray(d["directions"]), gains=np.asarray(d["gains"]),
                   strain_jacobian=np.asarray(d["strain_jacobian"]),
                   vertex_jacobian=None if vj is None else np.asarray(vj), estimator=d.get("estimator") or {},
                   calibration=d.get("calibration"), report=d.get("report") or {})

    def save(self, path: str | os.PathLike) -> Path:
        """Write JSON atomically (a crash never leaves half a file); returns the path."""
        return write_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str | os.PathLike) -> ActuationDirections:
        path = Path(path)
        if not path.is_file():
            raise ActuationError(f"{path}: actuation file not found (fit it with fit_actuation_directions)")
        return cls.from_json(path.read_text())



# ---------------------------------------------------------------------------------------------------------------
# Fitting on the hand
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DirectionFitConfig:
    """How the servos are stepped to fit actuation directions.

    amplitudes: |angle| rad of the steps. They must exceed the tendon slack (MOE: <= ~0.13 rad at an 8 mm
        pulley) and stay well inside the limits (clipped to them). return_to_rest: the visit sequence (see
        `sweep_plan`). False (default): one rest reading shared by all servos, then each servo visits +a..., -a...
        once: 1 + 2 k J settles. True: each servo visits 0, +a1..+ak..+a1, 0, -a1..-ak..-a1, 0 on its own: (4k + 1) J
        settles, every amplitude approached from both sides (the original sequence; see `fit_actuation_directions`
        for why the shorter one fits the same directions). settle: s to wait after each command before reading
        (servo travel, sensor creep). samples: distinct DAQ samples averaged per setting (noise).
        sample_interval: s between reads (>= one DAQ period; 400 Hz on MOE). rest_settle, rest_samples: rest
        recording for R0 when no calibration is given. min_gain: m/rad; a servo moving the mean vertex less
        than this is reported as disconnected. store_vertex_jacobian: keep [F, N, J, 2] (re-weighting).
    """

    amplitudes: tuple[float, ...] = (0.6,)
    settle: float = 0.3
    samples: int = 16
    sample_interval: float = 0.0025
    rest_settle: float = 0.3
    rest_samples: int = 40
    min_gain: float = 2e-4
    store_vertex_jacobian: bool = True
    return_to_rest: bool = False

    def __post_init__(self) -> None:
        if not self.amplitudes or not all(np.isfinite(a) and a > 0 for a in self.amplitudes):
            raise ValueError(f"amplitudes must be a non-empty tuple of angles > 0 rad, got {self.amplitudes!r}")
        if self.samples < 1 or self.rest_samples < 1:
            raise ValueError("samples and rest_samples must be >= 1")
        for name in ("settle", "sample_interval", "rest_settle", "min_gain"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if self.sample_interval <= 0:
            raise ValueError("sample_interval must be > 0 s")

    @classmethod
    def original(cls) -> DirectionFitConfig:
        """The sequence used before the shared-rest one (18 settles on MOE instead of 5): for comparisons."""
        return cls(amplitudes=(0.3, 0.6), samples=8, return_to_rest=True)


def read_average(hand: Hand, clock: Clock, samples: int, interval: float) -> np.ndarray:
    """Mean of `samples` distinct DAQ samples (by timestamp), resistance [F, S] ohm; raises on invalid data."""
    rows, last = [], None
    tries = 0
    while len(rows) < samples:
        r, t = hand.read_resistance()
        if t != last:
            rows.append(np.asarray(r, dtype=np.float64))
            last = t
        tries += 1
        if tries > 20 * samples + 100:
            raise ActuationError("the hand's DAQ timestamp does not advance (is the clock running?)")
        clock.wait_until(clock.now() + interval)
    return np.mean(rows, axis=0)


def measure_rest_r0(hand: Hand, clock: Clock, settle: float = 0.3, samples: int = 40,
                    interval: float = 0.0025) -> np.ndarray:
    """R0 [F, S] ohm from the hand at rest (servos released; nothing must touch the fingers)."""
    hand.release_servos()
    clock.wait_until(clock.now() + settle)
    rows, last = [], None
    while len(rows) < samples:
        r, t = hand.read_resistance()
        if t != last:
            rows.append(np.asarray(r, dtype=np.float64))
            last = t
        clock.wait_until(clock.now() + interval)
    return estimate_r0(np.asarray(rows))


def sweep_angles(amplitudes: tuple[float, ...], low: float, high: float) -> np.ndarray:
    """The visit sequence of one servo: 0, +a1..+ak..+a1, 0, -a1..-ak..-a1, 0 (clipped into [low, high])."""
    a = list(amplitudes)
    seq = [0.0, *a, *a[-2::-1], 0.0, *(-x for x in a), *(-x for x in a[-2::-1]), 0.0]
    return np.clip(np.asarray(seq), low, high)


def sweep_plan(config: DirectionFitConfig, low: np.ndarray, high: np.ndarray) -> list[tuple[int | None, float]]:
    """The settings visited, in order: (servo j, angle rad) moves servo j of every finger to the angle (the others
    at rest); (None, 0.0) is the rest (all servos at 0) whose reading enters every servo's fit. low, high: [J] rad,
    the angles every finger can reach (clipped into them)."""
    plan: list[tuple[int | None, float]] = []
    if config.return_to_rest:
        for j in range(len(low)):
            plan += [(j, float(a)) for a in sweep_angles(config.amplitudes, float(low[j]), float(high[j]))]
        return plan
    plan.append((None, 0.0))
    for j in range(len(low)):
        seq = np.clip([*config.amplitudes, *(-a for a in config.amplitudes)], low[j], high[j])
        plan += [(j, float(a)) for a in seq]
    return plan


def linear_slope(u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares slope of y [K, ...] on u [K] with an intercept: (slope [...], r2 [...] per component)."""
    uc = u - u.mean()
    yc = y - y.mean(axis=0)
    denom = float(uc @ uc)
    slope = np.tensordot(uc, yc, axes=(0, 0)) / denom
    resid = yc - uc.reshape(-1, *([1] * (y.ndim - 1))) * slope
    ss = np.sum(yc**2, axis=0)
    r2 = 1.0 - np.sum(resid**2, axis=0) / np.where(ss > 0, ss, 1.0)
    return slope, r2


def fit_actuation_directions(hand: Hand, estimator: Any, calibration: Any = None, *,
                             config: DirectionFitConfig = DirectionFitConfig(), clock: Clock | None = None,
                             save_to: str | os.PathLike | None = None) -> ActuationDirections:
    """Fit the actuation directions [F, J, 2] (and the strain Jacobian [F, S, J]) on a hand.

    hand: any `kinesoft.devices.Hand` (virtual or real). estimator: shape estimator, strain [F, S] ->
    vertices [F, N, 3] m (finger frames). calibration: a `kinesoft.align.Calibration` (its r0 and kappa turn
    resistances into strains; it is checked against the estimator); None: R0 measured at rest first (servos
    released, nothing touching), kappa = 1. clock: WallClock for a real hand, SimulatedClock(hand.step) for a
    virtual one. save_to: also write the JSON there (e.g. `actuation_path_for(calibration_path)`).

    Servo j of all fingers at once visits the settings of `sweep_plan` (the other servos at 0); at each setting
    the averaged resistances are turned into strains and shapes, and the per-vertex bending-plane displacement
    (x, z) and the strains are regressed on the angle (with an intercept), servo j's fit also using the shared
    rest reading. The hand is left with all servos at 0.

    Cost: every setting is one settle (a servo move and `settle` s of waiting on a real hand; a full FEM solve
    per finger on the virtual hand, whose settle time itself is free). The default sweep reads 1 + 2 J = 5
    settings where the original `return_to_rest` one read (4k + 1) J = 18, and fits the same directions
    (within 1.2 deg on the default MOE virtual hand, where the old sweep's own spread over DAQ noise seeds is
    0.6 deg; gains and strain Jacobian within ~3 % and ~5 %) for reasons that hold on hardware as well: with
    angles symmetric about the rest the least-squares slope does not depend on the rest readings at all (they
    only fix the intercept and r2), so visiting the rest three times per servo bought nothing but a check; the
    slope is dominated by the largest amplitude (weight a^2), so the small steps mostly added settles; the
    direction is set by where the two tendons of a servo pull, which is the same at every amplitude past the
    slack; and the noise the extra settings averaged out is averaged instead by more DAQ samples per setting
    (2.5 ms each, not a settle). The price is a weaker linearity check (r2 from 3 points per servo) and that
    each amplitude is approached from one side only, so hysteresis shifts the gain slightly but hardly the
    direction. The settle is kept at 0.3 s: it covers a 1.2 rad servo move (+a to -a, ~0.25 s on an XM430)
    and the sensors' fast creep; on the virtual hand, which is quasi-static, a shorter one saves no wall time
    (0.1 s gave the same directions within 0.01 deg).
    """
    clock = clock if clock is not None else WallClock()
    if calibration is not None:
        sensor_model = calibration.sensor_model()
        check = getattr(calibration, "check_estimator", None)
        if callable(check):
            check(estimator)
    else:
        sensor_model = SensorModel.uncalibrated(
            measure_rest_r0(hand, clock, config.rest_settle, config.rest_samples, config.sample_interval))
    f_count, s_count = sensor_model.n_fingers, sensor_model.n_sensors
    if (hand.n_fingers, hand.n_sensors) != (f_count, s_count):
        raise ActuationError(f"hand has F={hand.n_fingers}, S={hand.n_sensors} but the calibration F={f_count}, "
                             f"S={s_count}")
    feedback = ShapeFeedback(estimator, sensor_model)
    limits = hand.servo_limits
    j_count = limits.low.shape[1]
    low, high = np.max(limits.low, axis=0), np.min(limits.high, axis=0)  # [J]: reachable by every finger
    rest_cmd = np.clip(np.zeros((f_count, j_count)), limits.low, limits.high)
    plan = sweep_plan(config, low, high)
    shapes, strains = [], []  # per setting: [F, N, 2] m bending-plane shape, [F, S] strain
    for j, a in plan:
        cmd = rest_cmd.copy()
        if j is not None:
            cmd[:, j] = a
        hand.command_servos(cmd)
        clock.wait_until(clock.now() + config.settle)
        r = read_average(hand, clock, config.samples, config.sample_interval)
        e = feedback.strain(r)
        if feedback.last_bad.any():
            bad = np.flatnonzero(feedback.last_bad).tolist()
            where = "at rest" if j is None else f"at servo {j} = {a:.3f} rad"
            raise ActuationError(f"invalid sensor readings on finger(s) {bad} {where}; "
                                 "check the wiring before fitting directions")
        strains.append(e)
        shapes.append(feedback(r)[..., BENDING_AXES].astype(np.float64))
    hand.command_servos(rest_cmd)
    plant = []  # per servo: [F, N, 2] m/rad
    strain_jac = np.zeros((f_count, s_count, j_count))
    r2 = np.zeros((f_count, j_count))
    angles_used = []
    for j in range(j_count):
        # Servo j's fit: its own settings and the shared rest (whose angle is servo j's rest angle).
        idx = [i for i, (jj, _) in enumerate(plan) if jj == j or jj is None]
        seq = np.asarray([plan[i][1] if plan[i][0] == j else float(np.clip(0.0, low[j], high[j])) for i in idx])
        angles_used.append(seq.tolist())
        y = np.asarray([shapes[i] for i in idx])  # [K, F, N, 2]
        slope, _ = linear_slope(seq, y)  # [F, N, 2] m/rad
        plant.append(slope)
        mean_y = y.mean(axis=2)  # [K, F, 2]
        _, r2_mean = linear_slope(seq, mean_y)  # [F, 2]
        g = slope.mean(axis=1)  # [F, 2]
        r2[:, j] = np.sum(r2_mean * g**2, axis=-1) / np.maximum(np.sum(g**2, axis=-1), 1e-30)
        strain_jac[:, :, j], _ = linear_slope(seq, np.asarray([strains[i] for i in idx]))
    vertex_jac = np.stack(plant, axis=2)  # [F, N, J, 2]
    mean = vertex_jac.mean(axis=1)  # [F, J, 2]
    gains = np.linalg.norm(mean, axis=-1)
    weak = np.argwhere(gains < max(config.min_gain, 1e-12))
    if len(weak):
        names = ", ".join(f"finger {f} servo {j} ({1e3 * gains[f, j]:.3f} mm/rad)" for f, j in weak)
        raise ActuationError(f"servo(s) barely move the estimated shape: {names}; below {1e3 * config.min_gain:.3f} "
                             "mm/rad. Is the servo connected, the tendon attached, the estimator right?")
    from kinesoft.align import estimator_ref

    out = ActuationDirections(
        directions=mean / gains[..., None], gains=gains, strain_jacobian=strain_jac,
        vertex_jacobian=vertex_jac if config.store_vertex_jacobian else None, estimator=estimator_ref(estimator),
        calibration=calibration_fingerprint(calibration),
        report={"r2": r2, "angles": angles_used, "settle_s": config.settle, "samples": config.samples,
                "settles": len(plan), "return_to_rest": config.return_to_rest,
                "r0": np.asarray(sensor_model.r0), "calibrated": calibration is not None,
                "cross_talk": np.abs(np.sum(mean[:, 0] * mean[:, 1], axis=-1)) / np.prod(gains, axis=-1)
                if j_count == 2 else None},
    )
    if save_to is not None:
        out.save(save_to)
    return out
