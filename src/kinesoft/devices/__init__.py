"""kinesoft.devices: hardware protocols (Hand, DepthCamera, Arm) and their drivers.

    from kinesoft.devices import Hand, DepthCamera, Arm, CommandRangeError
    from kinesoft.devices.virtual import VirtualHand, VirtualDepthCamera   # simulator-backed, hidden truth

    cfg = load_hand_config(path_or_None)                                  # a real hand's TOML, or virtual
    with open_devices(cfg) as dev: ...                                    # dev.hand, dev.camera, dev.arm
    # real drivers (lazy SDK imports): kinesoft.devices.dynamixel.DynamixelHand, .daq.SerialStrainDAQ,
    # .watchdog.Watchdog, .realsense.RealSenseCamera, .xarm.XArm; emulators in kinesoft.devices.emulators

Only `kinesoft.devices.virtual` imports the simulator; importing this package does not.
"""

from kinesoft.devices.camera import CameraIntrinsics, DepthNoise, look_at, render_depth
from kinesoft.devices.config import HandConfig, HandConfigError, load_hand_config
from kinesoft.devices.protocols import (
    Arm,
    CommandRangeError,
    DepthCamera,
    DeviceError,
    Hand,
    PointCloud,
    ServoLimits,
)
from kinesoft.devices.real import Devices, open_devices

__all__ = [
    "Arm",
    "CameraIntrinsics",
    "CommandRangeError",
    "DepthCamera",
    "DepthNoise",
    "DeviceError",
    "Devices",
    "Hand",
    "HandConfig",
    "HandConfigError",
    "PointCloud",
    "ServoLimits",
    "load_hand_config",
    "look_at",
    "open_devices",
    "render_depth",
]
