"""The MOE hand's servos: Dynamixel X-series over Protocol 2.0 through `dynamixel_sdk` (`DynamixelHand`).

    hand = DynamixelHand(cfg.servos, cfg.limits.servo_limits(), daq=SerialStrainDAQ(cfg.daq))
    hand.command_servos(angles)          # [F, J] rad, checked against ServoLimits before anything is sent
    hand.servo_state()                   # ServoState: present position [F, J] rad, current [F, J] A, errors
    hand.release_servos()                # torque off (kinesthetic teaching)

Angles: theta [rad] = direction * (ticks - zero_offset_ticks) * 2 pi / 4096. At start the driver checks that
every ID answers, turns torque off (EEPROM is writable only then), selects the operating mode, and writes the
software limits into each servo's own Min/Max Position Limit and the configured Current Limit, then reads them
back. In position control (`servos.mode = "position"`, Operating Mode 3) a servo then refuses on its own what
`ServoLimits` refuses; in current-based position control ("current_position", mode 5) the servo caps its
current at Goal Current = current_limit instead and ignores the position limits (the X-series e-Manual: they
apply to position control only), so the software check is the only range guard. Torque goes on at the first
command (the goal is first set to where the servo is, so it does not jump).

Bus traffic: one GroupSyncWrite of Goal Position per command; GroupSyncRead of Present Current + Velocity +
Position (one contiguous block, addresses 126-135) and of Hardware Error Status (70). A lock serialises the bus
between the caller and the watchdog thread. Only this class talks to the SDK (imported lazily: `import
kinesoft.devices` works without the hardware extra).
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinesoft.devices.config import TICK_MAX, TICKS_PER_TURN, HandConfigError, ServosConfig
from kinesoft.devices.protocols import DeviceError, ServoLimits

log = logging.getLogger("kinesoft.devices.dynamixel")

# X-series control table (XM430 / XC330 / XL430 e-Manual, Protocol 2.0). EEPROM: addresses < 64.
ADDR_MODEL_NUMBER = 0  # 2 bytes, read-only
ADDR_ID = 7  # 1
ADDR_BAUD_RATE = 8  # 1
ADDR_OPERATING_MODE = 11  # 1 (3 = position control)
ADDR_CURRENT_LIMIT = 38  # 2, units CURRENT_UNIT_A
ADDR_MAX_POSITION_LIMIT = 48  # 4, ticks
ADDR_MIN_POSITION_LIMIT = 52  # 4, ticks
ADDR_SHUTDOWN = 63  # 1, which hardware errors turn torque off
EEPROM_END = 64
# RAM
ADDR_TORQUE_ENABLE = 64  # 1
ADDR_HARDWARE_ERROR_STATUS = 70  # 1, read-only
ADDR_GOAL_CURRENT = 102  # 2, units CURRENT_UNIT_A (used in current-based position control)
ADDR_GOAL_POSITION = 116  # 4, ticks
ADDR_MOVING = 122  # 1, read-only
ADDR_PRESENT_CURRENT = 126  # 2, signed, units CURRENT_UNIT_A
ADDR_PRESENT_VELOCITY = 128  # 4, signed, units VELOCITY_UNIT_RAD_S
ADDR_PRESENT_POSITION = 132  # 4, signed, ticks
OPERATING_MODE_POSITION = 3  # Min/Max Position Limit enforced by the servo
OPERATING_MODE_CURRENT_POSITION = 5  # current-based position control: Goal Current caps the torque

CURRENT_UNIT_A = 2.69e-3  # A per Current Limit / Present Current unit (XM430)
VELOCITY_UNIT_RAD_S = 0.229 * 2 * math.pi / 60  # rad/s per Present Velocity unit (0.229 rev/min)
RAD_PER_TICK = 2 * math.pi / TICKS_PER_TURN

# Hardware Error Status bits.
HW_ERROR_INPUT_VOLTAGE = 0x01
HW_ERROR_OVERHEATING = 0x04
HW_ERROR_MOTOR_ENCODER = 0x08
HW_ERROR_ELECTRICAL_SHOCK = 0x10
HW_ERROR_OVERLOAD = 0x20
HW_ERROR_NAMES = {HW_ERROR_INPUT_VOLTAGE: "input voltage", HW_ERROR_OVERHEATING: "overheating",
                  HW_ERROR_MOTOR_ENCODER: "motor encoder", HW_ERROR_ELECTRICAL_SHOCK: "electrical shock",
                  HW_ERROR_OVERLOAD: "overload"}

_STATE_BLOCK = (ADDR_PRESENT_CURRENT, ADDR_PRESENT_POSITION + 4 - ADDR_PRESENT_CURRENT)  # start, length (10)


def hardware_error_names(bits: int) -> list[str]:
    """Named Hardware Error Status bits, e.g. 0x24 -> ['overheating', 'overload']."""
    names = [name for bit, name in HW_ERROR_NAMES.items() if bits & bit]
    unknown = bits & ~sum(HW_ERROR_NAMES)
    return names + ([f"unknown bits 0x{unknown:02x}"] if unknown else [])


@dataclass(frozen=True)
class ServoFault:
    """A servo reporting a hardware error: finger, servo index in the finger, Dynamixel ID, raw bits."""

    finger: int
    servo: int
    dxl_id: int
    bits: int

    def __str__(self) -> str:
        return (f"finger {self.finger} servo {self.servo} (ID {self.dxl_id}): hardware error "
                f"{', '.join(hardware_error_names(self.bits))} (0x{self.bits:02x})")


@dataclass(frozen=True)
class ServoState:
    """One sync read of every servo: position [F, J] rad, velocity [F, J] rad/s, current [F, J] A (signed),
    hardware_error [F, J] int (Hardware Error Status bits), torque [F, J] bool (as last commanded)."""

    position: np.ndarray
    velocity: np.ndarray
    current: np.ndarray
    hardware_error: np.ndarray
    torque: np.ndarray

    def faults(self, ids: np.ndarray) -> list[ServoFault]:
        return [ServoFault(int(f), int(j), int(ids[f, j]), int(self.hardware_error[f, j]))
                for f, j in np.argwhere(self.hardware_error != 0)]


def _port_handler(sdk, port: str, latency_ms: float):
    """The SDK's PortHandler, waiting for status packets with this bus's latency timer instead of the SDK's
    module-wide 16 ms (same formula: transfer time + 2 x latency + 2 ms)."""

    class PortHandler(sdk.PortHandler):
        def setPacketTimeout(self, packet_length):  # noqa: N802 - the SDK's name
            self.packet_start_time = self.getCurrentTime()
            self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * latency_ms + 2.0

    return PortHandler(port)


def _sdk():
    try:
        import dynamixel_sdk
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the Dynamixel driver needs dynamixel-sdk: pip install 'kinesoft[hardware]'") from e
    return dynamixel_sdk


class DynamixelHand:
    """The MOE hand's servos (and, through `daq`, its strain sensors): implements `kinesoft.devices.Hand`.

    servos: bus, IDs, offsets, directions, current limit. limits: ServoLimits [F, J] rad (the config's
    `limits.servo_limits()`). daq: anything with read_resistance() -> ([F, S] ohm, t), n_fingers, n_sensors and
    close() (SerialStrainDAQ); None for a servo-only bus (read_resistance then raises DeviceError).
    """

    def __init__(self, servos: ServosConfig, limits: ServoLimits, daq: Any = None):
        sdk = _sdk()
        self.config = servos
        self._limits = ServoLimits(low=np.array(limits.low, dtype=np.float64),
                                   high=np.array(limits.high, dtype=np.float64))
        self._ids = np.asarray(servos.ids, dtype=np.int64)  # [F, J]
        self._offset = np.asarray(servos.zero_offset_ticks, dtype=np.float64)
        self._dir = np.asarray(servos.direction, dtype=np.float64)
        if self._ids.shape != self._limits.low.shape:
            raise HandConfigError(f"servos.ids is {list(self._ids.shape)} but the limits are "
                                  f"{list(self._limits.low.shape)} [F, J]")
        self._tick_lo, self._tick_hi = self._tick_limits()
        self._daq = daq
        self._lock = threading.RLock()
        self._torque = np.zeros(self._ids.shape, dtype=bool)
        self._goal: np.ndarray | None = None  # last goal sent, [F, J] ticks
        self._closed = False
        self.trip_reason: str | None = None
        """Why the servos were shut down by `emergency_stop` (the watchdog), None while all is well."""
        self._sdk = sdk
        self._port = _port_handler(sdk, servos.port, servos.latency_timer_ms)
        try:
            opened = self._port.openPort()
        except Exception as e:  # pyserial raises SerialException / OSError for a missing device
            raise DeviceError(f"cannot open the servo bus {servos.port!r}: {e}") from e
        if not opened or not self._port.setBaudRate(servos.baudrate):
            raise DeviceError(f"cannot open the servo bus {servos.port!r} at {servos.baudrate} bit/s")
        self._ph = sdk.PacketHandler(2.0)
        try:
            self._setup()
        except BaseException:
            self._port.closePort()
            raise

    # -- conversions --------------------------------------------------------------------------------------------
    def angles_to_ticks(self, angles: np.ndarray) -> np.ndarray:
        """[F, J] rad -> [F, J] ticks (float; rounded when sent)."""
        return self._offset + self._dir * np.asarray(angles, dtype=np.float64) / RAD_PER_TICK

    def ticks_to_angles(self, ticks: np.ndarray) -> np.ndarray:
        """[F, J] ticks -> [F, J] rad."""
        return self._dir * (np.asarray(ticks, dtype=np.float64) - self._offset) * RAD_PER_TICK

    def _tick_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-servo Min/Max Position Limit in ticks: the software range, rounded inward (a servo never accepts
        an angle the software refuses), checked to fit one turn (0 .. 4095)."""
        a = self.angles_to_ticks(self._limits.low)
        b = self.angles_to_ticks(self._limits.high)
        lo = np.ceil(np.minimum(a, b) - 1e-9).astype(np.int64)
        hi = np.floor(np.maximum(a, b) + 1e-9).astype(np.int64)
        bad = np.argwhere((lo < 0) | (hi > TICK_MAX))
        if len(bad):
            f, j = (int(i) for i in bad[0])
            raise HandConfigError(
                f"finger {f} servo {j}: zero_offset_ticks {int(self._offset[f, j])} with limits "
                f"[{self._limits.low[f, j]:.4g}, {self._limits.high[f, j]:.4g}] rad needs ticks "
                f"{lo[f, j]}..{hi[f, j]}, outside one turn 0..{TICK_MAX}; re-centre the horn or the offset")
        return lo, hi

    # -- bus helpers --------------------------------------------------------------------------------------------
    def _name(self, f: int, j: int) -> str:
        return f"finger {f} servo {j} (ID {int(self._ids[f, j])})"

    def _servos(self):
        for f in range(self._ids.shape[0]):
            for j in range(self._ids.shape[1]):
                yield f, j, int(self._ids[f, j])

    def _retry(self, what: str, fn, code=lambda out: out):
        """out = fn() until code(out) is COMM_SUCCESS, at most 1 + retries tries (a lost or corrupt packet is
        retried; the servo's own refusal, in the status packet's error byte, is not)."""
        last = None
        for _ in range(1 + self.config.retries):
            out = fn()
            last = code(out)
            if last == self._sdk.COMM_SUCCESS:
                return out
        raise DeviceError(f"{what}: {self._ph.getTxRxResult(last)} on {self.config.port!r}")

    def _write(self, f: int, j: int, addr: int, size: int, value: int) -> None:
        dxl_id = int(self._ids[f, j])
        fn = {1: self._ph.write1ByteTxRx, 2: self._ph.write2ByteTxRx, 4: self._ph.write4ByteTxRx}[size]
        with self._lock:  # the SDK returns (comm result, packet error)
            _, err = self._retry(f"write address {addr} of {self._name(f, j)}",
                                 lambda: fn(self._port, dxl_id, addr, value), code=lambda out: out[0])
        if err & 0x7F:  # bit 7 is the hardware-error alert, reported separately
            raise DeviceError(f"{self._name(f, j)} refused writing {value} to address {addr}: "
                              f"{self._ph.getRxPacketError(err)}")

    def _read(self, f: int, j: int, addr: int, size: int) -> int:
        dxl_id = int(self._ids[f, j])
        fn = {1: self._ph.read1ByteTxRx, 2: self._ph.read2ByteTxRx, 4: self._ph.read4ByteTxRx}[size]
        with self._lock:  # the SDK returns (value, comm result, packet error)
            value, _, err = self._retry(f"read address {addr} of {self._name(f, j)}",
                                        lambda: fn(self._port, dxl_id, addr), code=lambda out: out[1])
        if err & 0x7F:
            raise DeviceError(f"{self._name(f, j)} refused reading address {addr}: {self._ph.getRxPacketError(err)}")
        return int(value)

    def _setup(self) -> None:
        missing = []
        for f, j, dxl_id in self._servos():
            with self._lock:
                model = None
                for _ in range(1 + self.config.retries):
                    model, code, _err = self._ph.ping(self._port, dxl_id)
                    if code == self._sdk.COMM_SUCCESS:
                        break
                else:
                    missing.append(self._name(f, j))
                    continue
            log.info("found %s: model %s", self._name(f, j), model)
        if missing:
            raise DeviceError(f"no answer on {self.config.port!r} from {', '.join(missing)}: check power, wiring, "
                              f"baud rate ({self.config.baudrate}) and IDs")
        current_units = int(self.config.current_limit / CURRENT_UNIT_A)
        mode = OPERATING_MODE_POSITION if self.config.mode == "position" else OPERATING_MODE_CURRENT_POSITION
        for f, j, _ in self._servos():
            self._write(f, j, ADDR_TORQUE_ENABLE, 1, 0)  # EEPROM below is writable only with torque off
            self._write(f, j, ADDR_OPERATING_MODE, 1, mode)
            self._write(f, j, ADDR_MIN_POSITION_LIMIT, 4, int(self._tick_lo[f, j]))
            self._write(f, j, ADDR_MAX_POSITION_LIMIT, 4, int(self._tick_hi[f, j]))
            self._write(f, j, ADDR_CURRENT_LIMIT, 2, current_units)
            got = (self._read(f, j, ADDR_MIN_POSITION_LIMIT, 4), self._read(f, j, ADDR_MAX_POSITION_LIMIT, 4),
                   self._read(f, j, ADDR_CURRENT_LIMIT, 2))
            want = (int(self._tick_lo[f, j]), int(self._tick_hi[f, j]), current_units)
            if got != want:
                raise DeviceError(f"{self._name(f, j)} did not keep its limits: read back (min, max, current) = "
                                  f"{got}, wrote {want}")
            if mode == OPERATING_MODE_CURRENT_POSITION:
                self._write(f, j, ADDR_GOAL_CURRENT, 2, current_units)
        faults = self.hardware_errors()
        if faults:
            raise DeviceError("servo hardware error at start: " + "; ".join(str(x) for x in faults)
                              + " (power-cycle the servo or reboot it, and find the cause first)")

    def _sync_read(self, addr: int, size: int) -> dict[int, Any]:
        sdk = self._sdk
        with self._lock:
            group = sdk.GroupSyncRead(self._port, self._ph, addr, size)
            for _, _, dxl_id in self._servos():
                group.addParam(dxl_id)
            self._retry(f"sync read of address {addr} (+{size} bytes)", group.txRxPacket)
            return {dxl_id: group for _, _, dxl_id in self._servos()}

    # -- Hand protocol ------------------------------------------------------------------------------------------
    @property
    def n_fingers(self) -> int:
        """F."""
        return int(self._ids.shape[0])

    @property
    def n_sensors(self) -> int:
        """S, sensors per finger (from the DAQ's channel map)."""
        if self._daq is None:
            raise DeviceError("this DynamixelHand has no strain DAQ")
        return int(self._daq.n_sensors)

    @property
    def servo_limits(self) -> ServoLimits:
        """low/high [F, J] rad (the same range is in each servo's Min/Max Position Limit)."""
        return ServoLimits(low=self._limits.low.copy(), high=self._limits.high.copy())

    @property
    def daq(self) -> Any:
        """The strain DAQ behind read_resistance (None without one)."""
        return self._daq

    @property
    def servo_ids(self) -> np.ndarray:
        """[F, J] Dynamixel IDs."""
        return self._ids.copy()

    def read_resistance(self) -> tuple[np.ndarray, float]:
        """The DAQ's latest sample: (resistance [F, S] ohm, host time s)."""
        self._check_open()
        if self._daq is None:
            raise DeviceError("this DynamixelHand has no strain DAQ")
        return self._daq.read_resistance()

    def command_servos(self, angles: np.ndarray) -> None:
        """Goal positions for every servo, angles [F, J] rad, in one sync write. Raises CommandRangeError
        (nothing sent) outside `servo_limits`, DeviceError after a watchdog trip or on a bus failure."""
        self._check_open()
        a = self._limits.check(angles)  # before anything reaches the bus
        # Rounding may land one tick outside the inward-rounded servo limits; stay inside them.
        ticks = np.clip(np.rint(self.angles_to_ticks(a)), self._tick_lo, self._tick_hi).astype(np.int64)
        with self._lock:  # checked under the bus lock, so a command cannot slip in behind a watchdog trip
            if self.trip_reason is not None:
                raise DeviceError(f"servos are shut down: {self.trip_reason}; re-open the hand to continue")
            if not self._torque.all():
                self._torque_on()
            self._sync_write_goal(ticks)

    def release_servos(self) -> None:
        """Torque off on every servo (tendons slack; a person can move the fingers)."""
        if self._closed:
            return
        errors = []
        with self._lock:
            for f, j, _ in self._servos():
                try:
                    self._write(f, j, ADDR_TORQUE_ENABLE, 1, 0)
                    self._torque[f, j] = False
                except DeviceError as e:
                    errors.append(str(e))
            if errors:  # one broadcast as a last resort: no status comes back, but every servo hears it
                group = self._sdk.GroupSyncWrite(self._port, self._ph, ADDR_TORQUE_ENABLE, 1)
                for _, _, dxl_id in self._servos():
                    group.addParam(dxl_id, [0])
                group.txPacket()
                raise DeviceError("torque off not confirmed by: " + "; ".join(errors) + " (sent a broadcast)")

    def close(self) -> None:
        """Torque off, close the bus and the DAQ. Later calls raise DeviceError."""
        if self._closed:
            return
        try:
            self.release_servos()
        finally:
            self._closed = True
            self._port.closePort()
            if self._daq is not None:
                self._daq.close()

    # -- extras (optional beyond the Hand protocol) -------------------------------------------------------------
    def servo_state(self) -> ServoState:
        """Present position [F, J] rad, velocity rad/s, current A, hardware error bits, torque (one sync read
        each for the state block and the error status)."""
        self._check_open()
        f_count, j_count = self._ids.shape
        pos = np.zeros((f_count, j_count))
        vel, cur = np.zeros_like(pos), np.zeros_like(pos)
        with self._lock:
            g = self._sync_read(*_STATE_BLOCK)
            for f, j, dxl_id in self._servos():
                grp = g[dxl_id]
                pos[f, j] = _signed(grp.getData(dxl_id, ADDR_PRESENT_POSITION, 4), 32)
                vel[f, j] = _signed(grp.getData(dxl_id, ADDR_PRESENT_VELOCITY, 4), 32) * VELOCITY_UNIT_RAD_S
                cur[f, j] = _signed(grp.getData(dxl_id, ADDR_PRESENT_CURRENT, 2), 16) * CURRENT_UNIT_A
            err = self._hardware_error_bits()
            torque = self._torque.copy()
        return ServoState(position=self.ticks_to_angles(pos), velocity=self._dir * vel, current=self._dir * cur,
                          hardware_error=err, torque=torque)

    def hardware_errors(self) -> list[ServoFault]:
        """Servos reporting a hardware error (Hardware Error Status != 0), by finger and servo."""
        self._check_open()
        return ServoState(position=np.zeros(self._ids.shape), velocity=np.zeros(self._ids.shape),
                          current=np.zeros(self._ids.shape), hardware_error=self._hardware_error_bits(),
                          torque=self._torque.copy()).faults(self._ids)

    def hold(self) -> None:
        """Goal = present position on every servo with torque on (stop where they are)."""
        self._check_open()
        with self._lock:
            if not self._torque.any():
                return
            try:
                g = self._sync_read(ADDR_PRESENT_POSITION, 4)
                ticks = np.array([[_signed(g[i].getData(i, ADDR_PRESENT_POSITION, 4), 32) for i in row]
                                  for row in self._ids.tolist()], dtype=np.int64)
            except DeviceError as e:
                log.error("hold: cannot read present positions (%s); holding the last goal", e)
                return
            self._sync_write_goal(np.clip(ticks, self._tick_lo, self._tick_hi))

    def emergency_stop(self, reason: str, hold_time: float = 0.2) -> None:
        """Hold, wait hold_time s, torque off, and refuse further commands with `reason` (the watchdog's)."""
        import time

        with self._lock:
            if self.trip_reason is None:
                self.trip_reason = reason
            log.error("servo emergency stop: %s", reason)
            try:
                self.hold()
            except DeviceError as e:
                log.error("hold failed: %s", e)
        if hold_time > 0:
            time.sleep(hold_time)
        self.release_servos()

    # -- internals ----------------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise DeviceError("DynamixelHand is closed")

    def _hardware_error_bits(self) -> np.ndarray:
        with self._lock:
            g = self._sync_read(ADDR_HARDWARE_ERROR_STATUS, 1)
            return np.array([[g[i].getData(i, ADDR_HARDWARE_ERROR_STATUS, 1) for i in row]
                             for row in self._ids.tolist()], dtype=np.int64)

    def _torque_on(self) -> None:
        """Goal := present position, then torque on (so enabling never makes a finger jump)."""
        g = self._sync_read(ADDR_PRESENT_POSITION, 4)
        present = np.array([[_signed(g[i].getData(i, ADDR_PRESENT_POSITION, 4), 32) for i in row]
                            for row in self._ids.tolist()], dtype=np.int64)
        self._sync_write_goal(np.clip(present, self._tick_lo, self._tick_hi))
        for f, j, _ in self._servos():
            self._write(f, j, ADDR_TORQUE_ENABLE, 1, 1)
            self._torque[f, j] = True

    def _sync_write_goal(self, ticks: np.ndarray) -> None:
        # Last line of defence: whatever the caller did, a goal outside the servo's own limits is a bug here.
        if np.any(ticks < self._tick_lo) or np.any(ticks > self._tick_hi):
            raise AssertionError(f"goal ticks {ticks.tolist()} outside {self._tick_lo.tolist()}.."
                                 f"{self._tick_hi.tolist()}")
        group = self._sdk.GroupSyncWrite(self._port, self._ph, ADDR_GOAL_POSITION, 4)
        for f, j, dxl_id in self._servos():
            group.addParam(dxl_id, list(int(ticks[f, j]).to_bytes(4, "little", signed=True)))
        self._retry("sync write of Goal Position", group.txPacket)
        self._goal = ticks.copy()


def _signed(value: int, bits: int) -> int:
    value = int(value)
    return value - (1 << bits) if value >= 1 << (bits - 1) else value
