"""mrmcan codec: hand-written byte transcripts, cantools cross-checks both ways, counters,
unwrapping, property tests, and the protocol entry point.

The codec is int/bit based; cantools reads the DBC independently, and the transcripts below
were worked out by hand from the bit layout of docs/ARCHITECTURE.md, so neither check can pass
just because the codec agrees with itself.
"""

from __future__ import annotations

import math
import re

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mrm_hil.protocol.registry import available_protocols, load_protocol
from mrm_hil.drivers import mrmcan
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.drivers.mrmcan.codec import (
    Control,
    ControlAck,
    ControlCommand,
    ControlResult,
    FaultCode,
    Feedback,
    Frame,
    FtFeedback,
    HostHeartbeat,
    ModuleState,
    Status,
    StatusFlag,
    TorqueCommand,
)
from mrm_hil.errors import ProtocolError

# ---------------------------------------------------------------------------------------------
# A bit-serial CRC-8/SAE-J1850, written from the definition (poly 0x1D, init 0xFF, xorout 0xFF,
# MSB first, no reflection): a shift register, unlike the codec's table.


def crc8_reference(data: bytes) -> int:
    register = 0xFF
    for byte in data:
        for bit in range(7, -1, -1):
            feedback = ((register >> 7) ^ (byte >> bit)) & 1
            register = (register << 1) & 0xFF
            if feedback:
                register ^= 0x1D
    return register ^ 0xFF


def frame_crc_reference(arbitration_id: int, payload7: bytes) -> int:
    return crc8_reference(bytes([arbitration_id & 0xFF, arbitration_id >> 8]) + payload7)


def with_crc(arbitration_id: int, payload7: bytes) -> bytes:
    return payload7 + bytes([frame_crc_reference(arbitration_id, payload7)])


def test_crc_catalogue_check_value():
    # The CRC catalogue's check value of CRC-8/SAE-J1850 for "123456789".
    assert crc8_reference(b"123456789") == 0x4B
    assert codec.crc8_sae_j1850(b"123456789") == 0x4B
    assert codec.crc8_sae_j1850(b"") == crc8_reference(b"") == 0x00


@given(st.binary(max_size=20))
def test_crc_table_matches_bitwise_reference(data):
    assert codec.crc8_sae_j1850(data) == crc8_reference(data)


# ---------------------------------------------------------------------------------------------
# Transcripts. Payload bytes 0..6 worked out by hand; byte 7 as computed by the bit-serial CRC
# above (and checked against it in the test, so a wrong literal fails too).
#
# TORQUE_CMD g0: torques 0.5, -0.25, 0.0005, -1.0235 -> raw 1000 = 0x3E8, -500 = 0xE0C,
#   1 = 0x001, -2047 = 0x801 (12-bit two's complement); enables 1,0,1,1 -> 0xD; counter 9.
#   56-bit value 0x9_D_801_001_E0C_3E8 -> little-endian e8 c3 e0 01 10 80 9d.
# FEEDBACK node 2: motor 0x7F123456 (low 24 bits 0x123456), link 0xABCDE, counter 7,
#   status enabled|homed = 0x09 -> 0x09_7_ABCDE_123456 -> 56 34 12 de bc 7a 09.
# FT_FEEDBACK node 0x20: 12.34 N -> 1234 = 0x04D2, -5.00 N -> -500 = 0xFE0C, -0.001 N·m -> -1 =
#   0xFFFF, counter 3, status 5 -> d2 04 0c fe ff ff 53.
# CONTROL node 1: SET_HOME (6), argument -2 = 0xFFFFFFFE, reserved 0, counter 0x42.
# STATUS node 3: FAULT (3), fault 1, flags brake|fault|timeout = 0x16, uptime 0x0A0B0C, counter 255.
# HOST_HEARTBEAT: host_state 2, counter 0x10.
# CONTROL_ACK node 4: PING (7), OK, value 1 (protocol version), counter 0x42.

TRANSCRIPTS = [
    (
        "torque_cmd",
        lambda: codec.encode_torque_command(
            [0.5, -0.25, 0.0005, -1.0235], [True, False, True, True], counter=9
        )[0],
        0x080, "e8c3e00110809d", "e8c3e00110809d2f",
        TorqueCommand(0, (0.5, -0.25, 0.0005, -1.0235), (True, False, True, True), 9),
    ),
    (
        "feedback",
        lambda: codec.encode_feedback(
            2, 0x7F123456, 0xABCDE, 7, StatusFlag.ENABLED | StatusFlag.HOMED
        ),
        0x102, "563412debc7a09", "563412debc7a09d1",
        Feedback(2, 0x123456, 0xABCDE, 7, StatusFlag.ENABLED | StatusFlag.HOMED),
    ),
    (
        "ft_feedback",
        lambda: codec.encode_ft_feedback(0x20, 12.34, -5.0, -0.001, 3, 5),
        0x1A0, "d2040cfeffff53", "d2040cfeffff53d9",
        FtFeedback(0x20, 12.34, -5.0, -0.001, 3, 5),
    ),
    (
        "control",
        lambda: codec.encode_control(1, ControlCommand.SET_HOME, -2, 0x42),
        0x201, "06feffffff0042", "06feffffff004255",
        Control(1, ControlCommand.SET_HOME, -2, 0x42),
    ),
    (
        "status",
        lambda: codec.encode_status(
            3, ModuleState.FAULT, FaultCode.COMMAND_TIMEOUT,
            StatusFlag.BRAKE_ENGAGED | StatusFlag.FAULT | StatusFlag.COMMAND_TIMEOUT, 0x0A0B0C, 255,
        ),
        0x303, "0301160c0b0aff", "0301160c0b0aff48",
        Status(3, ModuleState.FAULT, FaultCode.COMMAND_TIMEOUT, StatusFlag(0x16), 0x0A0B0C, 255),
    ),
    (
        "host_heartbeat",
        lambda: codec.encode_host_heartbeat(2, 0x10),
        0x700, "02000000000010", "020000000000108b",
        HostHeartbeat(2, 0x10),
    ),
    (
        "control_ack",
        lambda: codec.encode_control_ack(4, ControlCommand.PING, ControlResult.OK, 1, 0x42),
        0x284, "07000100000042", "0700010000004276",
        ControlAck(4, ControlCommand.PING, ControlResult.OK, 1, 0x42),
    ),
]


