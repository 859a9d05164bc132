"""A second protocol written as a lab would write its own (tests/test_second_protocol.py): found by
its MODULE:ATTR path, `bus.protocol = "_toy_protocol:PROTOCOL"`, with tests/ on the path.

Its framing is not mrmcan's: one command frame per joint (a float32 torque), no checksum, 8-bit
counters, byte-aligned fields, ids base + node with bases 0x100 apart:

    0x100 + node  command  host -> drive  torque f32 (motor side N·m), enable u8, counter u8
    0x200 + node  request  host -> drive  request u8, argument i32, ticket u8
    0x300 + node  sample   drive -> host  motor count u24, link count u24, flags u8, counter u8
    0x400 + node  answer   drive -> host  request u8, result u8, value i32, ticket u8
    0x500 + node  status   drive -> host  state u8, fault u8, flags u8, counter u8 (every 100 ms, on change)
    0x600         force    sensor -> host fx i16, fy i16 (0.01 N), counter u8
    0x700         beat     host -> all    counter u8 (every 100 ms)
"""

from __future__ import annotations

import struct

from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.driver import ProtocolDriver
from mrm_hil.protocol.host import (Answered, BusErrorFrame, Corrupt, Force, Foreign, HostLink, ModuleStatus, Rejected,
                                   Sample)
from mrm_hil.protocol.module import DriveRequest, HostAlive, ModuleLink, Setpoints
from mrm_hil.protocol.schedule import Direction, FrameSpec
from mrm_hil.protocol.types import DriveState, RequestResult

COMMAND, REQUEST, SAMPLE, ANSWER, STATUS, FORCE, BEAT = (0x100 * k for k in range(1, 8))
HOST_ONLY = (COMMAND, REQUEST, BEAT)


def _signed32(value: int) -> int:
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >= 1 << 31 else value


class _Nodes:
    def __init__(self, profile):
        self.profile = profile
        self.nodes = [j.node_id for j in profile.joints]
        self.joint_of = {node: i for i, node in enumerate(self.nodes)}

    def split(self, arbitration_id: int) -> tuple[int, int | None]:
        """(base, joint index or None) of an id."""
        return arbitration_id & 0x700, self.joint_of.get(arbitration_id & 0xFF)


class ToyHost(_Nodes, HostLink):
    motor_count_bits = 24

    def __init__(self, profile):
        _Nodes.__init__(self, profile)
        self.counter, self.ticket, self.pending, self.sent, self.next_beat_ns = 0, 0, [], {}, 0

    @property
    def receive_ids(self):
        return [base + n for base in (SAMPLE, ANSWER, STATUS, COMMAND, REQUEST) for n in self.nodes] + [FORCE, BEAT]

    def command_frames(self, torque_nm, enable):
        self.counter = (self.counter + 1) % 256
        return [(COMMAND + n, struct.pack("<fBB", t, bool(e), self.counter)) for n, t, e in zip(self.nodes, torque_nm, enable)]

    def request(self, joint, request, argument=0):
        self.ticket = (self.ticket + 1) % 256
        self.pending.append((REQUEST + self.nodes[joint], struct.pack("<BiB", request, _signed32(argument), self.ticket)))
        self.sent[(joint, self.ticket)] = int(request)
        return self.ticket

    def request_frames(self):
        pending, self.pending = self.pending, []
        return pending

    def heartbeat_frames(self, t_ns):
        if t_ns < self.next_beat_ns:
            return []
        self.next_beat_ns = t_ns + 100_000_000
        return [(BEAT, bytes([self.counter]))]

    def is_current_answer(self, arbitration_id, data, arrival_ns, command_ns):
        base, joint = self.split(arbitration_id)
        answer = (base == SAMPLE and joint is not None and len(data) == 8) or (arbitration_id == FORCE and len(data) == 5)
        return answer and arrival_ns >= command_ns and data[-1] == self.counter

    def absorb(self, frames, command_ns):
        events, answered = [], set()
        for f in frames:
            data, (base, i) = bytes(f.data), self.split(f.arbitration_id)
            if f.is_error_frame:
                events.append(BusErrorFrame(f))
            elif base in HOST_ONLY and (i is not None or f.arbitration_id == BEAT):
                events.append(Foreign(f"a host's frame (id 0x{f.arbitration_id:03X}) that this host did not send"))
            elif f.arbitration_id == FORCE:
                if len(data) == 5 and data[4] == self.counter and f.timestamp_ns >= command_ns:
                    fx, fy = struct.unpack("<hh", data[:4])
                    events.append(Force(fx * 0.01, fy * 0.01))
            elif i is None:
                continue  # not one of our drives
            elif base == SAMPLE and len(data) != 8 or base == ANSWER and len(data) != 7 or base == STATUS and len(data) != 4:
                events.append(Corrupt(i, base == SAMPLE))
            elif base == SAMPLE:
                if data[7] != self.counter or f.timestamp_ns < command_ns or i in answered:
                    events.append(Rejected(i))
                else:
                    answered.add(i)
                    events.append(Sample(i, int.from_bytes(data[:3], "little"), int.from_bytes(data[3:6], "little"),
                                         data[6], f.timestamp_ns))
            elif base == ANSWER:
                request, result, value, ticket = struct.unpack("<BBiB", data)
                if self.sent.get((i, ticket)) == request:
                    events.append(Answered(i, ticket, request, RequestResult(result), value))
                else:
                    events.append(Foreign(f"an answer of joint {i + 1} to a request this host did not send"))
            elif base == STATUS:
                events.append(ModuleStatus(i, DriveState(data[0]), data[2], data[1]))
        return events


