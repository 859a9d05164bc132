"""The host side of CiA 402 drives (drivers/cia402/host.py) against emulated drives, frame for frame
as a session's cycle carries them (read, then write): bring-up by PING, the samples of the TPDOs,
homing, enabling through the state machine, the brake by SDO, the torque on the RPDO, a fault by
EMCY and its reset, disabling; a bring-up that fails, and another host's frames."""

from __future__ import annotations

import re

import pytest

from mrm_hil.config import load_profile
from mrm_hil.drivers.cia402 import EmulatedDrive
from mrm_hil.drivers.cia402 import statemachine as sm
from mrm_hil.drivers.cia402.host import Cia402HostLink
from mrm_hil.drivers.cia406 import EmulatedEncoder
from mrm_hil.errors import ModuleMissingError
from mrm_hil.io.transport import RawFrame
from mrm_hil.protocol.host import Answered, DriveLost, Force, Foreign, ModuleStatus, Rejected, Sample
from mrm_hil.protocol.types import DriveFault, DriveFlag, DriveState, Request, RequestResult

MS = 1_000_000


class Cycle:
    """A host link and its drives, stepped one control cycle at a time."""

    def __init__(self, devices=None):
        self.profile = load_profile("mrm2")
        self.link = Cia402HostLink(self.profile)
        self.devices = devices or [EmulatedDrive(j.node_id) for j in self.profile.joints]
        self.t = 0
        self.inbox = [f for d in self.devices for f in d.power_on(0)]
        self.command_ns = 0
        self.torque, self.enable = [0.0] * len(self.devices), [True] * len(self.devices)

    def step(self, extra=()):
        events = self.link.absorb([RawFrame(self.t, i, d, True) for i, d in list(self.inbox) + list(extra)],
                                  self.command_ns)
        self.t += MS
        frames = self.link.command_frames(self.torque, self.enable) + self.link.request_frames()
        frames += self.link.heartbeat_frames(self.t)
        self.command_ns = self.t
        self.inbox = [reply for can_id, data in frames for d in self.devices for reply in d.handle(can_id, data, self.t)]
        self.inbox += [f for d in self.devices for f in d.periodic(self.t)]
        return events

    def until(self, predicate, what, cycles=200):
        seen = []
        for _ in range(cycles):
            seen += self.step()
            if predicate(seen):
                return seen
        raise AssertionError(f"{what}: not within {cycles} cycles; events {seen[-5:]}")

    def answered(self, request, joints=(0, 1)):
        tickets = {i: self.link.request(i, request) for i in joints}
        events = self.until(lambda ev: all(any(isinstance(e, Answered) and e.joint == i and e.ticket == t for e in ev)
                                           for i, t in tickets.items()), f"{request.name} answered")
        return [e for e in events if isinstance(e, Answered) and (e.joint, e.ticket) in tickets.items()], events


def _samples(events, joint):
    return [e for e in events if isinstance(e, Sample) and e.joint == joint]


