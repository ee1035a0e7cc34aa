"""`kinesoft hand check`: is every part of the hand there and working? A verdict per part.

    kinesoft hand check                          # the virtual MOE hand
    kinesoft hand check --config hand.toml       # a real one

Parts, in order (a part that cannot be opened fails, and the others are still checked):

1. the config file (parsed by `load_hand_config`);
2. the strain DAQ: opens, streams at about its sample rate, few dropouts and checksum errors;
3. every sensor, read for `read_seconds` s with the hand at rest: open circuit / short / NaN (the readings
   `kinesoft.sensing.check_resistance` rejects), stuck (the value never changes), noisy (relative standard
   deviation above `noise_max`), each named by finger and sensor;
4. the servo bus: every ID answers, limits written, no hardware error (named by finger and servo);
5. every servo, one at a time: moved `move_deg` degrees inside its limits and back, the present position must
   follow within `position_tolerance_deg` (on the virtual hand, which has no encoders, a `response_deg` move
   must be accepted and the finger's sensors must respond);
6. the camera (one frame with points) and the arm (a finite wrist pose; the arm is not moved).

The servos end torque off. `run_hand_check` returns a HandCheckReport; the CLI prints it and exits 1 if any part
failed.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.devices.config import HandConfig, load_hand_config
from kinesoft.devices.protocols import CommandRangeError, DeviceError
from kinesoft.sensing import check_resistance

log = logging.getLogger("kinesoft.devices.check")


@dataclass
class HandCheckConfig:
    """Check a hand part by part: find each device, read every sensor, move each servo a little and back."""

    config: Path | None = None
    """Hand config TOML (None: the virtual MOE hand)."""
    read_seconds: float = 1.0
    """How long every sensor is read at rest [s]."""
    move_deg: float = 5.0
    """How far each servo is moved and brought back [deg]."""
    position_tolerance_deg: float = 1.5
    """How close the present position must come to the goal [deg]."""
    settle_s: float = 0.5
    """How long a servo may take to reach a goal [s]."""
    noise_max: float = 0.02
    """A channel whose relative standard deviation at rest exceeds this is noisy [-]."""
    response_deg: float = 20.0
    """Virtual hand: how far each servo is moved to see its sensors respond [deg] (a few degrees can vanish in
    tendon slack, up to 1 mm = 7 deg on the 8 mm pulley)."""
    response_z: float = 6.0
    """Virtual hand: a servo move must change a sensor's mean strain by this many standard errors [-]."""
    json_out: Path | None = None
    """Also write the report as JSON here."""


@dataclass
class PartResult:
    """One verdict: part (e.g. "sensor finger 1 sensor 2", "servo finger 0 servo 1"), ok, message."""

    part: str
    ok: bool
    message: str


@dataclass
class HandCheckReport:
    """All verdicts; ok when every part passed."""

    parts: list[PartResult] = field(default_factory=list)
    config: str = "virtual MOE hand"
    progress: Any = field(default=None, repr=False, compare=False)  # a tqdm bar, advanced per verdict

    @property
    def ok(self) -> bool:
        return bool(self.parts) and all(p.ok for p in self.parts)

    def add(self, part: str, ok: bool, message: str) -> PartResult:
        r = PartResult(part, bool(ok), message)
        self.parts.append(r)
        (log.info if ok else log.error)("%s: %s: %s", part, "ok" if ok else "FAIL", message)
        if self.progress is not None:
            self.progress.set_postfix_str(f"{part}: {'ok' if ok else 'FAIL'}", refresh=False)
            self.progress.update(1)
        return r

    def failed(self) -> list[PartResult]:
        return [p for p in self.parts if not p.ok]

    def text(self) -> str:
        width = max(len(p.part) for p in self.parts) if self.parts else 4
        lines = [f"hand check: {self.config}"]
        lines += [f"  {'ok  ' if p.ok else 'FAIL'}  {p.part:<{width}}  {p.message}" for p in self.parts]
        n_bad = len(self.failed())
        lines.append(f"verdict: {'PASS' if self.ok else f'FAIL ({n_bad} part(s))'}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"format": "kinesoft-hand-check", "format_version": 1, "config": self.config, "ok": self.ok,
                "parts": [asdict(p) for p in self.parts]}


# ---------------------------------------------------------------------------------------------------------------