@pytest.mark.parametrize(
    "build, arbitration_id, payload_hex, frame_hex, decoded",
    [t[1:] for t in TRANSCRIPTS],
    ids=[t[0] for t in TRANSCRIPTS],
)
def test_transcript(build, arbitration_id, payload_hex, frame_hex, decoded):
    expected = with_crc(arbitration_id, bytes.fromhex(payload_hex))
    assert expected == bytes.fromhex(frame_hex)  # the literal agrees with the reference CRC
    frame = build()
    assert frame == Frame(arbitration_id, expected)
    assert codec.decode(arbitration_id, expected) == decoded


def test_transcript_unsigned_set_home_argument():
    # 2**31 as the unsigned view SET_HOME computes: same bits as -2**31.
    frame = codec.encode_control(1, ControlCommand.SET_HOME, 2**31, 0)
    assert frame.data == with_crc(0x201, bytes.fromhex("06000000800000"))
    assert codec.decode(0x201, frame.data).argument == -(2**31)
    assert codec.encode_control(1, 6, 2**32 - 2, 0x42) == codec.encode_control(1, 6, -2, 0x42)


def test_transcript_group_1_and_missing_slots():
    # Group 1 (nodes 5..8) at 0x081; two slots given, the other two sent as 0, disabled.
    frame, clamped = codec.encode_torque_command(
        [-0.0005, 2.0], [False, True], counter=16 + 15, group=1
    )
    # raw -1 = 0xFFF, 2.0 clamped to 2047 = 0x7FF -> 0x7FF_FFF = ff ff 7f; enables 0b0010 and
    # counter 31 mod 16 = 15 -> byte 6 = 0xF2.
    assert clamped
    assert frame == Frame(0x081, with_crc(0x081, bytes.fromhex("ffff7f000000f2")))
    command = codec.decode(0x081, frame.data)
    assert command.torques_nm == (-0.0005, 1.0235, 0.0, 0.0)
    assert command.enables == (False, True, False, False)
    assert command.for_node(6) == (1.0235, True)
    assert command.for_node(5) == (-0.0005, False)
    with pytest.raises(ProtocolError, match="not node 4"):
        command.for_node(4)


# ---------------------------------------------------------------------------------------------
# Decode errors: one clear message naming the id and the cause.


def test_unknown_id():
    for arbitration_id in (0x000, 0x100, 0x180, 0x0A0, 0x701, 0x7FF, 0x1FFFFFFF, -1):
        with pytest.raises(ProtocolError, match="unknown arbitration id"):
            codec.decode(arbitration_id, bytes(8))


def test_wrong_length_names_id():
    frame = codec.encode_feedback(2, 0, 0, 0, 0)
    for data in (frame.data[:7], frame.data + b"\x00", b""):
        with pytest.raises(ProtocolError, match=r"0x102 \(FEEDBACK node 2\): length"):
            codec.decode(0x102, data)


def test_bad_crc_names_id():
    frame = codec.encode_status(1, ModuleState.DISABLED, 0, 0, 0, 0)
    bad = frame.data[:7] + bytes([frame.data[7] ^ 0x01])
    with pytest.raises(ProtocolError, match=r"0x301 \(STATUS node 1\): bad CRC"):
        codec.decode(0x301, bad)


def test_crc_covers_the_id():
    # The same payload under another node's id is rejected: a node that sends under a wrong id.
    frame = codec.encode_feedback(1, 1234, 5678, 3, 0)
    with pytest.raises(ProtocolError, match="bad CRC"):
        codec.decode(0x102, frame.data)


def _refresh_crc(arbitration_id: int, data: bytes) -> bytes:
    return with_crc(arbitration_id, data[:7])


