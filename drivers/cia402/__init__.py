"""CANopen CiA 402 servo drives with a load-side encoder (0x60E4 sub 1), in cyclic synchronous torque
mode (drivers/cia402/PROTOCOL.md): the drive's object dictionary (mrm-hil-drive.eds), the CiA 402
state machine (statemachine.py), the host's non-blocking bring-up (sdo.py, bringup.py) and its
side of the cycle (host.py), the bus schedule (schedule.py) and an emulated drive (drive.py) built
on python canopen.

Not yet a protocol a session can run (issue: real drives): the emulator's use of the drive (the
module side) and the protocol's registration come next."""

from __future__ import annotations

from .drive import DEFAULT_EDS, EmulatedDrive
from .statemachine import State402

__all__ = ["DEFAULT_EDS", "EmulatedDrive", "State402"]
