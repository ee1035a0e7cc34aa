"""Servo safety layer shared by every controller: position limits, a rate limit, hold on invalid input.

Every command a controller emits goes through `ServoGuard.apply`, so no input (NaN or inf estimates, huge
errors, overflowing products) can produce a command outside the hand's `ServoLimits` or a jump faster than
`max_rate`. Shapes: F fingers, J servos per finger (2 for MOE); angles in rad, rates in rad/s, periods in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinesoft.devices.protocols import ServoLimits


def check_positive(name: str, value: float, unit: str, upper: float = math.inf) -> float:
    """value as float if finite and 0 < value <= upper, else ValueError naming it (NaN, inf, <= 0)."""
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a number in {unit}, got {value!r}") from e
    if not (math.isfinite(v) and 0.0 < v <= upper):
        bound = "" if math.isinf(upper) else f" and <= {upper:.4g}"
        raise ValueError(f"{name} must be finite, > 0{bound} ({unit}), got {value!r}")
    return v


def as_limits(limits: ServoLimits) -> ServoLimits:
    """Validated float64 copy of `limits` (low/high [F, J] rad, finite, low <= high)."""
    low = np.array(limits.low, dtype=np.float64)
    high = np.array(limits.high, dtype=np.float64)
    if low.ndim != 2 or low.shape != high.shape:
        raise ValueError(f"servo limits must be low/high [F, J] rad of one shape, got {low.shape} and {high.shape}")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low <= high)):
        raise ValueError("servo limits must be finite with low <= high")
    low.setflags(write=False)
    high.setflags(write=False)
    return ServoLimits(low=low, high=high)


@dataclass
class GuardResult:
    """One guarded update. command: [F, J] rad (within limits). delta: [F, J] rad actually applied.
    held: [F] bool, fingers whose update was invalid (non-finite) and kept their last command.
    saturated: [F, J] bool, where the rate or position limit cut the requested change."""

    command: np.ndarray
    delta: np.ndarray
    held: np.ndarray
    saturated: np.ndarray


class ServoGuard:
    """Keeps the last command [F, J] rad and applies requested increments within position and rate limits.

    limits: the hand's ServoLimits. max_rate: rad/s. period: control period s (max step = max_rate * period).
    """

    def __init__(self, limits: ServoLimits, max_rate: float, period: float):
        self.limits = as_limits(limits)
        self.max_rate = check_positive("max_rate", max_rate, "rad/s")
        self.period = check_positive("period", period, "s")
        self.max_step = self.max_rate * self.period  # rad per control step
        self._command = self.clip(np.zeros(self.shape))

    @property
    def shape(self) -> tuple[int, int]:
        """(F, J)."""
        return tuple(self.limits.low.shape)  # type: ignore[return-value]

    @property
    def command(self) -> np.ndarray:
        """The last command [F, J] rad (a copy)."""
        return self._command.copy()

    def clip(self, angles: np.ndarray) -> np.ndarray:
        """angles [F, J] rad clipped into the limits (non-finite entries -> the nearest limit to 0)."""
        a = np.asarray(angles, dtype=np.float64)
        if a.shape != self.shape:
            raise ValueError(f"servo angles must be [F, J] = {self.shape} rad, got shape {a.shape}")
        safe = np.clip(0.0, self.limits.low, self.limits.high)
        a = np.where(np.isfinite(a), a, safe)
        return np.clip(a, self.limits.low, self.limits.high)

    def reset(self, command: np.ndarray | None = None) -> np.ndarray:
        """Set the last command (None: zeros), clipped into the limits; returns it [F, J] rad."""
        self._command = self.clip(np.zeros(self.shape) if command is None else command)
        return self._command.copy()

    def apply(self, delta: np.ndarray, hold: np.ndarray | None = None) -> GuardResult:
        """Add delta [F, J] rad to the last command under the limits. Fingers with a non-finite delta, or
        marked in hold [F] bool, keep their last command (flagged in `held`)."""
        d = np.asarray(delta, dtype=np.float64)
        if d.shape != self.shape:
            raise ValueError(f"servo increment must be [F, J] = {self.shape} rad, got shape {d.shape}")
        held = ~np.isfinite(d).all(axis=1)
        if hold is not None:
            held |= np.asarray(hold, dtype=bool).reshape(self.shape[0])
        if held.any():
            d = np.where(held[:, None], 0.0, d)
        new = np.clip(self._command + np.clip(d, -self.max_step, self.max_step), self.limits.low, self.limits.high)
        applied = new - self._command
        # Held fingers have d = applied = 0, so they never count as saturated.
        saturated = np.abs(applied - d) > 1e-12 * (1.0 + np.abs(d))
        self._command = new
        return GuardResult(command=new.copy(), delta=applied, held=held, saturated=saturated)
