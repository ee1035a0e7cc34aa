"""An Intel RealSense depth camera as a `DepthCamera` (pyrealsense2), points in the hand frame.

    cam = RealSenseCamera(cfg.camera, load_extrinsics(cfg.extrinsics_path()))
    pc = cam.capture()              # PointCloud: points [P, 3] m in the hand frame, extrinsics, timestamp s

The depth stream (z16) is started at the configured size and rate; each frame's depth (units x the sensor's
depth scale, m) is back-projected with the stream's pinhole intrinsics (librealsense pixel convention: pixel
(u, v) at coordinates (u, v); x right, y down, z forward, as the protocol's camera frame), every `stride`-th
pixel, keeping depths in [min_depth, max_depth] m, then moved into the hand frame by the hand-eye extrinsics
(p_hand = R p_cam + t). The SDK is imported lazily: "pip install 'kinesoft[realsense]'".
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kinesoft.devices.config import CameraDeviceConfig, HandConfigError
from kinesoft.devices.protocols import DeviceError, PointCloud


def load_extrinsics(path: Path | str | None) -> np.ndarray:
    """[4, 4] camera -> hand transform (m) from a JSON file ({"camera_to_hand": [[...] x 4]}), a .npy file or
    a whitespace text file. Raises HandConfigError naming the file if it is missing or not a rigid transform."""
    if path is None:
        raise HandConfigError("camera.extrinsics is not set (the hand-eye calibration, camera -> hand 4x4 in m)")
    p = Path(path)
    if not p.is_file():
        raise HandConfigError(f"camera.extrinsics file {p} does not exist")
    try:
        if p.suffix == ".json":
            d = json.loads(p.read_text())
            m = np.asarray(d["camera_to_hand"] if isinstance(d, dict) else d, dtype=np.float64)
        elif p.suffix == ".npy":
            m = np.load(p)
        else:
            m = np.loadtxt(p)
    except (KeyError, ValueError, json.JSONDecodeError) as e:
        raise HandConfigError(f"camera.extrinsics file {p}: cannot read a 4x4 matrix ({e})") from e
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise HandConfigError(f"camera.extrinsics file {p}: expected a finite 4x4 matrix, got shape {m.shape}")
    r = m[:3, :3]
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-4) and np.linalg.det(r) > 0 and np.allclose(m[3], [0, 0, 0, 1])):
        raise HandConfigError(f"camera.extrinsics file {p}: not a rigid transform (rotation must be orthonormal "
                              "with det +1, last row 0 0 0 1)")
    if np.linalg.norm(m[:3, 3]) > 5.0:
        raise HandConfigError(f"camera.extrinsics file {p}: translation {m[:3, 3].tolist()} is over 5 m from the "
                              "hand; the file must be in metres")
    return m


def _sdk():
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise ImportError("the RealSense camera needs pyrealsense2: pip install 'kinesoft[realsense]'") from e
    return rs


class RealSenseCamera:
    """Implements `kinesoft.devices.DepthCamera`. cfg: the config's [camera] section; extrinsics: [4, 4]
    camera -> hand (m)."""

    def __init__(self, cfg: CameraDeviceConfig, extrinsics: np.ndarray, *, timeout_s: float = 2.0):
        rs = _sdk()
        self._rs = rs
        self.config = cfg
        self._extrinsics = np.array(extrinsics, dtype=np.float64)
        self._timeout_ms = int(1000 * timeout_s)
        self._pipeline = rs.pipeline()
        rs_cfg = rs.config()
        if cfg.serial:
            rs_cfg.enable_device(cfg.serial)
        rs_cfg.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        try:
            profile = self._pipeline.start(rs_cfg)
        except RuntimeError as e:
            which = f"serial {cfg.serial}" if cfg.serial else "any"
            raise DeviceError(f"cannot start the RealSense ({which}) depth stream {cfg.width}x{cfg.height} at "
                              f"{cfg.fps} Hz: {e}") from e
        self._scale = float(profile.get_device().first_depth_sensor().get_depth_scale())  # m per unit
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self.fx, self.fy, self.ppx, self.ppy = float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy)
        self._closed = False

    @property
    def extrinsics(self) -> np.ndarray:
        """[4, 4] camera -> hand transform (m)."""
        return self._extrinsics.copy()

    def capture(self) -> PointCloud:
        """The next depth frame as points [P, 3] m in the hand frame; timestamp s (the camera's clock)."""
        if self._closed:
            raise DeviceError("RealSenseCamera is closed")
        try:
            frames = self._pipeline.wait_for_frames(self._timeout_ms)
        except RuntimeError as e:
            raise DeviceError(f"no RealSense frame within {self._timeout_ms} ms: {e}") from e
        depth = frames.get_depth_frame()
        z = np.asanyarray(depth.get_data()).astype(np.float64) * self._scale  # [H, W] m
        s = self.config.stride
        v, u = np.mgrid[0:z.shape[0]:s, 0:z.shape[1]:s]
        zs = z[::s, ::s]
        keep = (zs >= self.config.min_depth) & (zs <= self.config.max_depth)
        zk = zs[keep]
        p_cam = np.stack([(u[keep] - self.ppx) * zk / self.fx, (v[keep] - self.ppy) * zk / self.fy, zk], axis=1)
        ext = self._extrinsics
        points = p_cam @ ext[:3, :3].T + ext[:3, 3]
        return PointCloud(points=points, extrinsics=self.extrinsics, timestamp=float(depth.get_timestamp()) / 1e3)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._pipeline.stop()
