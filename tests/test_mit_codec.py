"""The MIT actuator protocol's codec (drivers/mit/): byte transcripts of the layout, the fixed-point
ends, and cantools reading the DBC (the shipped one and one made for other ranges) against the
codec in both directions over random values including the range ends; and the emulated actuator's
firmware behaviour (motor mode, replies, set zero, its impedance law)."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, strategies as st

from mrm_hil.drivers import mit
from mrm_hil.drivers.mit import codec, layout
from mrm_hil.errors import ProtocolError

REFERENCE = codec.MitRanges()
OTHER = codec.MitRanges(position_min_rad=-95.5, position_max_rad=95.5, velocity_min_rad_s=-30.0, velocity_max_rad_s=30.0,
                        kp_max_nm_per_rad=500.0, kd_max_nm_s_per_rad=5.0, torque_min_nm=-40.0, torque_max_nm=40.0)
SHIPPED_DBC = Path(mit.__file__).with_name("mit.dbc")
FIELDS = ("position", "velocity", "kp", "kd", "torque")


def _db(ranges, ids=(1, 2, 3), reply_id=0x7F0):
    return cantools.database.load_string(codec.dbc_text(ranges, ids, reply_id), strict=True)


def test_the_command_layout_byte_for_byte():
    # b0 = p >> 8, b1 = p & FF, b2 = v >> 4, b3 = (v & F) << 4 | kp >> 8, b4 = kp & FF,
    # b5 = kd >> 4, b6 = (kd & F) << 4 | t >> 8, b7 = t & FF
    high, low = layout.pack_command(0x1234, 0x567, 0x89A, 0xBCD, 0xEF0)
    assert high.to_bytes(4, "big") + low.to_bytes(4, "big") == bytes.fromhex("123456789ABCDEF0")
    assert layout.unpack_command(high, low) == (0x1234, 0x567, 0x89A, 0xBCD, 0xEF0)


def test_the_reply_layout_byte_for_byte():
    word = layout.pack_reply(0x05, 0x1234, 0x567, 0x89A)
    assert word.to_bytes(6, "big") == bytes.fromhex("05123456789A")
    assert layout.unpack_reply(word) == (0x05, 0x1234, 0x567, 0x89A)


def test_the_ends_of_every_range_and_beyond_are_the_ends_of_the_integers():
    for field, bits in zip(FIELDS, (16, 12, 12, 12, 12)):
        low, high, _ = REFERENCE._field(field)
        top = (1 << bits) - 1
        for nearest in (True, False):
            assert layout.to_uint(low, low, high, bits, nearest) == 0
            assert layout.to_uint(high, low, high, bits, nearest) == top
            assert layout.to_uint(high + 1e6, low, high, bits, nearest) == top
            assert layout.to_uint(low - 1e6, low, high, bits, nearest) == 0
        assert layout.to_float(0, low, high, bits) == low
        assert layout.to_float(top, low, high, bits) == pytest.approx(high, abs=1e-12)


def test_the_host_rounds_to_the_nearest_step_and_the_firmware_truncates():
    step = REFERENCE.step("torque")
    _, data, _ = codec.encode_command(1, REFERENCE, 0.0)
    sent = codec.decode_command(1, REFERENCE, data).torque_nm
    assert abs(sent) <= step / 2  # zero is not a step of a symmetric 12-bit range: half a step at most
    reply, _ = codec.encode_reply(1, REFERENCE, 0.0, 0.0, 0.0)
    read = codec.decode_reply(REFERENCE, reply).torque_nm
    assert -step < read <= 0.0  # what an actuator reports for zero: truncated, up to a step below


def test_a_value_outside_its_range_is_clamped_and_said():
    _, data, clamped = codec.encode_command(3, REFERENCE, 25.0)
    assert clamped and codec.decode_command(3, REFERENCE, data).torque_nm == pytest.approx(18.0)
    assert not codec.encode_command(3, REFERENCE, 17.9)[2]


@pytest.mark.parametrize("bad,what", [(math.nan, "torque"), (math.inf, "torque"), ("0.1", "torque")])
def test_what_is_not_a_finite_number_is_refused_naming_the_field(bad, what):
    with pytest.raises(ProtocolError, match=f"MIT {what}"):
        codec.encode_command(1, REFERENCE, bad)


@pytest.mark.parametrize("motor_id", [0, 128, True, 1.0])
def test_an_id_outside_1_to_127_is_refused(motor_id):
    with pytest.raises(ProtocolError, match="actuator id"):
        codec.encode_command(motor_id, REFERENCE, 0.0)


def test_special_frames_are_not_commands_and_lengths_are_checked():
    for frame, name in ((mit.ENTER_MOTOR_MODE, "enter motor mode"), (mit.EXIT_MOTOR_MODE, "exit motor mode"),
                        (mit.SET_ZERO, "set zero")):
        assert frame[:7] == b"\xff" * 7
        with pytest.raises(ProtocolError, match=name):
            codec.decode_command(1, REFERENCE, frame)
    with pytest.raises(ProtocolError, match="length 7"):
        codec.decode_command(1, REFERENCE, bytes(7))
    with pytest.raises(ProtocolError, match="length 8"):
        codec.decode_reply(REFERENCE, bytes(8))


def test_the_shipped_dbc_is_the_one_the_codec_writes_for_the_reference_ranges():
    assert SHIPPED_DBC.read_text() == codec.dbc_text(REFERENCE, range(1, 7), 0)


def _value(field, ranges):
    low, high, _ = ranges._field(field)
    return st.one_of(st.floats(low, high), st.sampled_from([low, high, 0.0 if low < 0 else low]))


def _command_values(ranges):
    return st.fixed_dictionaries({f: _value(f, ranges) for f in FIELDS})


@pytest.mark.parametrize("ranges", [REFERENCE, OTHER], ids=["reference", "other"])
@given(data=st.data())
def test_commands_agree_with_cantools_both_ways(ranges, data):
    db = _db(ranges)
    values = data.draw(_command_values(ranges))
    motor_id, frame, _ = codec.encode_command(2, ranges, values["torque"], values["position"], values["velocity"],
                                              values["kp"], values["kd"])
    decoded = codec.decode_command(motor_id, ranges, frame)
    theirs = db.decode_message(motor_id, frame)
    assert theirs == {"position": decoded.position_rad, "velocity": decoded.velocity_rad_s,
                      "kp": decoded.kp_nm_per_rad, "kd": decoded.kd_nm_s_per_rad, "torque": decoded.torque_nm}
    # a DBC tool's encoding of the same values (rounding to the nearest step) is the codec's
    assert db.encode_message(motor_id, values) == frame
    for field, value in values.items():
        assert abs(theirs[field] - value) <= ranges.step(field) / 2 + 1e-9


@pytest.mark.parametrize("ranges", [REFERENCE, OTHER], ids=["reference", "other"])
@given(data=st.data(), motor_id=st.integers(1, 127))
def test_replies_agree_with_cantools_both_ways(ranges, data, motor_id):
    db = _db(ranges, reply_id=0x7F0)
    p, v, t = (data.draw(_value(f, ranges)) for f in ("position", "velocity", "torque"))
    frame, _ = codec.encode_reply(motor_id, ranges, p, v, t)
    reply = codec.decode_reply(ranges, frame)
    theirs = db.decode_message(0x7F0, frame)
    assert theirs == {"motor_id": motor_id, "position": reply.position_rad, "velocity": reply.velocity_rad_s,
                      "torque": reply.torque_nm}
    for field, value, got in (("position", p, reply.position_rad), ("velocity", v, reply.velocity_rad_s),
                              ("torque", t, reply.torque_nm)):
        assert -ranges.step(field) - 1e-9 < got - value <= 1e-9  # truncated, as the firmware does
    # what a DBC tool encodes decodes here to what it decodes itself
    encoded = db.encode_message(0x7F0, {"motor_id": motor_id, "position": p, "velocity": v, "torque": t})
    mine = codec.decode_reply(ranges, encoded)
    assert db.decode_message(0x7F0, encoded) == {"motor_id": mine.motor_id, "position": mine.position_rad,
                                                 "velocity": mine.velocity_rad_s, "torque": mine.torque_nm}


def test_ranges_that_cannot_be_are_refused():
    with pytest.raises(ValueError, match="torque_min_nm must be below torque_max_nm"):
        codec.MitRanges(torque_min_nm=5.0, torque_max_nm=5.0)


# ------------------------------------------------------------------------- the emulated actuator
def _actuator(**state):
    from mrm_hil.drivers.mit.actuator import EmulatedActuator

    actuator = EmulatedActuator(4, reply_id=0x7F0)
    if state:
        actuator.set_state(**state)
    return actuator


def test_the_actuator_applies_nothing_until_motor_mode_and_answers_every_frame():
    actuator = _actuator(angle_rad=0.5, velocity_rad_s=-1.0)
    _, command, _ = codec.encode_command(4, REFERENCE, 2.0)
    [(reply_id, reply)] = actuator.handle(4, command, 0)
    assert reply_id == 0x7F0 and actuator.applied_torque_nm() == 0.0
    assert codec.decode_reply(REFERENCE, reply).torque_nm == pytest.approx(0.0, abs=REFERENCE.step("torque"))
    assert len(actuator.handle(4, mit.ENTER_MOTOR_MODE, 0)) == 1
    actuator.handle(4, command, 0)
    assert actuator.applied_torque_nm() == pytest.approx(2.0, abs=REFERENCE.step("torque") / 2)
    actuator.handle(4, mit.EXIT_MOTOR_MODE, 0)
    assert actuator.applied_torque_nm() == 0.0
    assert actuator.handle(3, mit.ENTER_MOTOR_MODE, 0) == [] and not actuator.motor_mode  # another actuator's


def test_the_actuator_reports_its_state_truncated_and_set_zero_rebases_it():
    actuator = _actuator(angle_rad=1.2345, velocity_rad_s=3.21)
    reply = codec.decode_reply(REFERENCE, actuator.handle(4, mit.ENTER_MOTOR_MODE, 0)[0][1])
    assert reply.motor_id == 4
    assert -REFERENCE.step("position") < reply.position_rad - 1.2345 <= 0.0
    assert -REFERENCE.step("velocity") < reply.velocity_rad_s - 3.21 <= 0.0
    reply = codec.decode_reply(REFERENCE, actuator.handle(4, mit.SET_ZERO, 0)[0][1])
    assert abs(reply.position_rad) <= REFERENCE.step("position")  # the present angle is the zero now
    actuator.set_state(angle_rad=1.2345 + 0.1, velocity_rad_s=0.0)
    assert actuator.position_rad == pytest.approx(0.1)


def test_the_actuator_follows_its_impedance_law_clamped_to_its_torque_range():
    actuator = _actuator(angle_rad=0.0, velocity_rad_s=0.0)
    actuator.handle(4, mit.ENTER_MOTOR_MODE, 0)
    _, command, _ = codec.encode_command(4, REFERENCE, 0.5, position_rad=0.2, velocity_rad_s=0.0, kp_nm_per_rad=10.0,
                                         kd_nm_s_per_rad=1.0)
    actuator.handle(4, command, 0)
    c = actuator.command
    actuator.set_state(angle_rad=0.05, velocity_rad_s=0.3)
    want = c.kp_nm_per_rad * (c.position_rad - 0.05) + c.kd_nm_s_per_rad * (c.velocity_rad_s - 0.3) + c.torque_nm
    assert actuator.applied_torque_nm() == pytest.approx(want) and abs(want - (10 * 0.15 - 0.3 + 0.5)) < 0.05
    actuator.set_state(angle_rad=-12.0, velocity_rad_s=0.0)
    assert actuator.applied_torque_nm() == REFERENCE.torque_max_nm  # 10 N·m/rad over 12.2 rad: clamped


def test_a_frame_the_actuator_cannot_read_gets_no_reply_and_is_counted():
    actuator = _actuator()
    assert actuator.handle(4, bytes(5), 0) == [] and actuator.rejected_frames == 1
