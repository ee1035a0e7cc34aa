"""The hand config file: which ports, IDs, offsets, channels and limits a real MOE hand uses.

    cfg = load_hand_config(Path("hand.toml"))   # or None: the virtual MOE hand
    with open_devices(cfg) as dev:               # dev.hand, dev.camera | None, dev.arm | None
        resistance, t = dev.hand.read_resistance()

The file is TOML (stdlib `tomllib`); `src/kinesoft/assets/hand/moe_example.toml` documents every key with its
unit (`example_config_path()` finds it). Every section and key is optional: a missing one takes the MOE default
below. Per-servo arrays are [F][J] (finger-major, F = 3 fingers, J = 2 servos for MOE) and the DAQ channel map is
[F][S] (S = 4 sensors); their sizes are checked against `HandDesign.moe()`, never typed a second time.

Units: angles rad, currents A, resistances ohm, voltages V, times s, rates Hz, lengths m; servo positions in
Dynamixel ticks (4096 per turn) only where the servo's own control table speaks ticks (zero_offset_ticks).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np

TICKS_PER_TURN = 4096
"""Dynamixel X-series position resolution: ticks per revolution (0.088 deg per tick)."""
TICK_MAX = TICKS_PER_TURN - 1
"""Largest Goal Position in position control mode (one turn: 0 .. 4095)."""


class HandConfigError(ValueError):
    """A hand config file (or a HandConfig) is invalid; the message names the key and the value."""


class HandConfigNotFound(HandConfigError, FileNotFoundError):
    """The hand config file does not exist (both a HandConfigError and a FileNotFoundError)."""


def _design():
    from kinesoft.hand import HandDesign  # lazy: `import kinesoft.devices` stays light

    return HandDesign.moe()


@functools.cache
def _layout() -> tuple[int, int, int, float]:
    """(F fingers, J servos per finger, S sensors per finger, servo_limit rad) of the MOE design."""
    d = _design()
    f0 = d.fingers[0]
    return len(d.fingers), int(f0.n_servos), int(f0.n_sensors), float(f0.servo_limit)


def _default_ids() -> tuple[tuple[int, ...], ...]:
    f, j, _, _ = _layout()
    return tuple(tuple(1 + k * j + s for s in range(j)) for k in range(f))  # 1, 2 | 3, 4 | 5, 6


def _default_offsets() -> tuple[tuple[int, ...], ...]:
    f, j, _, _ = _layout()
    return tuple((TICKS_PER_TURN // 2,) * j for _ in range(f))  # mid-range: +-180 deg of travel either way


def _default_directions() -> tuple[tuple[int, ...], ...]:
    f, j, _, _ = _layout()
    return tuple((1,) * j for _ in range(f))


def _default_channels() -> tuple[tuple[int, ...], ...]:
    f, _, s, _ = _layout()
    return tuple(tuple(k * s + i for i in range(s)) for k in range(f))  # finger-major 0..11


def _show(value: Any) -> Any:
    """Nested tuples as lists, for error messages that look like the TOML the user wrote."""
    return [_show(v) for v in value] if isinstance(value, tuple | list) else value


def _grid(value: Any, shape: tuple[int, int], key: str, kind: str) -> np.ndarray:
    try:
        a = np.asarray(value)
    except ValueError:  # ragged rows
        a = np.empty(0)
    if a.shape != shape:
        raise HandConfigError(f"{key} must be [F][{'J' if kind == 'servo' else 'S'}] = {list(shape)} "
                              f"(one row per finger), got {_show(value)!r}")
    return a


@dataclass(frozen=True)
class ServosConfig:
    """The Dynamixel X-series servos (Protocol 2.0) on one bus (a U2D2 or similar USB-RS485/TTL adapter).

    port: serial device. baudrate: bit/s, must match the servos' Baud Rate setting. ids: [F][J] Dynamixel ID of
    finger f's servo j (servo j pulls tendon pair FingerDesign.servo_pairs[j]). zero_offset_ticks: [F][J] the
    Present Position (ticks) at which the servo's angle is 0 rad (tendons just taut). direction: [F][J] +1 if
    a positive angle (pulling pair[0]) is a positive tick change, -1 if the servo is mounted mirrored.
    current_limit: A, written into each servo's Current Limit. mode: "position" (Operating Mode 3: the servo
    itself enforces Min/Max Position Limit; its torque is bounded only by the PWM limit) or "current_position"
    (Operating Mode 5, current-based position control: Goal Current = current_limit caps the tendon tension,
    but the servo ignores the position limits in this mode, so only the software limits hold). retries: extra
    tries of a bus transaction that timed out or came back corrupt. latency_timer_ms: the USB adapter's latency
    timer (FTDI default 16 ms); a status packet is awaited 2 x this + 2 ms plus its transfer time.
    """

    port: str = "/dev/ttyUSB0"
    baudrate: int = 1_000_000
    ids: tuple[tuple[int, ...], ...] = field(default_factory=_default_ids)
    zero_offset_ticks: tuple[tuple[int, ...], ...] = field(default_factory=_default_offsets)
    direction: tuple[tuple[int, ...], ...] = field(default_factory=_default_directions)
    current_limit: float = 1.0
    mode: Literal["position", "current_position"] = "position"
    retries: int = 2
    latency_timer_ms: float = 16.0

    def __post_init__(self) -> None:
        f, j, _, _ = _layout()
        ids = _grid(self.ids, (f, j), "servos.ids", "servo")
        flat = [int(i) for i in ids.ravel()]
        for i in flat:
            if not 0 <= i <= 252:
                raise HandConfigError(f"servos.ids: Dynamixel IDs are 0..252, got {i}")
        dup = sorted({i for i in flat if flat.count(i) > 1})
        if dup:
            raise HandConfigError(f"servos.ids: every servo needs its own ID, {dup} appear(s) twice in {self.ids!r}")
        for v in _grid(self.zero_offset_ticks, (f, j), "servos.zero_offset_ticks", "servo").ravel():
            if not 0 <= int(v) <= TICK_MAX:
                raise HandConfigError(f"servos.zero_offset_ticks: ticks are 0..{TICK_MAX}, got {int(v)}")
        for v in _grid(self.direction, (f, j), "servos.direction", "servo").ravel():
            if int(v) not in (1, -1):
                raise HandConfigError(f"servos.direction must be +1 or -1 per servo, got {int(v)}")
        if not (math.isfinite(self.current_limit) and self.current_limit > 0):
            raise HandConfigError(f"servos.current_limit must be a current > 0 A, got {self.current_limit!r}")
        if self.baudrate <= 0:
            raise HandConfigError(f"servos.baudrate must be > 0 bit/s, got {self.baudrate!r}")
        if self.retries < 0:
            raise HandConfigError(f"servos.retries must be >= 0, got {self.retries!r}")
        if not (math.isfinite(self.latency_timer_ms) and self.latency_timer_ms > 0):
            raise HandConfigError(f"servos.latency_timer_ms must be > 0 ms, got {self.latency_timer_ms!r}")


@dataclass(frozen=True)
class DividerConfig:
    """The voltage divider in front of each ADC channel: supply_v -- reference_ohm -- node -- sensor -- GND
    (sensor_side "low"), or the sensor on top (sensor_side "high"). The ADC reads the node: counts 0 ..
    2**adc_bits - 1 span 0 .. adc_reference_v (None: supply_v, a ratiometric ADC)."""

    supply_v: float = 3.3
    reference_ohm: float = 10e3
    adc_bits: int = 12
    adc_reference_v: float | None = None
    sensor_side: Literal["low", "high"] = "low"

    def __post_init__(self) -> None:
        for key in ("supply_v", "reference_ohm"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise HandConfigError(f"daq.divider.{key} must be > 0, got {v!r}")
        if not 8 <= self.adc_bits <= 24:
            raise HandConfigError(f"daq.divider.adc_bits must be 8..24, got {self.adc_bits!r}")
        if self.adc_reference_v is not None and not (math.isfinite(self.adc_reference_v)
                                                     and self.adc_reference_v > 0):
            raise HandConfigError(f"daq.divider.adc_reference_v must be > 0 V, got {self.adc_reference_v!r}")

    @property
    def full_scale(self) -> int:
        """Largest ADC count, 2**adc_bits - 1."""
        return (1 << self.adc_bits) - 1

    def counts_to_ohm(self, counts: np.ndarray) -> np.ndarray:
        """ADC counts [...] -> sensor resistance [...] ohm. A node at the rail reads +inf (open sensor on the low
        side) or 0 (shorted); both are then flagged by `kinesoft.sensing.check_resistance`."""
        c = np.asarray(counts, dtype=np.float64)
        v = c / self.full_scale * (self.adc_reference_v or self.supply_v)
        top = self.supply_v - v
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.sensor_side == "low":  # node = Vs R / (R + Rref)  ->  R = Rref V / (Vs - V)
                r = np.where(top > 0, self.reference_ohm * v / np.where(top > 0, top, 1.0), np.inf)
            else:  # node = Vs Rref / (R + Rref)  ->  R = Rref (Vs - V) / V
                r = np.where(v > 0, self.reference_ohm * top / np.where(v > 0, v, 1.0), np.inf)
        return r

    def ohm_to_counts(self, ohm: np.ndarray) -> np.ndarray:
        """Inverse of `counts_to_ohm` (rounded, clipped to 0 .. full_scale): what a DAQ board sends for a
        sensor of `ohm` [...] ohm (emulators, tests)."""
        r = np.asarray(ohm, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = r / (r + self.reference_ohm) if self.sensor_side == "low" else self.reference_ohm / (
                r + self.reference_ohm)
        frac = np.where(np.isposinf(r), 1.0 if self.sensor_side == "low" else 0.0, frac)
        v = frac * self.supply_v
        c = np.rint(v / (self.adc_reference_v or self.supply_v) * self.full_scale)
        return np.clip(c, 0, self.full_scale).astype(np.int64)


@dataclass(frozen=True)
class DaqConfig:
    """The strain DAQ on a serial port (frame formats: `kinesoft.devices.daq`).

    port: serial device. baudrate: bit/s (binary frames of 30 bytes at 400 Hz need >= 120 kbit/s). mode:
    "binary" (sync bytes, sequence counter, counts, CRC-16) or "csv" (one text line per sample). channels: [F][S]
    ADC channel of finger f's sensor s. frame_channels: channels per frame (None: as many as the map uses).
    count_bytes: 2 (uint16) or 3 (uint24) per count in a binary frame. sample_rate: Hz, what the board sends
    (used to count dropouts). reconnect_interval: s between reopen attempts after a disconnect. buffer_seconds:
    s of samples kept in the ring buffer.
    """

    port: str = "/dev/ttyACM0"
    baudrate: int = 921_600
    mode: Literal["binary", "csv"] = "binary"
    channels: tuple[tuple[int, ...], ...] = field(default_factory=_default_channels)
    frame_channels: int | None = None
    count_bytes: int = 2
    sample_rate: float = 400.0
    reconnect_interval: float = 0.5
    buffer_seconds: float = 10.0
    divider: DividerConfig = field(default_factory=DividerConfig)

    def __post_init__(self) -> None:
        f, _, s, _ = _layout()
        ch = _grid(self.channels, (f, s), "daq.channels", "sensor")
        flat = [int(c) for c in ch.ravel()]
        if min(flat) < 0:
            raise HandConfigError(f"daq.channels: channel numbers start at 0, got {min(flat)}")
        dup = sorted({c for c in flat if flat.count(c) > 1})
        if dup:
            raise HandConfigError(f"daq.channels: channel(s) {dup} are mapped to more than one sensor")
        if self.frame_channels is not None and self.frame_channels <= max(flat):
            raise HandConfigError(f"daq.frame_channels = {self.frame_channels} but daq.channels uses channel "
                                  f"{max(flat)} (channels are 0-based)")
        if self.count_bytes not in (2, 3):
            raise HandConfigError(f"daq.count_bytes must be 2 (uint16) or 3 (uint24), got {self.count_bytes!r}")
        if self.divider.adc_bits > 8 * self.count_bytes:
            raise HandConfigError(f"daq.divider.adc_bits = {self.divider.adc_bits} does not fit "
                                  f"daq.count_bytes = {self.count_bytes}")
        for key in ("sample_rate", "reconnect_interval", "buffer_seconds"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise HandConfigError(f"daq.{key} must be > 0, got {v!r}")

    @property
    def n_frame_channels(self) -> int:
        """Channels per frame: frame_channels, or 1 + the largest channel in the map."""
        return self.frame_channels if self.frame_channels is not None else 1 + int(np.max(self.channels))


@dataclass(frozen=True)
class CameraDeviceConfig:
    """The depth camera. kind: "none", "realsense" (pyrealsense2) or "virtual" (the simulator's).
    serial: RealSense serial number ("" = the first camera found). extrinsics: file with the [4, 4] camera ->
    hand transform in m (JSON {"camera_to_hand": [[...]]} or a .npy / whitespace .txt 4x4), relative to the
    config file; required for "realsense". width, height: px; fps: Hz. min_depth, max_depth: m, points outside
    are dropped. stride: keep every stride-th pixel in each direction (decimation)."""

    kind: Literal["none", "realsense", "virtual"] = "none"
    serial: str = ""
    extrinsics: Path | None = None
    width: int = 848
    height: int = 480
    fps: int = 30
    min_depth: float = 0.07
    max_depth: float = 0.5
    stride: int = 2

    def __post_init__(self) -> None:
        if self.kind == "realsense" and self.extrinsics is None:
            raise HandConfigError("camera.kind = 'realsense' needs camera.extrinsics (the hand-eye calibration "
                                  "file, camera -> hand 4x4 in m)")
        if not 0 <= self.min_depth < self.max_depth:
            raise HandConfigError(f"camera.min_depth/max_depth must satisfy 0 <= min < max m, got "
                                  f"{self.min_depth!r}, {self.max_depth!r}")
        for key in ("width", "height", "fps", "stride"):
            if getattr(self, key) <= 0:
                raise HandConfigError(f"camera.{key} must be > 0, got {getattr(self, key)!r}")


@dataclass(frozen=True)
class ArmDeviceConfig:
    """The arm carrying the hand. kind: "none" (a fixed hand, the default), "xarm" (xarm-python-sdk) or
    "virtual". ip: the xArm controller's address. workspace_low/high: m, axis-aligned box in the arm base frame
    the wrist must stay inside. speed: m/s of linear moves. The xArm's TCP offset must be set (UFACTORY Studio)
    so that its TCP is the hand frame."""

    kind: Literal["none", "xarm", "virtual"] = "none"
    ip: str = "192.168.1.196"
    workspace_low: tuple[float, float, float] = (-0.6, -0.6, 0.0)
    workspace_high: tuple[float, float, float] = (0.6, 0.6, 0.8)
    speed: float = 0.05

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_low, float), np.asarray(self.workspace_high, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise HandConfigError(f"arm.workspace_low < arm.workspace_high (x, y, z in m) per axis, got "
                                  f"{list(self.workspace_low)} and {list(self.workspace_high)}")
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise HandConfigError(f"arm.speed must be > 0 m/s, got {self.speed!r}")


@dataclass(frozen=True)
class LimitsConfig:
    """Safety limits. servo_low, servo_high: [F][J] rad (None: -/+ FingerDesign.moe().servo_limit); never
    wider than the design's limit. watchdog_timeout: s of DAQ silence that trips the watchdog. hold_time: s the
    servos hold their position after a trip before torque goes off. open_circuit_ohm: a reading at or above
    this is an open sensor (a fault)."""

    servo_low: tuple[tuple[float, ...], ...] | None = None
    servo_high: tuple[tuple[float, ...], ...] | None = None
    watchdog_timeout: float = 0.1
    hold_time: float = 0.2
    open_circuit_ohm: float = 1e7

    def __post_init__(self) -> None:
        f, j, _, lim = _layout()
        low, high = self.servo_bounds()
        for key, a in (("limits.servo_low", low), ("limits.servo_high", high)):
            if a.shape != (f, j):
                raise HandConfigError(f"{key} must be [F][J] = {[f, j]} rad, got {a.tolist()!r}")
            if np.any(np.abs(a) > lim + 1e-12) or not np.all(np.isfinite(a)):
                bad = a[np.argmax(~np.isfinite(a) | (np.abs(a) > lim))] if a.size else a
                raise HandConfigError(f"{key}: {float(np.ravel(bad)[0])!r} rad is outside the design's servo "
                                      f"range +-{lim} rad (FingerDesign.servo_limit)")
        if np.any(low >= high):
            fi, ji = (int(i) for i in np.argwhere(low >= high)[0])
            raise HandConfigError(f"limits: finger {fi} servo {ji} has servo_low {low[fi, ji]} >= servo_high "
                                  f"{high[fi, ji]} rad")
        for key in ("watchdog_timeout", "hold_time", "open_circuit_ohm"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0) or (key != "hold_time" and v == 0):
                raise HandConfigError(f"limits.{key} must be > 0, got {v!r}")

    def servo_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low [F, J] rad, high [F, J] rad)."""
        f, j, _, lim = _layout()
        out = []
        for key, value, default in (("servo_low", self.servo_low, -lim), ("servo_high", self.servo_high, lim)):
            if value is None:
                out.append(np.full((f, j), default))
                continue
            try:
                out.append(np.asarray(value, dtype=np.float64))
            except ValueError:
                raise HandConfigError(f"limits.{key} must be [F][J] = {[f, j]} rad, got {_show(value)!r}") from None
        return out[0], out[1]

    def servo_limits(self):
        """The `kinesoft.devices.ServoLimits` every driver checks commands against."""
        from kinesoft.devices.protocols import ServoLimits

        low, high = self.servo_bounds()
        return ServoLimits(low=low, high=high)


@dataclass(frozen=True)
class VirtualOptions:
    """The simulator-backed hand used when `virtual = true` (or no config file): element_size m (None: the
    design's default mesh), gap_seed (the hidden sim-to-real gap), noise_seed (DAQ noise)."""

    element_size: float | None = None
    gap_seed: int = 0
    noise_seed: int = 0


@dataclass(frozen=True)
class HandConfig:
    """Everything needed to open a hand: the servo bus, the strain DAQ, the camera, the arm, the limits.

    virtual: True builds the simulator's VirtualHand (and a virtual camera/arm where those say "virtual")
    instead of the real drivers. source: the file this came from (None: built in code); relative paths in it
    (camera.extrinsics) are resolved against its folder.
    """

    virtual: bool = False
    servos: ServosConfig = field(default_factory=ServosConfig)
    daq: DaqConfig = field(default_factory=DaqConfig)
    camera: CameraDeviceConfig = field(default_factory=CameraDeviceConfig)
    arm: ArmDeviceConfig = field(default_factory=ArmDeviceConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    sim: VirtualOptions = field(default_factory=VirtualOptions)
    source: Path | None = None

    @classmethod
    def virtual_moe(cls, element_size: float | None = None) -> HandConfig:
        """The virtual MOE hand with a virtual depth camera and no arm (what `load_hand_config(None)` gives)."""
        return cls(virtual=True, camera=CameraDeviceConfig(kind="virtual"), sim=VirtualOptions(element_size))

    @property
    def n_fingers(self) -> int:
        return len(self.servos.ids)

    def extrinsics_path(self) -> Path | None:
        """camera.extrinsics resolved against the config file's folder."""
        p = self.camera.extrinsics
        if p is None:
            return None
        p = Path(p).expanduser()
        return p if p.is_absolute() or self.source is None else (Path(self.source).parent / p)


# ---------------------------------------------------------------------------------------------------------------
# TOML -> dataclasses, with errors that name the key and the value
# ---------------------------------------------------------------------------------------------------------------

_SECTIONS = {"servos": ServosConfig, "daq": DaqConfig, "camera": CameraDeviceConfig, "arm": ArmDeviceConfig,
             "limits": LimitsConfig, "sim": VirtualOptions}


def _convert(value: Any, tp: Any, key: str) -> Any:
    """value (from TOML) as type `tp`, or HandConfigError naming key and value."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        errors = []
        for a in args:
            try:
                return _convert(value, a, key)
            except HandConfigError as e:
                errors.append(str(e))
        raise HandConfigError(errors[0])
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise HandConfigError(f"{key} = {value!r}: must be one of {list(typing.get_args(tp))}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise HandConfigError(f"{key} = {value!r}: expected an array")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise HandConfigError(f"{key} = {value!r}: expected {len(args)} values")
        return tuple(_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise HandConfigError(f"{key} = {value!r}: expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise HandConfigError(f"{key} = {value!r}: expected an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise HandConfigError(f"{key} = {value!r}: expected a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise HandConfigError(f"{key} = {value!r}: expected a string")
        return value
    if tp is Path:
        if not isinstance(value, str) or not value:
            raise HandConfigError(f"{key} = {value!r}: expected a file path (string)")
        return Path(value)
    raise TypeError(f"unsupported config type {tp!r} for {key}")


def _build(cls: type, table: Any, where: str) -> Any:
    if not isinstance(table, dict):
        raise HandConfigError(f"[{where}] must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.name != "source"]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise HandConfigError(f"unknown key(s) {', '.join(f'{where}.{k}' for k in unknown)} "
                              f"(allowed in [{where}]: {', '.join(names)})")
    kwargs = {k: _convert(v, hints[k], f"{where}.{k}") for k, v in table.items()}
    try:
        return cls(**kwargs)
    except HandConfigError:
        raise
    except (ValueError, TypeError) as e:
        raise HandConfigError(f"[{where}]: {e}") from e


def parse_hand_config(text: str, source: Path | None = None) -> HandConfig:
    """HandConfig from TOML text (see `load_hand_config`). Raises HandConfigError naming the key and value."""
    what = str(source) if source is not None else "hand config"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise HandConfigError(f"{what} is not valid TOML: {e}") from e
    unknown = sorted(set(data) - {"virtual", *_SECTIONS})
    if unknown:
        raise HandConfigError(f"{what}: unknown key(s)/section(s) {unknown} (allowed: virtual, "
                              f"{', '.join(f'[{s}]' for s in _SECTIONS)})")
    virtual = _convert(data.get("virtual", False), bool, "virtual")
    parts: dict[str, Any] = {}
    try:
        for name, cls in _SECTIONS.items():
            if name in data:
                parts[name] = _build(cls, data[name], name)
    except HandConfigError as e:
        raise HandConfigError(f"{what}: {e}") from None
    if virtual and "camera" not in data:
        parts["camera"] = CameraDeviceConfig(kind="virtual")  # the virtual hand comes with its camera
    return HandConfig(virtual=virtual, source=source, **parts)


def load_hand_config(path: Path | str | None) -> HandConfig:
    """Read a hand config TOML file; None gives the virtual MOE hand (`HandConfig.virtual_moe()`).

    Raises HandConfigError (a ValueError) naming the key and the value for any bad entry, HandConfigNotFound
    (a HandConfigError and a FileNotFoundError) for a missing file.
    """
    if path is None:
        return HandConfig.virtual_moe()
    p = Path(path).expanduser()
    if not p.is_file():
        raise HandConfigNotFound(f"hand config {p} does not exist (an example: {example_config_path()})")
    return parse_hand_config(p.read_text(), source=p)


def example_config_path() -> Path:
    """The documented example config shipped with the package (assets/hand/moe_example.toml)."""
    return Path(str(resources.files("kinesoft") / "assets" / "hand" / "moe_example.toml"))


def open_devices(cfg: HandConfig):
    """Open the hand, camera and arm named by `cfg` as a context manager yielding `Devices` (see
    `kinesoft.devices.real.open_devices`; on exit, an exception or Ctrl-C the servos hold, then go torque off)."""
    from kinesoft.devices.real import open_devices as _open

    return _open(cfg)
