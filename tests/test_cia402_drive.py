"""The emulated CiA 402 drive (drivers/cia402/) against python canopen, written by others: its state
machine against canopen's own CiA 402 tables, its EDS read by canopen, and canopen's master
(RemoteNode + BaseNode402) walking the drive through bring-up and its state machine on a virtual
bus, reading it by SDO and receiving its TPDOs after SYNC, which must agree with what the drive
was given to measure."""

from __future__ import annotations


import canopen
import pytest
from canopen.profiles.p402 import BaseNode402
from canopen.profiles.p402 import State402 as CanopenState402

from _canopen_devices import served
from _waits import EVENT_TIMEOUT_S, wait_until
from mrm_hil.drivers.cia402 import DEFAULT_EDS, EmulatedDrive
from mrm_hil.drivers.cia402 import statemachine as sm

NODE = 5
NAMES = {s: s.value.upper() for s in sm.State402}  # canopen names the states in capitals


def test_every_statusword_reads_as_its_state_in_canopens_table():
    for state in sm.State402:
        word = sm.statusword(state)
        mask, value = CanopenState402.SW_MASK[NAMES[state]]
        assert word & mask == value, state
        assert sm.state_of(word) is state
        matches = [name for name, (m, v) in CanopenState402.SW_MASK.items() if word & m == v]
        assert matches == [NAMES[state]], (state, matches)


def test_every_commanded_transition_of_canopens_table_is_the_drives():
    automatic = {("START", "NOT READY TO SWITCH ON"), ("NOT READY TO SWITCH ON", "SWITCH ON DISABLED"),
                 ("FAULT REACTION ACTIVE", "FAULT")}
    by_name = {name: state for state, name in NAMES.items()}
    for (start, end), controlword in CanopenState402.TRANSITIONTABLE.items():
        if (start, end) in automatic:
            continue
        previous = 0 if start == "FAULT" else sm.CW_ENABLE_OPERATION  # a fault reset is a rising edge
        assert sm.next_state(by_name[start], controlword, previous) is by_name[end], (start, end, hex(controlword))


def test_a_fault_reset_needs_a_rising_edge():
    assert sm.next_state(sm.S.FAULT, sm.CW_FAULT_RESET, sm.CW_FAULT_RESET) is sm.S.FAULT
    assert sm.next_state(sm.S.FAULT, sm.CW_ENABLE_OPERATION, 0) is sm.S.FAULT


def test_the_host_reaches_operation_enabled_one_controlword_at_a_time():
    state, previous = sm.after_power_on(), 0
    for _ in range(4):
        controlword = sm.controlword_toward_enabled(state)
        state, previous = sm.next_state(state, controlword, previous), controlword
    assert state is sm.S.OPERATION_ENABLED


def test_the_eds_is_a_cia402_servo_with_a_load_side_encoder_as_canopen_reads_it():
    od = canopen.import_od(str(DEFAULT_EDS), NODE)
    assert od[0x1000].default == 0x00020192  # profile 402, servo
    assert od[0x60E4][1].pdo_mappable and od[0x6064].pdo_mappable
    assert [od[0x1600][i].default for i in (1, 2)] == [0x60400010, 0x60710010]  # controlword, target torque
    assert [od[0x1A00][i].default for i in (1, 2)] == [0x60640020, 0x60E40120]  # position, load-side position
    assert od[0x1800][1].default == 0x180 + NODE and od[0x1400][1].default == 0x200 + NODE