@pytest.mark.parametrize(
    "arbitration_id, byte_index, bits",
    [
        (0x101, 6, 0x40),  # FEEDBACK status bit 6
        (0x101, 6, 0x80),  # FEEDBACK status bit 7
        (0x301, 2, 0x80),  # STATUS flags bit 7
        (0x201, 5, 0x01),  # CONTROL reserved byte
        (0x700, 1, 0x01),  # HOST_HEARTBEAT reserved bytes 1..5
        (0x700, 5, 0x80),
    ],
)
def test_reserved_bits_rejected(arbitration_id, byte_index, bits):
    data = bytearray(7)
    if arbitration_id == 0x301:
        data[0] = ModuleState.DISABLED
    data[byte_index] |= bits
    with pytest.raises(ProtocolError, match="reserved"):
        codec.decode(arbitration_id, _refresh_crc(arbitration_id, bytes(data)))


def test_unknown_enum_values_rejected_but_commands_pass():
    with pytest.raises(ProtocolError, match="unknown state 4"):
        codec.decode(0x301, _refresh_crc(0x301, bytes([4, 0, 0, 0, 0, 0, 0])))
    with pytest.raises(ProtocolError, match="unknown fault code 9"):  # 0..8 and 16 are defined
        codec.decode(0x301, _refresh_crc(0x301, bytes([3, 9, 0, 0, 0, 0, 0])))
    with pytest.raises(ProtocolError, match="unknown result 3"):
        codec.decode(0x281, _refresh_crc(0x281, bytes([1, 3, 0, 0, 0, 0, 0])))
    # An unknown command must reach the module (it answers UNKNOWN_COMMAND) and its echo the host.
    control = codec.decode(0x201, codec.encode_control(1, 99, 0, 1).data)
    assert control.command == 99 and not isinstance(control.command, ControlCommand)
    ack_frame = codec.encode_control_ack(1, 99, ControlResult.UNKNOWN_COMMAND, 0, 1)
    ack = codec.decode(0x281, ack_frame.data)
    assert ack.command == 99 and ack.result is ControlResult.UNKNOWN_COMMAND


def test_decode_accepts_bytearray_and_memoryview():
    frame = codec.encode_feedback(3, 42, 7, 1, StatusFlag.ENABLED)
    expected = codec.decode(frame.arbitration_id, frame.data)
    assert codec.decode(frame.arbitration_id, bytearray(frame.data)) == expected
    assert codec.decode(frame.arbitration_id, memoryview(frame.data)) == expected


def test_decode_rejects_non_bytes():
    with pytest.raises(ProtocolError, match="not bytes"):
        codec.decode(0x101, "abcdefgh")
    with pytest.raises(ProtocolError, match="unknown arbitration id"):
        codec.decode([1], bytes(8))  # unhashable id


# ---------------------------------------------------------------------------------------------
# Encode errors and scaling


def test_torque_rounding_and_clamping():
    frame, clamped = codec.encode_torque_command(
        [0.00074, -0.00026, 1.02374, -1.0236], [True] * 4, 0
    )
    torques = codec.decode(frame.arbitration_id, frame.data).torques_nm
    assert torques == (0.0005, -0.0005, 1.0235, -1.0235)
    assert not clamped  # 1.02374 rounds to the last step; -1.0236 rounds to -2047 too
    for beyond in (1.02376, -1.02376, 5.0, -1e9):
        frame, clamped = codec.encode_torque_command([beyond], [True], 0)
        assert clamped
        assert codec.decode(0x080, frame.data).torques_nm[0] == math.copysign(1.0235, beyond)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "0.5", None])
def test_non_finite_torque_refused(bad):
    with pytest.raises(ProtocolError, match="torque_0"):
        codec.encode_torque_command([bad], [True], 0)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: codec.encode_torque_command([0.0] * 5, [True] * 5, 0), "up to 4"),
        (lambda: codec.encode_torque_command([0.0, 0.0], [True], 0), "as many enables"),
        (lambda: codec.encode_torque_command([0.0], [True], 0, group=32), "group"),
        (lambda: codec.encode_torque_command([0.0], [True], 1.5), "counter"),
        (lambda: codec.encode_feedback(0, 0, 0, 0, 0), "node"),
        (lambda: codec.encode_feedback(128, 0, 0, 0, 0), "node"),
        (lambda: codec.encode_feedback(1, 0, 1 << 20, 0, 0), "link_count"),
        (lambda: codec.encode_feedback(1, 0, -1, 0, 0), "link_count"),
        (lambda: codec.encode_feedback(1, 0, 0, 0, 0x40), "reserved"),
        (lambda: codec.encode_feedback(1, 0.5, 0, 0, 0), "motor_count"),
        (lambda: codec.encode_ft_feedback(32, 0.0, math.nan, 0.0, 0, 0), "force_y"),
        (lambda: codec.encode_ft_feedback(32, 0.0, 0.0, 0.0, 0, 16), "status"),
        (lambda: codec.encode_control(1, 256, 0, 0), "command"),
        (lambda: codec.encode_control(1, 1, 2**32, 0), "argument"),
        (lambda: codec.encode_control(1, 1, -(2**31) - 1, 0), "argument"),
        (lambda: codec.encode_control_ack(1, 1, 3, 0, 0), "result"),
        (lambda: codec.encode_status(1, 4, 0, 0, 0, 0), "state"),
        (lambda: codec.encode_status(1, 1, 9, 0, 0, 0), "fault_code"),
        (lambda: codec.encode_status(1, 1, 0, 0x80, 0, 0), "reserved"),
        (lambda: codec.encode_host_heartbeat(256, 0), "host_state"),
    ],
)
def test_encode_refuses_values_that_do_not_fit(call, match):
    with pytest.raises(ProtocolError, match=match):
        call()


