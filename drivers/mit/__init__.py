"""The MIT actuator protocol (drivers/mit/PROTOCOL.md): its frame layouts (layout.py, compiled), its
codec (codec.py) and its DBC (mit.dbc, for the reference ranges; codec.dbc_text for any).

Not yet a protocol a session can run (issue: real drives): the host and module sides and the
link-side CiA 406 encoder come next."""

from __future__ import annotations

from .codec import (
    ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, Command, MitRanges, Reply, dbc_text, decode_command, decode_reply,
    encode_command, encode_reply,
)

__all__ = ["ENTER_MOTOR_MODE", "EXIT_MOTOR_MODE", "SET_ZERO", "Command", "MitRanges", "Reply", "dbc_text",
           "decode_command", "decode_reply", "encode_command", "encode_reply"]
