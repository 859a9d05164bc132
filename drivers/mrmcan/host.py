"""The host side of mrmcan (mrm_hil.protocol.HostLink): TORQUE_CMD per group of four nodes, CONTROL
requests with their CONTROL_ACKs, HOST_HEARTBEAT every 100 ms, and the answers read into events.

The counter rules of PROTOCOL.md ("Counters") live here: an answer is current when it echoes the
last TORQUE_CMD's counter and arrived after it; a second, different current answer of one node is a
second sender; the 4-bit counter coming round in a backlog is not.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.host import (Answered, BusErrorFrame, Corrupt, Event, Force, Foreign, HostLink, ModuleStatus,
                                   OutFrame, Rejected, Sample)
from mrm_hil.protocol.types import DriveState, Request, RequestResult

from . import codec, host_compiled
from .layout import CRC_TABLE, crc_registers

HOST_HEARTBEAT_PERIOD_NS = 100_000_000  # PROTOCOL.md: HOST_HEARTBEAT every 100 ms
_ANSWER_BASES = (codec.FEEDBACK_BASE_ID, codec.CONTROL_ACK_BASE_ID, codec.STATUS_BASE_ID)


def host_receive_ids(profile) -> list[int]:
    """The ids a host listens to: the answers (FEEDBACK, CONTROL_ACK, STATUS, FT_FEEDBACK), and the
    frames only a host sends (TORQUE_CMD, CONTROL, HOST_HEARTBEAT). A node does not receive its own
    frames, so one of those that arrives comes from a second sender, which the session stops for."""
    nodes = [j.node_id for j in profile.joints]
    ids = [codec.FEEDBACK_BASE_ID + n for n in nodes] + [codec.CONTROL_ACK_BASE_ID + n for n in nodes]
    ids += [codec.STATUS_BASE_ID + n for n in nodes]
    fs = profile.force_sensor
    if fs.present:
        ids.append(codec.FT_FEEDBACK_BASE_ID + fs.node_id)
    return ids + module_receive_ids(profile)


def module_receive_ids(profile) -> list[int]:
    """The ids the modules of a profile listen to: TORQUE_CMD groups, CONTROL, HOST_HEARTBEAT."""
    nodes = [j.node_id for j in profile.joints]
    groups = sorted({codec.command_slot(n)[0] for n in nodes})
    return ([codec.TORQUE_CMD_BASE_ID + g for g in groups] + [codec.CONTROL_BASE_ID + n for n in nodes]
            + [codec.HOST_HEARTBEAT_ID])


class MrmcanHostLink(HostLink):
    motor_count_bits = codec.MOTOR_COUNT_BITS

    def __init__(self, profile):
        super().__init__(profile)
        joints = profile.joints
        self._names = [f"joint {i + 1} ({j.name}, node {j.node_id})" for i, j in enumerate(joints)]
        self._joint_of_node = {j.node_id: i for i, j in enumerate(joints)}
        fs = profile.force_sensor
        self._sensor_node = fs.node_id if fs.present else None
        # TORQUE_CMD groups and, in each, (slot, joint index) of its nodes: node 4g + s + 1
        slots_of_group: dict[int, list[tuple[int, int]]] = {}
        for i, j in enumerate(joints):
            group, slot = codec.command_slot(j.node_id)
            slots_of_group.setdefault(group, []).append((slot, i))
        self._command_groups = tuple((g, tuple(sorted(v))) for g, v in sorted(slots_of_group.items()))
        # the compiled encoder's: each joint's group (its index in _command_ids) and slot
        groups = [g for g, _ in self._command_groups]
        self._command_ids = [codec.TORQUE_CMD_BASE_ID + g for g in groups]
        self._command_registers = crc_registers(codec.TORQUE_CMD_BASE_ID, groups)
        self._group_index = np.array([groups.index(codec.command_slot(j.node_id)[0]) for j in joints], np.int64)
        self._slot = np.array([codec.command_slot(j.node_id)[1] for j in joints], np.int64)
        self._torque = np.zeros(len(joints))
        self._enable = np.zeros(len(joints), np.int64)
        self._command_rows = np.zeros((len(groups), 2), np.int64)
        self.command_counter = 15  # the first command carries 0
        self._control_counter = 0
        self._pending: list[OutFrame] = []
        self._sent_controls: dict[tuple[int, int], int] = {}  # (joint, counter) -> command this host sent
        self._next_heartbeat_ns = 0
        self._heartbeat_counter = 0
        # the compiled decoder's constants: FEEDBACK id -> joint (-1: none), CRC registers, sensor
        self._joint_of_id = np.full(0x800, -1, np.int64)
        for i, j in enumerate(joints):
            self._joint_of_id[codec.FEEDBACK_BASE_ID + j.node_id] = i
        self._registers = crc_registers(codec.FEEDBACK_BASE_ID, [j.node_id for j in joints])
        self._sensor = np.array([codec.FT_FEEDBACK_BASE_ID + fs.node_id if fs.present else -1,
                                 crc_registers(codec.FT_FEEDBACK_BASE_ID, [fs.node_id])[0] if fs.present else 0], np.int64)
        self._rows = np.zeros((host_compiled.FRAME_ROWS, 4), np.int64)

    @property
    def receive_ids(self) -> list[int]:
        return host_receive_ids(self.profile)

    # ------------------------------------------------------------------ sending
    def command_frames(self, torque_nm: Sequence[float], enable: Sequence[bool]) -> list[OutFrame]:
        # one count per command sent, not per period: after skipped periods the next command is
        # 1 ahead, never 8..15, which a module reads as a second sender (PROTOCOL.md, Counters)
        self.command_counter = counter = (self.command_counter + 1) % 16
        self._torque[:] = torque_nm
        self._enable[:] = enable
        out = self._command_rows
        if host_compiled.command_payloads(self._torque, self._enable, self._group_index, self._slot, counter,
                                          self._command_registers, CRC_TABLE, out) == 0:
            return [(aid, (payload | crc << 56).to_bytes(8, "little"))
                    for aid, (payload, crc) in zip(self._command_ids, out.tolist())]
        frames = []  # a torque that is not finite: the codec's encoder refuses it, naming it
        for group, slots in self._command_groups:
            # slot s of group g is node 4g + s + 1 (PROTOCOL.md): placed by node id, never by joint index
            torques, enables = [0.0] * 4, [False] * 4
            for slot, i in slots:
                torques[slot], enables[slot] = torque_nm[i], enable[i]
            frame, _ = codec.encode_torque_command(torques, enables, counter, group)
            frames.append((frame.arbitration_id, frame.data))
        return frames

    def request(self, joint: int, request: Request, argument: int = 0) -> int:
        self._control_counter = counter = (self._control_counter + 1) % 256
        node = self.profile.joints[joint].node_id
        value = argument & 0xFFFFFFFF
        frame = codec.encode_control(node, int(request), value - (1 << 32) if value >= 1 << 31 else value, counter)
        self._pending.append((frame.arbitration_id, frame.data))
        self._sent_controls[(joint, counter)] = int(request)  # an ACK of anything else is foreign
        return counter

    def request_frames(self) -> list[OutFrame]:
        pending, self._pending = self._pending, []
        return pending

    def heartbeat_frames(self, t_ns: int) -> list[OutFrame]:
        if t_ns < self._next_heartbeat_ns:
            return []
        # by session time, not by period index: skipped periods or a low rate must not starve
        # the modules' heartbeat consumer (they refuse ENABLE, or fault, without it)
        frame = codec.encode_host_heartbeat(1, self._heartbeat_counter)
        self._heartbeat_counter = (self._heartbeat_counter + 1) % 256
        self._next_heartbeat_ns = t_ns + HOST_HEARTBEAT_PERIOD_NS
        return [(frame.arbitration_id, frame.data)]

    # ---------------------------------------------------------------- receiving
    def is_current_answer(self, arbitration_id: int, data: bytes, arrival_ns: int, command_ns: int) -> bool:
        if len(data) < 8 or arrival_ns < command_ns:
            return False
        base = arbitration_id & 0x780
        if base == codec.FEEDBACK_BASE_ID:
            return (data[5] >> 4) & 0x0F == self.command_counter  # FEEDBACK.counter: bits 44..47
        if base == codec.FT_FEEDBACK_BASE_ID:
            return data[6] & 0x0F == self.command_counter  # FT_FEEDBACK.counter: bits 48..51
        return False

    def steady_decode(self, frames: Sequence, command_ns: int, samples: np.ndarray, force: np.ndarray) -> int:
        rows = self._rows
        if len(frames) > host_compiled.FRAME_ROWS:
            return -1
        for r, raw in enumerate(frames):
            data = raw.data
            if raw.is_error_frame or len(data) != 8:
                return -1
            rows[r] = (raw.arbitration_id, int.from_bytes(data[:7], "little"), data[7], raw.timestamp_ns)
        return host_compiled.steady_decode(rows, len(frames), self.command_counter, command_ns, self._joint_of_id,
                                           self._registers, self._sensor, CRC_TABLE, samples, force)

    def absorb(self, frames: Sequence, command_ns: int) -> list[Event]:
        events: list[Event] = []
        n = len(self._names)
        got = [False] * n
        first_data: list[bytes | None] = [None] * n  # the accepted answer of each joint this cycle
        # an answer of the joint with another counter read after its accepted one: a backlog
        # (a module or emulator that stalled answers every command it missed, in order)
        backlog = [False] * n
        counter = self.command_counter
        for raw in frames:
            if raw.is_error_frame:
                events.append(BusErrorFrame(raw))
                continue
            try:
                msg = codec.decode(raw.arbitration_id, raw.data)
            except ProtocolError:
                base, node = raw.arbitration_id & 0x780, raw.arbitration_id & 0x7F
                i = self._joint_of_node.get(node) if base in _ANSWER_BASES else None
                if i is not None:
                    events.append(Corrupt(i, base == codec.FEEDBACK_BASE_ID))
                continue  # frames of other nodes (a babbler, unknown ids) are not ours
            if isinstance(msg, codec.Feedback):
                i = self._joint_of_node.get(msg.node)
                if i is None:
                    continue
                if msg.counter != counter or raw.timestamp_ns < command_ns:
                    events.append(Rejected(i))  # stale or reordered
                    backlog[i] = backlog[i] or got[i]
                    continue
                if got[i]:
                    if raw.data == first_data[i] or backlog[i]:
                        # the same frame twice (duplicated), or the 4-bit counter come round in a
                        # backlog: the answers to commands k and k + 16 both echo it, with the
                        # other counters' answers between them (a spoofer's frame comes alone)
                        events.append(Rejected(i))
                    else:
                        # One module sends one answer per command: a second, different answer with
                        # the right counter and CRC is a second sender for this node (a spoofer).
                        events.append(Foreign(f"two different FEEDBACK frames of {self._names[i]} answer one command"))
                    continue
                got[i] = True
                first_data[i] = raw.data
                events.append(Sample(i, msg.motor_count24, msg.link_count, int(msg.status_flags), raw.timestamp_ns))
            elif isinstance(msg, codec.FtFeedback):
                if msg.node == self._sensor_node and msg.counter == counter and raw.timestamp_ns >= command_ns:
                    events.append(Force(msg.fx_n, msg.fy_n))
            elif isinstance(msg, codec.ControlAck):
                i = self._joint_of_node.get(msg.node)
                if i is None:
                    continue
                if self._sent_controls.get((i, msg.counter)) != int(msg.command):
                    # the module answers a CONTROL this host never sent (e.g. a foreign DISABLE)
                    events.append(Foreign(f"{self._names[i]} acknowledged CONTROL {_command_name(msg.command)} "
                                          f"(counter {msg.counter}) that this host did not send"))
                    continue
                events.append(Answered(i, msg.counter, int(msg.command), RequestResult(int(msg.result)), msg.value))
            elif isinstance(msg, codec.Status):
                i = self._joint_of_node.get(msg.node)
                if i is not None:
                    events.append(ModuleStatus(i, DriveState(int(msg.state)), int(msg.flags), int(msg.fault_code)))
            elif isinstance(msg, (codec.TorqueCommand, codec.Control, codec.HostHeartbeat)):
                # Only this host sends these, and a CAN node does not receive its own frames: one
                # that arrives here comes from another sender (a second host, a replay, a spoofer).
                events.append(Foreign(f"{_frame_name(msg, raw.arbitration_id)} that this host did not send"))
        return events


def _command_name(command: int) -> str:
    try:
        return codec.ControlCommand(command).name
    except ValueError:
        return str(command)


def _frame_name(msg, arbitration_id: int) -> str:
    if isinstance(msg, codec.TorqueCommand):
        return f"TORQUE_CMD group {msg.group} (id 0x{arbitration_id:03X})"
    if isinstance(msg, codec.Control):
        return f"CONTROL {_command_name(msg.command)} for node {msg.node} (id 0x{arbitration_id:03X})"
    return f"HOST_HEARTBEAT (id 0x{arbitration_id:03X})"