def test_ft_feedback_saturates_like_a_sensor():
    frame = codec.encode_ft_feedback(32, 1000.0, -1000.0, 40.0, 0, 0)
    decoded = codec.decode(frame.arbitration_id, frame.data)
    assert (decoded.fx_n, decoded.fy_n, decoded.mz_nm) == (327.67, -327.68, 32.767)


def test_counters_and_wrapping_fields_taken_modulo():
    frame, _ = codec.encode_torque_command([], [], counter=16 * 1000 + 3)
    assert codec.decode(0x080, frame.data).counter == 3
    assert codec.decode(0x700, codec.encode_host_heartbeat(0, -1).data).counter == 255
    status = codec.decode(0x301, codec.encode_status(1, 1, 0, 0, (1 << 24) + 5, 256 + 7).data)
    assert (status.uptime_ms, status.counter) == (5, 7)
    feedback = codec.decode(0x101, codec.encode_feedback(1, -1, 0, 0, 0).data)
    assert feedback.motor_count24 == 0xFFFFFF


# ---------------------------------------------------------------------------------------------
# Counters


def test_torque_counter_accept_window():
    assert codec.counter_is_newer(0, 15)  # wrap 15 -> 0
    assert codec.counter_is_newer(1, 0)
    assert codec.counter_is_newer(6, 15)  # 7 ahead: lost frames are a gap
    assert not codec.counter_is_newer(7, 15)  # 8 ahead: stale
    assert not codec.counter_is_newer(15, 15)  # duplicate
    assert not codec.counter_is_newer(14, 15)  # reordered (older frame arrives late)
    for last in range(16):
        accepted = {n for n in range(16) if codec.counter_is_newer(n, last)}
        assert accepted == {(last + k) % 16 for k in range(1, 8)}


def test_eight_bit_counter_window():
    assert codec.counter_is_newer(0, 255, modulus=256)
    assert codec.counter_is_newer(126, 255, modulus=256)  # 127 ahead
    assert not codec.counter_is_newer(127, 255, modulus=256)  # 128 ahead
    assert not codec.counter_is_newer(255, 255, modulus=256)


def test_module_side_sequence_of_commands():
    # What a module sees: in order across the wrap, a gap, a duplicate, a reordered frame.
    arrivals = [13, 14, 15, 0, 0, 2, 1, 3, 11]
    expected = [True, True, True, True, False, True, False, True, False]
    last = 12
    verdicts = []
    for counter in arrivals:
        frame, _ = codec.encode_torque_command([0.1], [True], counter)
        received = codec.decode(frame.arbitration_id, frame.data).counter
        accepted = codec.counter_is_newer(received, last)
        verdicts.append(accepted)
        if accepted:
            last = received
    assert verdicts == expected


# ---------------------------------------------------------------------------------------------
# 24-bit motor count unwrap


def test_unwrap_across_the_wrap_both_directions():
    top = (1 << 24) - 16
    assert codec.unwrap_counter(0x000010, 24, top) == (1 << 24) + 0x10  # forward over 2**24
    assert codec.unwrap_counter(top, 24, (1 << 24) + 0x10) == top  # and back
    assert codec.unwrap_counter(0xFFFFFB, 24, 5) == -5  # backward below 0
    assert codec.unwrap_counter(3, 24, -5) == 3
    assert codec.unwrap_counter(0x123456, 24, 0x123456) == 0x123456
    with pytest.raises(ProtocolError):
        codec.unwrap_counter(1 << 24, 24, 0)


def test_unwrap_through_feedback_frames_over_the_32_bit_wrap():
    # The module's 32-bit counter runs down through 0 (wrapping to 2**32 - 1) and back up.
    home = 5000
    truth = [home - 3000 * k for k in range(10)] + [home - 27000 + 3_000_000 * k for k in range(8)]
    full = home
    for count in truth:
        counter32 = count % (1 << 32)
        frame = codec.encode_feedback(1, counter32, 0, 0, StatusFlag.HOMED)
        raw = codec.decode(frame.arbitration_id, frame.data).motor_count24
        full = codec.unwrap_counter(raw, codec.MOTOR_COUNT_BITS, full)
        assert full == count


@given(
    start=st.integers(-(2**40), 2**40),
    steps=st.lists(st.integers(-(2**23), 2**23 - 1), max_size=50),
)
def test_unwrap_recovers_any_path_with_steps_below_half_range(start, steps):
    truth = start
    full = start
    for step in steps:
        truth += step
        full = codec.unwrap_counter(truth & 0xFFFFFF, 24, full)
        assert full == truth


# ---------------------------------------------------------------------------------------------
# Strategies: every in-range value of every frame kind.

raw12 = st.integers(-2047, 2047)
counter4 = st.integers(0, 15)
counter8 = st.integers(0, 255)
node = st.integers(1, 127)
dbc_node = st.integers(1, 4)
flags = st.integers(0, 0x3F)
int32 = st.integers(-(2**31), 2**31 - 1)
raw16 = st.integers(-(2**15), 2**15 - 1)


