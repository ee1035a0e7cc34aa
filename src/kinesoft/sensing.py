"""Sensor model of the embedded conductive-rubber strain sensors (KineSoft paper, appendix "Details on Sensor
Model") and validation of raw resistance readings.

An incompressible cylinder of resistivity rho has R = rho L / A = rho L^2 / (A0 L0), so

    sqrt(R / R0) - 1 = (L - L0) / L0                                   (raw strain, paper eq. perf_relationship)

A fabrication offset eps in the sensor's length (wires, bonding) scales the strain the real sensor reports
relative to the simulated polyline by 1 / (1 + eps / L0); with hysteresis the factor differs between stretch and
compression, hence two factors per sensor. The correction (paper, alignment algorithm) is

    strain = kappa[..., 0] * raw   where raw >= 0 (stretch)
    strain = kappa[..., 1] * raw   where raw <  0 (compression)

so kappa has shape [F, S, 2] (24 numbers for MOE). Shapes: resistance [..., F, S] ohm (any leading axes, e.g.
[T, F, S]); r0 [F, S] ohm; strains dimensionless (L / L0 - 1).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

# Index of the stretch / compression factor on kappa's last axis.
KAPPA_STRETCH = 0
KAPPA_COMPRESSION = 1

# An embedded conductive-rubber cord tears long before it doubles in length; a raw |strain| above this is a
# wiring or DAQ fault, not a deformation (and R/R0 = 4 is far outside anything the shape models were trained on).
DEFAULT_MAX_ABS_STRAIN = 1.0
# Above this the DAQ's divider is at its rail: the sensor (or its lead) is open. 10 Mohm is ~100-1000x a
# typical conductive-rubber sensor (10-100 kohm) and what a 12-bit divider with a 10 kohm reference reads as
# "disconnected".
DEFAULT_OPEN_CIRCUIT_OHM = 1e7


class FaultKind(enum.StrEnum):
    """Why a resistance reading cannot be turned into a strain."""

    NAN = "nan"  # NaN from the DAQ (missed sample, driver error)
    OPEN_CIRCUIT = "open_circuit"  # inf or >= open_circuit_ohm: a broken sensor or lead
    NON_POSITIVE = "non_positive"  # <= 0 ohm: a short to ground or a sign/offset error in the DAQ
    OUT_OF_RANGE = "out_of_range"  # |sqrt(R/R0) - 1| > max_abs_strain: physically implausible


@dataclass(frozen=True)
class SensorFault:
    """One bad reading: finger and sensor index, the frame (index into the leading axes, () for a single
    [F, S] frame), its kind and the offending value in ohm."""

    finger: int
    sensor: int
    kind: FaultKind
    value: float
    frame: tuple[int, ...] = ()

    def __str__(self) -> str:
        where = f"frame {self.frame[0] if len(self.frame) == 1 else self.frame}, " if self.frame else ""
        return f"{where}finger {self.finger} sensor {self.sensor}: {self.kind.value} (R = {self.value!r} ohm)"


class SensorFaultError(ValueError):
    """Raised when resistances contain faults and the caller asked for strict validation.

    `faults` lists every fault found (a SensorFault per bad reading); the message names the first few.
    """

    def __init__(self, faults: Sequence[SensorFault], limit: int = 6):
        self.faults = list(faults)
        head = "; ".join(str(f) for f in self.faults[:limit])
        more = f" (+{len(self.faults) - limit} more)" if len(self.faults) > limit else ""
        super().__init__(f"{len(self.faults)} invalid resistance reading(s): {head}{more}")


@dataclass(frozen=True)
class FaultReport:
    """Result of `check_resistance`.

    ok: [...] bool per frame (leading axes of the input; a 0-d array for one [F, S] frame), False where any
    sensor of that frame is faulty. bad: [..., F, S] bool per reading. faults: one SensorFault per bad reading.
    """

    ok: np.ndarray
    bad: np.ndarray
    faults: list[SensorFault] = field(default_factory=list)

    def __bool__(self) -> bool:  # truthy when everything is fine
        return not self.faults

    def raise_if_any(self) -> None:
        """Raise SensorFaultError if there is any fault."""
        if self.faults:
            raise SensorFaultError(self.faults)


def _as_resistance(resistance: np.ndarray, r0: np.ndarray | None = None) -> np.ndarray:
    r = np.asarray(resistance, dtype=np.float64)
    if r.ndim < 2:
        raise ValueError(f"resistance must be [..., F, S] ohm (at least 2-D), got shape {r.shape}")
    if r0 is not None and np.asarray(r0).shape != r.shape[-2:]:
        raise ValueError(f"r0 must be [F, S] = {r.shape[-2:]} ohm, got shape {np.asarray(r0).shape}")
    return r


def check_resistance(
    resistance: np.ndarray,
    r0: np.ndarray | None = None,
    *,
    open_circuit_ohm: float = DEFAULT_OPEN_CIRCUIT_OHM,
    max_abs_strain: float = DEFAULT_MAX_ABS_STRAIN,
) -> FaultReport:
    """Find invalid readings without raising.

    Args:
        resistance: [..., F, S] ohm.
        r0: [F, S] ohm rest resistances; when given, readings whose raw strain |sqrt(R/R0) - 1| exceeds
            max_abs_strain are flagged OUT_OF_RANGE too.
        open_circuit_ohm: readings >= this (or +inf) are OPEN_CIRCUIT.

    Returns:
        FaultReport (ok per frame, bad per reading, the list of SensorFault naming finger and sensor).
    """
    r = _as_resistance(resistance, r0)
    kind = np.full(r.shape, -1, dtype=np.int8)
    kinds = list(FaultKind)
    with np.errstate(invalid="ignore"):
        kind[np.isnan(r)] = kinds.index(FaultKind.NAN)
        kind[(r >= open_circuit_ohm) | np.isposinf(r)] = kinds.index(FaultKind.OPEN_CIRCUIT)
        kind[r <= 0] = kinds.index(FaultKind.NON_POSITIVE)  # includes -inf
        if r0 is not None:
            r0a = np.asarray(r0, dtype=np.float64)
            if not (np.all(np.isfinite(r0a)) and np.all(r0a > 0)):
                raise ValueError(f"r0 must be finite and > 0 ohm, got {r0a.tolist()}")
            raw = np.sqrt(np.where(kind < 0, r, 1.0) / r0a) - 1.0
            kind[(kind < 0) & (np.abs(raw) > max_abs_strain)] = kinds.index(FaultKind.OUT_OF_RANGE)
    bad = kind >= 0
    faults = [
        SensorFault(finger=int(idx[-2]), sensor=int(idx[-1]), kind=kinds[kind[idx]], value=float(r[idx]),
                    frame=tuple(int(i) for i in idx[:-2]))
        for idx in zip(*np.nonzero(bad), strict=True)
    ]
    ok = ~bad.any(axis=(-2, -1))
    return FaultReport(ok=np.asarray(ok), bad=bad, faults=faults)


def validate_resistance(resistance: np.ndarray, r0: np.ndarray | None = None, **kwargs) -> np.ndarray:
    """Return resistance [..., F, S] as float64 ohm, or raise SensorFaultError naming every bad reading
    (NaN, open circuit, zero/negative, and with r0 implausible strain). kwargs: see `check_resistance`."""
    check_resistance(resistance, r0, **kwargs).raise_if_any()
    return np.asarray(resistance, dtype=np.float64)


def raw_strain(resistance: np.ndarray, r0: np.ndarray, *, validate: bool = True) -> np.ndarray:
    """Raw strain sqrt(R / R0) - 1: resistance [..., F, S] ohm, r0 [F, S] ohm -> [..., F, S].

    validate: raise SensorFaultError on invalid readings (pass False only for already-checked data).
    """
    r = validate_resistance(resistance, r0) if validate else _as_resistance(resistance, r0)
    return np.sqrt(r / np.asarray(r0, dtype=np.float64)) - 1.0


def resistance_from_raw_strain(strain: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """Inverse of `raw_strain`: R = R0 (1 + e)^2. strain [..., F, S], r0 [F, S] ohm -> [..., F, S] ohm."""
    e = np.asarray(strain, dtype=np.float64)
    if np.any(e <= -1.0):
        raise ValueError("strain must be > -1 (a sensor cannot shrink to zero length)")
    return np.asarray(r0, dtype=np.float64) * (1.0 + e) ** 2


def _check_kappa(kappa: np.ndarray, fs: tuple[int, ...]) -> np.ndarray:
    k = np.asarray(kappa, dtype=np.float64)
    if k.shape != (*fs, 2):
        raise ValueError(f"kappa must be [F, S, 2] = {(*fs, 2)} (stretch, compression), got shape {k.shape}")
    if not (np.all(np.isfinite(k)) and np.all(k > 0)):
        raise ValueError("kappa must be finite and > 0 (a correction factor cannot flip a strain's sign)")
    return k


def apply_kappa(raw: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """Corrected strain: raw [..., F, S] times kappa[..., 0] where raw >= 0 and kappa[..., 1] where raw < 0.

    kappa: [F, S, 2] (stretch, compression), or batched [..., F, S, 2] broadcasting against raw's leading axes.
    """
    e = np.asarray(raw, dtype=np.float64)
    k = np.asarray(kappa, dtype=np.float64)
    if k.ndim == 3:
        k = _check_kappa(k, e.shape[-2:])
    return e * np.where(e >= 0, k[..., KAPPA_STRETCH], k[..., KAPPA_COMPRESSION])


def remove_kappa(strain: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """Inverse of `apply_kappa`: strain [..., F, S] / kappa[sign] (kappa > 0 keeps the sign)."""
    e = np.asarray(strain, dtype=np.float64)
    k = _check_kappa(kappa, e.shape[-2:])
    return e / np.where(e >= 0, k[..., KAPPA_STRETCH], k[..., KAPPA_COMPRESSION])


def estimate_r0(
    resistance: np.ndarray,
    *,
    max_relative_spread: float = 0.02,
    open_circuit_ohm: float = DEFAULT_OPEN_CIRCUIT_OHM,
) -> np.ndarray:
    """Rest resistances R0 [F, S] ohm from a recording of the hand at rest, resistance [T, F, S] ohm.

    The median over time (robust to a few spikes). Raises SensorFaultError for invalid readings and ValueError
    when a sensor's rest readings spread (p95 - p5) by more than max_relative_spread of its median: the hand was
    not at rest, or that sensor is loose, and a wrong R0 would offset every strain it reports.
    """
    r = validate_resistance(resistance, open_circuit_ohm=open_circuit_ohm)
    if r.ndim != 3 or r.shape[0] < 1:
        raise ValueError(f"rest recording must be [T, F, S] ohm with T >= 1, got shape {r.shape}")
    r0 = np.median(r, axis=0)
    if r.shape[0] >= 3:
        spread = (np.percentile(r, 95, axis=0) - np.percentile(r, 5, axis=0)) / r0
        bad = np.argwhere(spread > max_relative_spread)
        if len(bad):
            names = ", ".join(f"finger {f} sensor {s} ({100 * spread[f, s]:.2f} %)" for f, s in bad[:6])
            raise ValueError(
                f"rest recording is not at rest: resistance spread above {100 * max_relative_spread:.1f} % for "
                f"{names}; record R0 with the hand untouched and the servos released"
            )
    return r0


@dataclass(frozen=True)
class SensorModel:
    """Resistances -> corrected strains for one hand: r0 [F, S] ohm, kappa [F, S, 2] (stretch, compression).

    `strain(resistance)` is what downstream code (shape estimation, control) feeds to an estimator.
    """

    r0: np.ndarray
    kappa: np.ndarray
    open_circuit_ohm: float = DEFAULT_OPEN_CIRCUIT_OHM
    max_abs_strain: float = DEFAULT_MAX_ABS_STRAIN

    def __post_init__(self) -> None:
        r0 = np.array(self.r0, dtype=np.float64)
        if r0.ndim != 2 or not (np.all(np.isfinite(r0)) and np.all(r0 > 0)):
            raise ValueError(f"r0 must be a finite positive [F, S] array in ohm, got {r0!r}")
        k = _check_kappa(self.kappa, r0.shape)
        r0.setflags(write=False)
        k = k.copy()
        k.setflags(write=False)
        object.__setattr__(self, "r0", r0)
        object.__setattr__(self, "kappa", k)

    @classmethod
    def uncalibrated(cls, r0: np.ndarray) -> SensorModel:
        """kappa = 1 everywhere (the paper's model with no fabrication offset)."""
        r0 = np.asarray(r0, dtype=np.float64)
        return cls(r0=r0, kappa=np.ones((*r0.shape, 2)))

    @property
    def n_fingers(self) -> int:
        return int(self.r0.shape[0])

    @property
    def n_sensors(self) -> int:
        return int(self.r0.shape[1])

    def check(self, resistance: np.ndarray) -> FaultReport:
        """Fault report for resistance [..., F, S] ohm (nothing raised)."""
        return check_resistance(resistance, self.r0, open_circuit_ohm=self.open_circuit_ohm,
                                max_abs_strain=self.max_abs_strain)

    def raw_strain(self, resistance: np.ndarray) -> np.ndarray:
        """sqrt(R / R0) - 1: [..., F, S] ohm -> [..., F, S]; raises SensorFaultError on bad readings."""
        self.check(resistance).raise_if_any()
        return raw_strain(resistance, self.r0, validate=False)

    def strain(self, resistance: np.ndarray) -> np.ndarray:
        """Corrected strain kappa[sign] * (sqrt(R / R0) - 1): [..., F, S] ohm -> [..., F, S]."""
        return apply_kappa(self.raw_strain(resistance), self.kappa)

    def resistance(self, strain: np.ndarray) -> np.ndarray:
        """Inverse of `strain`: corrected strain [..., F, S] -> resistance [..., F, S] ohm (no noise)."""
        return resistance_from_raw_strain(remove_kappa(strain, self.kappa), self.r0)
