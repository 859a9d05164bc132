"""CANopen CiA 402 servo drives with a load-side encoder (0x60E4 sub 1), in cyclic synchronous torque
mode (drivers/cia402/PROTOCOL.md), as the protocol "cia402": the drive's object dictionary
(mrm-hil-drive.eds), the CiA 402 state machine (statemachine.py), the host's non-blocking bring-up
(sdo.py, bringup.py) and its side of the cycle (host.py), the emulated drives' side (module.py) on
an emulated drive built on python canopen (drive.py), EMCY codes (emcy.py) and the bus schedule
(schedule.py)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from mrm_hil.protocol.driver import ProtocolDriver

from . import schedule
from .drive import DEFAULT_EDS, EmulatedDrive
from .statemachine import State402


class Cia402Protocol(ProtocolDriver):
    """CiA 402 drives for the runtime: the host side, the emulated drives' side, the EDS, the
    bus schedule."""

    name = "cia402"
    version = 1

    def host_link(self, profile):
        from .host import Cia402HostLink

        return Cia402HostLink(profile)

    def module_link(self, profile):
        from .module import Cia402ModuleLink

        return Cia402ModuleLink(profile)

    def check_profile(self, profile) -> None:
        from .options import check_eds, drive_eds

        check_eds(drive_eds(profile))

    def cycle_frames(self, n_joints: int, force_sensor: bool, node_ids=None):
        return schedule.cycle_frames(n_joints, force_sensor, node_ids)

    def busload(self, n_joints: int, force_sensor: bool, rate_hz: float, bitrate: float, node_ids=None):
        return schedule.busload(n_joints, force_sensor, rate_hz, bitrate, node_ids)

    def description_file(self) -> Path:
        return Path(str(resources.files(__name__).joinpath("mrm-hil-drive.eds")))


PROTOCOL = Cia402Protocol()

__all__ = ["DEFAULT_EDS", "EmulatedDrive", "PROTOCOL", "State402"]
