"""Bus schedule of MIT actuators with a CiA 406 link encoder per joint, and its worst-case bus load.

A control cycle carries one command per actuator (8 bytes) and its reply (6 bytes), and for the
link encoders the host's SYNC and each encoder's TPDO (its position, 4 bytes); with a force/torque
sensor node, its TPDO (8 bytes). The encoders' heartbeats (and the sensor's) and the host's run
at 10 Hz; the actuators have none.

Per joint 135 + 115 + 95 = 345 bits in the worst case, plus 55 for the SYNC: two joints at 1 kHz,
1 Mbit/s take 745 us a cycle (74.5 %, over the 70 % the runtime warns at).
"""

from __future__ import annotations

from collections.abc import Sequence

from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.schedule import BusLoad, Direction, FrameSpec, busload_of_frames

from .codec import COMMAND_LENGTH, MAX_ID, MIN_ID, REPLY_LENGTH

HEARTBEAT_HZ = 10.0
HOST_NODE = 0x7F  # the host's CANopen node id, for its heartbeat to the encoders


def cycle_frames(n_joints: int, force_sensor: bool, node_ids: Sequence[int] | None = None, reply_id: int = 0x7F0,
                 encoder_ids: Sequence[int] | None = None, sensor_node: int = 0x20) -> list[FrameSpec]:
    """Actuators on `node_ids` (default 1..n), their encoders on `encoder_ids` (default the
    actuator's id + 0x40)."""
    ids = list(range(1, n_joints + 1)) if node_ids is None else list(node_ids)
    encoders = [i + 0x40 for i in ids] if encoder_ids is None else list(encoder_ids)
    canopen_nodes = encoders + ([sensor_node] if force_sensor else []) + [HOST_NODE]
    if (len(ids) != n_joints or len(set(ids)) != n_joints or not all(MIN_ID <= i <= MAX_ID for i in ids)
            or len(encoders) != n_joints or len(set(canopen_nodes)) != len(canopen_nodes)
            or not all(1 <= n <= 0x7F for n in canopen_nodes)):
        raise ProtocolError(f"MIT: actuator ids {ids} must be distinct in {MIN_ID}..{MAX_ID}, the encoders' and the "
                            f"sensor's CANopen node ids {encoders} distinct in 1..126")
    canopen_ids = {base + node for node in canopen_nodes for base in (0x000, 0x080, 0x180, 0x580, 0x600, 0x700)}
    if reply_id in set(ids) | canopen_ids | {0x000, 0x080}:
        raise ProtocolError(f"MIT: reply id 0x{reply_id:03X} is an actuator's id or one of the CANopen nodes' (NMT, "
                            "SYNC, EMCY, PDO, SDO, heartbeat): the replies would read as their frames")
    frames = [FrameSpec("SYNC", 0x080, 0, Direction.HOST_TO_MODULE, frames_per_cycle=1)]
    for i, encoder in zip(ids, encoders):
        frames += [FrameSpec(f"MIT_COMMAND_{i}", i, COMMAND_LENGTH, Direction.HOST_TO_MODULE, frames_per_cycle=1),
                   FrameSpec(f"MIT_REPLY_{i}", reply_id, REPLY_LENGTH, Direction.MODULE_TO_HOST, frames_per_cycle=1),
                   FrameSpec(f"ENCODER_TPDO1_{encoder}", 0x180 + encoder, 4, Direction.MODULE_TO_HOST,
                             frames_per_cycle=1)]
    if force_sensor:
        frames.append(FrameSpec(f"TPDO1_{sensor_node}", 0x180 + sensor_node, 8, Direction.MODULE_TO_HOST,
                                frames_per_cycle=1))
    frames += [FrameSpec(f"HEARTBEAT_{node}", 0x700 + node, 1, Direction.MODULE_TO_HOST, rate_hz=HEARTBEAT_HZ)
               for node in canopen_nodes[:-1]]
    frames.append(FrameSpec("HEARTBEAT_HOST", 0x700 + HOST_NODE, 1, Direction.HOST_TO_MODULE, rate_hz=HEARTBEAT_HZ))
    return frames


def busload(n_joints: int, force_sensor: bool, rate_hz: float, bitrate: float, node_ids: Sequence[int] | None = None,
            reply_id: int = 0x7F0) -> BusLoad:
    """Worst-case bus load of the schedule at control rate `rate_hz` and `bitrate` bit/s."""
    return busload_of_frames(cycle_frames(n_joints, force_sensor, node_ids, reply_id), rate_hz, bitrate)
