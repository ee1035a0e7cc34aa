"""DynamixelHand through the real dynamixel_sdk against the byte-level Protocol 2.0 emulator on a pty: limits
written into the servos, no out-of-limit goal on the bus, hardware errors by finger and servo, the watchdog and
Ctrl-C ending in torque off."""

from __future__ import annotations

import math
import random
import time
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("dynamixel_sdk")
pytest.importorskip("serial")


from ptys import have_pty, wait_until  # noqa: E402

if not have_pty():  # the emulators need pseudo-terminals (Linux, macOS)
    pytest.skip("no pseudo-terminals on this platform", allow_module_level=True)

import dynamixel_sdk as sdk  # noqa: E402

from kinesoft.devices import CommandRangeError, DeviceError  # noqa: E402
from kinesoft.devices import dynamixel as dx  # noqa: E402
from kinesoft.devices.config import DaqConfig, HandConfig, LimitsConfig, ServosConfig  # noqa: E402
from kinesoft.devices.emulators.dynamixel import (  # noqa: E402
    DynamixelEmulator,
    crc16,
    make_packet,
    stuff,
    unstuff,
)

IDS = ((11, 12), (13, 14), (15, 16))
OFFSETS = ((2048, 2048), (1900, 2200), (2048, 2000))
DIRECTIONS = ((1, -1), (1, 1), (-1, 1))
# narrower than the design's +-1.5 rad, asymmetric, so a direction or offset mistake shows
LOW = ((-1.0, -1.2), (-0.5, -1.5), (-1.0, -0.8))
HIGH = ((1.2, 0.6), (1.5, 1.0), (0.4, 1.1))


def _servos(port: str, **kw) -> ServosConfig:
    return ServosConfig(port=port, baudrate=57600, ids=IDS, zero_offset_ticks=OFFSETS, direction=DIRECTIONS,
                        current_limit=0.5, retries=3, latency_timer_ms=50.0, **kw)  # a loaded CI machine is slow


def _limits() -> LimitsConfig:
    return LimitsConfig(servo_low=LOW, servo_high=HIGH)


def _expected_ticks(f: int, j: int) -> tuple[int, int]:
    """Min/Max Position Limit ticks computed here from first principles (4096 ticks per turn)."""
    k = 4096 / (2 * math.pi)
    a = OFFSETS[f][j] + DIRECTIONS[f][j] * LOW[f][j] * k
    b = OFFSETS[f][j] + DIRECTIONS[f][j] * HIGH[f][j] * k
    return math.ceil(min(a, b) - 1e-9), math.floor(max(a, b) + 1e-9)


@pytest.fixture
def emu():
    with DynamixelEmulator(ids=[i for row in IDS for i in row]) as e:
        yield e


@pytest.fixture
def hand(emu):
    h = dx.DynamixelHand(_servos(emu.port_name), _limits().servo_limits())
    yield h
    h.close()


def test_crc_and_stuffing_agree_with_the_sdk():
    ph = sdk.PacketHandler(2.0)
    rng = random.Random(0)
    for _ in range(50):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        assert crc16(data) == ph.updateCRC(0, list(data), len(data))
    body = bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0x07, 0xFF, 0xFF, 0xFD])
    assert stuff(body) == bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0x07, 0xFF, 0xFF, 0xFD, 0xFD])
    assert unstuff(stuff(body)) == body
    pkt = list(make_packet(3, 0x55, body[1:]))
    # the SDK's own un-stuffing of the packet gives back the parameters
    out = ph.removeStuffing(pkt)
    length = out[5] | out[6] << 8
    assert bytes(out[7:7 + length - 2]) == body


