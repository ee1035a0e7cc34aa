"""Device protocols shared by the virtual (simulator-backed) and the real drivers.

`shape`, `align`, `control` and `policy` code talks to hardware only through these, so the same code drives
`kinesoft.devices.virtual` in tests and benchmarks and a real MOE hand, RealSense camera and arm in the lab.

Frames and units: the hand frame is `kinesoft.hand.HandDesign`'s (origin at the palm centre, +z along the
fingers); poses are homogeneous [4, 4] transforms with translations in m; angles in rad; time in s on the
device's own clock; resistances in ohm. F fingers, S sensors per finger, J servos per finger (2 for MOE).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class DeviceError(RuntimeError):
    """A device cannot do what was asked (closed, disconnected, not ready)."""


class CommandRangeError(ValueError):
    """A command lies outside the device's limits. Drivers raise it instead of clipping silently."""


@dataclass(frozen=True)
class ServoLimits:
    """Per-servo range: low [F, J] rad, high [F, J] rad (a command must satisfy low <= theta <= high)."""

    low: np.ndarray
    high: np.ndarray

    def check(self, angles: np.ndarray) -> np.ndarray:
        """Return angles [F, J] rad as float64, or raise CommandRangeError naming finger, servo and value
        (NaN, a wrong shape or an out-of-range value: never clipped)."""
        a = np.asarray(angles, dtype=np.float64)
        if a.shape != self.low.shape:
            raise CommandRangeError(f"servo command must be [F, J] = {self.low.shape} rad, got shape {a.shape}")
        bad = ~np.isfinite(a) | (a < self.low - 1e-12) | (a > self.high + 1e-12)
        if bad.any():
            f, j = (int(i) for i in np.argwhere(bad)[0])
            raise CommandRangeError(
                f"servo command out of range: finger {f} servo {j} = {float(a[f, j])!r} rad, allowed "
                f"[{self.low[f, j]:.4g}, {self.high[f, j]:.4g}] rad ({int(bad.sum())} value(s) rejected; "
                "nothing was sent)"
            )
        return a


@dataclass(frozen=True)
class PointCloud:
    """One depth-camera frame.

    points: [P, 3] m in the hand frame. extrinsics: [4, 4] camera -> hand transform (p_hand = R p_cam + t,
    camera axes OpenCV-style: x right, y down, z forward). timestamp: s on the camera's clock.
    """

    points: np.ndarray
    extrinsics: np.ndarray
    timestamp: float


@runtime_checkable
class Hand(Protocol):
    """A sensorised tendon-driven hand (MOE: 3 fingers x 4 strain sensors, 2 servos per finger)."""

    @property
    def n_fingers(self) -> int:
        """F."""
        ...

    @property
    def n_sensors(self) -> int:
        """S, sensors per finger."""
        ...

    @property
    def servo_limits(self) -> ServoLimits:
        """Allowed servo angles, low/high [F, J] rad."""
        ...

    def read_resistance(self) -> tuple[np.ndarray, float]:
        """The latest DAQ sample: (resistance [F, S] ohm, its timestamp in s)."""
        ...

    def command_servos(self, angles: np.ndarray) -> None:
        """Drive the servos to angles [F, J] rad. Raises CommandRangeError outside `servo_limits`."""
        ...

    def release_servos(self) -> None:
        """Let the tendons go slack (kinesthetic teaching: a person moves the fingers)."""
        ...

    def close(self) -> None:
        """Release the hardware; later calls raise DeviceError."""
        ...


@runtime_checkable
class DepthCamera(Protocol):
    """An RGB-D camera seen as a point-cloud source in the hand frame."""

    @property
    def extrinsics(self) -> np.ndarray:
        """[4, 4] camera -> hand transform (m)."""
        ...

    def capture(self) -> PointCloud:
        """The latest frame: points [P, 3] m in the hand frame, extrinsics, timestamp s."""
        ...

    def close(self) -> None:
        ...


@runtime_checkable
class Arm(Protocol):
    """The arm carrying the hand; poses are the wrist (= hand frame) in the arm's base frame."""

    def wrist_pose(self) -> np.ndarray:
        """[4, 4] hand frame -> arm base frame (m)."""
        ...

    def move_to(self, pose: np.ndarray) -> None:
        """Move the wrist to pose [4, 4] (m). Raises CommandRangeError outside the workspace."""
        ...

    def close(self) -> None:
        ...
