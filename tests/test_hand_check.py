"""`kinesoft hand check`: passes on the virtual hand; on the emulators it names the broken channel, the stuck
channel, the noisy channel, the servo that does not follow and the one with a hardware error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kinesoft.devices.check import HandCheckConfig, run_hand_check


def _virtual_toml(tmp_path):
    p = tmp_path / "virtual.toml"
    p.write_text("virtual = true\n[sim]\nelement_size = 0.008\n")
    return p


def test_virtual_hand_passes(tmp_path):
    out = tmp_path / "check.json"
    rep = run_hand_check(HandCheckConfig(config=_virtual_toml(tmp_path), read_seconds=0.25, json_out=out))
    assert rep.ok, rep.text()
    names = [p.part for p in rep.parts]
    assert sum(n.startswith("sensor finger") for n in names) == 12
    assert sum(n.startswith("servo finger") for n in names) == 6
    assert "camera" in names
    d = json.loads(out.read_text())
    assert d["ok"] is True and len(d["parts"]) == len(rep.parts)


def test_virtual_hand_servo_check_can_fail(tmp_path):
    # a move too small to take up the tendon slack leaves the sensors unchanged: the check must say so
    rep = run_hand_check(HandCheckConfig(config=_virtual_toml(tmp_path), read_seconds=0.1, response_deg=0.05))
    assert not rep.ok
    assert any(p.part.startswith("servo finger") and "did not respond" in p.message for p in rep.failed())


# -- on the emulators -------------------------------------------------------------------------------------


IDS = ((1, 2), (3, 4), (5, 6))


@pytest.fixture
def rig(tmp_path):
    import os

    pytest.importorskip("dynamixel_sdk")
    pytest.importorskip("serial")
    try:
        for fd in os.openpty():
            os.close(fd)
    except OSError:
        pytest.skip("no pseudo-terminals on this platform (the emulators need them)")
    from kinesoft.devices.config import DaqConfig
    from kinesoft.devices.emulators.daq import StrainDAQEmulator
    from kinesoft.devices.emulators.dynamixel import DynamixelEmulator

    r = np.linspace(8e3, 30e3, 12).reshape(3, 4)
    noise = np.full((3, 4), 0.002)
    with DynamixelEmulator(ids=range(1, 7)) as servos, StrainDAQEmulator(DaqConfig(), r, noise=noise) as daq:
        toml = tmp_path / "hand.toml"
        # latency_timer_ms: a loaded machine answers slower than a servo on a real bus
        toml.write_text(f'[servos]\nport = "{servos.port_name}"\nbaudrate = 57600\nlatency_timer_ms = 50.0\n'
                        f'[daq]\nport = "{daq.port_name}"\n[limits]\nhold_time = 0.0\n')
        yield servos, daq, toml


def test_healthy_emulated_hand_passes(rig):
    servos, _, toml = rig
    rep = run_hand_check(HandCheckConfig(config=toml, read_seconds=0.3))
    assert rep.ok, rep.text()
    assert not any(servos.torque(i) for i in range(1, 7))  # the check ends torque off
    assert {p.part for p in rep.parts} >= {"daq", "servo bus", "servo finger 2 servo 1", "sensor finger 2 sensor 3"}


def test_broken_parts_are_named(rig):
    from kinesoft.devices import dynamixel as dx

    servos, daq, toml = rig
    daq.set_sensor(1, 2, np.inf)  # open: a torn lead
    daq.set_stuck(0, 3, 1500)  # stuck ADC channel
    noise = daq.noise.copy()
    noise[2, 1] = 0.1
    daq.noise = noise  # a loose connector
    servos.set_stuck(4)  # finger 1 servo 1 does not turn
    rep = run_hand_check(HandCheckConfig(config=toml, read_seconds=0.3, settle_s=0.3))
    failed = {p.part: p.message for p in rep.failed()}
    assert set(failed) == {"sensor finger 1 sensor 2", "sensor finger 0 sensor 3", "sensor finger 2 sensor 1",
                           "servo finger 1 servo 1"}, rep.text()
    assert "open_circuit" in failed["sensor finger 1 sensor 2"]
    assert "stuck" in failed["sensor finger 0 sensor 3"]
    assert "noisy" in failed["sensor finger 2 sensor 1"]
    assert "did not follow" in failed["servo finger 1 servo 1"]
    assert "FAIL" in rep.text() and "sensor finger 1 sensor 2" in rep.text()
    # a servo in hardware error at start fails the bus, by finger and servo; the sensors are still checked
    servos.set_stuck(4, False)
    servos.inject_hardware_error(6, dx.HW_ERROR_OVERHEATING)
    rep = run_hand_check(HandCheckConfig(config=toml, read_seconds=0.2))
    failed = {p.part: p.message for p in rep.failed()}
    assert "servo bus" in failed and "finger 2 servo 1 (ID 6)" in failed["servo bus"]
    assert "overheating" in failed["servo bus"]
    assert "sensor finger 1 sensor 2" in failed


def test_cli_exit_code_and_output(rig, capsys):
    from kinesoft.cli import main

    _, daq, toml = rig
    assert main(["hand", "check", "--config", str(toml), "--read-seconds", "0.2"]) == 0
    daq.set_sensor(2, 2, np.inf)
    assert main(["hand", "check", "--config", str(toml), "--read-seconds", "0.2"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  sensor finger 2 sensor 2" in out and "verdict: FAIL" in out


# -- camera and arm drivers against fake SDKs (the SDKs' call signatures, no hardware) ----------------------


class _FakeRealSense:
    """A stand-in for the pyrealsense2 module: pipeline / config / stream / format, one depth frame."""

    def __init__(self, depth_units: np.ndarray, scale: float = 1e-3, fx=400.0, fy=410.0, ppx=20.0, ppy=15.0):
        import types

        self.calls: list[tuple] = []
        fake = self
        self.stream = types.SimpleNamespace(depth="depth")
        self.format = types.SimpleNamespace(z16="z16")
        intr = types.SimpleNamespace(fx=fx, fy=fy, ppx=ppx, ppy=ppy, width=depth_units.shape[1],
                                     height=depth_units.shape[0])

        class config:  # noqa: N801 - the SDK's names
            def enable_device(self, serial):
                fake.calls.append(("enable_device", serial))

            def enable_stream(self, stream, width, height, fmt, fps):
                fake.calls.append(("enable_stream", stream, width, height, fmt, fps))

        class _Frame:
            def get_data(self):
                return depth_units

            def get_timestamp(self):
                return 1234.5  # ms

        class _Frames:
            def get_depth_frame(self):
                return _Frame()

        class pipeline:  # noqa: N801
            def start(self, cfg):
                fake.calls.append(("start",))
                sensor = types.SimpleNamespace(get_depth_scale=lambda: scale)
                device = types.SimpleNamespace(first_depth_sensor=lambda: sensor)
                vsp = types.SimpleNamespace(get_intrinsics=lambda: intr)
                stream = types.SimpleNamespace(as_video_stream_profile=lambda: vsp)
                return types.SimpleNamespace(get_device=lambda: device, get_stream=lambda s: stream)

            def wait_for_frames(self, timeout_ms):
                fake.calls.append(("wait_for_frames", timeout_ms))
                return _Frames()

            def stop(self):
                fake.calls.append(("stop",))

        self.config, self.pipeline = config, pipeline


class _FakeXArmAPI:
    """xarm.wrapper.XArmAPI stand-in: records calls; positions in mm and rad as the SDK returns them."""

    instances: list = []

    def __init__(self, ip):
        self.ip, self.calls, self.connected, self.error_code = ip, [], True, 0
        self.position = [400.0, 0.0, 300.0, np.pi, 0.0, 0.0]
        self.move_code = 0
        _FakeXArmAPI.instances.append(self)

    def motion_enable(self, enable=True):
        self.calls.append(("motion_enable", enable))
        return 0

    def set_mode(self, mode):
        self.calls.append(("set_mode", mode))
        return 0

    def set_state(self, state=0):
        self.calls.append(("set_state", state))
        return 0

    def get_position(self, is_radian=None):
        assert is_radian is True
        return 0, list(self.position)

    def set_position(self, x=None, y=None, z=None, roll=None, pitch=None, yaw=None, radius=None, speed=None,
                     mvacc=None, mvtime=None, relative=False, is_radian=None, wait=False, timeout=None, **kw):
        self.calls.append(("set_position", dict(x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw, speed=speed,
                                                is_radian=is_radian, wait=wait)))
        return self.move_code

    def disconnect(self):
        self.calls.append(("disconnect",))


def _extrinsics_file(tmp_path):
    from scipy.spatial.transform import Rotation

    ext = np.eye(4)
    ext[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    ext[:3, 3] = [0.0, 0.0, 0.1]
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({"camera_to_hand": ext.tolist()}))
    return p, ext


def test_realsense_points_in_the_hand_frame(tmp_path, monkeypatch):
    import sys

    from kinesoft.devices.config import CameraDeviceConfig
    from kinesoft.devices.realsense import RealSenseCamera, load_extrinsics

    depth = np.full((30, 40), 300, dtype=np.uint16)  # a wall 0.3 m away
    depth[0, 0] = 0  # no depth
    depth[1, 1] = 900  # beyond max_depth
    fake = _FakeRealSense(depth)
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    path, ext = _extrinsics_file(tmp_path)
    cfg = CameraDeviceConfig(kind="realsense", serial="123", extrinsics=path, width=40, height=30, fps=30,
                             stride=1, min_depth=0.1, max_depth=0.5)
    cam = RealSenseCamera(cfg, load_extrinsics(path))
    from kinesoft.devices import DepthCamera

    assert isinstance(cam, DepthCamera)
    assert ("enable_device", "123") in fake.calls and ("enable_stream", "depth", 40, 30, "z16", 30) in fake.calls
    pc = cam.capture()
    assert pc.points.shape == (30 * 40 - 2, 3) and pc.timestamp == pytest.approx(1.2345)
    # pixel (u, v) = (ppx, ppy) = (20, 15) is on the optical axis: camera (0, 0, 0.3) -> hand frame
    u, v = 20, 15
    k = v * 40 + u - 2  # two invalid pixels come before it in row-major order
    np.testing.assert_allclose(pc.points[k], ext[:3, :3] @ [0, 0, 0.3] + ext[:3, 3], atol=1e-9)
    # one pixel right is x = +0.3 / fx in the camera frame
    cam_pt = np.linalg.solve(ext[:3, :3], pc.points[k + 1] - ext[:3, 3])
    np.testing.assert_allclose(cam_pt, [0.3 / 400.0, 0.0, 0.3], atol=1e-9)
    np.testing.assert_allclose(pc.extrinsics, ext)
    cam.close()
    assert fake.calls[-1] == ("stop",)


def test_extrinsics_file_errors(tmp_path):
    from kinesoft.devices.config import HandConfigError
    from kinesoft.devices.realsense import load_extrinsics

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"camera_to_hand": (2 * np.eye(4)).tolist()}))
    with pytest.raises(HandConfigError, match="bad.json.*rigid"):
        load_extrinsics(bad)
    mm = tmp_path / "mm.txt"
    m = np.eye(4)
    m[:3, 3] = [100.0, 0, 240.0]  # millimetres by mistake
    np.savetxt(mm, m)
    with pytest.raises(HandConfigError, match="metres"):
        load_extrinsics(mm)
    with pytest.raises(HandConfigError, match="does not exist"):
        load_extrinsics(tmp_path / "none.json")


def test_xarm_pose_conversion_workspace_and_codes():
    from kinesoft.devices import Arm, CommandRangeError, DeviceError
    from kinesoft.devices.config import ArmDeviceConfig
    from kinesoft.devices.xarm import XArm

    arm = XArm(ArmDeviceConfig(kind="xarm", ip="10.0.0.2", speed=0.1), api_factory=_FakeXArmAPI)
    assert isinstance(arm, Arm)
    api = _FakeXArmAPI.instances[-1]
    assert api.ip == "10.0.0.2" and api.calls[:3] == [("motion_enable", True), ("set_mode", 0), ("set_state", 0)]
    pose = arm.wrist_pose()
    np.testing.assert_allclose(pose[:3, 3], [0.4, 0.0, 0.3])
    np.testing.assert_allclose(pose[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)  # roll = pi: tool down
    target = pose.copy()
    target[:3, 3] = [0.35, 0.05, 0.25]
    arm.move_to(target)
    name, kw = api.calls[-1]
    assert name == "set_position" and kw["wait"] is True and kw["is_radian"] is True
    assert (kw["x"], kw["y"], kw["z"]) == pytest.approx((350.0, 50.0, 250.0)) and kw["speed"] == pytest.approx(100)
    n = len(api.calls)
    outside = target.copy()
    outside[2, 3] = -0.1
    with pytest.raises(CommandRangeError, match="outside the workspace"):
        arm.move_to(outside)
    with pytest.raises(CommandRangeError, match="rigid"):
        arm.move_to(np.diag([1.0, 1.0, -1.0, 1.0]))
    assert len(api.calls) == n  # nothing was sent
    api.move_code = 9
    with pytest.raises(DeviceError, match="set_position returned code 9"):
        arm.move_to(target)
    arm.close()
    assert api.calls[-1] == ("disconnect",)


def test_hand_check_with_camera_and_arm(rig, tmp_path, monkeypatch):
    import sys
    import types

    _, _, toml = rig
    monkeypatch.setitem(sys.modules, "pyrealsense2", _FakeRealSense(np.full((30, 40), 300, dtype=np.uint16)))
    monkeypatch.setitem(sys.modules, "xarm", types.ModuleType("xarm"))
    monkeypatch.setitem(sys.modules, "xarm.wrapper", types.SimpleNamespace(XArmAPI=_FakeXArmAPI))
    path, _ = _extrinsics_file(tmp_path)
    text = toml.read_text() + (f'[camera]\nkind = "realsense"\nextrinsics = "{path}"\nwidth = 40\nheight = 30\n'
                               '[arm]\nkind = "xarm"\n')
    toml.write_text(text)
    rep = run_hand_check(HandCheckConfig(config=toml, read_seconds=0.2))
    parts = {p.part: p for p in rep.parts}
    assert parts["camera"].ok and "points in the hand frame" in parts["camera"].message
    assert parts["arm"].ok and "[0.4, 0.0, 0.3]" in parts["arm"].message
    assert rep.ok, rep.text()
