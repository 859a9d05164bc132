"""The emulated joints' side of MIT actuators with a CiA 406 link encoder each
(mrm_hil.protocol.ModuleLink).

The emulator's rules for a module (emulator/arm.py: enable only when homed and with a live host,
the command timeout, the brake's delays, its faults) stay the emulator's; this link translates:

- "enter motor mode" is ENABLE and, the brake going with motor mode, BRAKE_RELEASE; "exit motor
  mode" is BRAKE_ENGAGE and DISABLE; "set zero" is SET_HOME to 0 (the actuator counts from here);
  each is answered by the actuator's reply (none when the module refuses to enable: the host then
  waits in vain, as for a dead actuator);
- a command (torque mode: kp = kd = 0; an impedance command is not emulated and is refused, as an
  unreadable frame) is the joint's output torque, over the gear ratio the module's motor torque;
  it acts at the host's SYNC, which follows the cycle's commands, with the others (one Setpoints);
- a module's answer is its actuator's reply (output position: the module's motor count over the
  gear ratio; velocity from the last two; torque: the last command) and its encoder's TPDO1 (the
  link count, in the encoder's code sequence, while the encoder is NMT operational): a joint
  answers as one unit in the emulator's fault model, where the hardware's two devices could fail
  apart. A module in FAULT sends no reply: MIT cannot say it faulted;
- the encoder is a CANopen device of its own (drivers/cia406: SDO, NMT); its heartbeat is the
  module's state report; the force sensor a CANopen node (TPDO1, fx, fy) once NMT started.
"""

from __future__ import annotations

import math
import zlib

from mrm_hil.drivers.canopen_node import NMT_OPERATIONAL, sdo
from mrm_hil.drivers.canopen_node.force_sensor import SensorNmt, encode_force
from mrm_hil.drivers.cia406.encoder import EmulatedEncoder
from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.host import OutFrame
from mrm_hil.protocol.module import DriveRequest, HostAlive, ModuleLink, Reply, Setpoints
from mrm_hil.protocol.types import DriveFlag, Request, RequestResult, signed32

from . import codec, layout
from .options import options_of
from .schedule import HOST_NODE

SYNC_ID = 0x080
_FAULT = int(DriveFlag.FAULT)
_SYNTHETIC = -1  # the ticket of a request the link makes (no frame of the host names one)



