"""Shared by the tests that talk to the device emulators over pseudo-terminals (test_daq, test_dynamixel)."""

from __future__ import annotations

import os
import time


def have_pty() -> bool:
    """True where os.openpty works (Linux, macOS): the emulators need pseudo-terminals."""
    try:
        m, s = os.openpty()
    except OSError:
        return False
    os.close(m)
    os.close(s)
    return True


def wait_until(pred, timeout: float) -> bool:
    """Poll pred() every 10 ms for up to `timeout` s (the emulator and the driver run in other threads)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()
