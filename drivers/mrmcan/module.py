"""The module side of mrmcan (mrm_hil.protocol.module.ModuleLink): what the emulated modules read
of TORQUE_CMD, CONTROL and HOST_HEARTBEAT, and their FEEDBACK, FT_FEEDBACK, CONTROL_ACK and STATUS.
The batch forms run compiled (module_compiled.py)."""

from __future__ import annotations

import math

import numpy as np

from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.host import OutFrame
from mrm_hil.protocol.module import DriveRequest, HostAlive, ModuleInput, ModuleLink, Setpoints

from . import codec, module_compiled
from .layout import CRC_TABLE, crc_registers
from .host import module_receive_ids


class MrmcanModuleLink(ModuleLink):
    command_counter_modulus = codec.TORQUE_CMD_COUNTER_MODULUS
    status_counter_modulus = codec.COUNTER8_MODULUS
    protocol_version = codec.PROTOCOL_VERSION

    def __init__(self, profile):
        super().__init__(profile)
        nodes = [j.node_id for j in profile.joints]
        self._nodes = np.array(nodes, np.int64)
        self._joint_of_node = {node: i for i, node in enumerate(nodes)}
        fs = profile.force_sensor
        self._sensor_node = fs.node_id
        self._fb_registers = crc_registers(codec.FEEDBACK_BASE_ID, nodes)
        self._st_registers = crc_registers(codec.STATUS_BASE_ID, nodes)
        self._ft_register = int(crc_registers(codec.FT_FEEDBACK_BASE_ID, [fs.node_id])[0])
        self._cmd_registers = {  # TORQUE_CMD id -> (group, CRC register after the id)
            codec.TORQUE_CMD_BASE_ID + g: (g, int(crc_registers(codec.TORQUE_CMD_BASE_ID, [g])[0]))
            for g in sorted({codec.command_slot(node)[0] for node in nodes})
        }
        self._out = np.zeros((max(1, len(nodes)), 3), np.int64)

    @property
    def receive_ids(self) -> list[int]:
        return module_receive_ids(self.profile)

    @property
    def heartbeat_ids(self) -> frozenset[int]:
        return frozenset((codec.HOST_HEARTBEAT_ID,))

    @property
    def command_ids(self) -> frozenset[int]:
        return frozenset(range(codec.TORQUE_CMD_BASE_ID, codec.TORQUE_CMD_BASE_ID + codec.MAX_GROUP + 1))

    def decode(self, arbitration_id: int, data: bytes) -> ModuleInput | None:
        frame = codec.decode(arbitration_id, data)  # ProtocolError: unreadable
        if isinstance(frame, codec.TorqueCommand):
            torques = {}
            for i, node in enumerate(self._nodes.tolist()):
                group, slot = codec.command_slot(node)
                if group == frame.group:
                    torques[i] = (frame.torques_nm[slot], bool(frame.enables[slot]))
            # payload: data bytes 0..6, what an exact duplicate repeats
            return Setpoints(frame.counter, int.from_bytes(data[:7], "little"), torques)
        if isinstance(frame, codec.Control):
            i = self._joint_of_node.get(frame.node)
            return None if i is None else DriveRequest(i, int(frame.command), frame.argument, frame.counter)
        if isinstance(frame, codec.HostHeartbeat):
            return HostAlive(frame.counter)
        return None

    def feedback(self, joint: int, motor_count: int, link_count: int, flags: int, counter: int) -> OutFrame:
        frame = codec.encode_feedback(int(self._nodes[joint]), motor_count, link_count, counter, flags)
        return frame.arbitration_id, frame.data

    def answer(self, joint: int, request: int, result: int, value: int, ticket: int) -> OutFrame:
        frame = codec.encode_control_ack(int(self._nodes[joint]), request, result, value, ticket)
        return frame.arbitration_id, frame.data

    def status(self, joint: int, state: int, fault_code: int, flags: int, uptime_ms: int, counter: int) -> OutFrame:
        frame = codec.encode_status(int(self._nodes[joint]), state, fault_code, flags, uptime_ms, counter)
        return frame.arbitration_id, frame.data

    def force(self, fx_n: float, fy_n: float, counter: int) -> OutFrame:
        if not (math.isfinite(fx_n) and math.isfinite(fy_n)):
            raise ProtocolError(f"FT_FEEDBACK: force not finite ({fx_n}, {fy_n} N)")
        payload, crc = module_compiled.ft_payload(fx_n, fy_n, counter, self._ft_register, CRC_TABLE)
        return codec.FT_FEEDBACK_BASE_ID + self._sensor_node, (payload | crc << 56).to_bytes(8, "little")

    # ------------------------------------------------------------ steady path
    def warm_up(self) -> None:
        n = len(self._nodes)
        scratch = np.zeros(n), np.zeros(n, np.int64), np.zeros(n, np.int64)
        module_compiled.decode_torque_command(0, 0, 0, 0, self._nodes, CRC_TABLE, *scratch)
        rows, out = np.zeros((n, 6), np.int64), self._out.copy()
        module_compiled.feedback_rows(rows, 0, 0, self._nodes, self._fb_registers, CRC_TABLE, out)
        module_compiled.status_rows(rows, 0, self._nodes, self._st_registers, CRC_TABLE, out)
        module_compiled.ft_payload(0.0, 0.0, 0, self._ft_register, CRC_TABLE)

    def setpoints_into(self, arbitration_id, data, torque_nm, enable, addressed):
        command = self._cmd_registers.get(arbitration_id)
        if command is None or len(data) != 8:
            return None
        payload = int.from_bytes(data[:7], "little")
        counter = module_compiled.decode_torque_command(payload, data[7], command[1], command[0], self._nodes,
                                                        CRC_TABLE, torque_nm, enable, addressed)
        return None if counter < 0 else (counter, payload)

    def feedback_rows(self, rows, count, counter):
        module_compiled.feedback_rows(rows, count, counter, self._nodes, self._fb_registers, CRC_TABLE, self._out)
        return _frames(codec.FEEDBACK_BASE_ID, self._out, count)

    def status_rows(self, rows, count):
        module_compiled.status_rows(rows, count, self._nodes, self._st_registers, CRC_TABLE, self._out)
        return _frames(codec.STATUS_BASE_ID, self._out, count)


def _frames(base_id: int, rows: np.ndarray, count: int) -> list[OutFrame]:
    """(id, data) of the compiled encoders' first `count` frames, rows (node, payload, CRC)."""
    return [(base_id + node, (payload | crc << 56).to_bytes(8, "little")) for node, payload, crc in rows[:count].tolist()]
