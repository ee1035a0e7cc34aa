"""An emulated MOE hand to try the real-hand code path without hardware:

    python -m kinesoft.devices.emulators [--dir DIR]
    kinesoft hand check --config DIR/hand.toml          # in another terminal

Starts the Dynamixel emulator (IDs 1-6) and the strain DAQ emulator (400 Hz binary frames, 12 sensors of
8-30 kohm with 0.2 % noise) on pseudo-terminals linked as DIR/ttyDXL and DIR/ttyDAQ, writes DIR/hand.toml
pointing at them, and serves until Ctrl-C.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from kinesoft.devices.config import DaqConfig
from kinesoft.devices.emulators.daq import StrainDAQEmulator
from kinesoft.devices.emulators.dynamixel import DynamixelEmulator


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m kinesoft.devices.emulators", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", type=Path, default=None, help="where the port links and hand.toml go (default: a "
                                                            "new temporary folder)")
    args = ap.parse_args()
    folder = args.dir or Path(tempfile.mkdtemp(prefix="kinesoft-emulated-hand-"))
    folder.mkdir(parents=True, exist_ok=True)
    r = np.linspace(8e3, 30e3, 12).reshape(3, 4)
    with DynamixelEmulator(link_path=folder / "ttyDXL") as servos, \
            StrainDAQEmulator(DaqConfig(), r, noise=0.002, link_path=folder / "ttyDAQ") as daq:
        toml = folder / "hand.toml"
        toml.write_text(f'# emulated MOE hand (python -m kinesoft.devices.emulators)\n[servos]\nport = '
                        f'"{servos.port_name}"\nlatency_timer_ms = 50.0\n[daq]\nport = "{daq.port_name}"\n')
        print(f"emulated hand: servos on {servos.port_name}, DAQ on {daq.port_name}\n"
              f"  kinesoft hand check --config {toml}\nCtrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
