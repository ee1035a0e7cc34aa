"""The strain DAQ on a serial port (`SerialStrainDAQ`, pyserial): 12 channels at about 400 Hz.

Frame formats (what a DAQ board must send; `kinesoft.devices.emulators.daq` sends both):

binary (`mode = "binary"`), little-endian, one frame per sample, no gaps needed between frames:

    offset  size          field
    0       2             sync: 0xA5 0x5A
    2       2             sequence counter, uint16, +1 per sample, wraps 65535 -> 0
    4       n * b         n = frame_channels ADC counts, b = count_bytes (2: uint16, 3: uint24)
    4+n*b   2             CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor) of bytes
                          2 .. 4+n*b-1 (sequence and counts)

    12 channels x uint16: 30 bytes per frame, 12 kB/s at 400 Hz (>= 120 kbit/s on the wire).

csv (`mode = "csv"`, for simple boards): one ASCII line per sample, `\\n` or `\\r\\n` terminated:

    <sequence>,<count 0>,...,<count n-1>        e.g. "17,2048,2050,...,1999"
    (or the n counts alone, without a sequence number: dropouts are then not detected)

Counts become ohm through the divider (`DividerConfig.counts_to_ohm`); a node at the rail reads +inf or 0 ohm,
flagged by `kinesoft.sensing.check_resistance` (open circuit, short). The reader thread keeps the latest sample
with its host timestamp (time.monotonic, s) and a ring buffer of `buffer_seconds`; it counts frames, dropouts
(sequence gaps), checksum errors and garbage (bytes/lines that are not a frame); when the port disappears
(unplugged: read fails or the device vanishes) it closes it and reopens it every `reconnect_interval` s.
"""

from __future__ import annotations

import binascii
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from kinesoft.devices.config import DaqConfig
from kinesoft.devices.protocols import DeviceError
from kinesoft.sensing import DEFAULT_OPEN_CIRCUIT_OHM, SensorFault, check_resistance

log = logging.getLogger("kinesoft.devices.daq")

