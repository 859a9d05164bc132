"""The bus schedules of the real drives (drivers/cia402/schedule.py, drivers/mit/schedule.py): the
worst-case arithmetic of their cycles, and README's table of loads and highest rates, which must
be what the schedules compute."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mrm_hil.drivers.cia402 import schedule as cia402
from mrm_hil.drivers.mit import schedule as mit
from mrm_hil.drivers.mrmcan import schedule as mrmcan
from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.schedule import highest_rate_hz, worst_case_bits

README = Path(__file__).resolve().parents[1] / "README.md"
HEARTBEAT_BITS = worst_case_bits(1)  # a 1-byte heartbeat


def test_two_cia402_drives_take_a_sync_an_rpdo_and_two_tpdos_each():
    # 55 + 2 x (95 + 135 + 135) = 785 bits a cycle, plus three heartbeats at 10 Hz averaged in
    load = cia402.busload(2, False, 1000.0, 1e6)
    assert [worst_case_bits(0), worst_case_bits(4), worst_case_bits(8)] == [55, 95, 135]
    assert load.worst_case_bits_per_cycle == pytest.approx(785 + 3 * HEARTBEAT_BITS * 0.01)
    slower_status = cia402.busload(2, False, 1000.0, 1e6, status_every_syncs=10)
    assert slower_status.worst_case_bits_per_cycle == pytest.approx(55 + 2 * (95 + 135 + 13.5) + 3 * HEARTBEAT_BITS * 0.01)


def test_two_mit_joints_take_a_command_a_reply_and_an_encoder_tpdo_each_and_the_encoders_sync():
    load = mit.busload(2, False, 1000.0, 1e6)
    assert [worst_case_bits(8), worst_case_bits(6)] == [135, 115]
    assert load.worst_case_bits_per_cycle == pytest.approx(55 + 2 * (135 + 115 + 95) + 3 * HEARTBEAT_BITS * 0.01)


def test_node_ids_a_bus_cannot_carry_are_refused():
    with pytest.raises(ProtocolError, match="distinct"):
        cia402.cycle_frames(2, False, [3, 3])
    with pytest.raises(ProtocolError, match="the host is 127"):
        cia402.cycle_frames(1, False, [127])
    with pytest.raises(ProtocolError, match="status_every_syncs"):
        cia402.cycle_frames(1, False, status_every_syncs=0)
    with pytest.raises(ProtocolError, match="MIT"):
        mit.cycle_frames(2, False, [1, 2], encoder_ids=[5, 5])


SCHEDULES = {
    "mrmcan": lambda n, hz: mrmcan.busload(n, False, hz, 1e6),
    "CiA 402, TPDO2 (status) every SYNC": lambda n, hz: cia402.busload(n, False, hz, 1e6),
    "CiA 402, TPDO2 every 10th SYNC": lambda n, hz: cia402.busload(n, False, hz, 1e6, status_every_syncs=10),
    "MIT + a CiA 406 encoder per joint": lambda n, hz: mit.busload(n, False, hz, 1e6),
}


def test_readmes_table_of_loads_and_rates_is_what_the_schedules_compute():
    text = README.read_text(encoding="utf-8")
    for name, busload_of in SCHEDULES.items():
        row = re.search(rf"^\| {re.escape(name)} \|(.*)\|$", text, re.M)
        assert row, f"README has no row {name!r}"
        cells = [c.strip() for c in row.group(1).split("|")]
        want = [f"{busload_of(n, 1000.0).load_fraction * 100:.1f} % / "
                f"{highest_rate_hz(lambda hz: busload_of(n, hz), 0.70):.0f} Hz" for n in (2, 4, 6)]
        assert cells == want, name
