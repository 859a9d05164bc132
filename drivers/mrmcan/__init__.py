"""The reference joint-module protocol "mrmcan": classic CAN, 11-bit ids, 8-byte frames with a
CRC-8 and sequence counters (docs/ARCHITECTURE.md; human description in PROTOCOL.md here).

`PROTOCOL` describes it for the entry-point group "mrm_hil.protocols"; the codec's names are
re-exported so that `from mrm_hil.drivers.mrmcan import encode_torque_command` works.
"""

from __future__ import annotations

from importlib import resources
from importlib.resources.abc import Traversable
from types import ModuleType

from mrm_hil.protocol.driver import ProtocolDriver

from . import codec, schedule
from .codec import (
    FT_SENSOR_NODE,
    PROTOCOL_VERSION,
    Control,
    ControlAck,
    ControlCommand,
    ControlResult,
    Decoded,
    FaultCode,
    Feedback,
    Frame,
    FtFeedback,
    HostHeartbeat,
    ModuleState,
    Status,
    StatusFlag,
    TorqueCommand,
    counter_is_newer,
    crc8_sae_j1850,
    decode,
    encode_control,
    encode_control_ack,
    encode_feedback,
    encode_ft_feedback,
    encode_host_heartbeat,
    encode_status,
    encode_torque_command,
    frame_crc,
    is_mrmcan_id,
    unwrap_counter,
)
from .host import MrmcanHostLink
from .schedule import BusLoad, BusLoadRow, Direction, FrameSpec, worst_case_bits


class MrmcanProtocol(ProtocolDriver):
    """mrmcan for the runtime: its host side, its module side, its DBC, its bus schedule."""

    name = "mrmcan"
    version = PROTOCOL_VERSION
    kernel_modules = tuple(f"{__name__}.{m}" for m in ("layout", "host_compiled", "module_compiled"))
    dbc_filename = "mrmcan.dbc"

    @property
    def codec(self) -> ModuleType:
        return codec

    @property
    def dbc_path(self) -> Traversable:
        """The DBC file (package data). A pathlib.Path on a normal or editable install."""
        return resources.files(__name__).joinpath(self.dbc_filename)

    def description_file(self):
        return self.dbc_path

    def host_link(self, profile) -> MrmcanHostLink:
        return MrmcanHostLink(profile)

    def module_link(self, profile):
        from .module import MrmcanModuleLink

        return MrmcanModuleLink(profile)

    def dbc_text(self) -> str:
        return self.dbc_path.read_text(encoding="ascii")

    def cycle_frames(self, n_joints: int, force_sensor: bool, node_ids=None) -> list[FrameSpec]:
        return schedule.cycle_frames(n_joints, force_sensor, node_ids)

    def max_motor_torque_nm(self) -> float:
        return codec.TORQUE_LIMIT_NM  # 12 bits of 0.0005 N·m

    def busload(self, n_joints: int, force_sensor: bool, rate_hz: float, bitrate: float, node_ids=None) -> BusLoad:
        return schedule.busload(n_joints, force_sensor, rate_hz, bitrate, node_ids)


PROTOCOL = MrmcanProtocol()

__all__ = [
    "PROTOCOL", "MrmcanProtocol", "codec", "schedule",
    "FT_SENSOR_NODE", "PROTOCOL_VERSION",
    "Control", "ControlAck", "ControlCommand", "ControlResult", "Decoded", "FaultCode", "Feedback",
    "Frame", "FtFeedback", "HostHeartbeat", "ModuleState", "Status", "StatusFlag", "TorqueCommand",
    "counter_is_newer", "crc8_sae_j1850", "decode", "encode_control", "encode_control_ack",
    "encode_feedback", "encode_ft_feedback", "encode_host_heartbeat", "encode_status",
    "encode_torque_command", "frame_crc", "is_mrmcan_id", "unwrap_counter",
    "BusLoad", "BusLoadRow", "Direction", "FrameSpec", "worst_case_bits",
]
