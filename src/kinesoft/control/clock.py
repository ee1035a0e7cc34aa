"""Clocks for control loops: the same loop code runs on wall time (real hand) or on a simulated clock that
advances a virtual device (the simulator solves while the clock "waits").

All times in s. A clock only needs `now()` and `wait_until(t)`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Time source of a control loop (s)."""

    def now(self) -> float:
        """Current time, s."""
        ...

    def wait_until(self, t: float) -> None:
        """Return at time t s (immediately if t is past)."""
        ...


class WallClock:
    """time.monotonic with sleeping; for a real hand. `late` counts wait_until calls that found t past."""

    def __init__(self) -> None:
        self.late = 0

    def now(self) -> float:
        return time.monotonic()

    def wait_until(self, t: float) -> None:
        dt = t - time.monotonic()
        if dt > 0:
            time.sleep(dt)
        else:
            self.late += 1


class SimulatedClock:
    """A clock that advances a simulated device: wait_until(t) calls advance(t - now) (e.g. VirtualHand.step,
    where the physics is solved), so estimation and control cost no simulated time.

    advance: callable taking dt >= 0 s. start: initial time s (e.g. the device's own clock).
    """

    def __init__(self, advance: Callable[[float], None], start: float = 0.0):
        if not math.isfinite(start):
            raise ValueError(f"start must be a finite time in s, got {start!r}")
        self._advance = advance
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def wait_until(self, t: float) -> None:
        dt = float(t) - self._t
        if dt > 0:
            self._advance(dt)
            self._t = float(t)
