"""Byte-level emulators of the MOE hand's hardware on pseudo-terminals, for tests and for trying a config
without a hand: `DynamixelEmulator` (X-series servos, Protocol 2.0) and `StrainDAQEmulator` (the strain DAQ's
binary and CSV streams). They speak to the real drivers through a port name, exactly like the hardware."""
