"""What every emulated CANopen device of the drivers shares (device.py): a python canopen LocalNode for
the object dictionary and the SDO server, plus the CiA 301 services a LocalNode leaves to its
application: NMT, PDOs on SYNC and on arrival, the heartbeat."""

from __future__ import annotations

from .device import (
    NMT_INITIALISING, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL, NMT_STOPPED, CanopenDevice, OutFrame,
)

__all__ = ["CanopenDevice", "NMT_INITIALISING", "NMT_OPERATIONAL", "NMT_PRE_OPERATIONAL", "NMT_STOPPED", "OutFrame"]
