"""Pure codec of the mrmcan reference protocol: frames <-> values, no I/O.

The wire format is fixed by docs/ARCHITECTURE.md, section "Reference protocol mrmcan", and
defined for tools by mrmcan.dbc next to this file. This module is built on integer bit
operations (not cantools) because it runs on the control path: a frame's 56 payload bits are
handled as one Python int, little-endian (Intel) as the DBC says; the cyclic frames' fields are
packed and unpacked, and the CRC-8 computed, by layout.py, which the compiled steady steps use too.

Host side:   encode_torque_command, encode_control, encode_host_heartbeat, decode.
Module side: encode_feedback, encode_ft_feedback, encode_control_ack, encode_status, decode.

Every encoder returns a `Frame` (11-bit id, 8 data bytes). `decode` returns one frozen
dataclass per frame kind, or raises ProtocolError with one message naming the id and the cause.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Callable, Sequence

from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.types import DriveFault, DriveFlag, DriveState

from . import layout
from .layout import (  # noqa: F401 - the codec's names for the wire's widths and scales (layout.py's)
    CRC_TABLE, FORCE_STEP_N, FT_RAW_MAX, FT_RAW_MIN, FT_TORQUE_STEP_NM, LINK_COUNT_BITS, MOTOR_COUNT_BITS,
    STATUS_RESERVED_MASK, TORQUE_BITS, TORQUE_RAW_LIMIT, TORQUE_STEP_NM, UPTIME_BITS,
)

PROTOCOL_VERSION = 1  # what a module answers to PING (CONTROL_ACK.value)

FRAME_LENGTH = 8  # every mrmcan frame carries 8 data bytes; byte 7 is the CRC
PAYLOAD_LENGTH = 7

# Arbitration ids (11-bit). Per-node frames are base + node.
TORQUE_CMD_BASE_ID = 0x080  # + group, group = (node - 1) // 4
FEEDBACK_BASE_ID = 0x100
FT_FEEDBACK_BASE_ID = 0x180
CONTROL_BASE_ID = 0x200
CONTROL_ACK_BASE_ID = 0x280
STATUS_BASE_ID = 0x300
HOST_HEARTBEAT_ID = 0x700

MIN_NODE = 1
MAX_NODE = 0x7F  # base + node must stay below the next base (0x80 apart)
FT_SENSOR_NODE = 0x20  # the force-sensor node of the reference setup: FT_FEEDBACK id 0x1A0
JOINTS_PER_GROUP = 4  # one TORQUE_CMD carries the torques of 4 consecutive nodes
MAX_GROUP = (MAX_NODE - MIN_NODE) // JOINTS_PER_GROUP  # 31 -> TORQUE_CMD ids 0x080..0x09F

# Signal widths and scales (ARCHITECTURE.md table): layout.py's, where the fields are packed.
TORQUE_LIMIT_NM = TORQUE_RAW_LIMIT * TORQUE_STEP_NM
TORQUE_CMD_COUNTER_MODULUS = 16
COUNTER8_MODULUS = 256  # CONTROL, CONTROL_ACK, STATUS, HOST_HEARTBEAT
INT32_MIN = -(1 << 31)
UINT32_MAX = (1 << 32) - 1

_MASK24 = (1 << 24) - 1
_MASK20 = (1 << 20) - 1
_MASK32 = (1 << 32) - 1
_PAYLOAD_MASK = (1 << 56) - 1


class ControlCommand(IntEnum):
    """CONTROL.command."""

    ENABLE = 1
    DISABLE = 2
    FAULT_RESET = 3
    BRAKE_ENGAGE = 4
    BRAKE_RELEASE = 5
    SET_HOME = 6
    PING = 7


class ControlResult(IntEnum):
    """CONTROL_ACK.result."""

    OK = 0
    REJECTED_STATE = 1
    UNKNOWN_COMMAND = 2


# STATUS.state, FEEDBACK.status / STATUS.flags and STATUS.fault_code carry the project's drive
# states, flags and fault codes unchanged (mrm_hil/protocol/types.py); bits 6-7 of the flags are
# reserved and must be 0.
ModuleState = DriveState
StatusFlag = DriveFlag
FaultCode = DriveFault



# Enum lookups by raw value, built once: calling an enum class costs about a microsecond,
# a dict or tuple lookup a few tens of nanoseconds.
_STATUS_FLAGS = tuple(StatusFlag(value) for value in range(64))
_COMMANDS = {member.value: member for member in ControlCommand}
_RESULTS = {member.value: member for member in ControlResult}
_STATES = {member.value: member for member in ModuleState}
_FAULT_CODES = {member.value: member for member in FaultCode}


# ---------------------------------------------------------------------------------------------
# CRC-8/SAE-J1850: poly 0x1D, init 0xFF, xorout 0xFF, not reflected (check "123456789" -> 0x4B)

_CRC_TABLE = layout.CRC_TABLE_BYTES


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850 of `data` (init and final xor included)."""
    crc = layout.CRC_INIT
    table = _CRC_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ layout.CRC_XOROUT


