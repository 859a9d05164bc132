"""The host side of CiA 402 drives (mrm_hil.protocol.HostLink), in cyclic synchronous torque mode.

Each cycle: the host's SYNC (the drives sample on it), then one RPDO1 per drive (controlword and
target torque in per mille of the drive's rated torque, acting at the next SYNC); the drives answer
with TPDO1 (position, load-side position: a Sample) and TPDO2 (statusword, torque, velocity). The
host's heartbeat goes out every 100 ms. The session's requests become:

- PING: the drive's bring-up (bringup.py, by NMT and SDO); answered when it is done (a failed one,
  a wrong device type or encoder resolution, an SDO abort, is a ModuleMissingError naming the node, the step and the
  object: the session never enables, exit 3);
- ENABLE / DISABLE: the controlword walks the drive's state machine to operation enabled / to
  switch on disabled; answered when the statusword reports it;
- FAULT_RESET: a rising edge of controlword bit 7; answered when the drive leaves fault;
- BRAKE_ENGAGE / BRAKE_RELEASE: 0x60FE:01 bit 0 by SDO; answered with the SDO's answer;
- SET_HOME: the host's own (a drive's position is not reset): the motor count of every later sample
  is the drive's position plus the offset that makes it the value asked; answered at once.

A Sample's flags are the drive's state as its statusword reports it (ENABLED in operation enabled,
FAULT in fault or fault reaction, BRAKE_ENGAGED by statusword bit 14) and HOMED once set home. An
EMCY with an error code is a ModuleStatus in FAULT with that code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from mrm_hil.drivers.canopen_node.force_sensor import decode_force, start_frame
from mrm_hil.drivers.canopen_node.heartbeat import HeartbeatWatch
from mrm_hil.errors import ModuleMissingError, ProtocolError
from mrm_hil.protocol.host import (Answered, BusErrorFrame, DriveLost, Event, Force, Foreign, HostLink, ModuleStatus,
                                   OutFrame, Rejected, Sample)
from mrm_hil.protocol.types import DriveFlag, DriveState, Request, RequestResult, signed32

from mrm_hil.drivers.canopen_node import sdo
from . import statemachine as sm
from .bringup import Bringup, BringupConfig, cst_steps
from .drive import EMCY_BASE, SET_BRAKE, SW_BRAKE_SET
from .emcy import fault_name, fault_of

PROTOCOL_VERSION = 1  # what a PING's answer carries
HEARTBEAT_PERIOD_NS = 100_000_000
SYNC_ID = 0x080
_S = sm.State402
_HOMED, _ENABLED, _BRAKE_ENGAGED, _FAULT = (int(f) for f in (DriveFlag.HOMED, DriveFlag.ENABLED, DriveFlag.BRAKE_ENGAGED,
                                                            DriveFlag.FAULT))



class Cia402HostLink(HostLink):
    motor_count_bits = 32

    def __init__(self, profile, config: BringupConfig | None = None):
        super().__init__(profile)
        self.config = config or BringupConfig(rate_hz=profile.control.rate_hz)
        joints = profile.joints
        self.n = n = len(joints)
        self._nodes = [j.node_id for j in joints]
        self._joint_of_node = {node: i for i, node in enumerate(self._nodes)}
        self._names = [f"joint {i + 1} ({j.name}, node {j.node_id})" for i, j in enumerate(joints)]
        self._link_modulus = [1 << j.link_encoder_bits for j in joints]
        fs = profile.force_sensor
        self._sensor_id = 0x180 + fs.node_id if fs.present else None  # its TPDO: fx, fy (0.01 N)
        self._sensor_started = False
        self._statusword: list[int | None] = [None] * n
        self._position: list[int | None] = [None] * n  # the drive's last position, increments (32 bits)
        self._error_code = [0] * n
        self._controlword = [0] * n
        self._want_enabled = [False] * n
        self._fault_reset = [False] * n  # a reset asked: bit 7 after a cycle without it
        self._rated_mnm = [1000] * n
        self._home_offset = [0] * n
        self._homed = [False] * n
        self._ticket = 0
        self._waiting: dict[int, tuple[int, int]] = {}  # joint -> (request, ticket) answered by a state
        self._bringups: dict[int, tuple[Bringup, int]] = {}
        self._sdo: dict[int, tuple[int, int, int]] = {}  # joint -> (request, ticket, 0x60FE value) awaiting its SDO
        self._pending: list[OutFrame] = []
        self._ready: list[Answered] = []  # answers with no frame to wait for (SET_HOME), given with the next absorb
        self._next_heartbeat_ns = 0
        # the host consumes each drive's heartbeat once its bring-up is done: a drive must confirm
        # operational, then report it at most heartbeat_timeout_s apart (the profile's figure, the
        # one its drive applies to the host's heartbeat)
        self._heartbeats = HeartbeatWatch([round(j.heartbeat_timeout_s * 1e9) for j in joints])
        self._watching = self._heartbeats.watching
        # a node id in use twice: each SYNC makes one TPDO1 of a drive, and a late one only comes
        # later, never adds one, so more TPDO1 than SYNCs since its bring-up are two devices (a
        # frame repeated within a cycle, the same bytes again, is counted once)
        self._syncs_sent = 0  # SYNCs this link sent
        self._syncs_at_bringup = [0] * n  # ... when the drive's bring-up was done
        self._tpdo1_seen = [0] * n  # its TPDO1 read since then, before this cycle
        self._tpdo1_now = [0] * n  # ... in this cycle (command_ns)
        self._tpdo1_cycle_ns: int | None = None
        self._twice = [False] * n
        # steady_decode: the kind of each frame of an ordinary cycle (TPDO1 of joint i: i, its
        # TPDO2: n + i, the sensor's TPDO: 2n) and the bits every drive's two set
        self._steady_ids = {0x180 + node: i for i, node in enumerate(self._nodes)}
        self._steady_ids.update({0x280 + node: n + i for i, node in enumerate(self._nodes)})
        if self._sensor_id is not None:
            self._steady_ids[self._sensor_id] = 2 * n
        self._steady_drives = (1 << 2 * n) - 1
        self._steady_positions: list[tuple[bytes, int]] = [(bytes(8), 0)] * n

    @property
    def receive_ids(self) -> list[int]:
        answers = [base + node for node in self._nodes for base in (0x180, 0x280, EMCY_BASE, sdo.RESPONSE_BASE, 0x700)]
        answers += [self._sensor_id] if self._sensor_id is not None else []
        host_only = [0x000, SYNC_ID, 0x700 + self.config.host_node]
        host_only += [base + node for node in self._nodes for base in (0x200, sdo.REQUEST_BASE)]
        return answers + host_only

    @property
    def answers_per_cycle(self) -> int:
        return self.n * (2 if self.config.status_every_syncs == 1 else 1) + (self._sensor_id is not None)

    # ------------------------------------------------------------------ sending
    def command_frames(self, torque_nm: Sequence[float], enable: Sequence[bool]) -> list[OutFrame]:
        # the RPDOs before the SYNC: a drive applies a synchronous RPDO at the next SYNC, which is
        # then this cycle's (a command acts one period after the samples it was computed from)
        frames = []
        for i, node in enumerate(self._nodes):
            self._controlword[i] = controlword = self._next_controlword(i)
            per_mille = 0
            if enable[i]:
                value = float(torque_nm[i]) * 1e6 / self._rated_mnm[i]
                if value != value:
                    raise ProtocolError(f"{self._names[i]}: torque command {torque_nm[i]} is not a number")
                per_mille = max(-32768, min(32767, round(value)))
            frames.append((0x200 + node, controlword.to_bytes(2, "little") + per_mille.to_bytes(2, "little", signed=True)))
        self._syncs_sent += 1
        return frames + [(SYNC_ID, b"")]

    def _next_controlword(self, i: int) -> int:
        state = sm.state_of(self._statusword[i]) if self._statusword[i] is not None else None
        if state in (_S.FAULT, _S.FAULT_REACTION_ACTIVE):
            if self._fault_reset[i] and not self._controlword[i] & sm.CW_FAULT_RESET:
                return sm.CW_FAULT_RESET  # the rising edge
            return sm.CW_DISABLE_VOLTAGE
        if not self._want_enabled[i] or state is None:
            return sm.CW_DISABLE_VOLTAGE
        return sm.controlword_toward_enabled(state) or sm.CW_DISABLE_VOLTAGE

    def request(self, joint: int, request: Request, argument: int = 0) -> int:
        self._ticket = ticket = (self._ticket + 1) % 256
        node = self._nodes[joint]
        if request == Request.PING:
            if self._sensor_id is not None and not self._sensor_started:
                # the sensor node sends its TPDO only in NMT operational: started with the drives
                self._sensor_started = True
                self._pending.append(start_frame(self._sensor_id - 0x180))
            # the drive consumes the host's heartbeat with the profile's timeout of the joint
            timeout_ms = round(self.profile.joints[joint].heartbeat_timeout_s * 1000)
            # and its position must count the profile's motor encoder increments (0x608F)
            config = replace(self.config, host_heartbeat_timeout_ms=timeout_ms,
                             motor_counts_per_rev=self.profile.joints[joint].motor_encoder_counts_per_rev)
            self._bringups[joint] = (Bringup(node, cst_steps(node, config)), ticket)
        elif request in (Request.ENABLE, Request.DISABLE):
            self._want_enabled[joint] = request == Request.ENABLE
            self._waiting[joint] = (int(request), ticket)
        elif request == Request.FAULT_RESET:
            self._fault_reset[joint] = True
            self._waiting[joint] = (int(request), ticket)
        elif request in (Request.BRAKE_ENGAGE, Request.BRAKE_RELEASE):
            value = SET_BRAKE if request == Request.BRAKE_ENGAGE else 0
            self._pending.append((sdo.REQUEST_BASE + node, sdo.download_request(0x60FE, 1, value.to_bytes(4, "little"))))
            self._sdo[joint] = (int(request), ticket, value)
        elif request == Request.SET_HOME:
            self._home_offset[joint] = (argument - self._position[joint]) & 0xFFFF_FFFF if self._has_position(joint) else 0
            self._homed[joint] = self._has_position(joint)
            result = RequestResult.OK if self._homed[joint] else RequestResult.REJECTED_STATE
            self._ready.append(Answered(joint, ticket, int(request), result, argument & 0xFFFF_FFFF))
        else:
            self._ready.append(Answered(joint, ticket, int(request), RequestResult.UNKNOWN_REQUEST, 0))
        return ticket

    def request_frames(self) -> list[OutFrame]:
        pending, self._pending = self._pending, []
        for i, (bringup, ticket) in list(self._bringups.items()):
            pending += bringup.frames()
            if bringup.done:  # its last steps (NMT) are sent now: the drive is operational
                del self._bringups[i]
                self._rated_mnm[i] = bringup.values["rated_torque_mnm"]
                self._heartbeats.watch(i)
                # (this cycle's SYNC went out before its NMT start: no TPDO answers it)
                self._syncs_at_bringup[i], self._tpdo1_seen[i], self._tpdo1_now[i] = self._syncs_sent, 0, 0
                self._ready.append(Answered(i, ticket, int(Request.PING), RequestResult.OK, PROTOCOL_VERSION))
        return pending

    def heartbeat_frames(self, t_ns: int) -> list[OutFrame]:
        if t_ns < self._next_heartbeat_ns:
            return []
        self._next_heartbeat_ns = t_ns + HEARTBEAT_PERIOD_NS
        return [(0x700 + self.config.host_node, bytes((0x05,)))]  # operational

    # ---------------------------------------------------------------- receiving
    def _has_position(self, joint: int) -> bool:
        return self._position[joint] is not None

    def is_current_answer(self, arbitration_id: int, data: bytes, arrival_ns: int, command_ns: int) -> bool:
        node, base = arbitration_id & 0x7F, arbitration_id & 0x780
        answer = arbitration_id == self._sensor_id or (node in self._joint_of_node and base in (0x180, 0x280))
        return arrival_ns >= command_ns and answer and len(data) == 8

    def fault_name(self, code: int) -> str:
        return fault_name(code)

    def flags(self, joint: int) -> int:
        # (plain ints, not DriveFlag's operators: this is every sample's)
        word = self._statusword[joint]
        state = sm.state_of(word) if word is not None else None
        flags = _HOMED if self._homed[joint] else 0
        if state is _S.OPERATION_ENABLED:
            flags |= _ENABLED
        if state in (_S.FAULT, _S.FAULT_REACTION_ACTIVE) or self._error_code[joint]:
            flags |= _FAULT  # (an EMCY with an error code: until its "error reset" EMCY)
        if word is None or word & SW_BRAKE_SET:
            flags |= _BRAKE_ENGAGED
        return flags

    def drive_state(self, joint: int) -> DriveState:
        flags = self.flags(joint)
        if flags & DriveFlag.FAULT:
            return DriveState.FAULT
        return DriveState.ENABLED if flags & DriveFlag.ENABLED else DriveState.DISABLED

    def steady_decode(self, frames: Sequence, command_ns: int, samples, force) -> int:
        """An ordinary running cycle: per drive its TPDO1 and TPDO2 once each, after the command,
        the statusword as it was; the sensor's TPDO at most once; nothing else and nothing the
        link waits for. Any other cycle (a heartbeat, an EMCY, an SDO answer, a state change, a
        late or doubled TPDO, a second sender's frame, a heartbeat due) is absorb's."""
        n = self.n
        if self._ready or self._waiting or self._bringups or self._sdo or not 2 * n <= len(frames) <= 2 * n + 1:
            return -1
        kinds = self._steady_ids
        seen = 0
        fresh = 0
        positions = self._steady_positions
        for raw in frames:
            kind = kinds.get(raw.arbitration_id)
            data = raw.data
            if kind is None or raw.is_error_frame or raw.timestamp_ns < command_ns or len(data) != 8:
                return -1
            bit = 1 << kind
            if seen & bit:
                return -1
            seen |= bit
            if kind == 2 * n:  # the force sensor
                force[0], force[1] = decode_force(data)
                fresh = 1
            elif kind >= n:  # TPDO2: the statusword must not have changed
                if int.from_bytes(data[:2], "little") != self._statusword[kind - n]:
                    return -1
            else:
                positions[kind] = (data, raw.timestamp_ns)
        if seen & self._steady_drives != self._steady_drives:
            return -1
        if any(self._heartbeats.overdue(i, command_ns) for i in range(n)):
            return -1  # absorb says the drive is lost
        self._tpdo1_cycle(command_ns)
        for i in range(n):
            if self._watching[i]:
                self._tpdo1_now[i] = 1
                if self._too_many_tpdo1(i):
                    return -1  # absorb says so
        for i in range(n):
            data, arrival_ns = positions[i]
            position, load = int.from_bytes(data[:4], "little"), int.from_bytes(data[4:8], "little")
            self._position[i] = position
            samples[i, 0] = (position + self._home_offset[i]) & 0xFFFF_FFFF
            samples[i, 1] = load % self._link_modulus[i]
            samples[i, 2] = self.flags(i)
            samples[i, 3] = arrival_ns
        return fresh

    def absorb(self, frames: Sequence, command_ns: int) -> list[Event]:
        events: list[Event] = list(self._ready)
        self._ready.clear()
        got = [False] * self.n
        # a drive's statusword (TPDO2) and EMCY before its samples (TPDO1): a sample's flags are
        # the drive's state when it was taken, which comes on the same SYNC
        frames = sorted(frames, key=lambda raw: raw.arbitration_id & 0x780 not in (0x280, EMCY_BASE))
        # a PDO carries no counter: of two TPDO1 of a drive after this command, the later is the
        # fresh one (one sender's frames keep their order on CAN; the earlier came late)
        fresh = {raw.arbitration_id & 0x7F: k for k, raw in enumerate(frames)
                 if raw.arbitration_id & 0x780 == 0x180 and raw.arbitration_id & 0x7F in self._joint_of_node
                 and not raw.is_error_frame and raw.timestamp_ns >= command_ns}
        tpdo1_bytes: dict[int, set[bytes]] = {}  # per drive, the TPDO1 read this cycle
        self._tpdo1_cycle(command_ns)
        for k, raw in enumerate(frames):
            if raw.is_error_frame:
                events.append(BusErrorFrame(raw))
                continue
            can_id, data = raw.arbitration_id, bytes(raw.data)
            node, base = can_id & 0x7F, can_id & 0x780
            i = self._joint_of_node.get(node)
            if can_id == self._sensor_id:
                if raw.timestamp_ns >= command_ns and len(data) == 8:
                    events.append(Force(*decode_force(data)))
                continue
            if can_id in (0x000, SYNC_ID, 0x700 + self.config.host_node) or (i is not None and base in (0x200, 0x600)):
                events.append(Foreign(f"a host's frame (id 0x{can_id:03X}) that this host did not send"))
            elif i is None:
                continue
            elif base == 0x580:
                self._sdo_answer(i, can_id, data, events)
            elif base == 0x180 and len(data) == 8:
                if data not in tpdo1_bytes.setdefault(i, set()) and self._watching[i]:
                    self._tpdo1_now[i] += 1
                if self._too_many_tpdo1(i) and not self._twice[i]:
                    self._twice[i] = True
                    events.append(Foreign(f"{self._tpdo1_seen[i] + self._tpdo1_now[i]} TPDO1 of node {node} for {self._syncs_since_bringup(i)} SYNCs since "
                                          f"its bring-up: two devices answer as {self._names[i]} (a node id in use twice)"))
                tpdo1_bytes[i].add(data)
                if raw.timestamp_ns < command_ns or got[i] or fresh.get(node) != k:
                    events.append(Rejected(i))
                    continue
                got[i] = True
                position = signed32(int.from_bytes(data[:4], "little"))
                load = int.from_bytes(data[4:8], "little")
                self._position[i] = position & 0xFFFF_FFFF
                motor = (position + self._home_offset[i]) & 0xFFFF_FFFF
                events.append(Sample(i, motor, load % self._link_modulus[i], self.flags(i), raw.timestamp_ns))
            elif base == 0x280 and len(data) == 8:
                word = int.from_bytes(data[:2], "little")
                changed = word != self._statusword[i]
                self._statusword[i] = word
                self._answer_by_state(i, events)
                if changed:
                    events.append(ModuleStatus(i, self.drive_state(i), self.flags(i), self._error_code[i]))
            elif base == 0x700 and len(data) == 1:
                lost = self._heartbeats.heard(i, data[0] & 0x7F, raw.timestamp_ns)
                if lost is not None:
                    events.append(DriveLost(i, lost))
            elif base == EMCY_BASE and len(data) == 8:
                self._error_code[i] = code = fault_of(int.from_bytes(data[:2], "little"))
                if code:
                    events.append(ModuleStatus(i, DriveState.FAULT, self.flags(i) | DriveFlag.FAULT, code))
        events += [DriveLost(i, text) for i, text in self._heartbeats.due(command_ns)]
        return events

    def _tpdo1_cycle(self, command_ns: int) -> None:
        """Start counting this cycle's TPDO1 (again: the steady decoder may have counted them
        before absorb reads the same frames)."""
        if command_ns != self._tpdo1_cycle_ns:
            self._tpdo1_cycle_ns = command_ns
            for i in range(self.n):
                self._tpdo1_seen[i] += self._tpdo1_now[i]
        self._tpdo1_now = [0] * self.n

    def _too_many_tpdo1(self, i: int) -> bool:
        """More TPDO1 of drive i than SYNCs sent since its bring-up (a SYNC is counted as it is
        sent, its TPDOs come later)."""
        return self._watching[i] and self._tpdo1_seen[i] + self._tpdo1_now[i] > self._syncs_since_bringup(i)

    def _syncs_since_bringup(self, i: int) -> int:
        return self._syncs_sent - self._syncs_at_bringup[i]

    def _sdo_answer(self, i: int, can_id: int, data: bytes, events: list) -> None:
        if i in self._bringups:
            bringup, _ = self._bringups[i]
            bringup.absorb(can_id, data)
            if bringup.failure is not None:
                del self._bringups[i]
                # the node is not the drive the profile names, or refuses to become it: the
                # session never enables (exit 3, as a module that never answered)
                raise ModuleMissingError(f"cia402 bring-up of {self._names[i]}: {bringup.failure}")
            return
        if i in self._sdo:
            response = sdo.parse_response(data)
            if response is None or (response.index, response.sub) != (0x60FE, 1):
                return
            request, ticket, _ = self._sdo.pop(i)
            result = RequestResult.OK if response.kind == "download" else RequestResult.REJECTED_STATE
            events.append(Answered(i, ticket, request, result, 0))

    def _answer_by_state(self, i: int, events: list) -> None:
        if i not in self._waiting:
            return
        request, ticket = self._waiting[i]
        state = sm.state_of(self._statusword[i])
        faulted = state in (_S.FAULT, _S.FAULT_REACTION_ACTIVE)
        if request == Request.ENABLE and (state is _S.OPERATION_ENABLED or faulted):
            result = RequestResult.OK if state is _S.OPERATION_ENABLED else RequestResult.REJECTED_STATE
        elif request == Request.DISABLE and state is not _S.OPERATION_ENABLED:
            result = RequestResult.OK
        elif request == Request.FAULT_RESET and not faulted:
            self._fault_reset[i] = False
            result = RequestResult.OK
        else:
            return
        del self._waiting[i]
        events.append(Answered(i, ticket, request, result, 0))
