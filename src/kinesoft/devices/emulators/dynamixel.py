"""A byte-level Dynamixel X-series emulator speaking Protocol 2.0 on a pseudo-terminal.

    with DynamixelEmulator(ids=range(1, 7)) as emu:
        port = emu.port_name          # give this to dynamixel_sdk.PortHandler (or to a hand config's servos.port)
        ...
        emu.goal_log                  # every Goal Position that reached the bus: (id, ticks, accepted)

It answers instruction packets with status packets exactly as a servo on the bus would: header FF FF FD 00, ID,
length, instruction, params, CRC-16 (polynomial 0x8005, the Protocol 2.0 table), byte stuffing (FF FF FD ->
FF FF FD FD) both ways. Instructions: PING (also broadcast), READ, WRITE, SYNC_READ, SYNC_WRITE, REBOOT. Each ID
has its own control table (the X-series addresses in `kinesoft.devices.dynamixel`) with the servo's rules:

- EEPROM (address < 64, e.g. position and current limits) is writable only with torque off (Access Error);
- read-only fields (model number, present values, hardware error status) refuse writes (Access Error);
- a Goal Position outside Min/Max Position Limit is refused (Data Limit Error) and not applied, in position
  control mode (3); in other modes the limits do not apply, as on the real servo; a Goal Current above the
  Current Limit is refused;
- a hardware error (`inject_hardware_error`) latches in Hardware Error Status, turns torque off (shutdown),
  sets the Alert bit (0x80) of every status packet, and keeps torque off until REBOOT.

The present position follows the goal at `speed` ticks/s while torque is on (and not `stuck`). Users can run it
to try a config without a hand: `python -m kinesoft.devices.emulators.dynamixel` prints the port and serves
IDs 1-6 until Ctrl-C.
"""

from __future__ import annotations

import errno
import os
import select
import struct
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from kinesoft.devices import dynamixel as dx
from kinesoft.devices.emulators.base import PtyEmulator

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
BROADCAST_ID = 0xFE
INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_STATUS, INST_SYNC_READ, INST_SYNC_WRITE = 0x55, 0x82, 0x83
# Status packet error numbers (low 7 bits of the error byte); bit 7 is the hardware-error Alert.
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = range(1, 8)
ERR_ALERT = 0x80

TABLE_SIZE = 256  # enough for every address the driver uses (the real table continues with indirect data)
XM430_W350_MODEL = 1020
XM430_CURRENT_LIMIT_MAX = 1193  # units of 2.69 mA
# Read-only fields: (address, size).
_READ_ONLY = [(dx.ADDR_MODEL_NUMBER, 2), (6, 1), (dx.ADDR_HARDWARE_ERROR_STATUS, 1), (dx.ADDR_MOVING, 1),
              (dx.ADDR_PRESENT_CURRENT, 2), (dx.ADDR_PRESENT_VELOCITY, 4), (dx.ADDR_PRESENT_POSITION, 4)]


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC = _crc_table()


def crc16(data: bytes) -> int:
    """Protocol 2.0 CRC-16 (polynomial 0x8005, MSB first, initial value 0) of data."""
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Byte stuffing of instruction/params/error: every FF FF FD gets an extra FD (so no header inside)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Inverse of `stuff`: FF FF FD FD -> FF FF FD."""
    out = bytearray()
    i = 0
    while i < len(body):
        b = body[i]
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF and i + 1 < len(body) \
                and body[i + 1] == 0xFD:
            i += 1  # drop the stuffed FD
        i += 1
    return bytes(out)


def make_packet(dxl_id: int, instruction: int, params: bytes) -> bytes:
    """A complete Protocol 2.0 packet (header, ID, length, stuffed instruction + params, CRC)."""
    body = stuff(bytes([instruction]) + params)
    head = HEADER + bytes([dxl_id]) + struct.pack("<H", len(body) + 2)
    pkt = head + body
    return pkt + struct.pack("<H", crc16(pkt))


@dataclass
class EmulatedServo:
    """One servo's state: control table bytes, when its present position last moved."""

    dxl_id: int
    table: bytearray = field(default_factory=lambda: bytearray(TABLE_SIZE))
    stuck: bool = False
    last_update: float = field(default_factory=time.monotonic)

    def get(self, addr: int, size: int, signed: bool = False) -> int:
        return int.from_bytes(self.table[addr:addr + size], "little", signed=signed)

    def put(self, addr: int, size: int, value: int) -> None:
        self.table[addr:addr + size] = int(value).to_bytes(size, "little", signed=value < 0)