def test_limits_written_into_each_servo_with_torque_off_first(emu):
    for i in emu._servos:  # servos left powered by a previous run: EEPROM is locked until torque goes off
        emu.servo(i).put(dx.ADDR_TORQUE_ENABLE, 1, 1)
    h = dx.DynamixelHand(_servos(emu.port_name), _limits().servo_limits())
    try:
        for f in range(3):
            for j in range(2):
                lo, hi = _expected_ticks(f, j)
                i = IDS[f][j]
                assert emu.read(i, dx.ADDR_MIN_POSITION_LIMIT, 4) == lo
                assert emu.read(i, dx.ADDR_MAX_POSITION_LIMIT, 4) == hi
                assert emu.read(i, dx.ADDR_CURRENT_LIMIT, 2) == int(0.5 / 2.69e-3)
                assert emu.read(i, dx.ADDR_OPERATING_MODE, 1) == dx.OPERATING_MODE_POSITION
                assert not emu.torque(i)
        # the servo itself now refuses a goal outside its limits (what a buggy caller bypassing us would get)
        port = sdk.PortHandler(emu.port_name)
        assert emu.goal_log == []
    finally:
        h.close()
    port.openPort()
    port.setBaudRate(57600)
    ph = sdk.PacketHandler(2.0)
    lo, hi = _expected_ticks(0, 0)
    _, err = ph.write4ByteTxRx(port, IDS[0][0], dx.ADDR_GOAL_POSITION, hi + 5)
    port.closePort()
    assert err & 0x7F == 6  # Data Limit Error
    assert emu.goal_log == [(IDS[0][0], hi + 5, False)]


def test_implements_the_hand_protocol(emu, daq_emu):
    from kinesoft.devices import Hand
    from kinesoft.devices.daq import SerialStrainDAQ

    daq = SerialStrainDAQ(DaqConfig(port=daq_emu.port_name))
    h = dx.DynamixelHand(_servos(emu.port_name), _limits().servo_limits(), daq=daq)
    try:
        assert isinstance(h, Hand)
        h._port.setPacketTimeout(11)  # the SDK's wait for a status packet follows servos.latency_timer_ms
        assert h._port.packet_timeout == pytest.approx(11 * h._port.tx_time_per_byte + 2 * 50.0 + 2.0)
        assert (h.n_fingers, h.n_sensors) == (3, 4)
        r, _ = h.read_resistance()
        np.testing.assert_allclose(r, 20e3, rtol=3e-3)
        np.testing.assert_allclose(h.servo_limits.high, HIGH)
    finally:
        h.close()
    assert not daq._thread.is_alive()  # closing the hand closed its DAQ
    with pytest.raises(DeviceError, match="closed"):
        h.command_servos(np.zeros((3, 2)))


def test_commands_reach_the_servos_and_present_position_follows(emu, hand):
    target = np.array([[0.3, -0.4], [1.0, 0.2], [-0.7, 0.5]])
    hand.command_servos(target)
    # a sync write has no status packet: wait until the emulator has taken it off the bus
    assert _wait(lambda: len(emu.goal_log) == 12)  # 6 from enabling torque (goal = present), 6 commanded
    goals = {i: t for i, t, ok in emu.goal_log[-6:]}
    for f in range(3):
        for j in range(2):
            want = OFFSETS[f][j] + DIRECTIONS[f][j] * target[f, j] * 4096 / (2 * math.pi)
            assert abs(goals[IDS[f][j]] - want) <= 0.5
            assert emu.torque(IDS[f][j])
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        st = hand.servo_state()
        if np.allclose(st.position, target, atol=2 * dx.RAD_PER_TICK):
            break
        time.sleep(0.02)
    np.testing.assert_allclose(st.position, target, atol=2 * dx.RAD_PER_TICK)
    assert np.all(st.current > 0) or np.all(np.abs(st.current) > 0)  # holding current, sign by direction
    assert st.hardware_error.tolist() == [[0, 0]] * 3 and st.torque.all()
    hand.release_servos()
    assert not any(emu.torque(i) for row in IDS for i in row)