def test_a_drive_is_brought_up_homed_enabled_commanded_faulted_reset_and_disabled():
    c = Cycle()
    for i, d in enumerate(c.devices):
        d.set_measurements(position_inc=1000 * (i + 1), load_position_inc=(1 << 19) + 77 * (i + 1), velocity_inc_s=0,
                           torque_actual_permille=0)
    answers, _ = c.answered(Request.PING)
    assert {a.result for a in answers} == {RequestResult.OK} and all(d.nmt_state == 0x05 for d in c.devices)
    assert all(d.value(0x6060) == 10 for d in c.devices)  # the bring-up set cyclic synchronous torque

    samples = _samples(c.step() + c.step(), 1)
    assert samples and samples[-1].motor_count == 2000 and samples[-1].link_count == 154  # load mod 2^19
    assert samples[-1].flags & DriveFlag.BRAKE_ENGAGED and not samples[-1].flags & DriveFlag.ENABLED

    answers, _ = c.answered(Request.BRAKE_ENGAGE)
    assert {a.result for a in answers} == {RequestResult.OK}
    home = [c.link.request(i, Request.SET_HOME, 123_456_789 + i) for i in range(2)]
    events = c.step() + c.step()
    assert {(a.joint, a.value) for a in events if isinstance(a, Answered) and a.ticket in home} == {
        (0, 123_456_789), (1, 123_456_790)}
    latest = _samples(events, 0)[-1]
    assert latest.motor_count == 123_456_789 and latest.flags & DriveFlag.HOMED

    answers, _ = c.answered(Request.ENABLE)
    assert {a.result for a in answers} == {RequestResult.OK}
    assert all(d.state is sm.S.OPERATION_ENABLED for d in c.devices)
    c.answered(Request.BRAKE_RELEASE)
    flags = _samples(c.step() + c.step(), 0)[-1].flags
    assert flags & DriveFlag.ENABLED and not flags & DriveFlag.BRAKE_ENGAGED

    c.torque = [0.3, -0.25]  # N·m; the drives' rated torque is 1000 mN·m: 300 and -250 per mille
    c.step(), c.step(), c.step()
    assert [d.applied_torque_nm for d in c.devices] == pytest.approx([0.3, -0.25])
    c.enable = [False, True]
    c.step(), c.step(), c.step()
    assert [d.applied_torque_nm for d in c.devices] == pytest.approx([0.0, -0.25])

    emcy = c.devices[1].fault(0x2310)  # over-current
    events = c.step(extra=emcy) + c.step()
    faults = [e for e in events if isinstance(e, ModuleStatus) and e.state is DriveState.FAULT]
    assert faults and faults[0].joint == 1 and faults[0].fault_code == DriveFault.OVER_CURRENT  # EMCY 0x2310
    assert c.link.fault_name(0x2310 + 1) == "EMCY 0x2311"  # a code with no project name keeps its own
    assert _samples(events, 1)[-1].flags & DriveFlag.FAULT and c.devices[1].applied_torque_nm == 0.0
    answers, _ = c.answered(Request.FAULT_RESET, joints=(1,))
    assert answers[0].result is RequestResult.OK and c.devices[1].state is not sm.S.FAULT

    answers, _ = c.answered(Request.DISABLE)
    assert {a.result for a in answers} == {RequestResult.OK}
    assert all(d.state is sm.S.SWITCH_ON_DISABLED and d.applied_torque_nm == 0.0 for d in c.devices)


def test_a_node_that_is_no_cia402_drive_ends_the_bringup_with_a_protocol_error():
    profile = load_profile("mrm2")
    c = Cycle(devices=[EmulatedDrive(profile.joints[0].node_id), EmulatedEncoder(profile.joints[1].node_id)])
    c.link.request(0, Request.PING), c.link.request(1, Request.PING)
    with pytest.raises(ModuleMissingError, match=r"cia402 bring-up of joint 2 \(.*\): node \d+: device type \(0x1000:00\): "
                                            r"device type 0x00010196 is not a CiA 402 drive"):
        for _ in range(50):
            c.step()


def test_another_hosts_frames_are_foreign():
    c = Cycle()
    events = c.step(extra=[(0x080, b""), (0x200 + c.profile.joints[0].node_id, bytes(4))])
    assert len([e for e in events if isinstance(e, Foreign)]) == 2  # a second SYNC producer, another host's RPDO


def test_a_sample_from_before_the_command_is_rejected_and_of_two_the_later_is_taken():
    # a TPDO has no counter: of two of one drive after the command, the earlier came late
    c = Cycle()
    c.answered(Request.PING)
    node = c.profile.joints[0].node_id
    tpdo = (0x180 + node, bytes(8))
    late, fresh = (0x180 + node, bytes(8)), (0x180 + node, (5).to_bytes(4, "little") + bytes(4))
    events = c.link.absorb([RawFrame(c.command_ns - 1, *tpdo, True), RawFrame(c.command_ns, *late, True),
                            RawFrame(c.command_ns, *fresh, True)], c.command_ns)
    ours = [e for e in events if getattr(e, "joint", None) == 0]
    assert [type(e) for e in ours] == [Rejected, Rejected, Sample] and ours[-1].motor_count == 5


