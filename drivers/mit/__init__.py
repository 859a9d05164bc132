"""The MIT actuator protocol (drivers/mit/PROTOCOL.md): its frame layouts (layout.py, compiled), its
codec (codec.py), its DBC (mit.dbc, for the reference ranges; codec.dbc_text for any) and an
emulated actuator (actuator.py).

Not yet a protocol a session can run (issue: real drives): its host and module sides, with the
link-side CiA 406 encoder (drivers/cia406/), come next."""

from __future__ import annotations

from .actuator import EmulatedActuator
from .codec import (
    ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, Command, MitRanges, Reply, dbc_text, decode_command, decode_reply,
    encode_command, encode_reply,
)

__all__ = ["EmulatedActuator", "ENTER_MOTOR_MODE", "EXIT_MOTOR_MODE", "SET_ZERO", "Command", "MitRanges", "Reply", "dbc_text",
           "decode_command", "decode_reply", "encode_command", "encode_reply"]
