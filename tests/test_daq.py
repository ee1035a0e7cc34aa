"""SerialStrainDAQ through pyserial against the DAQ emulator on a pty at 400 Hz: frame formats, counts -> ohm,
the channel map, garbage, checksum errors, dropouts, disconnect/reconnect, faults by finger and sensor."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("serial")


from ptys import have_pty, wait_until  # noqa: E402

if not have_pty():  # the emulators need pseudo-terminals (Linux, macOS)
    pytest.skip("no pseudo-terminals on this platform", allow_module_level=True)

from kinesoft.devices import DeviceError  # noqa: E402
from kinesoft.devices.config import DaqConfig, DividerConfig  # noqa: E402
from kinesoft.devices.daq import SerialStrainDAQ, crc16_ccitt, encode_frame  # noqa: E402
from kinesoft.devices.emulators.daq import StrainDAQEmulator  # noqa: E402
from kinesoft.sensing import FaultKind  # noqa: E402

R = np.linspace(5e3, 50e3, 12).reshape(3, 4)  # ohm, a different value per sensor so a mapping error shows
# a shuffled channel map: finger f sensor s on channel MAP[f][s]
MAP = ((3, 0, 7, 1), (2, 11, 4, 9), (5, 10, 6, 8))


def _wait(pred) -> bool:
    return wait_until(pred, timeout=3.0)


def test_crc_is_ccitt_false_and_frame_layout():
    assert crc16_ccitt(b"123456789") == 0x29B1  # the CRC-16/CCITT-FALSE check value
    f = encode_frame(0x0102, [1, 2, 0xFFFF], count_bytes=2)
    assert f[:2] == b"\xa5\x5a" and f[2:4] == b"\x02\x01" and len(f) == 2 + 2 + 6 + 2
    assert f[4:6] == b"\x01\x00" and f[8:10] == b"\xff\xff"
    assert int.from_bytes(f[-2:], "little") == crc16_ccitt(f[2:-2])


@pytest.mark.parametrize(("mode", "count_bytes", "bits"), [("binary", 2, 12), ("binary", 3, 20), ("csv", 2, 16)])
def test_stream_through_the_channel_map_to_ohm(tmp_path, mode, count_bytes, bits):
    cfg = DaqConfig(mode=mode, count_bytes=count_bytes, channels=MAP, divider=DividerConfig(adc_bits=bits))
    with StrainDAQEmulator(cfg, R) as emu, SerialStrainDAQ(replace(cfg, port=emu.port_name)) as daq:
        r, t = daq.read_resistance()
        assert r.shape == (3, 4)
        np.testing.assert_allclose(r, R, rtol=3e-3 if bits == 12 else 1e-4)  # ADC quantisation
        assert abs(t - time.monotonic()) < 1.0
        assert daq.wait_samples(120, timeout=3.0)
        st = daq.stats()
        assert st.dropouts == 0 and st.checksum_errors == 0 and st.garbage == 0 and st.connected
        # ~400 Hz; the bounds are wide because the emulator thread shares a loaded machine (lost frames are
        # checked exactly above, through the sequence counter)
        assert 150 < st.rate < 800, st.rate
        ts, rr = daq.recent(0.2)
        assert rr.shape[1:] == (3, 4) and len(ts) > 20 and np.all(np.diff(ts) >= 0)


def test_garbage_checksum_errors_and_dropouts_are_counted(tmp_path):
    cfg = DaqConfig()
    with StrainDAQEmulator(cfg, R) as emu, SerialStrainDAQ(replace(cfg, port=emu.port_name)) as daq:
        daq.read_resistance()
        assert daq.wait_samples(20, 2.0)
        emu.inject_garbage(77)
        emu.inject_bad_checksum(4)
        emu.drop(9)
        assert _wait(lambda: emu.sent["bad_checksum"] == 4 and daq.stats().checksum_errors == 4)
        assert daq.wait_samples(40, 2.0)
        st = daq.stats()
        frame = len(encode_frame(0, np.zeros(12, int)))
        assert st.checksum_errors == 4
        # bytes outside a valid frame: the injected noise and the bodies of the 4 corrupted frames
        assert st.garbage == 77 + 4 * (frame - 2)
        # a sequence gap for each dropped sample and each corrupted frame (it never arrived as a sample)
        assert st.dropouts == 9 + 4
        np.testing.assert_allclose(daq.read_resistance()[0], R, rtol=3e-3)  # good samples still decode


def test_csv_garbage_and_dropouts(tmp_path):
    cfg = DaqConfig(mode="csv")
    with StrainDAQEmulator(cfg, R) as emu, SerialStrainDAQ(replace(cfg, port=emu.port_name)) as daq:
        daq.read_resistance()
        emu.inject_garbage(5)
        emu.drop(3)
        assert _wait(lambda: daq.stats().garbage == 5 and daq.stats().dropouts == 3)
        np.testing.assert_allclose(daq.read_resistance()[0], R, rtol=3e-3)


def test_disconnect_and_reconnect(tmp_path):
    cfg = DaqConfig(reconnect_interval=0.05)
    with StrainDAQEmulator(cfg, R, link_path=tmp_path / "ttyDAQ") as emu, \
            SerialStrainDAQ(replace(cfg, port=emu.port_name)) as daq:
        daq.read_resistance()
        emu.disconnect(0.3)
        assert _wait(lambda: not daq.stats().connected or daq.stats().disconnects == 1)
        assert _wait(lambda: daq.age() > 0.2)  # silent while unplugged (what trips the watchdog)
        assert _wait(lambda: daq.stats().reconnects == 1 and daq.age() < 0.05)
        st = daq.stats()
        assert st.disconnects == 1 and st.connected
        np.testing.assert_allclose(daq.read_resistance()[0], R, rtol=3e-3)
        # the re-plugged board restarts its counter: not counted as 60 000 dropouts
        assert st.dropouts == 0


def test_open_short_and_missing_port(tmp_path):
    cfg = DaqConfig()
    r = R.copy()
    r[1, 2] = np.inf  # open sensor: the divider node sits at the rail
    r[2, 0] = 0.0  # shorted sensor
    with StrainDAQEmulator(cfg, r) as emu, SerialStrainDAQ(replace(cfg, port=emu.port_name)) as daq:
        got, _ = daq.read_resistance()
        assert np.isposinf(got[1, 2]) and got[2, 0] == 0.0
        faults = {(f.finger, f.sensor): f.kind for f in daq.latest_faults()}
        assert faults == {(1, 2): FaultKind.OPEN_CIRCUIT, (2, 0): FaultKind.NON_POSITIVE}
    daq = SerialStrainDAQ(replace(cfg, port=str(tmp_path / "nothing"), reconnect_interval=0.05))
    try:
        with pytest.raises(DeviceError, match="nothing.*cannot open"):
            daq.read_resistance(timeout=0.2)
    finally:
        daq.close()