def check_sensors(report: HandCheckReport, resistance: np.ndarray, cfg: HandCheckConfig,
                  open_circuit_ohm: float) -> None:
    """Verdict per sensor from a rest recording resistance [K, F, S] ohm."""
    r = np.asarray(resistance, dtype=np.float64)
    k, f_count, s_count = r.shape
    fr = check_resistance(r, open_circuit_ohm=open_circuit_ohm)
    for f in range(f_count):
        for s in range(s_count):
            name = f"sensor finger {f} sensor {s}"
            bad = fr.bad[:, f, s]
            if bad.any():
                kinds = sorted({x.kind.value for x in fr.faults if x.finger == f and x.sensor == s})
                report.add(name, False, f"{', '.join(kinds)} in {int(bad.sum())}/{k} samples "
                                        f"(R = {_fmt_ohm(r[np.argmax(bad), f, s])})")
                continue
            x = r[:, f, s]
            med = float(np.median(x))
            if k >= 10 and float(np.ptp(x)) == 0.0:
                report.add(name, False, f"stuck: the same reading {_fmt_ohm(med)} in all {k} samples")
                continue
            rel = float(np.std(x) / med)
            if rel > cfg.noise_max:
                report.add(name, False, f"noisy: {100 * rel:.2f} % relative std at rest "
                                        f"(limit {100 * cfg.noise_max:.2f} %), median {_fmt_ohm(med)}")
                continue
            report.add(name, True, f"{_fmt_ohm(med)}, {100 * rel:.3f} % noise")


def _fmt_ohm(v: float) -> str:
    if not math.isfinite(v):
        return f"{v} ohm"
    return f"{v / 1e3:.2f} kohm" if abs(v) >= 1e3 else f"{v:.1f} ohm"


def _move_targets(start: np.ndarray, limits, f: int, j: int, step: float) -> np.ndarray | None:
    """start [F, J] with servo (f, j) moved by +step, or -step if that leaves the limits; None if neither fits."""
    for sgn in (1.0, -1.0):
        t = start.copy()
        t[f, j] += sgn * step
        if limits.low[f, j] <= t[f, j] <= limits.high[f, j]:
            return t
    return None


def _wait_position(hand, target: np.ndarray, f: int, j: int, tol: float, timeout: float):
    """Poll servo (f, j) until it is well inside the tolerance (tol / 4: settled, not just passing through) or
    timeout s passed and at least 5 readings were taken (a host that stalled past the deadline must still see
    the servo move); returns (|position error| rad, the last ServoState)."""
    deadline = time.monotonic() + timeout
    reads = 0
    while True:
        st = hand.servo_state()
        reads += 1
        err = abs(float(st.position[f, j] - target[f, j]))
        if err <= tol / 4 or (time.monotonic() >= deadline and reads >= 5):
            return err, st
        time.sleep(0.01)


def check_servos_real(report: HandCheckReport, hand, cfg: HandCheckConfig) -> None:
    """Each servo moved a little and back, present position must follow (a DynamixelHand)."""
    limits = hand.servo_limits
    step = math.radians(cfg.move_deg)
    tol = math.radians(cfg.position_tolerance_deg)
    start = np.clip(hand.servo_state().position, limits.low, limits.high)
    hand.command_servos(start)  # hold where the fingers are: torque on without a jump
    f_count, j_count = start.shape
    for f in range(f_count):
        for j in range(j_count):
            name = f"servo finger {f} servo {j}"
            target = _move_targets(start, limits, f, j, step)
            if target is None:
                report.add(name, False, f"limits [{limits.low[f, j]:.3f}, {limits.high[f, j]:.3f}] rad leave no "
                                        f"room for a {cfg.move_deg} deg move")
                continue
            try:
                hand.command_servos(target)
                err_out, st = _wait_position(hand, target, f, j, tol, cfg.settle_s)
                current = float(st.current[f, j])
                hand.command_servos(start)
                err_back, st = _wait_position(hand, start, f, j, tol, cfg.settle_s)
            except DeviceError as e:
                report.add(name, False, str(e))
                continue
            faults = [x for x in st.faults(hand.servo_ids) if x.finger == f and x.servo == j]
            moved = f"{math.degrees(target[f, j] - start[f, j]):+.1f} deg and back"
            if faults:
                report.add(name, False, f"{moved}: {faults[0]}")
            elif err_out > tol or err_back > tol:
                report.add(name, False, f"{moved}: present position did not follow (error "
                                        f"{math.degrees(err_out):.2f} / {math.degrees(err_back):.2f} deg, limit "
                                        f"{cfg.position_tolerance_deg} deg): tendon jammed, horn loose or overload")
            else:
                report.add(name, True, f"{moved}: error {math.degrees(err_out):.2f} / {math.degrees(err_back):.2f}"
                                       f" deg, current {1e3 * current:.0f} mA")