def test_no_out_of_limit_command_reaches_the_bus(emu, hand):
    """Random commands (in range, out of range, NaN, inf, wrong shape): every rejected one raises before any
    byte is sent; every goal the emulator saw lies inside the servo's own limits and was accepted."""
    rng = np.random.default_rng(0)
    low, high = np.array(LOW), np.array(HIGH)
    sent_ok = 0
    for k in range(60):
        a = rng.uniform(low - 0.3, high + 0.3)
        if k % 10 == 3:
            a[rng.integers(3), rng.integers(2)] = np.nan
        if k % 10 == 7:
            a[rng.integers(3), rng.integers(2)] = -np.inf
        bad = ~np.isfinite(a) | (a < low) | (a > high)
        before = len(emu.goal_log)
        if k % 15 == 14:
            with pytest.raises(CommandRangeError):
                hand.command_servos(a[:2])
            assert len(emu.goal_log) == before
            continue
        if bad.any():
            with pytest.raises(CommandRangeError, match="finger .* servo .* rad"):
                hand.command_servos(a)
            assert len(emu.goal_log) == before, "a rejected command reached the bus"
        else:
            hand.command_servos(a)
            sent_ok += 1
            assert _wait(lambda n=before: len(emu.goal_log) > n)
    assert sent_ok >= 5  # the test exercised both sides
    # the limits themselves are allowed, exactly
    hand.command_servos(low)
    hand.command_servos(high)
    n_expected = 6 * (1 + sent_ok + 2)  # torque-on goal, each accepted command, the two limit commands
    assert _wait(lambda: len(emu.goal_log) >= n_expected)
    time.sleep(0.05)
    assert len(emu.goal_log) == n_expected, "something other than the accepted commands reached the bus"
    assert all(ok for _, _, ok in emu.goal_log)
    for i, t, _ in emu.goal_log:
        f, j = next((f, j) for f in range(3) for j in range(2) if IDS[f][j] == i)
        lo, hi = _expected_ticks(f, j)
        assert lo <= t <= hi


def test_hypothesis_commands_never_leave_the_limits(emu, hand):
    hyp = pytest.importorskip("hypothesis")
    st = pytest.importorskip("hypothesis.strategies")
    low, high = np.array(LOW), np.array(HIGH)
    floats = st.one_of(st.floats(min_value=-3.0, max_value=3.0), st.sampled_from([np.nan, np.inf, -np.inf]))
    # The first command turns the torque on, and that first writes goal := present position: a second sync write
    # of six goals, which lands after the command returns (a sync write has no reply) and once landed in the next
    # example, under load, as a leak (CI, session 10). Engage before the examples, so each sends one sync write.
    hand.command_servos(np.zeros((3, 2)))
    assert _wait(lambda: len(emu.goal_log) >= 12)

    @hyp.settings(max_examples=40, deadline=None, database=None, derandomize=True)
    @hyp.given(st.lists(floats, min_size=6, max_size=6))
    def check(values):
        a = np.array(values).reshape(3, 2)
        before = len(emu.goal_log)
        ok = np.all(np.isfinite(a)) and np.all(a >= low) and np.all(a <= high)
        if ok:
            hand.command_servos(a)
            # The emulator logs the sync write from its own thread: wait for this command's six goals, so the
            # next example's count starts after them (else they land mid-example and look like a leak).
            assert _wait(lambda: len(emu.goal_log) >= before + 6)
        else:
            with pytest.raises(CommandRangeError):
                hand.command_servos(a)
            assert len(emu.goal_log) == before

    check()
    time.sleep(0.05)  # let the last sync writes land
    assert emu.goal_log and all(ok for _, _, ok in emu.goal_log)


def test_byte_stuffed_status_packets_decode(emu, hand):
    # Present Velocity -1 (FF FF FF FF) then Present Position 0x7FD (FD 07 ..) puts FF FF FD inside the status
    # packet's parameters: the emulator must stuff it, the SDK unstuff it.
    s = emu.servo(IDS[0][0])
    s.put(dx.ADDR_PRESENT_VELOCITY, 4, -1)
    s.put(dx.ADDR_PRESENT_POSITION, 4, 0x7FD)
    st = hand.servo_state()
    assert st.position[0, 0] == pytest.approx((0x7FD - OFFSETS[0][0]) * dx.RAD_PER_TICK)
    assert st.velocity[0, 0] == pytest.approx(-dx.VELOCITY_UNIT_RAD_S)