@st.composite
def torque_args(draw, group=st.integers(0, 31)):
    count = draw(st.integers(0, 4))
    return dict(
        torques_nm=[r * 0.0005 for r in draw(st.lists(raw12, min_size=count, max_size=count))],
        enables=draw(st.lists(st.booleans(), min_size=count, max_size=count)),
        counter=draw(counter4),
        group=draw(group),
    )


def feedback_args(nodes=node):
    return st.fixed_dictionaries(dict(
        node=nodes, motor_count=st.integers(-(2**40), 2**40), link_count=st.integers(0, 2**20 - 1),
        counter=counter4, status_flags=flags,
    ))


def ft_args(nodes=node):
    return st.fixed_dictionaries(dict(
        node=nodes, fx_n=raw16.map(lambda r: r * 0.01), fy_n=raw16.map(lambda r: r * 0.01),
        mz_nm=raw16.map(lambda r: r * 0.001), counter=counter4, status=st.integers(0, 15),
    ))


def control_args(nodes=node):
    return st.fixed_dictionaries(dict(
        node=nodes, command=st.integers(0, 255), argument=int32, counter=counter8,
    ))


def ack_args(nodes=node):
    return st.fixed_dictionaries(dict(
        node=nodes, command=st.integers(0, 255), result=st.sampled_from(ControlResult),
        value=int32, counter=counter8,
    ))


def status_args(nodes=node):
    return st.fixed_dictionaries(dict(
        node=nodes, state=st.sampled_from(ModuleState), fault_code=st.sampled_from(FaultCode),
        flags=flags, uptime_ms=st.integers(0, 2**40), counter=counter8,
    ))


heartbeat_args = st.fixed_dictionaries(dict(host_state=st.integers(0, 255), counter=counter8))


def _torque_frame(args):
    return codec.encode_torque_command(**args)[0]


def any_frame(nodes=node, groups=st.integers(0, 31)):
    """A valid frame of any kind (as the codec encodes it)."""
    return st.one_of(
        torque_args(groups).map(_torque_frame),
        feedback_args(nodes).map(lambda a: codec.encode_feedback(**a)),
        ft_args(nodes).map(lambda a: codec.encode_ft_feedback(**a)),
        control_args(nodes).map(lambda a: codec.encode_control(**a)),
        ack_args(nodes).map(lambda a: codec.encode_control_ack(**a)),
        status_args(nodes).map(lambda a: codec.encode_status(**a)),
        heartbeat_args.map(lambda a: codec.encode_host_heartbeat(**a)),
    )


# ---------------------------------------------------------------------------------------------
# Round trips


@given(torque_args())
def test_round_trip_torque_command(args):
    frame, clamped = codec.encode_torque_command(**args)
    assert not clamped
    assert frame.arbitration_id == 0x080 + args["group"]
    decoded = codec.decode(frame.arbitration_id, frame.data)
    pad = 4 - len(args["torques_nm"])
    assert decoded == TorqueCommand(
        args["group"],
        tuple(args["torques_nm"]) + (0.0,) * pad,
        tuple(args["enables"]) + (False,) * pad,
        args["counter"],
    )


@given(st.lists(st.floats(-1.0235, 1.0235), min_size=1, max_size=4))
def test_any_in_range_torque_is_within_half_a_step(torques):
    frame, clamped = codec.encode_torque_command(torques, [True] * len(torques), 0)
    assert not clamped
    decoded = codec.decode(frame.arbitration_id, frame.data).torques_nm
    for sent, received in zip(torques, decoded):
        assert abs(sent - received) <= 0.00025 + 1e-12


@given(feedback_args())
def test_round_trip_feedback(args):
    frame = codec.encode_feedback(**args)
    assert codec.decode(frame.arbitration_id, frame.data) == Feedback(
        args["node"], args["motor_count"] & 0xFFFFFF, args["link_count"], args["counter"],
        StatusFlag(args["status_flags"]),
    )


@given(ft_args(), st.floats(-400, 400), st.sampled_from([0.005, -0.005, 0.015, 327.675, 1e9, -1e9]))
def test_the_emulated_sensors_compiled_frames_are_those_of_encode_ft_feedback(args, fx, edge):
    # the emulated sensor's per-cycle encoder (module_compiled.ft_payload: no moment, status 0):
    # the same rounding (halves to even), saturation and bytes as the codec's
    from mrm_hil.config import load_profile
    from mrm_hil.drivers.mrmcan.module import MrmcanModuleLink

    profile = load_profile("mrm2")
    link = MrmcanModuleLink(profile)
    args.update(node=profile.force_sensor.node_id, mz_nm=0.0, status=0)
    for force in (args["fx_n"], fx, edge):
        args["fx_n"] = force
        frame = codec.encode_ft_feedback(**args)
        assert link.force(args["fx_n"], args["fy_n"], args["counter"]) == (frame.arbitration_id, frame.data)
    with pytest.raises(ProtocolError, match="not finite"):
        link.force(args["fx_n"], float("nan"), args["counter"])


@given(ft_args())
def test_round_trip_ft_feedback(args):
    frame = codec.encode_ft_feedback(**args)
    assert codec.decode(frame.arbitration_id, frame.data) == FtFeedback(
        args["node"], args["fx_n"], args["fy_n"], args["mz_nm"], args["counter"], args["status"]
    )


