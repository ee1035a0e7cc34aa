"""A strain DAQ board on a pseudo-terminal: streams binary frames or CSV lines (format: `kinesoft.devices.daq`)
at `rate` Hz, with faults on demand.

    with StrainDAQEmulator(DaqConfig(), resistance=np.full((3, 4), 20e3), link_path=tmp / "daq") as emu:
        daq = SerialStrainDAQ(replace(cfg, port=emu.port_name))
        emu.inject_garbage(40); emu.inject_bad_checksum(3); emu.drop(5)
        emu.disconnect(0.3)          # unplug: the pty goes away, a new one appears behind the same link
        emu.pause(0.2)               # the board stops sending (the watchdog's "DAQ silent")

Faults: `set_resistance` per sensor (np.inf: an open sensor -> counts at the rail), `set_stuck` (a channel
whose value never changes), `noise` (relative RMS resistance noise per sample, scalar or [F, S]). `sent`
counts what was injected, so tests can compare the driver's statistics against the truth.
A disconnect is emulated like USB: the pty is closed (the driver's read fails) and a fresh one appears behind
`link_path` after the given time, which is why a link path is needed for reconnect tests.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np

from kinesoft.devices.config import DaqConfig
from kinesoft.devices.daq import encode_csv, encode_frame
from kinesoft.devices.emulators.base import PtyEmulator


class StrainDAQEmulator(PtyEmulator):
    """resistance: [F, S] ohm per sensor (through cfg.channels to channels); unmapped channels read mid-scale."""

    def __init__(self, cfg: DaqConfig | None = None, resistance: np.ndarray | None = None, *,
                 rate: float | None = None, noise: float | np.ndarray = 0.0, seed: int = 0,
                 link_path: Path | None = None, csv_sequence: bool = True):
        cfg = DaqConfig() if cfg is None else cfg
        self.cfg = cfg
        self.rate = float(rate if rate is not None else cfg.sample_rate)
        self.csv_sequence = csv_sequence
        ch = np.asarray(cfg.channels)
        self.noise = np.broadcast_to(np.asarray(noise, dtype=np.float64), ch.shape).copy()
        r = np.full(ch.shape, 20e3) if resistance is None else np.asarray(resistance, dtype=np.float64)
        if r.shape != ch.shape:
            raise ValueError(f"resistance must be [F, S] = {ch.shape} ohm, got {r.shape}")
        self._r = r.copy()
        self._stuck: dict[tuple[int, int], int] = {}
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._pending: list[tuple[str, object]] = []  # injections applied by the streaming thread, in order
        self._seq = 0
        self.sent = {"frames": 0, "dropped": 0, "bad_checksum": 0, "garbage_bytes": 0, "garbage_lines": 0,
                     "disconnects": 0, "unread": 0}
        """What the emulator did: frames sent, frames skipped (dropped), frames sent with a bad CRC, garbage,
        disconnects, frames lost because nobody had the port open (unread)."""
        super().__init__(link_path, "strain-daq-emulator")
        self._silent_until = 0.0
        self._reopen_at: float | None = None
        self._bad_left = 0  # frames still to corrupt
        self._open_pty()

    # -- faults ---------------------------------------------------------------------------------------------------
    def set_resistance(self, resistance: np.ndarray) -> None:
        """All sensors, [F, S] ohm (np.inf: open)."""
        with self._lock:
            self._r = np.asarray(resistance, dtype=np.float64).copy()

    def set_sensor(self, finger: int, sensor: int, ohm: float) -> None:
        with self._lock:
            self._r[finger, sensor] = ohm

    def set_stuck(self, finger: int, sensor: int, counts: int | None = 1234) -> None:
        """Freeze one sensor's channel at `counts` (None: unfreeze)."""
        with self._lock:
            if counts is None:
                self._stuck.pop((finger, sensor), None)
            else:
                self._stuck[(finger, sensor)] = int(counts)

    def inject_garbage(self, nbytes: int) -> None:
        """nbytes of line noise between two frames (bytes that can never form a sync word / a CSV line)."""
        self._inject("garbage", int(nbytes))

    def inject_bad_checksum(self, n: int = 1) -> None:
        """The next n frames go out with a wrong CRC (binary) or a corrupted field (CSV)."""
        self._inject("bad", int(n))

    def drop(self, n: int = 1) -> None:
        """Skip n samples (their sequence numbers are used up, nothing is sent)."""
        self._inject("drop", int(n))

    def pause(self, seconds: float) -> None:
        """Send nothing for `seconds` s (the port stays open); the sequence keeps counting, as on a board
        whose ADC stalls."""
        with self._lock:
            self._silent_until = time.monotonic() + seconds

    def disconnect(self, seconds: float) -> None:
        """Unplug for `seconds` s: close the pty now, open a new one (behind link_path) afterwards."""
        self._inject("disconnect", float(seconds))

    def _inject(self, kind: str, value: object) -> None:
        with self._lock:
            self._pending.append((kind, value))

    # -- internals ------------------------------------------------------------------------------------------------
    def _write(self, data: bytes) -> bool:
        if self._master < 0:
            return False
        try:
            os.write(self._master, data)
            return True
        except (BlockingIOError, OSError):  # nobody reading: a UART with no listener just loses bytes
            return False

    def _counts(self) -> np.ndarray:
        ch = np.asarray(self.cfg.channels)
        r = self._r * (1.0 + self.noise * self._rng.standard_normal(self._r.shape)) if self.noise.any() else self._r
        sensor_counts = self.cfg.divider.ohm_to_counts(r)
        for (f, s), c in self._stuck.items():
            sensor_counts[f, s] = c
        counts = np.full(self.cfg.n_frame_channels, self.cfg.divider.full_scale // 2, dtype=np.int64)
        counts[ch.ravel()] = sensor_counts.ravel()
        return counts

    def _run(self) -> None:  # the board: stream at `rate` Hz, faults as injected
        period = 1.0 / self.rate
        next_t = time.monotonic()
        binary = self.cfg.mode == "binary"
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                time.sleep(min(next_t - now, 0.002))
                continue
            next_t += period
            if next_t < now - 0.1:  # far behind (a loaded machine): do not burst, just carry on
                next_t = now
            with self._lock:
                pending, self._pending = self._pending, []
                silent = now < self._silent_until
                counts = self._counts()
            for kind, value in pending:
                if kind == "garbage":
                    if binary:  # 0x00..0x7F: no 0xA5, so never a sync word
                        self._write(bytes(self._rng.integers(0, 0x80, int(value), dtype=np.uint8)))
                        self.sent["garbage_bytes"] += int(value)
                    else:
                        self._write(b"#$%garbage&*\n" * int(value))
                        self.sent["garbage_lines"] += int(value)
                elif kind == "drop":
                    self._seq = (self._seq + int(value)) & 0xFFFF
                    self.sent["dropped"] += int(value)
                elif kind == "bad":
                    self._bad_left += int(value)
                elif kind == "disconnect":
                    self._close_pty()
                    self.sent["disconnects"] += 1
                    self._reopen_at = now + float(value)
            if self._reopen_at is not None:
                if now < self._reopen_at:
                    continue
                self._reopen_at = None
                self._open_pty()
                self._seq = 0  # a re-plugged board restarts its counter
            bad = self._bad_left > 0
            if bad and not silent:
                self._bad_left -= 1
            seq = self._seq
            self._seq = (self._seq + 1) & 0xFFFF
            if silent:
                continue
            if binary:
                frame = encode_frame(seq, counts, self.cfg.count_bytes)
                if bad:
                    frame = frame[:-1] + bytes([frame[-1] ^ 0xFF])
            else:
                frame = encode_csv(seq if self.csv_sequence else None, counts)
                if bad:
                    frame = frame.replace(b",", b",x", 1)
            if self._write(frame):
                self.sent["bad_checksum" if bad else "frames"] += 1
            else:
                self.sent["unread"] += 1