def test_a_drive_whose_heartbeat_stops_is_lost_after_the_profiles_timeout():
    c = Cycle()
    c.answered(Request.PING)
    silent = 0x700 + c.profile.joints[1].node_id
    timeout_ms = c.profile.joints[1].heartbeat_timeout_s * 1000
    for _ in range(150):  # its heartbeats (every 100 ms) confirm it operational
        assert not [e for e in c.step() if isinstance(e, DriveLost)]
    lost, t0 = [], c.t
    for _ in range(int(timeout_ms) + 150):
        c.inbox = [f for f in c.inbox if f[0] != silent]
        lost += [(c.t, e) for e in c.step() if isinstance(e, DriveLost)]
    assert [e.joint for _, e in lost] == [1], lost  # the one whose heartbeat stopped, once; never the other
    t_lost, event = lost[0]
    # its last heartbeat came at most a period (100 ms) before t0, and is more than the limit old
    assert (timeout_ms - 100) * MS < t_lost - t0 <= (timeout_ms + 2) * MS
    assert re.fullmatch(r"no heartbeat for \d+ ms \(limit 300 ms\)", event.text), event.text


def test_a_drive_that_leaves_nmt_operational_is_lost_at_its_next_heartbeat():
    c = Cycle()
    c.answered(Request.PING)
    for _ in range(150):
        assert not [e for e in c.step() if isinstance(e, DriveLost)]
    node = c.profile.joints[0].node_id
    c.devices[0].handle(0x000, bytes((0x02, node)), c.t)  # NMT stop (its own error behaviour, 0x1029)
    events = c.until(lambda ev: any(isinstance(e, DriveLost) for e in ev), "lost", cycles=120)
    lost = [e for e in events if isinstance(e, DriveLost)]
    assert [(e.joint, e.text) for e in lost] == [(0, "NMT state stopped (heartbeat), not operational")]
    assert not _samples(c.step() + c.step(), 0)  # a stopped drive sends no PDO


def test_two_devices_answering_as_one_node_are_a_second_sender():
    # a second drive configured with the elbow's node id: two different TPDO1 of node 2 each cycle
    # (a late TPDO comes alone, now and then: once is rejected, twice in a row is two devices)
    profile = load_profile("mrm2")
    devices = [EmulatedDrive(j.node_id) for j in profile.joints] + [EmulatedDrive(profile.joints[1].node_id)]
    c = Cycle(devices)
    for k, d in enumerate(devices):
        d.set_measurements(position_inc=1000 * (k + 1), load_position_inc=5000 * (k + 1), velocity_inc_s=0,
                           torque_actual_permille=0)
    c.answered(Request.PING)
    events = c.until(lambda ev: any(isinstance(e, Foreign) for e in ev), "a second sender", cycles=10)
    foreign = [e for e in events if isinstance(e, Foreign)]
    assert "two devices answer as joint 2 (elbow, node 2) (a node id in use twice)" in foreign[0].text


def test_late_tpdos_are_not_a_second_device():
    # a drive's TPDO1 held back a cycle (a late one beside the next, then none), again and again:
    # the count of TPDO1 never passes the SYNCs sent
    c = Cycle()
    c.answered(Request.PING)
    tpdo1 = 0x180 + c.profile.joints[0].node_id
    held = []
    for cycle in range(40):
        late = held
        held = [f for f in c.inbox if f[0] == tpdo1] if cycle % 3 == 0 else []
        c.inbox = [f for f in c.inbox if f not in held] + late
        assert not [e for e in c.step() if isinstance(e, Foreign)], cycle


def test_two_force_sensor_tpdos_in_a_cycle_are_read_in_order_and_never_a_drives():
    # (real time: a late one beside the fresh one; the sensor's node is no drive's)
    c = Cycle()
    c.answered(Request.PING)
    sensor = 0x180 + c.profile.force_sensor.node_id
    for _ in range(3):
        frames = [RawFrame(c.command_ns, sensor, (100).to_bytes(2, "little", signed=True) + bytes(6), True),
                  RawFrame(c.command_ns, sensor, (-250).to_bytes(2, "little", signed=True) + bytes(6), True)]
        events = c.link.absorb(frames, c.command_ns)
        forces = [e for e in events if isinstance(e, Force)]
        assert [f.fx_n for f in forces] == pytest.approx([1.0, -2.5]) and not [e for e in events if isinstance(e, Foreign)]