def check_servos_virtual(report: HandCheckReport, hand, cfg: HandCheckConfig) -> None:
    """Virtual hand (no encoders): each command must be accepted and the finger's sensors must respond: the mean
    of 0.1 s of readings after the move differs from the one before by more than `response_z` standard errors
    on at least one of the finger's sensors."""
    limits = hand.servo_limits
    step = math.radians(cfg.response_deg)
    start = np.clip(np.zeros(limits.low.shape), limits.low, limits.high)
    hand.command_servos(start)
    hand.step(cfg.settle_s)
    r_start = _read_rest_virtual(hand, 0.1)  # [K, F, S] ohm
    for f in range(start.shape[0]):
        for j in range(start.shape[1]):
            name = f"servo finger {f} servo {j}"
            target = _move_targets(start, limits, f, j, step)
            if target is None:
                report.add(name, False, f"limits leave no room for a {cfg.response_deg} deg move")
                continue
            try:
                hand.command_servos(target)
                hand.step(cfg.settle_s)
                r_moved = _read_rest_virtual(hand, 0.1)
                hand.command_servos(start)
                hand.step(cfg.settle_s)
            except (DeviceError, CommandRangeError) as e:
                report.add(name, False, str(e))
                continue
            z, change = _response(r_start[:, f], r_moved[:, f])
            moved = f"{math.degrees(target[f, j] - start[f, j]):+.1f} deg and back"
            if z < cfg.response_z:
                report.add(name, False, f"{moved}: finger {f}'s sensors did not respond (largest change "
                                        f"{change:.2e} strain, {z:.1f} standard errors < {cfg.response_z})")
            else:
                report.add(name, True, f"{moved}: command accepted, finger {f} strain changed by up to "
                                       f"{change:.2e} ({z:.0f} standard errors; no position feedback on the "
                                       "virtual hand)")