_crc_register_after_id = layout.crc_register_after_id


def _crc_from_register(register: int, payload: bytes | bytearray | memoryview) -> int:
    """The CRC byte of a frame's 7 payload bytes from the register after its id (layout.crc)."""
    return layout.crc(register, int.from_bytes(payload[:PAYLOAD_LENGTH], "little"), CRC_TABLE)


def frame_crc(arbitration_id: int, payload: bytes | bytearray | memoryview) -> int:
    """The CRC byte of a frame: CRC-8/SAE-J1850 over id & 0xFF, id >> 8, payload bytes 0..6."""
    return _crc_from_register(_crc_register_after_id(arbitration_id), payload[:PAYLOAD_LENGTH])


# ---------------------------------------------------------------------------------------------
# Counters


def counter_is_newer(new: int, last: int, modulus: int = TORQUE_CMD_COUNTER_MODULUS) -> bool:
    """Accept window of ARCHITECTURE.md: `new` is accepted when it is 1 .. modulus/2 - 1 ahead
    of `last` (1..7 for the 4-bit TORQUE_CMD counter: a lost frame is a gap, not an error);
    equal (duplicate) or modulus/2 .. modulus-1 ahead (stale or reordered) is rejected."""
    ahead = (new - last) % modulus
    return 0 < ahead < modulus // 2


def unwrap_counter(raw: int, bits: int, previous_full: int) -> int:
    """The full integer nearest to `previous_full` whose low `bits` bits equal `raw`.

    For the 24-bit FEEDBACK.motor_count: start from the value sent with SET_HOME (or the
    first sample) and pass each new sample with the previous result. Correct as long as the
    counter moves less than 2**(bits-1) between samples (8.4 million counts for 24 bits).
    """
    span = 1 << bits
    if not 0 <= raw < span:
        raise ProtocolError(f"unwrap_counter: raw value {raw} does not fit in {bits} bits")
    half = span >> 1
    step = (raw - previous_full + half) % span - half  # in [-half, half)
    return previous_full + step


# ---------------------------------------------------------------------------------------------
# Frames and decoded values


@dataclass(frozen=True, slots=True)
class Frame:
    """One CAN frame as the transport sends it: an 11-bit id and 8 data bytes."""

    arbitration_id: int
    data: bytes


def command_slot(node: int) -> tuple[int, int]:
    """(TORQUE_CMD group, slot) that carry `node`'s torque: slot s of group g is node 4g + s + 1."""
    return divmod(node - MIN_NODE, JOINTS_PER_GROUP)


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """TORQUE_CMD (host -> modules), 0x080 + group; slot s is node 4 * group + s + 1."""

    group: int
    torques_nm: tuple[float, float, float, float]  # motor side, quantized to 0.0005 N·m
    enables: tuple[bool, bool, bool, bool]
    counter: int  # 0..15

    def for_node(self, node: int) -> tuple[float, bool]:
        """(torque_nm, enabled) of `node`; ProtocolError when the node is not in this group."""
        group, slot = command_slot(node)
        if group != self.group or node < MIN_NODE:
            raise ProtocolError(
                f"TORQUE_CMD group {self.group} carries nodes {self.group * 4 + 1}.."
                f"{self.group * 4 + 4}, not node {node}"
            )
        return self.torques_nm[slot], self.enables[slot]


@dataclass(frozen=True, slots=True)
class Feedback:
    """FEEDBACK (module -> host), 0x100 + node."""

    node: int
    motor_count24: int  # low 24 bits of the 32-bit motor counter; see unwrap_counter
    link_count: int  # 20-bit absolute link encoder count
    counter: int  # echo of the TORQUE_CMD counter this answers
    status_flags: StatusFlag


