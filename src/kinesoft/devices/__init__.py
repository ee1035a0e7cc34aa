"""kinesoft.devices: hardware protocols (Hand, DepthCamera, Arm) and their drivers.

    from kinesoft.devices import Hand, DepthCamera, Arm, CommandRangeError
    from kinesoft.devices.virtual import VirtualHand, VirtualDepthCamera   # simulator-backed, hidden truth

Only `kinesoft.devices.virtual` imports the simulator; importing this package does not.
"""

from kinesoft.devices.camera import CameraIntrinsics, DepthNoise, look_at, render_depth
from kinesoft.devices.protocols import (
    Arm,
    CommandRangeError,
    DepthCamera,
    DeviceError,
    Hand,
    PointCloud,
    ServoLimits,
)

__all__ = [
    "Arm",
    "CameraIntrinsics",
    "CommandRangeError",
    "DepthCamera",
    "DepthNoise",
    "DeviceError",
    "Hand",
    "PointCloud",
    "ServoLimits",
    "look_at",
    "render_depth",
]