def test_hardware_error_reported_by_finger_and_servo(emu, hand):
    hand.command_servos(np.zeros((3, 2)))
    emu.inject_hardware_error(IDS[1][1], dx.HW_ERROR_OVERLOAD | dx.HW_ERROR_OVERHEATING)
    faults = hand.hardware_errors()
    assert [(x.finger, x.servo, x.dxl_id) for x in faults] == [(1, 1, IDS[1][1])]
    text = str(faults[0])
    assert "finger 1 servo 1 (ID 14)" in text and "overload" in text and "overheating" in text
    assert hand.servo_state().hardware_error[1, 1] == 0x24


def test_missing_servo_and_error_at_start_are_named(emu):
    cfg = _servos(emu.port_name)
    bad = replace(cfg, ids=((11, 12), (13, 14), (15, 99)), retries=0)
    with pytest.raises(DeviceError, match=r"finger 2 servo 1 \(ID 99\)"):
        dx.DynamixelHand(bad, _limits().servo_limits())
    emu.inject_hardware_error(IDS[0][1], dx.HW_ERROR_ELECTRICAL_SHOCK)
    with pytest.raises(DeviceError, match=r"finger 0 servo 1 \(ID 12\).*electrical shock"):
        dx.DynamixelHand(cfg, _limits().servo_limits())


def test_offset_that_cannot_hold_the_limits_is_refused(emu):
    cfg = replace(_servos(emu.port_name), zero_offset_ticks=((100, 2048), (2048, 2048), (2048, 2048)))
    with pytest.raises(ValueError, match="finger 0 servo 0.*zero_offset_ticks 100"):
        dx.DynamixelHand(cfg, _limits().servo_limits())


# -- watchdog and open_devices on both emulators ------------------------------------------------------------


@pytest.fixture
def daq_emu(tmp_path):
    from kinesoft.devices.emulators.daq import StrainDAQEmulator

    with StrainDAQEmulator(DaqConfig(), np.full((3, 4), 20e3), link_path=tmp_path / "daq") as e:
        yield e


def _hand_config(emu, daq_emu, watchdog_timeout: float = 0.1) -> HandConfig:
    return HandConfig(servos=_servos(emu.port_name), daq=DaqConfig(port=daq_emu.port_name, reconnect_interval=0.05),
                      limits=replace(_limits(), hold_time=0.05, watchdog_timeout=watchdog_timeout))


def _all_torque_off(emu) -> bool:
    return not any(emu.torque(i) for row in IDS for i in row)


def _wait(pred) -> bool:
    return wait_until(pred, timeout=2.0)


@pytest.mark.parametrize("fault", ["daq_silent", "sensor_fault", "servo_error"])
def test_watchdog_trips_to_torque_off(emu, daq_emu, fault):
    from kinesoft.devices.real import open_devices

    with open_devices(_hand_config(emu, daq_emu)) as dev:
        dev.hand.read_resistance()
        dev.hand.command_servos(np.zeros((3, 2)))
        assert not _all_torque_off(emu)
        time.sleep(0.15)
        assert dev.watchdog.trip is None  # a healthy hand does not trip
        if fault == "daq_silent":
            daq_emu.pause(1.0)
        elif fault == "sensor_fault":
            daq_emu.set_sensor(2, 3, np.inf)  # finger 2 sensor 3 comes open
        else:
            emu.inject_hardware_error(IDS[0][0], dx.HW_ERROR_OVERLOAD)
        n_writes = len(emu.write_log)
        assert _wait(lambda: dev.watchdog.trip is not None)
        assert _wait(lambda: _all_torque_off(emu)), "watchdog did not turn torque off"
        # first hold (goal := present position on every servo), then torque off
        after = emu.write_log[n_writes:]
        holds = [k for k, (_, addr, _) in enumerate(after) if addr == dx.ADDR_GOAL_POSITION]
        offs = [k for k, (_, addr, data) in enumerate(after) if addr == dx.ADDR_TORQUE_ENABLE and data == b"\x00"]
        assert len(holds) >= 5 and len(offs) >= 5 and max(holds) < min(offs), after
        trip = dev.watchdog.trip
        assert trip.kind == fault
        if fault == "sensor_fault":
            assert "finger 2 sensor 3" in trip.reason and "open_circuit" in trip.reason
        if fault == "servo_error":
            assert "finger 0 servo 0 (ID 11)" in trip.reason and "overload" in trip.reason
        if fault == "daq_silent":
            assert "100 ms" in trip.reason
        with pytest.raises(DeviceError, match="watchdog"):
            dev.hand.command_servos(np.zeros((3, 2)))
    assert dev.exit_reason.startswith("watchdog:")