class DynamixelEmulator(PtyEmulator):
    """Servos `ids` on a pseudo-terminal bus. Thread-safe inspection: `goal_log`, `servo(id)`, `torque(id)`.

    link_path: also expose the bus under this path (a symlink to the pty), like /dev/serial/by-id.
    speed: ticks/s the present position moves toward the goal with torque on.
    """

    def __init__(self, ids: Iterable[int] = range(1, 7), *, link_path: Path | None = None, speed: float = 4000.0,
                 initial_position: int = 2048):
        self._servos = {int(i): self._fresh(int(i), initial_position) for i in ids}
        self.speed = float(speed)
        self.goal_log: list[tuple[int, int, bool]] = []
        """Every Goal Position written to the bus: (ID, ticks, accepted by the servo)."""
        self.write_log: list[tuple[int, int, bytes]] = []
        """Every write the servos applied, in bus order: (ID, address, data)."""
        self.packets: dict[str, int] = {"received": 0, "crc_errors": 0, "answered": 0}
        self._lock = threading.Lock()
        super().__init__(link_path, "dynamixel-emulator")
        self._open_pty()

    @staticmethod
    def _fresh(dxl_id: int, position: int) -> EmulatedServo:
        s = EmulatedServo(dxl_id)
        s.put(dx.ADDR_MODEL_NUMBER, 2, XM430_W350_MODEL)
        s.put(6, 1, 52)  # firmware version
        s.put(dx.ADDR_ID, 1, dxl_id)
        s.put(dx.ADDR_OPERATING_MODE, 1, dx.OPERATING_MODE_POSITION)
        s.put(dx.ADDR_SHUTDOWN, 1, 0x34)  # factory default: overheating, electrical shock, overload shut down
        s.put(dx.ADDR_CURRENT_LIMIT, 2, XM430_CURRENT_LIMIT_MAX)
        s.put(dx.ADDR_MAX_POSITION_LIMIT, 4, 4095)
        s.put(dx.ADDR_MIN_POSITION_LIMIT, 4, 0)
        s.put(dx.ADDR_GOAL_POSITION, 4, position)
        s.put(dx.ADDR_PRESENT_POSITION, 4, position)
        return s

    # -- inspection and fault injection ---------------------------------------------------------------------------
    def servo(self, dxl_id: int) -> EmulatedServo:
        return self._servos[dxl_id]

    def read(self, dxl_id: int, addr: int, size: int, signed: bool = False) -> int:
        """A control table value (thread-safe)."""
        with self._lock:
            self._advance(self._servos[dxl_id])
            return self._servos[dxl_id].get(addr, size, signed)

    def torque(self, dxl_id: int) -> bool:
        return bool(self.read(dxl_id, dx.ADDR_TORQUE_ENABLE, 1))

    def inject_hardware_error(self, dxl_id: int, bits: int) -> None:
        """Latch hardware error `bits` (e.g. dynamixel.HW_ERROR_OVERLOAD) on one servo; torque goes off if the
        Shutdown register selects any of them (the factory default covers overload and overheating)."""
        with self._lock:
            s = self._servos[dxl_id]
            s.put(dx.ADDR_HARDWARE_ERROR_STATUS, 1, s.get(dx.ADDR_HARDWARE_ERROR_STATUS, 1) | bits)
            if bits & s.get(dx.ADDR_SHUTDOWN, 1):
                s.put(dx.ADDR_TORQUE_ENABLE, 1, 0)

    def set_stuck(self, dxl_id: int, stuck: bool = True) -> None:
        """A servo whose horn does not turn (a jammed tendon): its present position stops following."""
        with self._lock:
            self._servos[dxl_id].stuck = stuck

    # -- the bus --------------------------------------------------------------------------------------------------
    def _run(self) -> None:  # the bus: answer each instruction packet
        buf = bytearray()
        while not self._stop.is_set():
            r, _, _ = select.select([self._master], [], [], 0.02)
            if not r:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError as e:
                if e.errno == errno.EIO:  # nobody has the slave open right now
                    time.sleep(0.01)
                    continue
                raise
            buf.extend(chunk)
            while True:
                pkt = self._take_packet(buf)
                if pkt is None:
                    break
                reply = self._handle(*pkt)
                if reply:
                    self._send(reply)

    def _take_packet(self, buf: bytearray) -> tuple[int, int, bytes] | None:
        """Pop one complete instruction packet off buf: (id, instruction, unstuffed params), None if incomplete.
        Bytes before a header and packets with a bad CRC are dropped (a real servo ignores them too)."""
        while True:
            i = buf.find(HEADER)
            if i < 0:
                del buf[:max(0, len(buf) - 3)]
                return None
            del buf[:i]
            if len(buf) < 7:
                return None
            length = struct.unpack_from("<H", buf, 5)[0]
            total = 7 + length
            if len(buf) < total:
                return None
            pkt = bytes(buf[:total])
            del buf[:total]
            self.packets["received"] += 1
            if crc16(pkt[:-2]) != struct.unpack_from("<H", pkt, total - 2)[0]:
                self.packets["crc_errors"] += 1
                continue
            body = unstuff(pkt[7:-2])
            return pkt[4], body[0], body[1:]

    def _send(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + 0.5
        while view and time.monotonic() < deadline:
            try:
                n = os.write(self._master, view)
                view = view[n:]
            except BlockingIOError:
                time.sleep(0.001)
        self.packets["answered"] += 1

    def _status(self, s: EmulatedServo, error: int, params: bytes = b"") -> bytes:
        alert = ERR_ALERT if s.get(dx.ADDR_HARDWARE_ERROR_STATUS, 1) else 0
        return make_packet(s.dxl_id, INST_STATUS, bytes([error | alert]) + params)

    def _advance(self, s: EmulatedServo) -> None:
        """Move the present position toward the goal for the time since the last update."""
        now = time.monotonic()
        dt, s.last_update = now - s.last_update, now
        present = s.get(dx.ADDR_PRESENT_POSITION, 4, signed=True)
        if s.get(dx.ADDR_TORQUE_ENABLE, 1) and not s.stuck:
            goal = s.get(dx.ADDR_GOAL_POSITION, 4, signed=True)
            step = max(1, int(self.speed * dt))
            new = present + max(-step, min(step, goal - present))
            s.put(dx.ADDR_PRESENT_POSITION, 4, new)
            s.put(dx.ADDR_MOVING, 1, int(new != goal))
            # a little holding current, more while moving (units of 2.69 mA)
            s.put(dx.ADDR_PRESENT_CURRENT, 2, 20 + min(200, abs(goal - new)))
        else:
            s.put(dx.ADDR_MOVING, 1, 0)
            s.put(dx.ADDR_PRESENT_CURRENT, 2, 0)

    def _write(self, s: EmulatedServo, addr: int, data: bytes) -> int:
        """Apply a WRITE to one servo's table under the servo's rules; returns the error number (0: done)."""
        end = addr + len(data)
        if end > TABLE_SIZE or not data:
            return ERR_DATA_LENGTH
        for a, n in _READ_ONLY:
            if addr < a + n and a < end:
                return ERR_ACCESS
        torque_on = bool(s.get(dx.ADDR_TORQUE_ENABLE, 1))
        if addr < dx.EEPROM_END and torque_on:
            return ERR_ACCESS  # EEPROM is locked while torque is on
        if addr <= dx.ADDR_GOAL_POSITION < end:
            if addr != dx.ADDR_GOAL_POSITION or len(data) < 4:
                return ERR_DATA_LENGTH
            goal = int.from_bytes(data[:4], "little", signed=True)
            lo, hi = s.get(dx.ADDR_MIN_POSITION_LIMIT, 4), s.get(dx.ADDR_MAX_POSITION_LIMIT, 4)
            if s.get(dx.ADDR_OPERATING_MODE, 1) != dx.OPERATING_MODE_POSITION:
                lo, hi = -1_048_575, 1_048_575  # position limits apply in position control only (multi-turn range)
            accepted = lo <= goal <= hi
            self.goal_log.append((s.dxl_id, goal, accepted))
            if not accepted:
                return ERR_DATA_LIMIT
        if addr <= dx.ADDR_CURRENT_LIMIT < end:
            if int.from_bytes(data[dx.ADDR_CURRENT_LIMIT - addr:dx.ADDR_CURRENT_LIMIT - addr + 2], "little") \
                    > XM430_CURRENT_LIMIT_MAX:
                return ERR_DATA_RANGE
        if addr <= dx.ADDR_GOAL_CURRENT < end:
            k = dx.ADDR_GOAL_CURRENT - addr
            if int.from_bytes(data[k:k + 2], "little", signed=True) > s.get(dx.ADDR_CURRENT_LIMIT, 2):
                return ERR_DATA_LIMIT
        if addr <= dx.ADDR_TORQUE_ENABLE < end and data[dx.ADDR_TORQUE_ENABLE - addr] \
                and s.get(dx.ADDR_HARDWARE_ERROR_STATUS, 1):
            return ERR_RESULT_FAIL  # a latched hardware error keeps torque off until reboot
        self._advance(s)
        s.table[addr:end] = data
        self.write_log.append((s.dxl_id, addr, bytes(data)))
        return 0

    def _handle(self, dxl_id: int, inst: int, params: bytes) -> bytes | None:
        with self._lock:
            if inst == INST_PING:
                targets = list(self._servos.values()) if dxl_id == BROADCAST_ID else (
                    [self._servos[dxl_id]] if dxl_id in self._servos else [])
                return b"".join(self._status(s, 0, struct.pack("<HB", s.get(0, 2), s.get(6, 1))) for s in targets)
            if inst == INST_SYNC_WRITE:
                addr, size = struct.unpack_from("<HH", params, 0)
                rec = 1 + size
                for k in range(4, len(params) - rec + 1, rec):
                    s = self._servos.get(params[k])
                    if s is not None:
                        self._write(s, addr, params[k + 1:k + rec])
                return None  # no status packets for a sync write
            if inst == INST_SYNC_READ:
                addr, size = struct.unpack_from("<HH", params, 0)
                out = []
                for i in params[4:]:
                    s = self._servos.get(i)
                    if s is None:
                        break  # a missing servo: the bus goes quiet, the master times out
                    self._advance(s)
                    if addr + size > TABLE_SIZE:
                        out.append(self._status(s, ERR_DATA_RANGE))
                    else:
                        out.append(self._status(s, 0, bytes(s.table[addr:addr + size])))
                return b"".join(out)
            s = self._servos.get(dxl_id)
            if s is None:
                return None  # nobody with that ID on the bus
            if inst == INST_READ:
                addr, size = struct.unpack_from("<HH", params, 0)
                if addr + size > TABLE_SIZE:
                    return self._status(s, ERR_DATA_RANGE)
                self._advance(s)
                return self._status(s, 0, bytes(s.table[addr:addr + size]))
            if inst == INST_WRITE:
                addr = struct.unpack_from("<H", params, 0)[0]
                return self._status(s, self._write(s, addr, params[2:]))
            if inst == INST_REBOOT:
                s.put(dx.ADDR_HARDWARE_ERROR_STATUS, 1, 0)
                s.put(dx.ADDR_TORQUE_ENABLE, 1, 0)
                return self._status(s, 0)
            return self._status(s, ERR_INSTRUCTION)


def main() -> None:  # pragma: no cover - interactive
    with DynamixelEmulator() as emu:
        print(f"Dynamixel X-series emulator (IDs 1-6, Protocol 2.0) on {emu.port_name}; Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":  # pragma: no cover
    main()
