"""The fixed-rate control loop on the `Hand` protocol: read resistances, estimate, control, command.

    log = run_loop(hand, controller, target_fn, duration=3.0, clock=SimulatedClock(hand.step, hand.time))

`controller` is a ShapeController or StrainTrackingController (anything with `period`, `reset(command)`,
`measure(resistance)`, `update(measurement, target)`); `target_fn(t)` gives the target at t s after the start
([F, N, 3] m vertices or [F, S] strains, matching the controller). One step at t_k = t_0 + k * period:

    wait until t_k -> read_resistance -> measure (sensing + estimation) -> update (control law + limits)
    -> on_step(...) -> command_servos

`step_seconds` times measure + update only (estimation + control, what the paper's 100 Hz budget is about);
the device I/O and the target function are timed separately.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kinesoft.control.clock import Clock, WallClock
from kinesoft.control.controllers import ControlOutput
from kinesoft.control.limits import check_positive
from kinesoft.devices.protocols import Hand

StepCallback = Callable[[int, float, np.ndarray, ControlOutput], None]


@dataclass
class LoopLog:
    """What a run_loop did. T steps, F fingers, J servos.

    t: [T] s since the start. command: [T, F, J] rad sent at each step. held: [T, F] bool. saturated: [T, F, J]
    bool. error: [T, F] the controller's projected error magnitude (m or strain). step_seconds: [T] s of
    estimation + control. io_seconds: [T] s of read_resistance + command_servos. late: steps that began after
    their slot (wall clock only). measurements: [T, ...] if kept.
    """

    t: np.ndarray
    command: np.ndarray
    held: np.ndarray
    saturated: np.ndarray
    error: np.ndarray
    step_seconds: np.ndarray
    io_seconds: np.ndarray
    late: int = 0
    measurements: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def step_summary_us(self) -> dict[str, float]:
        """Estimation + control time per step: median, p95, max, mean in microseconds."""
        s = 1e6 * self.step_seconds
        if len(s) == 0:
            return {"median": float("nan"), "p95": float("nan"), "max": float("nan"), "mean": float("nan")}
        return {"median": float(np.median(s)), "p95": float(np.percentile(s, 95)), "max": float(s.max()),
                "mean": float(s.mean())}


def run_loop(hand: Hand, controller: Any, target_fn: Callable[[float], np.ndarray], duration: float, *,
             clock: Clock | None = None, initial: np.ndarray | None = None, on_step: StepCallback | None = None,
             keep_measurements: bool = False) -> LoopLog:
    """Run `controller` on `hand` for `duration` s at the controller's period (100 Hz by default).

    clock: WallClock (default; a real hand) or SimulatedClock(hand.step, hand.time) for a virtual one.
    initial: the first command [F, J] rad (None: 0), sent before the first step. on_step(k, t, measurement,
    output) is called every step before the command is sent (evaluation hooks read the device's state there: it
    is the state the measurement came from). Exceptions propagate; the last command stays on the servos.
    """
    duration = check_positive("duration", duration, "s")
    clock = clock if clock is not None else WallClock()
    period = float(controller.period)
    n_steps = max(1, int(round(duration / period)))
    cmd0 = controller.reset(initial)
    hand.command_servos(cmd0)
    f, j = cmd0.shape
    log = LoopLog(t=np.zeros(n_steps), command=np.zeros((n_steps, f, j)), held=np.zeros((n_steps, f), bool),
                  saturated=np.zeros((n_steps, f, j), bool), error=np.zeros((n_steps, f)),
                  step_seconds=np.zeros(n_steps), io_seconds=np.zeros(n_steps))
    meas: list[np.ndarray] = []
    late0 = getattr(clock, "late", 0)
    t0 = clock.now()
    for k in range(n_steps):
        t_k = t0 + k * period
        clock.wait_until(t_k)
        target = target_fn(k * period)
        a = time.perf_counter()
        resistance, _ = hand.read_resistance()
        b = time.perf_counter()
        m = controller.measure(resistance)
        out = controller.update(m, target)
        c = time.perf_counter()
        if on_step is not None:
            on_step(k, k * period, m, out)
        d = time.perf_counter()
        hand.command_servos(out.command)
        e = time.perf_counter()
        log.t[k] = k * period
        log.command[k] = out.command
        log.held[k] = out.held
        log.saturated[k] = out.saturated
        log.error[k] = out.error
        log.step_seconds[k] = c - b
        log.io_seconds[k] = (b - a) + (e - d)
        if keep_measurements:
            meas.append(np.array(m, copy=True))
    clock.wait_until(t0 + n_steps * period)  # the last command acts for a full period too
    log.late = int(getattr(clock, "late", 0) - late0)
    if keep_measurements:
        log.measurements = np.asarray(meas)
    return log
