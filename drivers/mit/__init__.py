"""The MIT actuator protocol (drivers/mit/PROTOCOL.md) as the protocol "mit": MIT actuators in torque
mode with a CiA 406 absolute encoder on each joint's output (an MIT actuator has none). Its frame
layouts (layout.py, compiled), codec (codec.py), DBC (mit.dbc, for the reference ranges;
codec.dbc_text for any), the profile's options (options.py: the actuator model's ranges, the reply
id, the encoders' node ids), the host's side (host.py), the emulated joints' side (module.py) and
an emulated actuator with the firmware's behaviour (actuator.py)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from mrm_hil.protocol.driver import ProtocolDriver

from . import schedule
from .actuator import EmulatedActuator
from .codec import (
    ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, Command, MitRanges, Reply, dbc_text, decode_command, decode_reply,
    encode_command, encode_reply,
)
from .options import MitOptions, options_of


class MitProtocol(ProtocolDriver):
    """MIT actuators with CiA 406 link encoders for the runtime: the host side, the emulated joints'
    side, the DBC, the bus schedule."""

    name = "mit"
    version = 1
    kernel_modules = (f"{__name__}.layout",)

    def host_link(self, profile):
        from .host import MitHostLink

        return MitHostLink(profile)

    def module_link(self, profile):
        from .module import MitModuleLink

        return MitModuleLink(profile)

    def check_profile(self, profile) -> None:
        options_of(profile)
        self.profile_frames(profile)  # the reply id beside the CANopen nodes' ids

    def cycle_frames(self, n_joints: int, force_sensor: bool, node_ids=None):
        return schedule.cycle_frames(n_joints, force_sensor, node_ids)

    def profile_frames(self, profile):
        options = options_of(profile)
        return schedule.cycle_frames(profile.n_joints, profile.force_sensor.present, [j.node_id for j in profile.joints],
                                     options.reply_id, options.encoder_node_ids, profile.force_sensor.node_id)

    def busload(self, n_joints: int, force_sensor: bool, rate_hz: float, bitrate: float, node_ids=None):
        return schedule.busload(n_joints, force_sensor, rate_hz, bitrate, node_ids)

    def description_file(self) -> Path:
        return Path(str(resources.files(__name__).joinpath("mit.dbc")))


PROTOCOL = MitProtocol()

__all__ = ["EmulatedActuator", "ENTER_MOTOR_MODE", "EXIT_MOTOR_MODE", "SET_ZERO", "Command", "MitOptions", "MitRanges",
           "PROTOCOL", "Reply", "dbc_text", "decode_command", "decode_reply", "encode_command", "encode_reply",
           "options_of"]
