"""The host side of MIT actuators with a CiA 406 link encoder per joint (mrm_hil.protocol.HostLink).

Each cycle: a torque-mode command per actuator (kp = kd = 0, the output torque: the motor-side
torque asked times the gear ratio), then the host's SYNC, on which the link encoders and a force
sensor node send their TPDO. Every frame to an actuator is answered by one reply (its output
position, velocity, torque); a joint's Sample is the last reply of its actuator in the cycle with
its encoder's TPDO of the same cycle (motor count: the reply's output position times the gear
ratio, in the profile's motor encoder counts; link count: the encoder's position value).

The MIT protocol has no status, no fault report and no brake of its own, so:

- a request's frame goes first in the cycle, before the commands, and the actuator's next reply
  answers it (an actuator answers its frames in order): PING is the encoder's bring-up (NMT, SDO:
  drivers/canopen_node/bringup.py) and "exit motor mode" answered; ENABLE is "enter motor mode";
  SET_HOME is "set zero" (the reply then says 0, and the motor counts of later samples are offset
  to the value asked);
- the brake is driven with motor mode (options brake = "with-motor-mode": the actuator's own brake,
  released in motor mode): BRAKE_ENGAGE is "exit motor mode", which also takes the torque off, so
  a stop on such actuators is brake and torque-off at once (category 0 with the brake);
  BRAKE_RELEASE is answered at once in motor mode (refused outside it: nothing would hold the arm)
  and DISABLE at once out of it;
- a Sample's flags are what the host has made of the actuator (ENABLED in motor mode,
  BRAKE_ENGAGED out of it, HOMED once set zero); FAULT comes from the encoder (its EMCY) or from
  a reply at the end of the position range (the actuator clamps: the position is not known);
- an actuator that faults goes quiet as far as the host can tell (its replies stop: lost answers).

The encoders' heartbeats are consumed as CiA 402 drives' are (DriveLost). A frame on an id only a
host sends (an actuator's command id, SYNC, NMT, the host's heartbeat, an encoder's SDO request) is
a second sender's (Foreign).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from mrm_hil.drivers.canopen_node import sdo
from mrm_hil.drivers.canopen_node.bringup import NMT_PRE_OPERATIONAL, NMT_START, Bringup, Step, pdo_steps
from mrm_hil.drivers.canopen_node.force_sensor import decode_force, start_frame
from mrm_hil.drivers.canopen_node.heartbeat import HeartbeatWatch
from mrm_hil.errors import ModuleMissingError, ProtocolError
from mrm_hil.protocol.host import (Answered, BusErrorFrame, DriveLost, Event, Force, Foreign, HostLink, ModuleStatus,
                                   OutFrame, Rejected, Sample)
from mrm_hil.protocol.types import DriveFlag, DriveState, Request, RequestResult

from . import codec
from .options import options_of
from .schedule import HOST_NODE

PROTOCOL_VERSION = 1  # what a PING's answer carries
HEARTBEAT_PERIOD_NS = 100_000_000
SYNC_ID = 0x080
EMCY_BASE = 0x080
DEVICE_PROFILE_406 = 0x0196
#: the link's own fault codes (ModuleStatus.fault_code): an encoder's EMCY is ENCODER_EMCY | its code
POSITION_RANGE_END = 0x2_0001
ENCODER_EMCY = 0x1_0000
RESEND_AFTER_CYCLES = 25  # a request's frame unanswered this long goes again (25 ms at 1 kHz)
_HOMED, _ENABLED, _BRAKE_ENGAGED, _FAULT = (int(f) for f in (DriveFlag.HOMED, DriveFlag.ENABLED, DriveFlag.BRAKE_ENGAGED,
                                                            DriveFlag.FAULT))


def _device_type_check(value: int, _read: dict) -> str | None:
    if value & 0xFFFF != DEVICE_PROFILE_406:
        return f"device type 0x{value:08X} is not a CiA 406 encoder (profile 0x{DEVICE_PROFILE_406:04X})"
    return None


def _range_check(counts: int):
    def check(value: int, _read: dict) -> str | None:
        if value != counts:
            return (f"total measuring range 0x6002 is {value} counts; the profile's link_encoder_bits make it "
                    f"{counts}: the link angle would be wrong")
        return None

    return check


def encoder_steps(node_id: int, counts_per_turn: int, heartbeat_ms: int) -> list[Step]:
    """The bring-up of a CiA 406 single-turn encoder as a joint's link encoder: its position value
    0x6004 in TPDO1 on every SYNC, its heartbeat."""
    return [
        Step("NMT pre-operational", nmt=NMT_PRE_OPERATIONAL),
        Step("device type", 0x1000, 0, check=_device_type_check),
        Step("total measuring range", 0x6002, 0, check=_range_check(counts_per_turn)),
        Step("producer heartbeat", 0x1017, 0, heartbeat_ms, size=2),
        *pdo_steps(0x1800, 0x1A00, 0x180 + node_id, 1, [0x60040020], "TPDO1"),
        Step("NMT operational", nmt=NMT_START),
    ]


class MitHostLink(HostLink):
    motor_count_bits = 32

    def __init__(self, profile):
        super().__init__(profile)
        self.options = options = options_of(profile)
        self.ranges = ranges = options.ranges
        joints = profile.joints
        self.n = n = len(joints)
        self._actuators = [j.node_id for j in joints]
        self._joint_of_actuator = {a: i for i, a in enumerate(self._actuators)}
        self._encoders = list(options.encoder_node_ids)
        self._joint_of_encoder = {e: i for i, e in enumerate(self._encoders)}
        self._names = [f"joint {i + 1} ({j.name}, actuator {j.node_id}, encoder node {e})"
                       for i, (j, e) in enumerate(zip(joints, self._encoders))]
        # output radians -> motor encoder counts (the profile's resolution; the reply's own is coarser)
        self._counts_per_rad = [j.gear_ratio * j.motor_encoder_counts_per_rev / (2 * math.pi) for j in joints]
        self._gear = [j.gear_ratio for j in joints]
        self._link_modulus = [1 << j.link_encoder_bits for j in joints]
        half_step = ranges.step("position") / 2
        self._position_ends = (ranges.position_min_rad + half_step, ranges.position_max_rad - half_step)
        # a braked joint's reply right after set zero is within a few steps of 0
        self._zero_tolerance_rad = 10 * ranges.step("position")
        fs = profile.force_sensor
        self._sensor_id = 0x180 + fs.node_id if fs.present else None
        self._sensor_started = False
        self._motor_mode = [False] * n
        self._homed = [False] * n
        self._home_offset = [0] * n
        self._error_code = [0] * n
        self._ticket = 0
        self._specials: list[list[tuple[bytes, int, int]]] = [[] for _ in range(n)]  # to send: (frame, request, ticket)
        self._awaiting: list[list[tuple[bytes, int, int, int]]] = [[] for _ in range(n)]  # sent, unanswered
        self._awaiting_cycles = [0] * n  # cycles the oldest of them has waited
        self._argument = [0] * n  # SET_HOME's value asked
        self._pings: dict[int, list] = {}  # joint -> [ticket, encoder brought up, actuator replied]
        self._bringups: dict[int, Bringup] = {}
        self._ready: list[Event] = []
        self._pending: list[OutFrame] = []
        self._next_heartbeat_ns = 0
        self._heartbeats = HeartbeatWatch([round(j.heartbeat_timeout_s * 1e9) for j in joints])
        # a torque-mode command is one frame with only its torque field changing (kp = kd = 0,
        # position and velocity 0): its other fields, and the torque's fixed point, once
        _, zero, _ = codec.encode_command(self._actuators[0], ranges, 0.0)
        self._command_high = zero[:4]
        self._command_low = int.from_bytes(zero[4:], "big") & ~0xFFF
        self._torque_fixed = (ranges.torque_min_nm, ranges.torque_max_nm, ranges.step("torque"))
        self._position_fixed = (ranges.position_min_rad, ranges.step("position"))
        # steady_decode: the kind of each frame of an ordinary cycle (a reply: its actuator id; an
        # encoder's TPDO: the joint; the sensor's TPDO: the sensor)
        self._steady_encoders = {0x180 + e: i for i, e in enumerate(self._encoders)}
        self._steady_all = (1 << 2 * n) - 1
        self._steady_parts: list[tuple[bytes, int]] = [(bytes(6), 0)] * (2 * n)

    @property
    def receive_ids(self) -> list[int]:
        answers = [self.options.reply_id]
        answers += [base + e for e in self._encoders for base in (0x180, EMCY_BASE, sdo.RESPONSE_BASE, 0x700)]
        answers += [self._sensor_id] if self._sensor_id is not None else []
        host_only = [0x000, SYNC_ID, 0x700 + HOST_NODE] + list(self._actuators)
        host_only += [sdo.REQUEST_BASE + e for e in self._encoders]
        return answers + host_only

    @property
    def answers_per_cycle(self) -> int:
        return 2 * self.n + (self._sensor_id is not None)

    # ------------------------------------------------------------------ sending
    def command_frames(self, torque_nm: Sequence[float], enable: Sequence[bool]) -> list[OutFrame]:
        # a request's frame first: the actuator's first reply of the cycle then answers it, the
        # last one (to the command) is the sample
        frames: list[OutFrame] = []
        for i, specials in enumerate(self._specials):
            sent_now = bool(specials)
            for frame, request, ticket in specials:
                frames.append((self._actuators[i], frame))
                self._awaiting[i].append((frame, request, ticket, self._argument[i]))
                self._awaiting_cycles[i] = 0
            specials.clear()
            if self._awaiting[i] and not sent_now:
                # no reply for RESEND_AFTER_CYCLES: the frame (or its reply) was lost; again (each is
                # idempotent: enter or exit motor mode, set zero of a braked joint)
                self._awaiting_cycles[i] += 1
                if self._awaiting_cycles[i] >= RESEND_AFTER_CYCLES:
                    self._awaiting_cycles[i] = 0
                    frames.append((self._actuators[i], self._awaiting[i][0][0]))
        low, high, step = self._torque_fixed
        top = (1 << 12) - 1
        for i, actuator in enumerate(self._actuators):
            output_nm = 0.0
            if enable[i]:
                output_nm = float(torque_nm[i]) * self._gear[i]
                if output_nm != output_nm:
                    raise ProtocolError(f"{self._names[i]}: torque command {torque_nm[i]} is not a number")
            # the codec's fixed point (layout.to_uint, nearest): clamped to the range, rounded
            u = max(0, min(top, round((min(high, max(low, output_nm)) - low) / step)))
            frames.append((actuator, self._command_high + (self._command_low | u).to_bytes(4, "big")))
        return frames + [(SYNC_ID, b"")]

    def request(self, joint: int, request: Request, argument: int = 0) -> int:
        self._ticket = ticket = (self._ticket + 1) % 256
        special = self._specials[joint].append
        if request == Request.PING:
            if self._sensor_id is not None and not self._sensor_started:
                # the sensor node sends its TPDO only in NMT operational: started with the encoders
                self._sensor_started = True
                self._pending.append(start_frame(self._sensor_id - 0x180))
            # the encoder's bring-up, and the actuator out of motor mode (whatever a last host left)
            e = self._encoders[joint]
            joint_spec = self.profile.joints[joint]
            self._bringups[joint] = Bringup(e, encoder_steps(e, 1 << joint_spec.link_encoder_bits,
                                                             self.options.encoder_heartbeat_ms))
            self._pings[joint] = [ticket, False, False]
            special((codec.EXIT_MOTOR_MODE, int(request), ticket))
        elif request == Request.ENABLE:
            special((codec.ENTER_MOTOR_MODE, int(request), ticket))
        elif request in (Request.BRAKE_ENGAGE, Request.DISABLE):
            if request == Request.DISABLE and not self._motor_mode[joint]:
                self._answer(joint, ticket, request, RequestResult.OK, 0)
            else:
                special((codec.EXIT_MOTOR_MODE, int(request), ticket))
        elif request == Request.BRAKE_RELEASE:
            # the brake goes with motor mode: released by ENABLE already, or nothing would hold the arm
            result = RequestResult.OK if self._motor_mode[joint] else RequestResult.REJECTED_STATE
            self._answer(joint, ticket, request, result, 0)
        elif request == Request.SET_HOME:
            self._argument[joint] = argument & 0xFFFF_FFFF
            special((codec.SET_ZERO, int(request), ticket))
        elif request == Request.FAULT_RESET:
            # the link's faults are its own records (an encoder's EMCY, a reply at the range end):
            # forgotten; a fault that persists comes back with its next frame
            self._error_code[joint] = 0
            self._answer(joint, ticket, request, RequestResult.OK, 0)
        else:
            self._answer(joint, ticket, request, RequestResult.UNKNOWN_REQUEST, 0)
        return ticket

    def _answer(self, joint: int, ticket: int, request: int, result: RequestResult, value: int) -> None:
        self._ready.append(Answered(joint, ticket, int(request), result, value))

    def request_frames(self) -> list[OutFrame]:
        pending, self._pending = self._pending, []
        for i, bringup in list(self._bringups.items()):
            pending += bringup.frames()
            if bringup.done:  # its last step (NMT start) goes out now
                del self._bringups[i]
                self._heartbeats.watch(i)
                self._ping_progress(i, encoder=True)
        return pending

    def heartbeat_frames(self, t_ns: int) -> list[OutFrame]:
        if t_ns < self._next_heartbeat_ns:
            return []
        self._next_heartbeat_ns = t_ns + HEARTBEAT_PERIOD_NS
        return [(0x700 + HOST_NODE, bytes((0x05,)))]  # operational

    # ---------------------------------------------------------------- receiving
    def is_current_answer(self, arbitration_id: int, data: bytes, arrival_ns: int, command_ns: int) -> bool:
        if arrival_ns < command_ns:
            return False
        if arbitration_id == self.options.reply_id:
            return len(data) == codec.REPLY_LENGTH and data[0] in self._joint_of_actuator
        if arbitration_id == self._sensor_id:
            return len(data) == 8
        return arbitration_id & 0x780 == 0x180 and arbitration_id & 0x7F in self._joint_of_encoder and len(data) == 4

    def fault_name(self, code: int) -> str:
        if code == POSITION_RANGE_END:
            return "reply position at the end of the actuator's range"
        if code & ENCODER_EMCY:
            return f"link encoder EMCY 0x{code & 0xFFFF:04X}"
        return super().fault_name(code)

    def flags(self, joint: int) -> int:
        # (plain ints: this is every sample's)
        return ((_HOMED if self._homed[joint] else 0) | (_ENABLED if self._motor_mode[joint] else _BRAKE_ENGAGED)
                | (_FAULT if self._error_code[joint] else 0))

    def steady_decode(self, frames: Sequence, command_ns: int, samples, force) -> int:
        """An ordinary running cycle: per joint one reply of its actuator and one TPDO of its
        encoder, after the command, no request of the link's under way; the sensor's TPDO at most
        once; nothing else. Any other cycle (a request's reply, a heartbeat, an EMCY, an SDO
        answer, a late or doubled frame, a second sender's, a heartbeat due, a reply at the
        position range's end) is absorb's."""
        n = self.n
        if self._ready or self._bringups or self._pings or not 2 * n <= len(frames) <= 2 * n + 1:
            return -1
        if any(self._awaiting) or any(self._specials):
            return -1
        reply_id, actuators, encoders = self.options.reply_id, self._joint_of_actuator, self._steady_encoders
        seen = 0
        fresh = 0
        parts = self._steady_parts
        for raw in frames:
            can_id, data = raw.arbitration_id, raw.data
            if raw.is_error_frame or raw.timestamp_ns < command_ns:
                return -1
            if can_id == reply_id and len(data) == 6:
                part = actuators.get(data[0], -1)
            elif len(data) == 4:
                part = encoders.get(can_id, -1 - n) + n
            elif can_id == self._sensor_id and len(data) == 8 and not fresh:
                force[0], force[1] = decode_force(data)
                fresh = 1
                continue
            else:
                return -1
            if part < 0 or seen >> part & 1:
                return -1
            seen |= 1 << part
            parts[part] = (data, raw.timestamp_ns)
        if seen != self._steady_all:
            return -1
        overdue = self._heartbeats.overdue
        for i in range(n):
            if overdue(i, command_ns):
                return -1
        position_min, step = self._position_fixed
        low, high = self._position_ends
        for i in range(n):
            data, reply_ns = parts[i]
            position_rad = int.from_bytes(data[1:3], "big") * step + position_min
            if self._homed[i] and not low < position_rad < high:
                return -1  # absorb faults it
            encoder_data, encoder_ns = parts[n + i]
            samples[i, 0] = (round(position_rad * self._counts_per_rad[i]) + self._home_offset[i]) & 0xFFFF_FFFF
            samples[i, 1] = int.from_bytes(encoder_data, "little") % self._link_modulus[i]
            samples[i, 2] = self.flags(i)
            samples[i, 3] = max(reply_ns, encoder_ns)
        return fresh

    def absorb(self, frames: Sequence, command_ns: int) -> list[Event]:
        events: list[Event] = list(self._ready)
        self._ready.clear()
        n = self.n
        motor: list[int | None] = [None] * n  # this cycle's sample parts
        motor_ns = [0] * n
        motor_answered = [False] * n  # the reply taken answered a request (a later one is the command's)
        link: list[int | None] = [None] * n
        link_ns = [0] * n
        reply_id = self.options.reply_id
        for raw in frames:
            if raw.is_error_frame:
                events.append(BusErrorFrame(raw))
                continue
            can_id, data = raw.arbitration_id, bytes(raw.data)
            current = raw.timestamp_ns >= command_ns
            if can_id == reply_id:
                if len(data) != codec.REPLY_LENGTH or data[0] not in self._joint_of_actuator:
                    continue  # another device's reply on this id: not one of ours
                i = self._joint_of_actuator[data[0]]
                count, answered = self._reply(i, data, events)
                if current:
                    # an actuator answers its frames in order: the last reply is the command's
                    if motor[i] is not None and not motor_answered[i]:
                        events.append(Rejected(i))  # two replies to one command
                    motor[i], motor_ns[i], motor_answered[i] = count, raw.timestamp_ns, answered
                elif not answered:
                    events.append(Rejected(i))  # a late reply, to the last cycle's command
                continue
            if can_id == self._sensor_id:
                if current and len(data) == 8:
                    events.append(Force(*decode_force(data)))
                continue
            node, base = can_id & 0x7F, can_id & 0x780
            if can_id in (0x000, SYNC_ID, 0x700 + HOST_NODE) or can_id in self._joint_of_actuator or (
                    base == sdo.REQUEST_BASE and node in self._joint_of_encoder):
                events.append(Foreign(f"a host's frame (id 0x{can_id:03X}) that this host did not send"))
                continue
            i = self._joint_of_encoder.get(node)
            if i is None:
                continue
            if base == 0x180 and len(data) == 4:
                if not current:
                    events.append(Rejected(i))
                    continue
                if link[i] is not None:
                    events.append(Rejected(i))  # of two in a cycle the later is the fresh one
                link[i], link_ns[i] = int.from_bytes(data, "little") % self._link_modulus[i], raw.timestamp_ns
            elif base == sdo.RESPONSE_BASE:
                bringup = self._bringups.get(i)
                if bringup is not None:
                    bringup.absorb(can_id, data)
                    if bringup.failure is not None:
                        del self._bringups[i]
                        raise ModuleMissingError(f"mit bring-up of {self._names[i]}'s link encoder: {bringup.failure}")
            elif base == 0x700 and len(data) == 1:
                lost = self._heartbeats.heard(i, data[0] & 0x7F, raw.timestamp_ns)
                if lost is not None:
                    events.append(DriveLost(i, f"link encoder (node {node}): {lost}"))
            elif base == EMCY_BASE and len(data) == 8:
                code = int.from_bytes(data[:2], "little")
                self._error_code[i] = ENCODER_EMCY | code if code else 0
                if code:
                    events.append(ModuleStatus(i, DriveState.FAULT, self.flags(i), self._error_code[i]))
        for i in range(n):
            if motor[i] is not None and link[i] is not None:
                events.append(Sample(i, motor[i], link[i], self.flags(i), max(motor_ns[i], link_ns[i])))
        events += [DriveLost(i, f"link encoder (node {self._encoders[i]}): {text}")
                   for i, text in self._heartbeats.due(command_ns)]
        return events

    def _reply(self, i: int, data: bytes, events: list) -> tuple[int, bool]:
        """An actuator's reply: answers its oldest request awaiting one; returns its motor count and
        whether it answered a request."""
        position_min, step = self._position_fixed
        position_rad = (int.from_bytes(data[1:3], "big") * step) + position_min  # (codec.decode_reply's)
        count = round(position_rad * self._counts_per_rad[i])
        answered = bool(self._awaiting[i])
        if answered and self._awaiting[i][0][0] == codec.SET_ZERO and abs(position_rad) > self._zero_tolerance_rad:
            # a reply from before the zero (to an earlier frame, late): the zero's own says 0
            return (count + self._home_offset[i]) & 0xFFFF_FFFF, False
        if answered:
            self._awaiting_cycles[i] = 0
            frame, request, ticket, argument = self._awaiting[i].pop(0)
            value = 0
            if frame == codec.ENTER_MOTOR_MODE:
                self._motor_mode[i] = True
            elif frame == codec.EXIT_MOTOR_MODE:
                self._motor_mode[i] = False
            elif frame == codec.SET_ZERO:
                # the actuator counts from here: the sample's motor count is the value asked here
                self._home_offset[i] = (argument - count) & 0xFFFF_FFFF
                self._homed[i] = True
                value = argument
            if request == Request.PING:
                self._ping_progress(i, actuator=True)
            else:
                events.append(Answered(i, ticket, request, RequestResult.OK, value))
        low, high = self._position_ends
        if self._homed[i] and not low < position_rad < high and self._error_code[i] != POSITION_RANGE_END:
            # the actuator clamps what it reports: the torsion, so the torque, is not known
            self._error_code[i] = POSITION_RANGE_END
            events.append(ModuleStatus(i, DriveState.FAULT, self.flags(i), POSITION_RANGE_END))
        return (count + self._home_offset[i]) & 0xFFFF_FFFF, answered

    def _ping_progress(self, i: int, encoder: bool = False, actuator: bool = False) -> None:
        ping = self._pings.get(i)
        if ping is None:
            return
        ping[1] |= encoder
        ping[2] |= actuator
        if ping[1] and ping[2]:
            del self._pings[i]
            self._answer(i, ping[0], Request.PING, RequestResult.OK, PROTOCOL_VERSION)
