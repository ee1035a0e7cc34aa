"""The real hand's watchdog: stop the servos when the hand can no longer feel itself or a servo is hurt.

A background thread checks, every `period` s:

- the strain DAQ has been silent for more than `timeout` s (default 0.1 s; counted from `start()` until the
  first sample), e.g. the board was unplugged or stalled;
- the latest sample has a sensor fault (NaN, open circuit, short: `kinesoft.sensing.check_resistance`);
- every `servo_period` s, a servo reports a hardware error (overload, overheating, ...; Hardware Error Status).

The first of these trips it: the servos hold their position, then after `hold_time` s go torque off
(`DynamixelHand.emergency_stop`), the reason is logged, stored in `Watchdog.trip` and in the hand's
`trip_reason`, and every later `command_servos` raises DeviceError naming it. A trip is final for this session:
re-open the devices after fixing the cause.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from kinesoft.devices.protocols import DeviceError

log = logging.getLogger("kinesoft.devices.watchdog")


@dataclass(frozen=True)
class WatchdogTrip:
    """Why the watchdog stopped the servos. kind: "daq_silent" | "sensor_fault" | "servo_error" |
    "bus_error"; reason: a sentence naming the part (finger, sensor or servo); time: time.monotonic() s."""

    kind: str
    reason: str
    time: float


class Watchdog:
    """hand: has emergency_stop(reason, hold_time) and hardware_errors() (DynamixelHand). daq: has age() and
    latest_faults() (SerialStrainDAQ), or None to watch the servos only."""

    def __init__(self, hand: Any, daq: Any, *, timeout: float = 0.1, hold_time: float = 0.2, period: float = 0.01,
                 servo_period: float = 0.1, on_trip: Callable[[WatchdogTrip], None] | None = None):
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"watchdog timeout must be > 0 s, got {timeout!r}")
        self.hand, self.daq = hand, daq
        self.timeout, self.hold_time, self.period, self.servo_period = timeout, hold_time, period, servo_period
        self.on_trip = on_trip
        self.trip: WatchdogTrip | None = None
        """The trip, once it happened (None while all is well)."""
        self._started = math.nan
        self._last_servo_check = -math.inf
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Watchdog:
        self._started = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="kinesoft-watchdog", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)

    def check(self, now: float | None = None) -> WatchdogTrip | None:
        """One round of checks (the thread calls this); returns the trip it found, without acting on it."""
        now = time.monotonic() if now is None else now
        if self.daq is not None:
            age = self.daq.age()
            since_start = now - self._started if math.isfinite(self._started) else 0.0
            silent = min(age, since_start) if math.isinf(age) else age
            if silent > self.timeout:
                what = "no sample since start" if math.isinf(age) else f"last sample {1e3 * age:.0f} ms ago"
                return WatchdogTrip("daq_silent", f"strain DAQ silent for more than {1e3 * self.timeout:.0f} ms "
                                    f"({what})", now)
            faults = self.daq.latest_faults()
            if faults:
                return WatchdogTrip("sensor_fault", "sensor fault: " + "; ".join(str(f) for f in faults[:6]), now)
        if now - self._last_servo_check >= self.servo_period:
            self._last_servo_check = now
            try:
                errors = self.hand.hardware_errors()
            except DeviceError as e:
                return WatchdogTrip("bus_error", f"servo bus not answering: {e}", now)
            if errors:
                return WatchdogTrip("servo_error", "; ".join(str(e) for e in errors), now)
        return None

    def fire(self, trip: WatchdogTrip) -> None:
        """Act on a trip: log it, stop the servos (hold, then torque off), remember it."""
        if self.trip is not None:
            return
        self.trip = trip
        log.error("watchdog tripped (%s): %s; servos hold, then torque off", trip.kind, trip.reason)
        try:
            self.hand.emergency_stop(f"watchdog: {trip.reason}", self.hold_time)
        except Exception as e:  # noqa: BLE001 - report, the trip stands regardless
            log.error("watchdog could not stop the servos cleanly: %s", e)
        if self.on_trip is not None:
            self.on_trip(trip)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            trip = self.check()
            if trip is not None:
                self.fire(trip)
                return
