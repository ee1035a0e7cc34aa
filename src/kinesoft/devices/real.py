"""Open a hand from its config, and always leave it safe: `open_devices(cfg)`.

    with open_devices(load_hand_config(path)) as dev:
        dev.add_cleanup(lambda reason: recorder.close(incomplete=True))   # e.g. flush an episode
        dev.hand.command_servos(...)

`cfg.virtual` builds the simulator-backed VirtualHand (and VirtualDepthCamera / VirtualArm where the config
says "virtual"); otherwise the real drivers: DynamixelHand on a SerialStrainDAQ (with a Watchdog), a
RealSenseCamera, an XArm. Whatever ends the `with` block (its end, an exception, Ctrl-C), the same shutdown
runs: cleanups first (so an episode is on disk before anything else can fail), then the servos hold their
position for `limits.hold_time` s and go torque off, then every device closes. Each step is logged with the
reason, and a failing or interrupted step never skips the ones after it.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kinesoft.devices.config import HandConfig, HandConfigError
from kinesoft.devices.protocols import Arm, DepthCamera, Hand

log = logging.getLogger("kinesoft.devices")


@dataclass
class Devices:
    """What `open_devices` yields: hand (the Hand protocol), camera (DepthCamera or None), arm (Arm or None),
    watchdog (the real hand's Watchdog, None for the virtual hand), config, and after the block the reason it
    ended (`exit_reason`)."""

    hand: Hand
    camera: DepthCamera | None = None
    arm: Arm | None = None
    watchdog: Any = None
    config: HandConfig | None = None
    exit_reason: str | None = None
    _cleanups: list[Callable[[str], None]] = field(default_factory=list)

    def add_cleanup(self, fn: Callable[[str], None]) -> None:
        """Run fn(reason) at shutdown, before the servos are released (last added runs first). Use it to
        flush and mark an episode incomplete: it runs on Ctrl-C and on crashes too."""
        self._cleanups.append(fn)

    def shutdown(self, reason: str) -> None:
        """Cleanups, servos safe (hold, then torque off), close everything; logs each step. Idempotent."""
        if self.exit_reason is not None:
            return
        self.exit_reason = reason
        log.warning("shutting down devices: %s", reason)
        interrupted = False
        steps: list[tuple[str, Callable[[], Any]]] = [(f"cleanup {fn!r}", lambda fn=fn: fn(reason))
                                                       for fn in reversed(self._cleanups)]
        if self.watchdog is not None:
            steps.append(("stop watchdog", self.watchdog.stop))
        hold = self.config.limits.hold_time if self.config is not None else 0.0
        steps.append(("servos to a safe state", lambda: safe_stop(self.hand, hold)))
        for name, dev in (("hand", self.hand), ("camera", self.camera), ("arm", self.arm)):
            if dev is not None:
                steps.append((f"close {name}", dev.close))
        for name, step in steps:
            try:
                step()
            except KeyboardInterrupt:  # a second Ctrl-C must not leave the servos powered: finish, then re-raise
                interrupted = True
                log.error("%s: interrupted; continuing shutdown so the servos end torque off", name)
            except Exception as e:  # noqa: BLE001 - every later step must still run
                log.error("%s failed: %s: %s", name, type(e).__name__, e)
        if interrupted:
            raise KeyboardInterrupt


def safe_stop(hand: Hand, hold_time: float) -> None:
    """Hold the current position for hold_time s (a driver with `hold()`), then release (torque off)."""
    hold = getattr(hand, "hold", None)
    if callable(hold):
        hold()
        if hold_time > 0:
            time.sleep(hold_time)
    hand.release_servos()


def _load_extrinsics(path) -> np.ndarray:
    from kinesoft.devices.realsense import load_extrinsics

    return load_extrinsics(path)


def _build(cfg: HandConfig, stack: contextlib.ExitStack) -> Devices:
    """Construct the devices; everything opened so far is closed by `stack` if a later one fails."""
    if cfg.virtual:
        from kinesoft.devices.virtual import CameraConfig, GapConfig, VirtualDepthCamera, VirtualHand, VirtualHandConfig

        hand = VirtualHand(VirtualHandConfig(element_size=cfg.sim.element_size, gap=GapConfig(seed=cfg.sim.gap_seed),
                                             noise_seed=cfg.sim.noise_seed))
        stack.callback(hand.close)
        camera = None
        if cfg.camera.kind == "virtual":
            camera = VirtualDepthCamera(hand, CameraConfig())
        elif cfg.camera.kind == "realsense":
            camera = _open_realsense(cfg, stack)
        arm = _open_arm(cfg, stack)
        return Devices(hand=hand, camera=camera, arm=arm, config=cfg)

    from kinesoft.devices.daq import SerialStrainDAQ
    from kinesoft.devices.dynamixel import DynamixelHand
    from kinesoft.devices.watchdog import Watchdog

    daq = SerialStrainDAQ(cfg.daq, open_circuit_ohm=cfg.limits.open_circuit_ohm)
    stack.callback(daq.close)
    hand = DynamixelHand(cfg.servos, cfg.limits.servo_limits(), daq=daq)
    stack.callback(hand.close)
    watchdog = Watchdog(hand, daq, timeout=cfg.limits.watchdog_timeout, hold_time=cfg.limits.hold_time)
    watchdog.start()
    stack.callback(watchdog.stop)
    if cfg.camera.kind == "virtual":
        raise HandConfigError("camera.kind = 'virtual' needs the virtual hand (virtual = true): the simulated "
                              "camera films the simulated fingers")
    camera = _open_realsense(cfg, stack) if cfg.camera.kind == "realsense" else None
    arm = _open_arm(cfg, stack)
    return Devices(hand=hand, camera=camera, arm=arm, watchdog=watchdog, config=cfg)


def _open_realsense(cfg: HandConfig, stack: contextlib.ExitStack):
    from kinesoft.devices.realsense import RealSenseCamera

    cam = RealSenseCamera(cfg.camera, _load_extrinsics(cfg.extrinsics_path()))
    stack.callback(cam.close)
    return cam


def _open_arm(cfg: HandConfig, stack: contextlib.ExitStack):
    if cfg.arm.kind == "none":
        return None
    if cfg.arm.kind == "virtual":
        from kinesoft.devices.virtual import VirtualArm, VirtualArmConfig

        lo, hi = np.asarray(cfg.arm.workspace_low), np.asarray(cfg.arm.workspace_high)
        home = tuple(float(v) for v in 0.5 * (lo + hi))
        return VirtualArm(VirtualArmConfig(workspace_low=cfg.arm.workspace_low,
                                           workspace_high=cfg.arm.workspace_high, home=home))
    from kinesoft.devices.xarm import XArm

    arm = XArm(cfg.arm)
    stack.callback(arm.close)
    return arm


class Terminated(KeyboardInterrupt):
    """SIGTERM inside `open_devices` (a `kill`, a closed terminal, a job scheduler): handled like Ctrl-C."""


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into `Terminated` while the devices are open (main thread only: Python delivers signals
    there), so a kill still runs the shutdown instead of leaving the servos powered."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def open_devices(cfg: HandConfig) -> Iterator[Devices]:
    """Context manager: `Devices(hand, camera | None, arm | None)` built from cfg (virtual or real).

    On leaving the block for any reason the servos hold, then go torque off, and everything closes; the reason
    ("run finished", "interrupted (Ctrl-C)", "terminated (SIGTERM)", "error: ...", or the watchdog's trip) is
    logged and stored in `Devices.exit_reason`. Exceptions propagate unchanged; inside the block (main thread)
    SIGTERM raises `Terminated`, a KeyboardInterrupt.
    """
    with contextlib.ExitStack() as stack:
        devices = _build(cfg, stack)
        stack.pop_all()  # from here on, Devices.shutdown owns closing (in the safe order)
    reason = "run finished"
    try:
        with _sigterm_as_interrupt():
            yield devices
    except Terminated:
        reason = "terminated (SIGTERM)"
        raise
    except KeyboardInterrupt:
        reason = "interrupted (Ctrl-C)"
        raise
    except BaseException as e:
        reason = f"error: {type(e).__name__}: {e}"
        raise
    finally:
        trip = getattr(devices.watchdog, "trip", None)
        if trip is not None and reason == "run finished":
            reason = f"watchdog: {trip.reason}"
        devices.shutdown(reason)