@pytest.mark.parametrize("how", ["ctrl-c", "error", "sigterm"])
def test_interrupt_inside_open_devices_turns_torque_off(emu, daq_emu, how):
    import os
    import signal

    from kinesoft.devices.real import open_devices

    flushed = []
    previous_handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(ZeroDivisionError if how == "error" else KeyboardInterrupt):
        # a lenient watchdog: this test is about the exit path, not about a starved emulator thread tripping it
        with open_devices(_hand_config(emu, daq_emu, watchdog_timeout=1.0)) as dev:
            dev.add_cleanup(lambda reason: flushed.append((reason, _all_torque_off(emu))))
            dev.hand.command_servos(np.full((3, 2), 0.2))
            assert not _all_torque_off(emu)
            if how == "ctrl-c":
                raise KeyboardInterrupt
            if how == "sigterm":
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1.0)  # the handler raises here
            _ = 1 / 0
    assert _all_torque_off(emu)
    # the episode flush ran first, while the servos were still holding
    assert flushed and flushed[0][1] is False
    want = {"ctrl-c": "interrupted (Ctrl-C)", "sigterm": "terminated (SIGTERM)",
            "error": "error: ZeroDivisionError: division by zero"}[how]
    assert dev.exit_reason == want
    assert signal.getsignal(signal.SIGTERM) is previous_handler  # open_devices restored it
    with pytest.raises(DeviceError):
        dev.hand.command_servos(np.zeros((3, 2)))


def test_current_based_position_mode_caps_the_current(emu):
    h = dx.DynamixelHand(_servos(emu.port_name, mode="current_position"), _limits().servo_limits())
    try:
        units = int(0.5 / 2.69e-3)
        for row in IDS:
            for i in row:
                assert emu.read(i, dx.ADDR_OPERATING_MODE, 1) == dx.OPERATING_MODE_CURRENT_POSITION
                assert emu.read(i, dx.ADDR_GOAL_CURRENT, 2) == units
        # the servo ignores position limits in this mode: the software check is what keeps a bad goal off the bus
        n = len(emu.goal_log)
        with pytest.raises(CommandRangeError):
            h.command_servos(np.array(HIGH) + 0.1)
        time.sleep(0.05)
        assert len(emu.goal_log) == n
    finally:
        h.close()


def test_torque_comes_back_without_a_jump_after_release(emu, hand):
    """Kinesthetic teaching: release, a person moves the finger, then the next command re-enables torque with
    the goal first set to where the servo now is."""
    hand.command_servos(np.zeros((3, 2)))
    hand.release_servos()
    assert not any(emu.torque(i) for row in IDS for i in row)
    moved = emu.servo(IDS[2][0])
    moved.put(dx.ADDR_PRESENT_POSITION, 4, 2100)  # pushed by hand while released
    n = len(emu.write_log)
    hand.command_servos(np.full((3, 2), 0.1))
    assert _wait(lambda: sum(1 for i, a, _ in emu.write_log[n:] if a == dx.ADDR_GOAL_POSITION) >= 12)
    writes = [(k, a, d) for k, (i, a, d) in enumerate(emu.write_log[n:]) if i == IDS[2][0]]
    goal_at, _, first = next(w for w in writes if w[1] == dx.ADDR_GOAL_POSITION)
    first_goal = int.from_bytes(first, "little")
    torque_on = next(k for k, a, _ in writes if a == dx.ADDR_TORQUE_ENABLE)
    assert first_goal == 2100 and goal_at < torque_on  # goal := present, before torque on
    assert all(emu.torque(i) for row in IDS for i in row)
