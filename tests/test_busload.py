"""mrmcan bus schedule and worst-case bus load (docs/TARGETS.md: keep the worst case at or below 70 %)."""

from __future__ import annotations

import cantools
import pytest

from mrm_hil.drivers.mrmcan import PROTOCOL
from mrm_hil.drivers.mrmcan.schedule import (
    Direction,
    busload,
    cycle_frames,
    frame_bits,
    worst_case_bits,
)
from mrm_hil.errors import ProtocolError

KHZ = 1000.0
MBIT = 1_000_000


def test_frame_lengths_as_in_linux_length_h():
    assert worst_case_bits(8) == 135
    assert frame_bits(8, stuffing=False) == 111
    assert worst_case_bits(0) == 55
    assert frame_bits(0, stuffing=False) == 47
    # 29-bit id: 20 more header bits, and their stuff bits.
    assert frame_bits(8, extended=True, stuffing=False) == 131
    assert worst_case_bits(8, extended=True) == 160
    # Every byte adds 8 bits and, in the worst case, 2 stuff bits.
    assert [worst_case_bits(n) - worst_case_bits(n - 1) for n in range(1, 9)] == [10] * 8
    with pytest.raises(ProtocolError):
        worst_case_bits(9)


def test_two_joints_and_force_sensor_fit():
    load = busload(2, True, KHZ, MBIT)
    # 4 frames a cycle (command, 2 feedback, force) at 135 bits, plus 2 STATUS and 1 heartbeat
    # at 10 Hz, i.e. 0.01 frames a cycle each.
    assert load.frames_per_cycle == pytest.approx(4.03)
    assert load.worst_case_bits_per_cycle == pytest.approx(4 * 135 + 3 * 1.35)
    assert load.load_fraction == pytest.approx(0.54405)
    assert load.load_fraction < 0.70
    assert load.nominal_load_fraction == pytest.approx(4.03 * 111 / 1000)
    assert load.worst_case_busy_s == pytest.approx(544.05e-6)


def test_four_joints_without_sensor_fit():
    load = busload(4, False, KHZ, MBIT)
    assert load.load_fraction == pytest.approx((5 * 135 + 5 * 1.35) / 1000)
    assert load.load_fraction < 0.70


def test_four_joints_with_sensor_exceed_the_target():
    load = busload(4, True, KHZ, MBIT)
    assert load.load_fraction == pytest.approx((6 * 135 + 5 * 1.35) / 1000)
    assert load.load_fraction > 0.70


def test_rows_add_up_and_periodic_frames_are_averaged():
    load = busload(3, True, 500.0, 500_000)
    assert sum(r.worst_case_bits_per_cycle for r in load.rows) == pytest.approx(
        load.worst_case_bits_per_cycle
    )
    assert sum(r.frames_per_cycle for r in load.rows) == pytest.approx(load.frames_per_cycle)
    by_name = {r.frame.name: r for r in load.rows}
    assert by_name["STATUS_2"].frames_per_cycle == pytest.approx(10.0 / 500.0)
    assert by_name["HOST_HEARTBEAT"].frames_per_cycle == pytest.approx(10.0 / 500.0)
    assert by_name["FEEDBACK_3"].frames_per_cycle == 1.0
    assert load.load_fraction == pytest.approx(load.worst_case_bits_per_cycle * 500.0 / 500_000)


def test_schedule_frames():
    frames = cycle_frames(2, True)
    assert [(f.name, f.arbitration_id, f.direction) for f in frames] == [
        ("TORQUE_CMD_G0", 0x080, Direction.HOST_TO_MODULE),
        ("FEEDBACK_1", 0x101, Direction.MODULE_TO_HOST),
        ("FEEDBACK_2", 0x102, Direction.MODULE_TO_HOST),
        ("FT_FEEDBACK", 0x1A0, Direction.MODULE_TO_HOST),
        ("STATUS_1", 0x301, Direction.MODULE_TO_HOST),
        ("STATUS_2", 0x302, Direction.MODULE_TO_HOST),
        ("HOST_HEARTBEAT", 0x700, Direction.HOST_TO_MODULE),
    ]
    for frame in frames:
        assert frame.dlc == 8
        assert (frame.frames_per_cycle is None) != (frame.rate_hz is None)
    assert {f.rate_hz for f in frames if f.rate_hz is not None} == {10.0}


def test_more_than_four_joints_use_a_second_command_group():
    names = [f.name for f in cycle_frames(5, False)]
    assert names[:2] == ["TORQUE_CMD_G0", "TORQUE_CMD_G1"]
    assert busload(5, False, KHZ, MBIT).frames_per_cycle == pytest.approx(2 + 5 + 0.06)


def test_schedule_names_and_ids_match_the_dbc():
    db = cantools.database.load_file(str(PROTOCOL.dbc_path), strict=True)
    for frame in cycle_frames(4, True):
        message = db.get_message_by_name(frame.name)
        assert message.frame_id == frame.arbitration_id
        assert message.length == frame.dlc
        if frame.rate_hz is not None:
            assert message.cycle_time == 1000.0 / frame.rate_hz


@pytest.mark.parametrize(
    "args",
    [(0, False, KHZ, MBIT), (32, True, KHZ, MBIT), (128, False, KHZ, MBIT), (2.0, False, KHZ, MBIT),
     (True, False, KHZ, MBIT), (2, False, 0.0, MBIT), (2, False, float("nan"), MBIT),
     (2, False, KHZ, -1), (2, False, KHZ, float("inf"))],
)
def test_bad_arguments(args):
    with pytest.raises(ProtocolError):
        busload(*args)


def test_protocol_object_exposes_the_schedule():
    assert PROTOCOL.cycle_frames(2, False) == cycle_frames(2, False)
    assert PROTOCOL.busload(4, False, KHZ, MBIT) == busload(4, False, KHZ, MBIT)