def _response(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """Largest per-sensor change of mean raw strain between two recordings [K, S] ohm: (in standard errors,
    in strain)."""
    ref = np.median(before, axis=0)
    e0, e1 = np.sqrt(before / ref) - 1.0, np.sqrt(after / ref) - 1.0
    diff = np.abs(e1.mean(axis=0) - e0.mean(axis=0))
    sem = np.sqrt(e0.var(axis=0) / len(e0) + e1.var(axis=0) / len(e1)) + 1e-12
    k = int(np.argmax(diff / sem))
    return float(diff[k] / sem[k]), float(diff[k])


def _read_rest_virtual(hand, seconds: float) -> np.ndarray:
    n = max(2, int(round(seconds * hand.daq_rate)))
    out = []
    for _ in range(n):
        hand.step(1.0 / hand.daq_rate)
        out.append(hand.read_resistance()[0])
    return np.stack(out)


def check_daq(report: HandCheckReport, daq, cfg: HandCheckConfig, hand_cfg: HandConfig) -> np.ndarray | None:
    """Stream health; returns the rest recording [K, F, S] ohm (None when nothing came)."""
    try:
        daq.read_resistance(timeout=max(0.5, cfg.read_seconds))
    except DeviceError as e:
        report.add("daq", False, str(e))
        return None
    before = daq.stats()
    time.sleep(cfg.read_seconds)
    t, r = daq.recent(cfg.read_seconds)
    st = daq.stats()
    frames = st.frames - before.frames
    dropouts = st.dropouts - before.dropouts
    crc = st.checksum_errors - before.checksum_errors
    expected = hand_cfg.daq.sample_rate
    rate = frames / cfg.read_seconds
    msg = (f"{hand_cfg.daq.port}: {rate:.0f} Hz (expected {expected:.0f}), {dropouts} dropouts, {crc} checksum "
           f"errors, {st.garbage - before.garbage} garbage, {st.disconnects - before.disconnects} disconnects")
    lost = dropouts / max(1, frames + dropouts)
    ok = rate >= 0.5 * expected and lost <= 0.05 and st.disconnects == before.disconnects
    report.add("daq", ok, msg)
    return r if len(r) else None


def run_hand_check(cfg: HandCheckConfig) -> HandCheckReport:
    """Check every part of the hand named by cfg.config (virtual without one); see the module docstring."""
    from tqdm import tqdm

    hand_cfg = load_hand_config(cfg.config)
    report = HandCheckReport(config=str(cfg.config) if cfg.config is not None else "virtual MOE hand")
    f_count, s_count = np.asarray(hand_cfg.daq.channels).shape
    n_parts = 3 + f_count * s_count + int(np.asarray(hand_cfg.servos.ids).size) + 2  # config, daq, bus, ..., cam, arm
    report.progress = tqdm(total=n_parts, desc="hand check", unit="part", disable=None, leave=False)
    report.add("config", True, "virtual MOE hand" if hand_cfg.virtual else
               f"servos on {hand_cfg.servos.port}, DAQ on {hand_cfg.daq.port} ({hand_cfg.daq.mode}), camera "
               f"{hand_cfg.camera.kind}, arm {hand_cfg.arm.kind}")
    try:
        if hand_cfg.virtual:
            _check_virtual(report, cfg, hand_cfg)
        else:
            _check_real(report, cfg, hand_cfg)
    finally:
        report.progress.close()
        report.progress = None
        if cfg.json_out is not None:
            from kinesoft.io import write_atomic

            write_atomic(cfg.json_out, json.dumps(report.to_dict(), indent=2) + "\n")
    return report


def _check_virtual(report: HandCheckReport, cfg: HandCheckConfig, hand_cfg: HandConfig) -> None:
    from kinesoft.devices.real import open_devices

    with open_devices(hand_cfg) as dev:
        report.add("daq", True, f"virtual DAQ at {dev.hand.daq_rate:.0f} Hz")
        check_sensors(report, _read_rest_virtual(dev.hand, cfg.read_seconds), cfg, hand_cfg.limits.open_circuit_ohm)
        check_servos_virtual(report, dev.hand, cfg)
        _check_camera_arm(report, dev.camera, dev.arm)


def _check_real(report: HandCheckReport, cfg: HandCheckConfig, hand_cfg: HandConfig) -> None:
    # Parts are opened one by one (not through open_devices) so that a dead part fails alone, and without the
    # watchdog: a broken sensor must be named here, not stop the servo test.
    from kinesoft.devices.real import safe_stop

    opened: list[Any] = []
    try:
        daq = None
        try:
            from kinesoft.devices.daq import SerialStrainDAQ

            daq = SerialStrainDAQ(hand_cfg.daq, open_circuit_ohm=hand_cfg.limits.open_circuit_ohm)
            opened.append(daq)
        except (DeviceError, ImportError, OSError) as e:
            report.add("daq", False, str(e))
        if daq is not None:
            rest = check_daq(report, daq, cfg, hand_cfg)
            if rest is not None:
                check_sensors(report, rest, cfg, hand_cfg.limits.open_circuit_ohm)
            else:
                report.add("sensors", False, "no samples to check")
        hand = None
        try:
            from kinesoft.devices.dynamixel import DynamixelHand

            hand = DynamixelHand(hand_cfg.servos, hand_cfg.limits.servo_limits(), daq=None)
            opened.append(hand)
            ids = ", ".join(str(i) for i in hand.servo_ids.ravel())
            report.add("servo bus", True, f"{hand_cfg.servos.port}: IDs {ids} answer, position and current limits "
                                          "written, no hardware error")
        except (DeviceError, ImportError, OSError, ValueError) as e:
            report.add("servo bus", False, str(e))
        if hand is not None:
            try:
                check_servos_real(report, hand, cfg)
            finally:
                try:
                    safe_stop(hand, hand_cfg.limits.hold_time)
                except DeviceError as e:
                    report.add("servo bus", False, f"torque off failed: {e}")
        camera = arm = None
        if hand_cfg.camera.kind == "realsense":
            try:
                from kinesoft.devices.realsense import RealSenseCamera, load_extrinsics

                camera = RealSenseCamera(hand_cfg.camera, load_extrinsics(hand_cfg.extrinsics_path()))
                opened.append(camera)
            except (DeviceError, ImportError, OSError, ValueError) as e:
                report.add("camera", False, str(e))
        if hand_cfg.arm.kind == "xarm":
            try:
                from kinesoft.devices.xarm import XArm

                arm = XArm(hand_cfg.arm)
                opened.append(arm)
            except (DeviceError, ImportError, OSError) as e:
                report.add("arm", False, str(e))
        _check_camera_arm(report, camera, arm)
    finally:
        for dev in reversed(opened):
            try:
                dev.close()
            except Exception as e:  # noqa: BLE001 - closing the rest matters more
                log.error("closing %r failed: %s", dev, e)


def _check_camera_arm(report: HandCheckReport, camera, arm) -> None:
    if camera is not None:
        try:
            pc = camera.capture()
            n = len(pc.points)
            finite = bool(np.all(np.isfinite(pc.points)))
            report.add("camera", n > 0 and finite, f"{n} points in the hand frame" + ("" if finite else ", non-finite"))
        except (DeviceError, RuntimeError) as e:
            report.add("camera", False, str(e))
    if arm is not None:
        try:
            pose = arm.wrist_pose()
            ok = pose.shape == (4, 4) and bool(np.all(np.isfinite(pose)))
            report.add("arm", ok, f"wrist at {np.round(pose[:3, 3], 4).tolist()} m (not moved by the check)")
        except (DeviceError, RuntimeError) as e:
            report.add("arm", False, str(e))
