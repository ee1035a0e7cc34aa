"""Hand config TOML: the example loads, defaults follow the MOE design, bad entries are named; open_devices
leaves the hand safe on a normal exit, an exception and Ctrl-C."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from kinesoft.devices.config import (
    DividerConfig,
    HandConfig,
    HandConfigError,
    example_config_path,
    load_hand_config,
    parse_hand_config,
)
from kinesoft.hand import HandDesign


def test_example_config_loads_and_documents_every_key():
    path = example_config_path()
    cfg = load_hand_config(path)
    assert not cfg.virtual and cfg.source == path
    design = HandDesign.moe()
    lim = design.fingers[0].servo_limit
    limits = cfg.limits.servo_limits()
    assert limits.low.shape == (len(design.fingers), design.fingers[0].n_servos)
    np.testing.assert_allclose(limits.high, lim)
    np.testing.assert_allclose(limits.low, -lim)
    assert np.asarray(cfg.daq.channels).shape == (3, 4) and cfg.daq.n_frame_channels == 12
    # every key of every section in the dataclasses appears in the example (set or commented out)
    text = path.read_text()
    import dataclasses

    for section in ("servos", "daq", "camera", "arm", "limits", "sim"):
        for f in dataclasses.fields(type(getattr(cfg, section))):
            if dataclasses.is_dataclass(f.type) or f.name == "divider":
                continue
            assert f"{f.name} =" in text, f"example config does not document {section}.{f.name}"
    for f in dataclasses.fields(DividerConfig):
        assert f"{f.name} =" in text


def test_none_and_virtual_flag_give_the_virtual_hand(tmp_path):
    cfg = load_hand_config(None)
    assert cfg.virtual and cfg.camera.kind == "virtual" and cfg.arm.kind == "none"
    p = tmp_path / "v.toml"
    p.write_text("virtual = true\n[sim]\nelement_size = 0.008\n")
    cfg = load_hand_config(p)
    assert cfg.virtual and cfg.sim.element_size == pytest.approx(0.008) and cfg.camera.kind == "virtual"


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ('[servos]\nbaudrate = "fast"\n', ["servos.baudrate", "'fast'", "integer"]),
        ("[servos]\nids = [[1, 2], [3, 4], [5, 5]]\n", ["servos.ids", "[5]"]),
        ("[servos]\nids = [[1, 2], [3, 4]]\n", ["servos.ids", "[3, 2]"]),
        ("[servos]\nids = [[1, 2], [3, 4], [5]]\n", ["servos.ids", "[3, 2]", "[5]"]),
        ("[limits]\nservo_low = [[-1, -1], [-1], [-1, -1]]\n", ["limits.servo_low", "[3, 2]"]),
        ("[servos]\ndirection = [[1, 1], [1, 0], [1, 1]]\n", ["servos.direction", "0"]),
        ("[servos]\nzero_offset_ticks = [[2048, 5000], [2048, 2048], [2048, 2048]]\n", ["zero_offset_ticks", "5000"]),
        ("[servos]\ncurrent_limit = -1\n", ["servos.current_limit", "-1"]),
        ("[servos]\nbaud = 57600\n", ["servos.baud", "allowed"]),
        ('[daq]\nmode = "json"\n', ["daq.mode", "'json'", "binary"]),
        ("[daq]\nchannels = [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 0]]\n", ["daq.channels", "[0]"]),
        ("[daq]\nframe_channels = 8\n", ["daq.frame_channels", "11"]),
        ("[daq.divider]\nreference_ohm = 0\n", ["reference_ohm", "0"]),
        ("[daq.divider]\nadc_bits = 20\n", ["adc_bits", "20", "count_bytes"]),
        ('[camera]\nkind = "realsense"\n', ["camera.extrinsics"]),
        ('[camera]\nkind = "kinect"\n', ["camera.kind", "'kinect'"]),
        ("[arm]\nworkspace_low = [0.0, 0.0, 1.0]\n", ["workspace_low", "1.0"]),
        ("[limits]\nservo_high = [[2.0, 1.0], [1.0, 1.0], [1.0, 1.0]]\n", ["servo_high", "2.0", "1.5"]),
        ("[limits]\nservo_low = [[1.0, -1.0], [-1.0, -1.0], [-1.0, -1.0]]\nservo_high = [[0.5, 1.0], [1.0, 1.0], "
         "[1.0, 1.0]]\n", ["finger 0 servo 0", "1.0", "0.5"]),
        ("[limits]\nwatchdog_timeout = 0\n", ["watchdog_timeout", "0"]),
        ("virtual = 1\n", ["virtual", "true or false"]),
        ("[servo]\nport = 'x'\n", ["servo", "[servos]"]),
        ("[servos\n", ["not valid TOML"]),
    ],
)
def test_parse_errors_name_key_and_value(tmp_path, text, needles):
    p = tmp_path / "hand.toml"
    p.write_text(text)
    with pytest.raises(HandConfigError) as e:
        load_hand_config(p)
    msg = str(e.value)
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"


def test_missing_file_names_the_path_and_the_example(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.toml.*moe_example.toml") as e:
        load_hand_config(tmp_path / "nope.toml")
    assert isinstance(e.value, HandConfigError)  # the CLI reports it as a usage error, not a traceback


def test_values_arrive_typed_and_extrinsics_resolve_next_to_the_file(tmp_path):
    (tmp_path / "cam.json").write_text(json.dumps({"camera_to_hand": np.eye(4).tolist()}))
    p = tmp_path / "hand.toml"
    p.write_text('[servos]\nport = "/dev/ttyX"\nbaudrate = 57600\ndirection = [[1, -1], [1, -1], [-1, 1]]\n'
                 '[camera]\nkind = "realsense"\nextrinsics = "cam.json"\n'
                 "[limits]\nservo_low = [[-1, -1], [-1, -1], [-1, -1]]\n")
    cfg = load_hand_config(p)
    assert cfg.servos.port == "/dev/ttyX" and cfg.servos.baudrate == 57600
    assert cfg.servos.direction[2] == (-1, 1)
    assert cfg.extrinsics_path() == tmp_path / "cam.json"
    low, high = cfg.limits.servo_bounds()
    assert low.dtype == np.float64 and np.all(low == -1.0) and np.all(high == 1.5)


def test_divider_round_trip_and_rails():
    d = DividerConfig(supply_v=3.3, reference_ohm=10e3, adc_bits=16)
    r = np.array([1e3, 10e3, 33e3, 100e3])
    back = d.counts_to_ohm(d.ohm_to_counts(r))
    np.testing.assert_allclose(back, r, rtol=0.02)  # 16-bit quantisation of the divider
    assert np.isposinf(d.counts_to_ohm(d.full_scale))  # node at the rail: open sensor
    assert d.counts_to_ohm(0) == 0.0  # shorted sensor
    hi = DividerConfig(sensor_side="high", adc_bits=16)
    np.testing.assert_allclose(hi.counts_to_ohm(hi.ohm_to_counts(r)), r, rtol=0.02)
    assert np.isposinf(hi.counts_to_ohm(0))


def test_example_parses_with_tomllib_and_matches_defaults():
    data = tomllib.loads(example_config_path().read_text())
    cfg = parse_hand_config(example_config_path().read_text())
    default = HandConfig()
    assert cfg.servos == default.servos and cfg.daq == default.daq and cfg.limits == default.limits
    assert data["servos"]["ids"] == [list(r) for r in default.servos.ids]


# -- open_devices: always safe ------------------------------------------------------------------------------


class _Spy:
    """Wraps a VirtualHand and logs release/close (what open_devices must do on the way out)."""

    def __init__(self, hand, log):
        self._hand, self.log = hand, log

    def __getattr__(self, name):
        return getattr(self._hand, name)

    def release_servos(self):
        self.log.append("release")
        self._hand.release_servos()

    def close(self):
        self.log.append("close")
        self._hand.close()


@pytest.mark.parametrize("how", ["normal", "error", "ctrl-c"])
def test_open_devices_releases_and_closes_on_every_exit(monkeypatch, how):
    from kinesoft.devices import real

    calls: list[str] = []
    orig = real._build

    def build(cfg, stack):
        dev = orig(cfg, stack)
        dev.hand = _Spy(dev.hand, calls)
        return dev

    monkeypatch.setattr(real, "_build", build)
    cfg = HandConfig.virtual_moe(element_size=8e-3)
    expected = {"normal": None, "error": RuntimeError, "ctrl-c": KeyboardInterrupt}[how]
    seen = {}

    def body():
        with real.open_devices(cfg) as dev:
            seen["dev"] = dev
            dev.add_cleanup(lambda reason: calls.append(f"cleanup:{reason}"))
            dev.hand.command_servos(np.zeros((3, 2)))
            if how == "error":
                raise RuntimeError("boom")
            if how == "ctrl-c":
                raise KeyboardInterrupt

    if expected is None:
        body()
    else:
        with pytest.raises(expected):
            body()
    reason = seen["dev"].exit_reason
    assert reason == {"normal": "run finished", "error": "error: RuntimeError: boom",
                      "ctrl-c": "interrupted (Ctrl-C)"}[how]
    # cleanup (episode flush) first, then the servos released, then closed
    assert calls == [f"cleanup:{reason}", "release", "close"]


def test_failing_cleanup_does_not_skip_the_release(monkeypatch):
    from kinesoft.devices import real

    calls: list[str] = []
    orig = real._build
    monkeypatch.setattr(real, "_build", lambda cfg, stack: _wrap(orig(cfg, stack), calls))
    with real.open_devices(HandConfig.virtual_moe(element_size=8e-3)) as dev:
        dev.add_cleanup(lambda reason: (_ for _ in ()).throw(OSError("disk full")))
    assert calls == ["release", "close"]


def _wrap(dev, calls):
    dev.hand = _Spy(dev.hand, calls)
    return dev