SYNC = b"\xa5\x5a"


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of data (binascii's table-driven crc_hqx with init 0xFFFF)."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(seq: int, counts, count_bytes: int = 2) -> bytes:
    """One binary frame (see the module docstring) for counts [n] (ints)."""
    body = struct.pack("<H", seq & 0xFFFF) + b"".join(int(c).to_bytes(count_bytes, "little") for c in counts)
    return SYNC + body + struct.pack("<H", crc16_ccitt(body))


def encode_csv(seq: int | None, counts) -> bytes:
    """One CSV line for counts [n] (with the sequence number first unless seq is None)."""
    fields = ([str(seq & 0xFFFF)] if seq is not None else []) + [str(int(c)) for c in counts]
    return (",".join(fields) + "\n").encode()


@dataclass(frozen=True)
class DaqStats:
    """Stream health since the DAQ was opened: frames (good samples), dropouts (samples missing from the
    sequence), checksum_errors, garbage (bytes not in a frame; in CSV mode, unparseable lines), disconnects,
    reconnects, connected (port open now), last_age (s since the last good sample; inf before the first),
    rate (Hz measured over the ring buffer)."""

    frames: int
    dropouts: int
    checksum_errors: int
    garbage: int
    disconnects: int
    reconnects: int
    connected: bool
    last_age: float
    rate: float


class SerialStrainDAQ:
    """Reads the strain DAQ in a background thread; `read_resistance()` -> ([F, S] ohm, t s).

    cfg: the config's [daq] section. open_circuit_ohm: readings at or above it count as open (faults).
    serial_factory: callable(port, baudrate) -> a pyserial-like object (tests); default serial.Serial.
    """

    def __init__(self, cfg: DaqConfig, *, open_circuit_ohm: float = DEFAULT_OPEN_CIRCUIT_OHM,
                 serial_factory=None, start: bool = True):
        try:
            import serial
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("the strain DAQ driver needs pyserial: pip install 'kinesoft[hardware]'") from e
        self._serial_mod = serial
        self.config = cfg
        self.open_circuit_ohm = float(open_circuit_ohm)
        self._factory = serial_factory or (lambda port, baud: serial.Serial(port, baud, timeout=0.02))
        self._channels = np.asarray(cfg.channels, dtype=np.int64)  # [F, S]
        self._n = cfg.n_frame_channels
        self._frame_len = 2 + 2 + self._n * cfg.count_bytes + 2
        cap = max(16, int(math.ceil(cfg.buffer_seconds * cfg.sample_rate)))
        self._ring_r = np.full((cap, *self._channels.shape), np.nan)
        self._ring_t = np.full(cap, np.nan)
        self._ring_seq = np.zeros(cap, dtype=np.int64)
        self._head = 0  # samples written in total
        self._lock = threading.Lock()
        self._new = threading.Condition(self._lock)
        self._last_seq: int | None = None
        self._counts = {"frames": 0, "dropouts": 0, "checksum_errors": 0, "garbage": 0, "disconnects": 0,
                        "reconnects": 0}
        self._connected = False
        self._opened_once = False
        self._last_error: str | None = None
        self._stop = threading.Event()
        self._ser = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"strain-daq {cfg.port}", daemon=True)
        if start:
            self._thread.start()

    # -- public -------------------------------------------------------------------------------------------------
    @property
    def n_fingers(self) -> int:
        return int(self._channels.shape[0])

    @property
    def n_sensors(self) -> int:
        return int(self._channels.shape[1])

    def read_resistance(self, timeout: float = 0.5) -> tuple[np.ndarray, float]:
        """The latest sample: (resistance [F, S] ohm, host time s (time.monotonic)). Before the first sample,
        waits up to `timeout` s, then raises DeviceError naming the port and what went wrong."""
        if self._closed:
            raise DeviceError("SerialStrainDAQ is closed")
        with self._new:
            if self._head == 0:
                self._new.wait_for(lambda: self._head > 0 or self._stop.is_set(), timeout)
            if self._head == 0:
                why = f" ({self._last_error})" if self._last_error else ""
                raise DeviceError(f"no strain sample from the DAQ on {self.config.port!r} within {timeout} s{why}")
            k = (self._head - 1) % len(self._ring_t)
            return self._ring_r[k].copy(), float(self._ring_t[k])

    def recent(self, seconds: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Samples of the last `seconds` s (None: the whole ring buffer), oldest first:
        (t [K] s, resistance [K, F, S] ohm)."""
        with self._lock:
            cap = len(self._ring_t)
            n = min(self._head, cap)
            idx = (np.arange(self._head - n, self._head)) % cap
            t, r = self._ring_t[idx].copy(), self._ring_r[idx].copy()
        if seconds is not None and len(t):
            keep = t >= time.monotonic() - seconds
            t, r = t[keep], r[keep]
        return t, r

    def wait_samples(self, n: int, timeout: float) -> bool:
        """Block until n more samples arrived (True) or timeout s passed (False)."""
        with self._new:
            target = self._head + n
            return self._new.wait_for(lambda: self._head >= target, timeout)

    def age(self) -> float:
        """s since the last good sample (inf before the first)."""
        with self._lock:
            if self._head == 0:
                return math.inf
            return time.monotonic() - float(self._ring_t[(self._head - 1) % len(self._ring_t)])

    def latest_faults(self) -> list[SensorFault]:
        """Faults of the latest sample (NaN, open circuit, short) by finger and sensor; [] when all are fine
        or before the first sample."""
        with self._lock:
            if self._head == 0:
                return []
            r = self._ring_r[(self._head - 1) % len(self._ring_t)].copy()
        return check_resistance(r, open_circuit_ohm=self.open_circuit_ohm).faults

    def stats(self) -> DaqStats:
        t, _ = self.recent()
        rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 2 and t[-1] > t[0] else 0.0
        with self._lock:
            c = dict(self._counts)
            connected = self._connected
        return DaqStats(connected=connected, last_age=self.age(), rate=float(rate), **c)

    def close(self) -> None:
        """Stop the reader thread and close the port (idempotent)."""
        self._closed = True
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        self._close_port()

    def __enter__(self) -> SerialStrainDAQ:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reader thread ------------------------------------------------------------------------------------------
    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - closing a vanished device may fail; it is gone either way
                pass

    def _run(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            if self._ser is None:
                try:
                    self._ser = self._factory(self.config.port, self.config.baudrate)
                    self._ser.reset_input_buffer()  # stale bytes from before we listened are not samples
                except Exception as e:  # noqa: BLE001 - any open failure means "not there yet": retry
                    self._last_error = f"cannot open: {e}"
                    self._stop.wait(self.config.reconnect_interval)
                    continue
                with self._lock:
                    self._connected = True
                    if self._opened_once:
                        self._counts["reconnects"] += 1
                        log.warning("strain DAQ on %s reconnected", self.config.port)
                    self._opened_once = True
                    self._last_seq = None  # a new connection starts a new sequence
                buf.clear()
            try:
                chunk = self._ser.read(max(1, self._ser.in_waiting))
            except Exception as e:  # noqa: BLE001 - SerialException / OSError: the device went away
                self._last_error = f"disconnected: {e}"
                log.warning("strain DAQ on %s disconnected: %s", self.config.port, e)
                with self._lock:
                    self._connected = False
                    self._counts["disconnects"] += 1
                self._close_port()
                self._stop.wait(self.config.reconnect_interval)
                continue
            if chunk:
                buf.extend(chunk)
                if self.config.mode == "binary":
                    self._parse_binary(buf)
                else:
                    self._parse_csv(buf)

    def _parse_binary(self, buf: bytearray) -> None:
        n, b, length = self._n, self.config.count_bytes, self._frame_len
        while True:
            i = buf.find(SYNC)
            if i < 0:
                keep = 1 if buf.endswith(SYNC[:1]) else 0  # half a sync word may end the chunk
                self._count("garbage", len(buf) - keep)
                del buf[:len(buf) - keep]
                return
            if i:
                self._count("garbage", i)
                del buf[:i]
            if len(buf) < length:
                return
            body = bytes(buf[2:length - 2])
            if crc16_ccitt(body) != struct.unpack_from("<H", buf, length - 2)[0]:
                # Not a frame (a corrupted one, or A5 5A inside garbage): skip this sync word and hunt again.
                self._count("checksum_errors", 1)
                del buf[:2]
                continue
            seq = struct.unpack_from("<H", body, 0)[0]
            raw = np.frombuffer(body, dtype=np.uint8, offset=2).reshape(n, b).astype(np.int64)
            counts = (raw * (256 ** np.arange(b))).sum(axis=1)
            del buf[:length]
            self._push(seq, counts)

    def _parse_csv(self, buf: bytearray) -> None:
        while True:
            i = buf.find(b"\n")
            if i < 0:
                if len(buf) > 64 * (self._n + 1):  # no newline in far more than a line: not a CSV stream
                    self._count("garbage", 1)
                    buf.clear()
                return
            line = bytes(buf[:i]).strip()
            del buf[:i + 1]
            if not line:
                continue
            try:
                fields = [int(x) for x in line.split(b",")]
            except ValueError:
                self._count("garbage", 1)
                continue
            if len(fields) == self._n + 1:
                self._push(fields[0] & 0xFFFF, np.asarray(fields[1:], dtype=np.int64))
            elif len(fields) == self._n:
                self._push(None, np.asarray(fields, dtype=np.int64))
            else:
                self._count("garbage", 1)

    def _count(self, key: str, n: int) -> None:
        if n:
            with self._lock:
                self._counts[key] += n

    def _push(self, seq: int | None, counts: np.ndarray) -> None:
        now = time.monotonic()
        full = self.config.divider.full_scale
        ohm_all = self.config.divider.counts_to_ohm(np.where(counts > full, full, counts))
        ohm = ohm_all[self._channels]  # [F, S] through the channel map
        with self._new:
            if seq is not None:
                if self._last_seq is not None:
                    gap = (seq - self._last_seq - 1) & 0xFFFF
                    if gap < 0x8000:  # a larger jump is a board reset, not 30 000 lost samples
                        self._counts["dropouts"] += gap
                self._last_seq = seq
            k = self._head % len(self._ring_t)
            self._ring_r[k] = ohm
            self._ring_t[k] = now
            self._ring_seq[k] = -1 if seq is None else seq
            self._head += 1
            self._counts["frames"] += 1
            self._new.notify_all()