@dataclass(frozen=True, slots=True)
class FtFeedback:
    """FT_FEEDBACK (force sensor -> host), 0x180 + node."""

    node: int
    fx_n: float
    fy_n: float
    mz_nm: float
    counter: int  # echo of the TORQUE_CMD counter
    status: int  # 4-bit sensor status; ARCHITECTURE.md gives its bits no meaning


@dataclass(frozen=True, slots=True)
class Control:
    """CONTROL (host -> module), 0x200 + node.

    `command` is a ControlCommand when the value is known, else the plain int: a module must
    still be able to read an unknown command to answer UNKNOWN_COMMAND.
    """

    node: int
    command: int
    argument: int  # signed 32-bit
    counter: int  # 0..255


@dataclass(frozen=True, slots=True)
class ControlAck:
    """CONTROL_ACK (module -> host), 0x280 + node; `command` echoes CONTROL.command (ControlCommand
    when known, else int)."""

    node: int
    command: int
    result: ControlResult
    value: int  # signed 32-bit; PING: protocol version, SET_HOME: the latched counter
    counter: int  # echo of CONTROL.counter


@dataclass(frozen=True, slots=True)
class Status:
    """STATUS (module -> host), 0x300 + node: on change and every 100 ms."""

    node: int
    state: ModuleState
    fault_code: FaultCode
    flags: StatusFlag
    uptime_ms: int  # 24 bits, wraps every 4.66 h
    counter: int  # 0..255


@dataclass(frozen=True, slots=True)
class HostHeartbeat:
    """HOST_HEARTBEAT (host -> all), 0x700, every 100 ms."""

    host_state: int  # 0..255
    counter: int  # 0..255


Decoded = TorqueCommand | Feedback | FtFeedback | Control | ControlAck | Status | HostHeartbeat


# ---------------------------------------------------------------------------------------------
# Argument checks (encoders). They raise ProtocolError: a value that cannot go on the wire.


def _as_int(value: object, what: str) -> int:
    if value.__class__ is int:
        return value  # type: ignore[return-value]
    try:  # bool, enum members and numpy integers are accepted; floats are not
        return value.__index__()  # type: ignore[attr-defined]
    except (AttributeError, TypeError):
        raise ProtocolError(f"{what} must be an integer, got {value!r}") from None


def _check_int(value: object, low: int, high: int, what: str) -> int:
    value = _as_int(value, what)
    if not low <= value <= high:
        raise ProtocolError(f"{what} = {value} is outside {low}..{high}")
    return value


def _check_node(node: object, frame: str) -> int:
    return _check_int(node, MIN_NODE, MAX_NODE, f"{frame} node")


def _modular(counter: object, modulus: int, frame: str) -> int:
    # Counters are modular by nature: a caller may pass its cycle index; the wire keeps the
    # low bits.
    return _as_int(counter, f"{frame} counter") % modulus


def _check_enum(value: object, members: dict, what: str) -> int:
    raw = _check_int(value, 0, 255, what)
    if raw not in members:
        raise ProtocolError(f"{what} = {raw} is not one of {sorted(members)}")
    return raw


def _not_a_finite_number(value: object, what: str) -> ProtocolError:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        number = 0.0
    if isinstance(value, (str, bytes)) or math.isfinite(number):
        return ProtocolError(f"{what} must be a number, got {value!r}")
    return ProtocolError(f"{what} = {number} is not finite")


