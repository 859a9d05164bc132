"""An emulated MIT actuator: frames in, frames out, no I/O of its own (the emulator or a test carries
them), with the behaviour of the Mini Cheetah actuator's firmware.

It answers every frame addressed to it (a command and each special frame) with one reply on the
host's id: its output position (from its zero), velocity and the torque it applies. In motor mode
it applies tau = kp (p_des - p) + kd (v_des - v) + t_ff, clamped to its torque range; outside motor
mode (at power-on, after "exit motor mode") none. "Set zero" makes the present position 0. The
state of the output shaft comes from the caller (`set_state`); the torque it applies is
`applied_torque_nm()`.
"""

from __future__ import annotations

from mrm_hil.errors import ProtocolError

from . import codec
from .codec import MitRanges


class EmulatedActuator:
    def __init__(self, motor_id: int, reply_id: int, ranges: MitRanges = MitRanges()):
        self.motor_id = motor_id
        self.reply_id = reply_id
        self.ranges = ranges
        self.motor_mode = False
        self.command = codec.Command(motor_id, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.zero_rad = 0.0  # the output angle "set zero" made 0
        self.angle_rad = self.velocity_rad_s = 0.0  # the output shaft, as the caller measured it
        self.rejected_frames = 0

    def set_state(self, angle_rad: float, velocity_rad_s: float) -> None:
        self.angle_rad, self.velocity_rad_s = float(angle_rad), float(velocity_rad_s)

    @property
    def position_rad(self) -> float:
        """The position the actuator reports: its output angle from its zero."""
        return self.angle_rad - self.zero_rad

    def applied_torque_nm(self) -> float:
        if not self.motor_mode:
            return 0.0
        c = self.command
        tau = (c.kp_nm_per_rad * (c.position_rad - self.position_rad) + c.kd_nm_s_per_rad * (c.velocity_rad_s - self.velocity_rad_s)
               + c.torque_nm)
        return min(self.ranges.torque_max_nm, max(self.ranges.torque_min_nm, tau))

    def handle(self, can_id: int, data: bytes, now_ns: int) -> list[tuple[int, bytes]]:
        """The reply a frame to this actuator gets (none for another's, or one it cannot read)."""
        if can_id != self.motor_id:
            return []
        data = bytes(data)
        if data == codec.ENTER_MOTOR_MODE:
            self.motor_mode = True
        elif data == codec.EXIT_MOTOR_MODE:
            self.motor_mode = False
        elif data == codec.SET_ZERO:
            self.zero_rad = self.angle_rad
        else:
            try:
                self.command = codec.decode_command(self.motor_id, self.ranges, data)
            except ProtocolError:
                self.rejected_frames += 1
                return []
        return [self.reply()]

    def reply(self) -> tuple[int, bytes]:
        frame, _ = codec.encode_reply(self.motor_id, self.ranges, self.position_rad, self.velocity_rad_s,
                                      self.applied_torque_nm())
        return self.reply_id, frame
