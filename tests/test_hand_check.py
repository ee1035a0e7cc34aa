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
    pytest.importorskip("dynamixel_sdk")
    pytest.importorskip("serial")
    from kinesoft.devices.config import DaqConfig
    from kinesoft.devices.emulators.daq import StrainDAQEmulator
    from kinesoft.devices.emulators.dynamixel import DynamixelEmulator

    r = np.linspace(8e3, 30e3, 12).reshape(3, 4)
    noise = np.full((3, 4), 0.002)
    with DynamixelEmulator(ids=range(1, 7)) as servos, StrainDAQEmulator(DaqConfig(), r, noise=noise) as daq:
        toml = tmp_path / "hand.toml"
        toml.write_text(f'[servos]\nport = "{servos.port_name}"\nbaudrate = 57600\n'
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