def _finite(value: object, what: str) -> float:
    """A physical value as a finite float; anything else is refused: NaN has no safe torque."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        raise _not_a_finite_number(value, what) from None
    if isinstance(value, (str, bytes)) or not math.isfinite(number):
        raise _not_a_finite_number(value, what)
    return number


def _frame(arbitration_id: int, payload_bits: int) -> Frame:
    payload = payload_bits.to_bytes(PAYLOAD_LENGTH, "little")
    register = _DISPATCH[arbitration_id][3]  # the CRC register after the id bytes
    return Frame(arbitration_id, payload + bytes((_crc_from_register(register, payload),)))


# ---------------------------------------------------------------------------------------------
# Host-side encoders


def encode_torque_command(
    torques_nm: Sequence[float],
    enables: Sequence[bool],
    counter: int,
    group: int = 0,
) -> tuple[Frame, bool]:
    """TORQUE_CMD of one group: up to 4 motor-side torques (slot s = node 4*group + s + 1).

    Slots not given are sent as torque 0, disabled. Each torque is rounded to the nearest
    0.0005 N·m step and clamped to +-1.0235 N·m. `counter` is taken mod 16.
    Returns (frame, clamped): clamped is True when any torque had to be clamped.
    """
    count = len(torques_nm)
    if count > JOINTS_PER_GROUP or len(enables) != count:
        raise ProtocolError(
            f"TORQUE_CMD takes up to {JOINTS_PER_GROUP} torques and as many enables, "
            f"got {count} torques and {len(enables)} enables"
        )
    group = _check_int(group, 0, MAX_GROUP, "TORQUE_CMD group")
    bits = 0
    any_clamped = False
    for slot in range(count):
        raw, clamped = layout.torque_raw(_finite(torques_nm[slot], f"TORQUE_CMD torque_{slot}"))
        any_clamped = any_clamped or clamped
        bits |= layout.torque_slot_bits(raw, bool(enables[slot]), slot)
    bits |= layout.torque_counter_bits(_modular(counter, TORQUE_CMD_COUNTER_MODULUS, "TORQUE_CMD"))
    arbitration_id = TORQUE_CMD_BASE_ID + group
    return _frame(arbitration_id, bits), any_clamped


def encode_control(node: int, command: int, argument: int, counter: int) -> Frame:
    """CONTROL to one module. `command` is a ControlCommand (any 0..255 is sent, so a test can
    send an unknown one). `argument` is a signed 32-bit value; 2**31 .. 2**32-1 (the unsigned
    view SET_HOME computes, value mod 2**32) is sent as the same bit pattern and decodes as
    value - 2**32. `counter` is taken mod 256."""
    node = _check_node(node, "CONTROL")
    command = _check_int(command, 0, 255, "CONTROL command")
    argument = _check_int(argument, INT32_MIN, UINT32_MAX, "CONTROL argument")
    counter = _modular(counter, COUNTER8_MODULUS, "CONTROL")
    bits = command | (argument & _MASK32) << 8 | counter << 48
    arbitration_id = CONTROL_BASE_ID + node
    return _frame(arbitration_id, bits)


def encode_host_heartbeat(host_state: int, counter: int) -> Frame:
    """HOST_HEARTBEAT; `host_state` 0..255, `counter` taken mod 256."""
    host_state = _check_int(host_state, 0, 255, "HOST_HEARTBEAT host_state")
    bits = host_state | _modular(counter, COUNTER8_MODULUS, "HOST_HEARTBEAT") << 48
    return _frame(HOST_HEARTBEAT_ID, bits)


# ---------------------------------------------------------------------------------------------
# Module-side encoders


def encode_feedback(
    node: int, motor_count: int, link_count: int, counter: int, status_flags: int
) -> Frame:
    """FEEDBACK of one module. `motor_count` may be any int (the module's 32-bit counter, or
    an unbounded one): its low 24 bits are sent. `link_count` must be 0..2**20-1.
    `counter` is the echoed TORQUE_CMD counter (taken mod 16)."""
    node = _check_node(node, "FEEDBACK")
    motor_count = _as_int(motor_count, "FEEDBACK motor_count")
    link_count = _check_int(link_count, 0, _MASK20, "FEEDBACK link_count")
    status_flags = _check_int(status_flags, 0, 0x3F, "FEEDBACK status (bits 6-7 reserved)")
    bits = layout.feedback_bits(motor_count & _MASK24, link_count,
                                _modular(counter, TORQUE_CMD_COUNTER_MODULUS, "FEEDBACK"), status_flags)
    arbitration_id = FEEDBACK_BASE_ID + node
    return _frame(arbitration_id, bits)


def encode_ft_feedback(
    node: int, fx_n: float, fy_n: float, mz_nm: float, counter: int, status: int
) -> Frame:
    """FT_FEEDBACK of the force-sensor node (FT_SENSOR_NODE in the reference setup). Forces are
    rounded to 0.01 N, the torque to 0.001 N·m, each clamped to its int16 range as a saturating
    sensor would. `counter` is the echoed TORQUE_CMD counter (mod 16); `status` 0..15."""
    node = _check_node(node, "FT_FEEDBACK")
    fx = layout.ft_raw(_finite(fx_n, "FT_FEEDBACK force_x"), FORCE_STEP_N)
    fy = layout.ft_raw(_finite(fy_n, "FT_FEEDBACK force_y"), FORCE_STEP_N)
    mz = layout.ft_raw(_finite(mz_nm, "FT_FEEDBACK torque_z"), FT_TORQUE_STEP_NM)
    status = _check_int(status, 0, 15, "FT_FEEDBACK status")
    bits = layout.ft_bits(fx, fy, mz, _modular(counter, TORQUE_CMD_COUNTER_MODULUS, "FT_FEEDBACK"), status)
    arbitration_id = FT_FEEDBACK_BASE_ID + node
    return _frame(arbitration_id, bits)


def encode_control_ack(node: int, command: int, result: int, value: int, counter: int) -> Frame:
    """CONTROL_ACK: echo `command` (0..255, also an unknown one) and `counter` (mod 256) of the
    CONTROL it answers; `result` a ControlResult; `value` signed 32-bit (2**31..2**32-1 sent as
    the same bit pattern, as in encode_control)."""
    node = _check_node(node, "CONTROL_ACK")
    command = _check_int(command, 0, 255, "CONTROL_ACK command")
    result = _check_enum(result, _RESULTS, "CONTROL_ACK result")
    value = _check_int(value, INT32_MIN, UINT32_MAX, "CONTROL_ACK value")
    bits = (
        command
        | result << 8
        | (value & _MASK32) << 16
        | _modular(counter, COUNTER8_MODULUS, "CONTROL_ACK") << 48
    )
    arbitration_id = CONTROL_ACK_BASE_ID + node
    return _frame(arbitration_id, bits)


def encode_status(
    node: int, state: int, fault_code: int, flags: int, uptime_ms: int, counter: int
) -> Frame:
    """STATUS of one module. `uptime_ms` may be any int: its low 24 bits are sent (the field
    wraps); `counter` taken mod 256."""
    node = _check_node(node, "STATUS")
    state = _check_enum(state, _STATES, "STATUS state")
    fault_code = _check_enum(fault_code, _FAULT_CODES, "STATUS fault_code")
    flags = _check_int(flags, 0, 0x3F, "STATUS flags (bits 6-7 reserved)")
    uptime_ms = _as_int(uptime_ms, "STATUS uptime_ms")
    bits = layout.status_bits(state, fault_code, flags, uptime_ms & _MASK24, _modular(counter, COUNTER8_MODULUS, "STATUS"))
    arbitration_id = STATUS_BASE_ID + node
    return _frame(arbitration_id, bits)


# ---------------------------------------------------------------------------------------------
# Decoding. Each kind's decoder gets (label, node or group, the 56 payload bits as an int).


def _signed(raw: int, bits: int) -> int:
    return raw - (1 << bits) if raw >> (bits - 1) else raw


def _status_flags(raw: int, label: str) -> StatusFlag:
    if raw & STATUS_RESERVED_MASK:
        raise ProtocolError(f"{label}: reserved status bits 6-7 set (0x{raw:02X})")
    return _STATUS_FLAGS[raw]


def _decode_torque_command(label: str, group: int, bits: int) -> TorqueCommand:
    torques, enables = zip(*[layout.torque_slot(bits, slot) for slot in range(JOINTS_PER_GROUP)])
    return TorqueCommand(group, torques, enables, layout.torque_counter(bits))


def _decode_feedback(label: str, node: int, bits: int) -> Feedback:
    motor, link, counter, flags = layout.feedback_fields(bits)
    return Feedback(node, motor, link, counter, _status_flags(flags, label))


def _decode_ft_feedback(label: str, node: int, bits: int) -> FtFeedback:
    return FtFeedback(node, *layout.ft_fields(bits))


def _decode_control(label: str, node: int, bits: int) -> Control:
    if bits >> 40 & 0xFF:
        raise ProtocolError(f"{label}: reserved byte 5 is 0x{bits >> 40 & 0xFF:02X}, must be 0")
    command = bits & 0xFF
    return Control(
        node,
        _COMMANDS.get(command, command),
        _signed(bits >> 8 & _MASK32, 32),
        bits >> 48 & 0xFF,
    )


def _decode_control_ack(label: str, node: int, bits: int) -> ControlAck:
    command = bits & 0xFF
    result = _RESULTS.get(bits >> 8 & 0xFF)
    if result is None:
        raise ProtocolError(f"{label}: unknown result {bits >> 8 & 0xFF}")
    return ControlAck(
        node,
        _COMMANDS.get(command, command),
        result,
        _signed(bits >> 16 & _MASK32, 32),
        bits >> 48 & 0xFF,
    )


def _decode_status(label: str, node: int, bits: int) -> Status:
    raw_state, raw_fault, flags, uptime_ms, counter = layout.status_fields(bits)
    state = _STATES.get(raw_state)
    if state is None:
        raise ProtocolError(f"{label}: unknown state {raw_state}")
    fault_code = _FAULT_CODES.get(raw_fault)
    if fault_code is None:
        raise ProtocolError(f"{label}: unknown fault code {raw_fault}")
    return Status(node, state, fault_code, _status_flags(flags, label), uptime_ms, counter)


def _decode_host_heartbeat(label: str, node: int, bits: int) -> HostHeartbeat:
    if bits >> 8 & 0xFF_FFFF_FFFF:
        raise ProtocolError(f"{label}: reserved bytes 1-5 are not 0")
    return HostHeartbeat(bits & 0xFF, bits >> 48 & 0xFF)


# Every valid id -> (label for messages, decoder, node or group, CRC register after the id).
_Decoder = Callable[[str, int, int], Decoded]
_DISPATCH: dict[int, tuple[str, _Decoder, int, int]] = {}


def _build_dispatch() -> None:
    def add(arbitration_id: int, label: str, decoder: _Decoder, number: int) -> None:
        label = f"mrmcan frame 0x{arbitration_id:03X} ({label})"
        _DISPATCH[arbitration_id] = (label, decoder, number, _crc_register_after_id(arbitration_id))

    for group in range(MAX_GROUP + 1):
        add(TORQUE_CMD_BASE_ID + group, f"TORQUE_CMD group {group}", _decode_torque_command, group)
    per_node = (
        (FEEDBACK_BASE_ID, "FEEDBACK", _decode_feedback),
        (FT_FEEDBACK_BASE_ID, "FT_FEEDBACK", _decode_ft_feedback),
        (CONTROL_BASE_ID, "CONTROL", _decode_control),
        (CONTROL_ACK_BASE_ID, "CONTROL_ACK", _decode_control_ack),
        (STATUS_BASE_ID, "STATUS", _decode_status),
    )
    for base, name, decoder in per_node:
        for node in range(MIN_NODE, MAX_NODE + 1):
            add(base + node, f"{name} node {node}", decoder, node)
    add(HOST_HEARTBEAT_ID, "HOST_HEARTBEAT", _decode_host_heartbeat, 0)


_build_dispatch()


def is_mrmcan_id(arbitration_id: int) -> bool:
    """True when `arbitration_id` is one of the protocol's ids (for receive filters)."""
    return arbitration_id in _DISPATCH