class MitModuleLink(ModuleLink):
    def __init__(self, profile):
        super().__init__(profile)
        options = options_of(profile)
        self.ranges = options.ranges
        self.reply_id = options.reply_id
        joints = profile.joints
        self.period_s = 1.0 / profile.control.rate_hz
        self._actuators = [j.node_id for j in joints]
        self._joint_of_actuator = {a: i for i, a in enumerate(self._actuators)}
        self.encoders = [EmulatedEncoder(e) for e in options.encoder_node_ids]
        self._joint_of_encoder = {e: i for i, e in enumerate(options.encoder_node_ids)}
        for encoder, j in zip(self.encoders, joints):  # a single-turn encoder of the profile's resolution
            for index in (0x6001, 0x6002):
                encoder.node.set_data(index, 0, (1 << j.link_encoder_bits).to_bytes(4, "little"))
            encoder.power_on(0)
        self._rad_per_count = [2 * math.pi / (j.gear_ratio * j.motor_encoder_counts_per_rev) for j in joints]
        self._gear = [j.gear_ratio for j in joints]
        self._sensor_node = profile.force_sensor.node_id
        self._sensor_nmt = SensorNmt(self._sensor_node)
        r = self.ranges
        self._torque_fixed = (r.torque_min_nm, r.step("torque"))
        self._torque_mode = tuple(layout.to_uint(0.0, *r._field(f), True) for f in ("kp", "kd"))  # kp = kd = 0
        # the reply's ranges, as layout.reply_word takes them
        self._reply_ranges = (r.position_min_rad, r.position_max_rad, r.velocity_min_rad_s, r.velocity_max_rad_s,
                              r.torque_min_nm, r.torque_max_nm)
        self._syncs = 0
        self._pending: dict[int, float] = {}  # joint -> its command's motor-side torque since the last SYNC
        n = len(joints)
        self._position_rad = [0.0] * n  # each actuator's last reported output position
        self._velocity_rad_s = [0.0] * n
        self._output_nm = [0.0] * n  # its last command's torque

    @property
    def receive_ids(self) -> list[int]:
        return [0x000, SYNC_ID, 0x700 + HOST_NODE, *self._actuators,
                *(sdo.REQUEST_BASE + e for e in self._joint_of_encoder)]

    heartbeat_ids = frozenset((0x700 + HOST_NODE,))

    @property
    def command_ids(self) -> frozenset[int]:
        return frozenset(self._actuators)

    def warm_up(self) -> None:
        # the reply's compiled encoder loaded (or compiled, on a cold cache: ~1 s) before any
        # session time runs, not inside the first cycle of a real-time session
        layout.reply_word(self._actuators[0], 0.0, 0.0, 0.0, *self._reply_ranges)

    def setpoints_into(self, arbitration_id, data, torque_nm, enable, addressed):
        return None  # the commands act at the SYNC: every frame goes through decode

    def decode(self, arbitration_id: int, data: bytes):
        data = bytes(data)
        if arbitration_id == 0x000:
            self._sensor_nmt.command(data)
            return [Reply(i, tuple(frames)) for i, encoder in enumerate(self.encoders)
                    if (frames := encoder.handle(0x000, data, 0))]
        if arbitration_id == SYNC_ID:
            return self._sync()
        if arbitration_id == 0x700 + HOST_NODE:
            return HostAlive(None)  # a CANopen heartbeat: the host's NMT state, no counter
        i = self._joint_of_actuator.get(arbitration_id)
        if i is not None:
            return self._actuator_frame(i, data)
        e = arbitration_id - sdo.REQUEST_BASE
        if e in self._joint_of_encoder:
            i = self._joint_of_encoder[e]
            return Reply(i, tuple(self.encoders[i].handle(arbitration_id, data, 0)))
        return None

    def _actuator_frame(self, i: int, data: bytes):
        if data == codec.ENTER_MOTOR_MODE:
            return [DriveRequest(i, int(Request.ENABLE), 0, _SYNTHETIC),
                    DriveRequest(i, int(Request.BRAKE_RELEASE), 0, _SYNTHETIC)]
        if data == codec.EXIT_MOTOR_MODE:
            return [DriveRequest(i, int(Request.BRAKE_ENGAGE), 0, _SYNTHETIC),
                    DriveRequest(i, int(Request.DISABLE), 0, _SYNTHETIC)]
        if data == codec.SET_ZERO:
            return DriveRequest(i, int(Request.SET_HOME), 0, _SYNTHETIC)
        if len(data) != codec.COMMAND_LENGTH:
            codec.decode_command(self._actuators[i], self.ranges, data)  # its ProtocolError
        high, low = int.from_bytes(data[:4], "big"), int.from_bytes(data[4:], "big")
        if ((high & 0xF) << 8 | low >> 24, (low >> 12) & 0xFFF) != self._torque_mode:  # (layout.unpack_command's bits)
            command = codec.decode_command(self._actuators[i], self.ranges, data)
            raise ProtocolError(f"MIT command to {self._actuators[i]}: kp {command.kp_nm_per_rad:g}, kd "
                                f"{command.kd_nm_s_per_rad:g}: impedance commands are not emulated (torque mode only)")
        torque_min, step = self._torque_fixed
        self._pending[i] = (low & 0xFFF) * step + torque_min  # (layout.to_float of the torque field)
        return []  # nothing acts before the SYNC

    def _sync(self) -> list:
        self._syncs += 1
        if not self._pending:
            return []
        commands = sorted(self._pending.items())
        self._pending.clear()
        torques = {}
        for i, output_nm in commands:
            self._output_nm[i] = output_nm
            torques[i] = (output_nm / self._gear[i], True)  # motor mode is the module's state, not a bit
        key = zlib.crc32(repr(commands).encode())  # what an exact repetition repeats
        return [Setpoints(self._syncs % self.command_counter_modulus, key, torques)]

    def _reply(self, i: int) -> OutFrame:
        # codec.encode_reply's (compiled, without its checks: this is every joint's every cycle)
        word = layout.reply_word(self._actuators[i], self._position_rad[i], self._velocity_rad_s[i], self._output_nm[i],
                                 *self._reply_ranges)
        return self.reply_id, word.to_bytes(codec.REPLY_LENGTH, "big")

    def answer(self, joint: int, request: int, result: int, value: int, ticket: int) -> OutFrame | None:
        if request == Request.ENABLE:
            return self._reply(joint) if result == RequestResult.OK else None
        if request == Request.SET_HOME:
            if result == RequestResult.OK:
                self._position_rad[joint], self._velocity_rad_s[joint] = 0.0, 0.0  # counting from here
            return self._reply(joint)
        if request == Request.DISABLE:
            return self._reply(joint)
        return None  # BRAKE_RELEASE, BRAKE_ENGAGE: the other half of a motor-mode frame, answered there

    def feedback(self, joint: int, motor_count: int, link_count: int, flags: int, counter: int) -> OutFrame:
        raise NotImplementedError("an MIT joint answers with its actuator's reply and its encoder's TPDO: feedback_rows")

    def feedback_rows(self, rows, count: int, counter: int) -> list[OutFrame]:
        out = []
        positions, velocities, period_s = self._position_rad, self._velocity_rad_s, self.period_s
        for joint, motor, link, flags in rows[:count, :4].tolist():
            position_rad = signed32(motor) * self._rad_per_count[joint]
            velocities[joint] = (position_rad - positions[joint]) / period_s
            positions[joint] = position_rad
            if not flags & _FAULT:
                out.append(self._reply(joint))
            encoder = self.encoders[joint]
            if encoder.nmt_state == NMT_OPERATIONAL:
                encoder.count = link
                out.append((encoder.tpdo1_id, encoder.position_value.to_bytes(4, "little")))
        return out

    def status(self, joint: int, state: int, fault_code: int, flags: int, uptime_ms: int, counter: int) -> OutFrame:
        encoder = self.encoders[joint]
        return 0x700 + encoder.node_id, bytes((encoder.nmt_state,))

    def force(self, fx_n: float, fy_n: float, counter: int) -> OutFrame:
        if not self._sensor_nmt.operational:
            return None  # a CANopen node sends no PDO before the host starts it
        return 0x180 + self._sensor_node, encode_force(fx_n, fy_n)