@given(control_args())
def test_round_trip_control(args):
    frame = codec.encode_control(**args)
    assert codec.decode(frame.arbitration_id, frame.data) == Control(**args)


@given(ack_args())
def test_round_trip_control_ack(args):
    frame = codec.encode_control_ack(**args)
    assert codec.decode(frame.arbitration_id, frame.data) == ControlAck(**args)


@given(status_args())
def test_round_trip_status(args):
    frame = codec.encode_status(**args)
    expected = dict(args, flags=StatusFlag(args["flags"]), uptime_ms=args["uptime_ms"] & 0xFFFFFF)
    assert codec.decode(frame.arbitration_id, frame.data) == Status(**expected)


@given(heartbeat_args)
def test_round_trip_host_heartbeat(args):
    frame = codec.encode_host_heartbeat(**args)
    assert frame.arbitration_id == 0x700
    assert codec.decode(0x700, frame.data) == HostHeartbeat(**args)


# ---------------------------------------------------------------------------------------------
# Robustness: arbitrary input raises only ProtocolError; every single-bit error is caught.


@settings(max_examples=500)
@given(arbitration_id=st.integers(-10, 0x1FFFFFFF + 10), data=st.binary(max_size=12))
def test_arbitrary_input_raises_only_protocol_error(arbitration_id, data):
    try:
        codec.decode(arbitration_id, data)
    except ProtocolError:
        pass


@settings(max_examples=500)
@given(
    arbitration_id=st.sampled_from([i for i in range(0x800) if codec.is_mrmcan_id(i)]),
    payload=st.binary(min_size=7, max_size=7),
)
def test_arbitrary_payload_with_valid_crc_decodes_or_names_the_field(arbitration_id, payload):
    # Gets past the CRC, so what remains is the field checks (reserved bits, enumerations).
    try:
        decoded = codec.decode(arbitration_id, with_crc(arbitration_id, payload))
    except ProtocolError as e:
        assert "reserved" in str(e) or "unknown" in str(e)
        assert f"0x{arbitration_id:03X}" in str(e)
    else:
        assert isinstance(decoded, (TorqueCommand, Feedback, FtFeedback, Control, ControlAck,
                                    Status, HostHeartbeat))


@given(frame=any_frame(), bit=st.integers(0, 63))
def test_any_single_bit_error_in_the_data_is_caught(frame, bit):
    corrupted = bytearray(frame.data)
    corrupted[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ProtocolError, match="bad CRC"):
        codec.decode(frame.arbitration_id, bytes(corrupted))


@given(frame=any_frame(), bit=st.integers(0, 10))
def test_any_single_bit_error_in_the_id_is_caught(frame, bit):
    with pytest.raises(ProtocolError, match="bad CRC|unknown arbitration id"):
        codec.decode(frame.arbitration_id ^ (1 << bit), frame.data)


@pytest.mark.parametrize("frame_hex, arbitration_id", [(t[4], t[2]) for t in TRANSCRIPTS])
def test_every_single_bit_flip_of_the_transcripts(frame_hex, arbitration_id):
    data = bytes.fromhex(frame_hex)
    for bit in range(64):
        corrupted = bytearray(data)
        corrupted[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ProtocolError, match="bad CRC"):
            codec.decode(arbitration_id, bytes(corrupted))


# ---------------------------------------------------------------------------------------------
# cantools, reading the DBC, against the codec in both directions


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(mrmcan.PROTOCOL.dbc_path), strict=True)


def as_signals(decoded) -> dict:
    """Our decoded dataclass as the DBC's signal dict (without crc)."""
    if isinstance(decoded, TorqueCommand):
        signals = {f"torque_{s}": decoded.torques_nm[s] for s in range(4)}
        signals |= {f"enable_{s}": int(decoded.enables[s]) for s in range(4)}
        return signals | {"counter": decoded.counter}
    if isinstance(decoded, Feedback):
        return dict(motor_count=decoded.motor_count24, link_count=decoded.link_count,
                    counter=decoded.counter, status=int(decoded.status_flags))
    if isinstance(decoded, FtFeedback):
        return dict(force_x=decoded.fx_n, force_y=decoded.fy_n, torque_z=decoded.mz_nm,
                    counter=decoded.counter, status=decoded.status)
    if isinstance(decoded, Control):
        return dict(command=int(decoded.command), argument=decoded.argument, reserved=0,
                    counter=decoded.counter)
    if isinstance(decoded, ControlAck):
        return dict(command=int(decoded.command), result=int(decoded.result), value=decoded.value,
                    counter=decoded.counter)
    if isinstance(decoded, Status):
        return dict(state=int(decoded.state), fault_code=int(decoded.fault_code),
                    flags=int(decoded.flags), uptime_ms=decoded.uptime_ms, counter=decoded.counter)
    if isinstance(decoded, HostHeartbeat):
        return dict(host_state=decoded.host_state, reserved=0, counter=decoded.counter)
    raise AssertionError(decoded)


