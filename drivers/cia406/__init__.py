"""CANopen CiA 406 absolute encoders: the link-side encoder a joint needs when its actuator has none
(an MIT actuator). The encoder's object dictionary (mrm-hil-encoder.eds) and an emulated encoder
(encoder.py) on drivers/canopen_node/. Not yet used by a protocol a session can run."""

from __future__ import annotations

from .encoder import DEFAULT_EDS, EmulatedEncoder

__all__ = ["DEFAULT_EDS", "EmulatedEncoder"]