def test_canopens_master_brings_the_drive_up_and_reads_what_it_measures(channel):
    drive = EmulatedDrive(NODE)
    with served(drive, channel) as (network, lock):
        node = BaseNode402(NODE, str(DEFAULT_EDS))
        # canopen's timeouts are its guesses of a drive's answer time; the VM stalls for up to 300 ms
        node.sdo.RESPONSE_TIMEOUT = EVENT_TIMEOUT_S
        for name in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO"):
            setattr(node, name, EVENT_TIMEOUT_S)
        network.add_node(node)

        node.nmt.state = "PRE-OPERATIONAL"
        assert node.sdo[0x1000].raw == 0x00020192
        node.setup_402_state_machine(read_pdos=True)  # the drive's PDO configuration, by SDO
        node.sdo[0x6060].raw = 10  # cyclic synchronous torque
        node.sdo[0x1017].raw = 100  # heartbeat producer, ms
        node.nmt.wait_for_heartbeat(EVENT_TIMEOUT_S)
        node.nmt.state = "OPERATIONAL"
        network.sync.start(0.005)  # the master's SYNC: the drive sends its TPDOs on each
        node.state = "OPERATION ENABLED"  # shutdown, switch on, enable operation through RPDO1
        assert drive.state is sm.S.OPERATION_ENABLED and node.state == "OPERATION ENABLED"

        with lock:
            drive.set_measurements(position_inc=-123456, load_position_inc=7890123, velocity_inc_s=-4321,
                                   torque_actual_permille=-250)
        assert node.sdo[0x6041].raw == drive.statusword
        assert node.sdo[0x6061].raw == 10
        assert node.sdo[0x6064].raw == -123456
        assert node.sdo[0x60E4][1].raw == 7890123
        assert node.sdo[0x6077].raw == -250

        def fresh_tpdos():
            node.tpdo[1].wait_for_reception(EVENT_TIMEOUT_S)
            node.tpdo[2].wait_for_reception(EVENT_TIMEOUT_S)
            return node.tpdo_values
        wait_until(lambda: fresh_tpdos().get(0x6064) == -123456 and node.tpdo_values.get(0x6077) == -250,
                   "TPDOs carrying the new measurements")
        assert node.tpdo_values[0x60E4] == 7890123 and node.tpdo_values[0x606C] == -4321

        # a torque command: per mille of the rated torque (0x6076, mN·m), through RPDO1
        rated_mnm = node.sdo[0x6076].raw
        node.rpdo[1][0x6071].raw = 250
        node.rpdo[1].transmit()
        wait_until(lambda: drive.applied_torque_nm == pytest.approx(0.25 * rated_mnm / 1000), "the drive applying 250 per mille")

        node.state = "QUICK STOP ACTIVE"
        assert drive.state is sm.S.QUICK_STOP_ACTIVE and drive.applied_torque_nm == 0.0
        node.state = "SWITCH ON DISABLED"
        assert drive.state is sm.S.SWITCH_ON_DISABLED


def test_tpdos_come_only_on_sync_and_only_while_operational():
    drive = EmulatedDrive(NODE)
    drive.power_on(0)
    assert drive.handle(0x80, b"", 0) == []  # pre-operational: no PDOs
    drive.handle(0x000, bytes((0x01, NODE)), 0)
    cob_ids = [can_id for can_id, _ in drive.handle(0x80, b"", 0)]
    assert cob_ids == [0x180 + NODE, 0x280 + NODE]
    drive.handle(0x000, bytes((0x02, 0)), 0)  # stopped (a broadcast)
    assert drive.handle(0x80, b"", 0) == []
    assert drive.handle(0x000, bytes((0x82, NODE)), 0) == [(0x700 + NODE, b"\x00")]  # reset communication: boot-up


def test_a_synchronous_rpdo_acts_at_the_next_sync():
    drive = EmulatedDrive(NODE)
    drive.power_on(0)
    drive.handle(0x600 + NODE, bytes((0x2F, 0x00, 0x14, 0x02, 1, 0, 0, 0)), 0)  # 0x1400:02 = 1 (synchronous)
    drive.handle(0x000, bytes((0x01, NODE)), 0)
    drive.handle(0x200 + NODE, bytes((0x06, 0, 0, 0)), 0)
    assert drive.state is sm.S.SWITCH_ON_DISABLED  # not yet
    drive.handle(0x80, b"", 0)
    assert drive.state is sm.S.READY_TO_SWITCH_ON