def test_dbc_loads_strictly_and_lists_the_reference_ids(db):
    names = {m.name: m.frame_id for m in db.messages}
    expected = {"TORQUE_CMD_G0": 0x080, "FT_FEEDBACK": 0x1A0, "HOST_HEARTBEAT": 0x700}
    for n in range(1, 5):
        expected |= {f"FEEDBACK_{n}": 0x100 + n, f"CONTROL_{n}": 0x200 + n,
                     f"CONTROL_ACK_{n}": 0x280 + n, f"STATUS_{n}": 0x300 + n}
    assert names == expected
    for message in db.messages:
        assert message.length == 8 and not message.is_extended_frame
        assert codec.is_mrmcan_id(message.frame_id)
        assert all(s.byte_order == "little_endian" for s in message.signals)
        crc = message.get_signal_by_name("crc")
        assert (crc.start, crc.length) == (56, 8)
    assert db.get_message_by_name("STATUS_1").cycle_time == 100
    assert db.get_message_by_name("HOST_HEARTBEAT").cycle_time == 100


# The signal table of docs/ARCHITECTURE.md, written out: (start bit, length, signed, factor).
ARCHITECTURE_LAYOUT = {
    "TORQUE_CMD": {
        **{f"torque_{s}": (12 * s, 12, True, 0.0005) for s in range(4)},
        **{f"enable_{s}": (48 + s, 1, False, 1) for s in range(4)},
        "counter": (52, 4, False, 1), "crc": (56, 8, False, 1),
    },
    "FEEDBACK": {
        "motor_count": (0, 24, False, 1), "link_count": (24, 20, False, 1),
        "counter": (44, 4, False, 1), "status": (48, 8, False, 1), "crc": (56, 8, False, 1),
    },
    "FT_FEEDBACK": {
        "force_x": (0, 16, True, 0.01), "force_y": (16, 16, True, 0.01),
        "torque_z": (32, 16, True, 0.001), "counter": (48, 4, False, 1),
        "status": (52, 4, False, 1), "crc": (56, 8, False, 1),
    },
    "CONTROL": {
        "command": (0, 8, False, 1), "argument": (8, 32, True, 1), "reserved": (40, 8, False, 1),
        "counter": (48, 8, False, 1), "crc": (56, 8, False, 1),
    },
    "CONTROL_ACK": {
        "command": (0, 8, False, 1), "result": (8, 8, False, 1), "value": (16, 32, True, 1),
        "counter": (48, 8, False, 1), "crc": (56, 8, False, 1),
    },
    "STATUS": {
        "state": (0, 8, False, 1), "fault_code": (8, 8, False, 1), "flags": (16, 8, False, 1),
        "uptime_ms": (24, 24, False, 1), "counter": (48, 8, False, 1), "crc": (56, 8, False, 1),
    },
    "HOST_HEARTBEAT": {
        "host_state": (0, 8, False, 1), "reserved": (8, 40, False, 1),
        "counter": (48, 8, False, 1), "crc": (56, 8, False, 1),
    },
}


def _kind(message_name: str) -> str:
    # TORQUE_CMD_G0 -> TORQUE_CMD, CONTROL_ACK_3 -> CONTROL_ACK, FT_FEEDBACK stays
    return re.sub(r"_G?\d+$", "", message_name)


def test_dbc_layout_matches_architecture(db):
    for message in db.messages:
        layout = {
            s.name: (s.start, s.length, s.is_signed, s.scale) for s in message.signals
        }
        assert all(s.offset == 0 for s in message.signals)
        assert layout == ARCHITECTURE_LAYOUT[_kind(message.name)], message.name


def test_walking_ones_agree_with_cantools(db):
    # One payload bit set at a time: a field at a wrong position or width in either the codec
    # or the DBC shows up as a disagreement (or as a frame one side cannot read).
    for message in db.messages:
        for bit in range(56):
            payload = (1 << bit).to_bytes(7, "little")
            data = with_crc(message.frame_id, payload)
            try:
                ours = codec.decode(message.frame_id, data)
            except ProtocolError as e:  # reserved bits or an undefined enumeration value
                assert "reserved" in str(e) or "unknown" in str(e), (message.name, bit, e)
                continue
            theirs = db.decode_message(message.frame_id, data, decode_choices=False, scaling=True)
            theirs.pop("crc")
            assert as_signals(ours) == theirs, (message.name, bit)


def test_dbc_value_tables_match_the_enums(db):
    def choices(message, signal):
        signal = db.get_message_by_name(message).get_signal_by_name(signal)
        return {int(k): str(v) for k, v in signal.choices.items()}

    assert choices("CONTROL_1", "command") == {m.value: m.name for m in ControlCommand}
    assert choices("CONTROL_ACK_2", "result") == {m.value: m.name for m in ControlResult}
    assert choices("STATUS_3", "state") == {m.value: m.name for m in ModuleState}
    assert choices("STATUS_4", "fault_code") == {m.value: m.name for m in FaultCode}


@settings(max_examples=300)
@given(frame=any_frame(nodes=dbc_node, groups=st.just(0)).filter(
    lambda f: not 0x180 < f.arbitration_id < 0x200))
def test_codec_frames_decoded_by_cantools(db, frame):
    signals = db.decode_message(
        frame.arbitration_id, frame.data, decode_choices=False, scaling=True
    )
    ours = codec.decode(frame.arbitration_id, frame.data)
    assert signals.pop("crc") == frame.data[7]
    assert signals == as_signals(ours)


