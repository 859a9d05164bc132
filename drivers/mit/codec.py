"""Codec of the MIT actuator protocol (the Mini Cheetah actuator's CAN interface, spoken by CubeMars
AK, MyActuator and others in their "MIT mode"): values <-> frames, no I/O.

Frames (classic CAN, 11-bit ids):
- command, host -> actuator, id = the actuator's id, 8 bytes: position, velocity, kp, kd and the
  feed-forward torque (layout.py); the actuator answers every command with a reply. In torque
  mode, what mrm-hil uses, kp = kd = 0 and only the torque acts.
- reply, actuator -> host, id = the host's ("master") id the actuator is configured with, 6 bytes:
  the actuator's id, position, velocity and torque (or current; the profile says which it is).
- special frames to the actuator's id: FF FF FF FF FF FF FF FC enter motor mode, ... FD exit
  motor mode (torque off), ... FE set the present position as zero.

Every field has a range that belongs to the actuator model (MitRanges; for example position
+-12.5 rad, velocity +-50 rad/s, kp 0..500, kd 0..5, torque +-18 N·m): the same bits mean
different values on different models. The position is the output shaft's as the motor's encoder
sees it (motor angle / gear ratio): an MIT actuator has no load-side encoder.

Encoders refuse what cannot go on the wire with ProtocolError (a value that is not a finite
number, an id outside 1..127, a frame of the wrong length); values outside a field's range are
clamped to it, as the firmware does, and say so (`clamped`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mrm_hil.errors import ProtocolError

from . import layout

COMMAND_LENGTH = 8
REPLY_LENGTH = 6
MIN_ID = 1
MAX_ID = 0x7F
ENTER_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFC,))
EXIT_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFD,))
SET_ZERO = bytes((0xFF,) * 7 + (0xFE,))
SPECIAL_FRAMES = {ENTER_MOTOR_MODE: "enter motor mode", EXIT_MOTOR_MODE: "exit motor mode", SET_ZERO: "set zero"}


@dataclass(frozen=True)
class MitRanges:
    """The value range of each field, an actuator model's (its manual or firmware says them)."""

    position_min_rad: float = -12.5
    position_max_rad: float = 12.5
    velocity_min_rad_s: float = -50.0
    velocity_max_rad_s: float = 50.0
    kp_min_nm_per_rad: float = 0.0
    kp_max_nm_per_rad: float = 500.0
    kd_min_nm_s_per_rad: float = 0.0
    kd_max_nm_s_per_rad: float = 5.0
    torque_min_nm: float = -18.0
    torque_max_nm: float = 18.0

    def __post_init__(self) -> None:
        for low, high in self.pairs():
            if not (math.isfinite(getattr(self, low)) and math.isfinite(getattr(self, high))
                    and getattr(self, low) < getattr(self, high)):
                raise ValueError(f"{low} must be below {high}, both finite")

    @staticmethod
    def pairs() -> tuple[tuple[str, str], ...]:
        return (("position_min_rad", "position_max_rad"), ("velocity_min_rad_s", "velocity_max_rad_s"),
                ("kp_min_nm_per_rad", "kp_max_nm_per_rad"), ("kd_min_nm_s_per_rad", "kd_max_nm_s_per_rad"), ("torque_min_nm", "torque_max_nm"))

    def step(self, field: str) -> float:
        """One integer step of a field ("position", "velocity", "kp", "kd", "torque")."""
        return layout.field_step(*self._field(field))

    def _field(self, field: str) -> tuple[float, float, int]:
        index = ("position", "velocity", "kp", "kd", "torque").index(field)
        low, high = self.pairs()[index]
        bits = (layout.POSITION_BITS, layout.VELOCITY_BITS, layout.KP_BITS, layout.KD_BITS, layout.TORQUE_BITS)[index]
        return getattr(self, low), getattr(self, high), bits


@dataclass(frozen=True, slots=True)
class Command:
    """A decoded command (what an actuator reads)."""

    motor_id: int
    position_rad: float
    velocity_rad_s: float
    kp_nm_per_rad: float
    kd_nm_s_per_rad: float
    torque_nm: float


@dataclass(frozen=True, slots=True)
class Reply:
    """A decoded reply."""

    motor_id: int
    position_rad: float
    velocity_rad_s: float
    torque_nm: float


def _finite(value: object, what: str) -> float:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        raise ProtocolError(f"{what} must be a number, got {value!r}") from None
    if isinstance(value, (str, bytes)):
        raise ProtocolError(f"{what} must be a number, got {value!r}")
    if not math.isfinite(number):
        raise ProtocolError(f"{what} = {number} is not finite")
    return number


def _check_id(motor_id: object, frame: str) -> int:
    if isinstance(motor_id, bool) or not hasattr(motor_id, "__index__"):
        raise ProtocolError(f"MIT {frame}: actuator id must be an integer, got {motor_id!r}")
    value = motor_id.__index__()  # type: ignore[union-attr]
    if not MIN_ID <= value <= MAX_ID:
        raise ProtocolError(f"MIT {frame}: actuator id {value} is outside {MIN_ID}..{MAX_ID}")
    return value


