"""A UFACTORY xArm carrying the hand, as an `Arm` (xarm-python-sdk's `XArmAPI`).

    arm = XArm(cfg.arm)
    arm.wrist_pose()                # [4, 4] hand frame -> arm base frame, m
    arm.move_to(pose)               # linear move; CommandRangeError outside the workspace box (nothing sent)

The xArm speaks mm and roll/pitch/yaw (extrinsic x-y-z: R = Rz(yaw) Ry(pitch) Rx(roll)); this driver converts
to and from SI [4, 4] poses. Its TCP offset must be set so that the TCP is the hand frame (UFACTORY Studio,
or `set_tcp_offset`). Every SDK call's return code is checked; a non-zero code raises DeviceError with it.
The SDK is imported lazily: "pip install 'kinesoft[xarm]'".
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from kinesoft.devices.config import ArmDeviceConfig
from kinesoft.devices.protocols import CommandRangeError, DeviceError


def _sdk():
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as e:
        raise ImportError("the xArm driver needs xarm-python-sdk: pip install 'kinesoft[xarm]'") from e
    return XArmAPI


def pose_to_xarm(pose: np.ndarray) -> list[float]:
    """[4, 4] (m) -> [x, y, z mm, roll, pitch, yaw rad]."""
    p = np.asarray(pose, dtype=np.float64)
    rpy = Rotation.from_matrix(p[:3, :3]).as_euler("xyz")
    return [*(1e3 * p[:3, 3]).tolist(), *rpy.tolist()]


def xarm_to_pose(xyzrpy) -> np.ndarray:
    """[x, y, z mm, roll, pitch, yaw rad] -> [4, 4] (m)."""
    v = np.asarray(xyzrpy, dtype=np.float64)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", v[3:6]).as_matrix()
    pose[:3, 3] = v[:3] / 1e3
    return pose


class XArm:
    """Implements `kinesoft.devices.Arm`. cfg: the config's [arm] section (ip, workspace box m, speed m/s)."""

    def __init__(self, cfg: ArmDeviceConfig, *, api_factory=None):
        self.config = cfg
        factory = api_factory or _sdk()
        try:
            self._api = factory(cfg.ip)
        except Exception as e:  # noqa: BLE001 - the SDK raises various errors for an unreachable controller
            raise DeviceError(f"cannot connect to the xArm at {cfg.ip}: {e}") from e
        if not getattr(self._api, "connected", True):
            raise DeviceError(f"cannot connect to the xArm at {cfg.ip}")
        self._check(self._api.motion_enable(enable=True), "motion_enable")
        self._check(self._api.set_mode(0), "set_mode(0)")  # position mode
        self._check(self._api.set_state(state=0), "set_state(0)")  # ready
        self._closed = False

    def _check(self, code, what: str) -> None:
        code = code[0] if isinstance(code, tuple | list) else code
        if code != 0:
            err = getattr(self._api, "error_code", None)
            raise DeviceError(f"xArm {what} returned code {code} (controller error {err})")

    def wrist_pose(self) -> np.ndarray:
        """[4, 4] hand frame -> arm base frame (m)."""
        if self._closed:
            raise DeviceError("XArm is closed")
        code, pos = self._api.get_position(is_radian=True)
        self._check(code, "get_position")
        return xarm_to_pose(pos)

    def move_to(self, pose: np.ndarray) -> None:
        """Linear move of the wrist to pose [4, 4] (m), waiting until it arrives. CommandRangeError (nothing
        sent) for a non-rigid pose or one outside the workspace box."""
        if self._closed:
            raise DeviceError("XArm is closed")
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (4, 4) or not np.all(np.isfinite(p)):
            raise CommandRangeError(f"arm pose must be a finite [4, 4] transform, got shape {p.shape}")
        r = p[:3, :3]
        if not (np.allclose(r.T @ r, np.eye(3), atol=1e-6) and np.linalg.det(r) > 0
                and np.allclose(p[3], [0, 0, 0, 1])):
            raise CommandRangeError("arm pose is not a rigid transform (rotation must be proper)")
        lo, hi = np.asarray(self.config.workspace_low), np.asarray(self.config.workspace_high)
        t = p[:3, 3]
        if np.any(t < lo) or np.any(t > hi):
            raise CommandRangeError(f"arm target {t.tolist()} m is outside the workspace {lo.tolist()}.."
                                    f"{hi.tolist()} m (nothing was sent)")
        x, y, z, roll, pitch, yaw = pose_to_xarm(p)
        self._check(self._api.set_position(x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw,
                                           speed=1e3 * self.config.speed, is_radian=True, wait=True),
                    "set_position")

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._api.disconnect()