@given(ft_args(nodes=st.just(0x20)))
def test_codec_ft_frames_decoded_by_cantools(db, args):
    frame = codec.encode_ft_feedback(**args)
    signals = db.decode_message(0x1A0, frame.data, decode_choices=False, scaling=True)
    assert signals.pop("crc") == frame.data[7]
    assert signals == as_signals(codec.decode(0x1A0, frame.data))


def _cantools_frame(db, name, signals) -> tuple[int, bytes]:
    message = db.get_message_by_name(name)
    data = message.encode(dict(signals, crc=0), scaling=True, strict=True)
    return message.frame_id, with_crc(message.frame_id, bytes(data[:7]))


signal_dicts = st.one_of(
    st.tuples(st.just("TORQUE_CMD_G0"), st.fixed_dictionaries(
        {f"torque_{s}": raw12.map(lambda r: r * 0.0005) for s in range(4)}
        | {f"enable_{s}": st.integers(0, 1) for s in range(4)} | {"counter": counter4})),
    st.tuples(dbc_node.map("FEEDBACK_{}".format), st.fixed_dictionaries(dict(
        motor_count=st.integers(0, 2**24 - 1), link_count=st.integers(0, 2**20 - 1),
        counter=counter4, status=flags))),
    st.tuples(st.just("FT_FEEDBACK"), st.fixed_dictionaries(dict(
        force_x=raw16.map(lambda r: r * 0.01), force_y=raw16.map(lambda r: r * 0.01),
        torque_z=raw16.map(lambda r: r * 0.001), counter=counter4, status=st.integers(0, 15)))),
    st.tuples(dbc_node.map("CONTROL_{}".format), st.fixed_dictionaries(dict(
        command=st.integers(0, 255), argument=int32, reserved=st.just(0), counter=counter8))),
    st.tuples(dbc_node.map("CONTROL_ACK_{}".format), st.fixed_dictionaries(dict(
        command=st.integers(0, 255), result=st.integers(0, 2), value=int32, counter=counter8))),
    st.tuples(dbc_node.map("STATUS_{}".format), st.fixed_dictionaries(dict(
        state=st.integers(0, 3), fault_code=st.sampled_from([int(f) for f in FaultCode]),
        flags=flags, uptime_ms=st.integers(0, 2**24 - 1), counter=counter8))),
    st.tuples(st.just("HOST_HEARTBEAT"), st.fixed_dictionaries(dict(
        host_state=st.integers(0, 255), reserved=st.just(0), counter=counter8))),
)


@settings(max_examples=300)
@given(signal_dicts)
def test_cantools_frames_decoded_by_codec(db, name_and_signals):
    name, signals = name_and_signals
    arbitration_id, data = _cantools_frame(db, name, signals)
    ours = as_signals(codec.decode(arbitration_id, data))
    theirs = db.decode_message(arbitration_id, data, decode_choices=False, scaling=True)
    theirs.pop("crc")
    assert ours == theirs
    for key, value in signals.items():  # and both agree with what was put in
        assert ours[key] == pytest.approx(value, abs=1e-9)


def test_cantools_frame_reencoded_by_codec_is_identical(db):
    # The same values through cantools and through the codec give the same bytes.
    arbitration_id, data = _cantools_frame(db, "TORQUE_CMD_G0", {
        "torque_0": 0.5, "torque_1": -0.25, "torque_2": 0.0005, "torque_3": -1.0235,
        "enable_0": 1, "enable_1": 0, "enable_2": 1, "enable_3": 1, "counter": 9,
    })
    assert (arbitration_id, data.hex()) == (0x080, "e8c3e00110809d2f")
    arbitration_id, data = _cantools_frame(db, "FEEDBACK_2", {
        "motor_count": 0x123456, "link_count": 0xABCDE, "counter": 7, "status": 9,
    })
    assert data.hex() == "563412debc7a09d1"


# ---------------------------------------------------------------------------------------------
# The protocol object and its entry point


def test_protocol_found_through_the_entry_point():
    assert "mrmcan" in available_protocols()
    protocol = load_protocol("mrmcan")
    assert protocol is mrmcan.PROTOCOL
    assert protocol.name == "mrmcan"
    assert protocol.codec is codec
    assert protocol.dbc_path.is_file()
    assert "BO_ 128 TORQUE_CMD_G0" in protocol.dbc_text()
    assert protocol.busload(2, True, 1000.0, 1e6).load_fraction < 0.70


def test_unknown_protocol_lists_the_known_ones():
    with pytest.raises(ProtocolError, match=r"unknown protocol 'nosuch'.*mrmcan"):
        load_protocol("nosuch")


def test_plugin_import_error_is_chained(monkeypatch):
    import importlib.metadata as metadata

    import mrm_hil.plugins as plugins
    import mrm_hil.protocol.registry as drivers

    broken = metadata.EntryPoint(name="broken", value="mrm_hil_no_such_module:PROTOCOL",
                                 group=drivers.ENTRY_POINT_GROUP)
    monkeypatch.setattr(plugins, "entry_points",
                        lambda group: metadata.EntryPoints([broken]))
    with pytest.raises(ProtocolError, match="broken.*failed to load") as info:
        load_protocol("broken")
    assert isinstance(info.value.__cause__, ModuleNotFoundError)