def decode(arbitration_id: int, data: bytes | bytearray | memoryview) -> Decoded:
    """Decode one received frame into its dataclass.

    Raises ProtocolError, naming the id and the cause, for an unknown id, a length other than
    8, a bad CRC, reserved bits set, or an enumerated value the protocol does not define
    (command fields excepted: see Control).
    """
    try:
        label, decoder, number, register = _DISPATCH[arbitration_id]
    except (KeyError, TypeError):
        raise ProtocolError(f"mrmcan: unknown arbitration id {_id_text(arbitration_id)}") from None
    try:
        length = len(data)
        if length != FRAME_LENGTH:
            raise ProtocolError(f"{label}: length {length}, expected {FRAME_LENGTH}")
        bits = int.from_bytes(data, "little")
    except (TypeError, ValueError):
        raise ProtocolError(f"{label}: data is not bytes ({type(data).__name__})") from None
    crc = data[7]
    expected = _crc_from_register(register, data[:PAYLOAD_LENGTH])
    if crc != expected:
        raise ProtocolError(f"{label}: bad CRC 0x{crc:02X}, expected 0x{expected:02X}")
    return decoder(label, number, bits & _PAYLOAD_MASK)


def _id_text(arbitration_id: object) -> str:
    if isinstance(arbitration_id, int):
        return f"0x{arbitration_id:03X}" if arbitration_id >= 0 else str(arbitration_id)
    return repr(arbitration_id)