class ToyModules(_Nodes, ModuleLink):
    command_counter_modulus = 256

    @property
    def receive_ids(self):
        return [base + n for base in (COMMAND, REQUEST) for n in self.nodes] + [BEAT]

    heartbeat_ids = frozenset((BEAT,))

    @property
    def command_ids(self):
        return frozenset(COMMAND + n for n in self.nodes)

    def decode(self, arbitration_id, data):
        base, i = self.split(arbitration_id)
        if arbitration_id == BEAT:
            return HostAlive(data[0])
        if i is None or base not in (COMMAND, REQUEST):
            return None
        if len(data) != 6:
            raise ProtocolError(f"toy: frame 0x{arbitration_id:03X} of {len(data)} bytes, not 6")
        if base == COMMAND:
            torque, enable, counter = struct.unpack("<fBB", data)
            return Setpoints(counter, int.from_bytes(data, "little"), {i: (torque, bool(enable))})
        return DriveRequest(i, *struct.unpack("<BiB", data))

    def feedback(self, joint, motor_count, link_count, flags, counter):
        data = (motor_count & 0xFFFFFF).to_bytes(3, "little") + (link_count & 0xFFFFFF).to_bytes(3, "little")
        return SAMPLE + self.nodes[joint], data + bytes([flags, counter])

    def answer(self, joint, request, result, value, ticket):
        return ANSWER + self.nodes[joint], struct.pack("<BBiB", request, result, _signed32(value), ticket)

    def status(self, joint, state, fault_code, flags, uptime_ms, counter):
        return STATUS + self.nodes[joint], bytes([state, fault_code, flags, counter % 256])

    def force(self, fx_n, fy_n, counter):
        raw = [max(-32768, min(32767, round(f / 0.01))) for f in (fx_n, fy_n)]
        return FORCE, struct.pack("<hhB", *raw, counter)


class ToyProtocol(ProtocolDriver):
    name = "_toy_protocol:PROTOCOL"  # the name a profile gives it: its MODULE:ATTR path

    def host_link(self, profile):
        return ToyHost(profile)

    def module_link(self, profile):
        return ToyModules(profile)

    def cycle_frames(self, n_joints, force_sensor, node_ids=None):
        nodes = list(node_ids or range(1, n_joints + 1))
        if any(not 1 <= n <= 0xFF for n in nodes):
            raise ProtocolError(f"toy: node ids must be 1..255, got {nodes}")
        frames = [FrameSpec(f"command_{n}", COMMAND + n, 6, Direction.HOST_TO_MODULE, frames_per_cycle=1) for n in nodes]
        frames += [FrameSpec(f"sample_{n}", SAMPLE + n, 8, Direction.MODULE_TO_HOST, frames_per_cycle=1) for n in nodes]
        frames += [FrameSpec(f"status_{n}", STATUS + n, 4, Direction.MODULE_TO_HOST, rate_hz=10.0) for n in nodes]
        frames.append(FrameSpec("beat", BEAT, 1, Direction.HOST_TO_MODULE, rate_hz=10.0))
        if force_sensor:
            frames.append(FrameSpec("force", FORCE, 5, Direction.MODULE_TO_HOST, frames_per_cycle=1))
        return frames


PROTOCOL = ToyProtocol()