def _field_int(ranges: MitRanges, field: str, value: object, nearest: bool) -> tuple[int, bool]:
    low, high, bits = ranges._field(field)
    x = _finite(value, f"MIT {field}")
    return layout.to_uint(x, low, high, bits, nearest), not low <= x <= high


def encode_command(motor_id: int, ranges: MitRanges, torque_nm: float, position_rad: float = 0.0,
                   velocity_rad_s: float = 0.0, kp_nm_per_rad: float = 0.0, kd_nm_s_per_rad: float = 0.0,
                   ) -> tuple[int, bytes, bool]:
    """(id, 8 data bytes, clamped) of a command; torque mode by default (kp = kd = 0). Each field
    is rounded to its nearest integer (see layout.py); clamped: a value was outside its range."""
    motor_id = _check_id(motor_id, "command")
    clamped = False
    ints = []
    for field, value in (("position", position_rad), ("velocity", velocity_rad_s), ("kp", kp_nm_per_rad),
                         ("kd", kd_nm_s_per_rad), ("torque", torque_nm)):
        u, c = _field_int(ranges, field, value, True)
        ints.append(u)
        clamped = clamped or c
    high, low = layout.pack_command(*ints)
    return motor_id, high.to_bytes(4, "big") + low.to_bytes(4, "big"), clamped


def decode_command(motor_id: int, ranges: MitRanges, data: bytes) -> Command:
    """A command as the actuator reads it (a special frame is not a command: see SPECIAL_FRAMES)."""
    if len(data) != COMMAND_LENGTH:
        raise ProtocolError(f"MIT command to {motor_id}: length {len(data)}, expected {COMMAND_LENGTH}")
    if bytes(data) in SPECIAL_FRAMES:
        raise ProtocolError(f"MIT command to {motor_id}: {SPECIAL_FRAMES[bytes(data)]} is a special frame")
    p, v, kp, kd, t = layout.unpack_command(int.from_bytes(data[:4], "big"), int.from_bytes(data[4:], "big"))
    return Command(motor_id, *(layout.to_float(u, *ranges._field(f)) for u, f in
                               ((p, "position"), (v, "velocity"), (kp, "kp"), (kd, "kd"), (t, "torque"))))


def encode_reply(motor_id: int, ranges: MitRanges, position_rad: float, velocity_rad_s: float,
                 torque_nm: float) -> tuple[bytes, bool]:
    """(6 data bytes, clamped) of an actuator's reply, truncated as the firmware does."""
    motor_id = _check_id(motor_id, "reply")
    ints = []
    clamped = False
    for field, value in (("position", position_rad), ("velocity", velocity_rad_s), ("torque", torque_nm)):
        u, c = _field_int(ranges, field, value, False)
        ints.append(u)
        clamped = clamped or c
    return layout.pack_reply(motor_id, *ints).to_bytes(REPLY_LENGTH, "big"), clamped


def decode_reply(ranges: MitRanges, data: bytes) -> Reply:
    if len(data) != REPLY_LENGTH:
        raise ProtocolError(f"MIT reply: length {len(data)}, expected {REPLY_LENGTH}")
    motor_id, p, v, t = layout.unpack_reply(int.from_bytes(data, "big"))
    return Reply(motor_id, layout.to_float(p, *ranges._field("position")),
                 layout.to_float(v, *ranges._field("velocity")), layout.to_float(t, *ranges._field("torque")))


# ------------------------------------------------------------------------------------ DBC
def dbc_text(ranges: MitRanges, motor_ids, reply_id: int) -> str:
    """The layout as a DBC: one command message per actuator id and the reply on reply_id, the
    fields big-endian with the ranges' scaling (factor = step, offset = minimum), so that a tool
    reading it (cantools, SavvyCAN, Vector's) decodes the frames as this codec does."""
    def signal(name: str, start: int, bits: int, field: str | None, unit: str) -> str:
        if field is None:
            return f' SG_ {name} : {start}|{bits}@0+ (1,0) [0|{(1 << bits) - 1}] "{unit}" Vector__XXX'
        low, high, _ = ranges._field(field)
        return (f' SG_ {name} : {start}|{bits}@0+ ({ranges.step(field)!r},{low!r}) [{low!r}|{high!r}] "{unit}"'
                " Vector__XXX")

    lines = ['VERSION ""', "", "NS_ :", "", "BS_:", "", "BU_: HOST ACTUATOR", ""]
    for motor_id in motor_ids:
        lines += [f"BO_ {_check_id(motor_id, 'DBC')} MIT_COMMAND_{motor_id}: 8 HOST",
                  signal("position", 7, 16, "position", "rad"), signal("velocity", 23, 12, "velocity", "rad/s"),
                  signal("kp", 27, 12, "kp", "N*m/rad"), signal("kd", 47, 12, "kd", "N*m*s/rad"),
                  signal("torque", 51, 12, "torque", "N*m"), ""]
    lines += [f"BO_ {reply_id} MIT_REPLY: 6 ACTUATOR", signal("motor_id", 7, 8, None, ""),
              signal("position", 15, 16, "position", "rad"), signal("velocity", 31, 12, "velocity", "rad/s"),
              signal("torque", 35, 12, "torque", "N*m"), ""]
    return "\n".join(lines) + "\n"
