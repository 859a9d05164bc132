"""Bus schedule of CiA 402 drives in cyclic synchronous torque mode and its worst-case bus load.

A control cycle carries the host's SYNC, one RPDO per drive (controlword and target torque, 4
bytes) and, sampled on the SYNC, each drive's TPDO1 (position and load-side position, 8 bytes)
and TPDO2 (statusword, torque actual, velocity, 8 bytes), the latter every `status_every_syncs`-th
SYNC (transmission type n) to save bus time; with a force/torque sensor node, its TPDO (8 bytes).
Every node's heartbeat, and the host's, run at 10 Hz. SDO traffic is bring-up only.

Two drives at 1 kHz, 1 Mbit/s: 55 + 2 x (95 + 135 + 135) = 785 us a cycle (78.5 %, over the 70 %
the runtime warns at) with TPDO2 every SYNC; every 10th SYNC: about 542 us (54 %).
"""

from __future__ import annotations

from collections.abc import Sequence

from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.schedule import BusLoad, Direction, FrameSpec, busload_of_frames

MIN_NODE, MAX_NODE = 1, 0x7F
HEARTBEAT_HZ = 10.0
HOST_NODE = 0x7F  # the host's own node id, for its heartbeat (0x700 + node)


def cycle_frames(n_joints: int, force_sensor: bool, node_ids: Sequence[int] | None = None, rate_hz: float = 1000.0,
                 status_every_syncs: int = 1, sensor_node: int = 0x20) -> list[FrameSpec]:
    nodes = list(range(1, n_joints + 1)) if node_ids is None else sorted(node_ids)
    taken = nodes + ([sensor_node] if force_sensor else []) + [HOST_NODE]
    if len(nodes) != n_joints or len(set(taken)) != len(taken) or not all(MIN_NODE <= n <= MAX_NODE for n in taken):
        raise ProtocolError(f"CANopen node ids must be distinct in {MIN_NODE}..{MAX_NODE - 1} (the host is "
                            f"{HOST_NODE}), got joints {nodes}" + (f", sensor {sensor_node}" if force_sensor else ""))
    if not (isinstance(status_every_syncs, int) and 1 <= status_every_syncs <= 240):
        raise ProtocolError(f"status_every_syncs must be 1..240 (a TPDO's synchronous transmission type), got "
                            f"{status_every_syncs!r}")
    status = {"frames_per_cycle": 1} if status_every_syncs == 1 else {"rate_hz": rate_hz / status_every_syncs}
    frames = [FrameSpec("SYNC", 0x080, 0, Direction.HOST_TO_MODULE, frames_per_cycle=1)]
    for node in nodes:
        frames += [FrameSpec(f"RPDO1_{node}", 0x200 + node, 4, Direction.HOST_TO_MODULE, frames_per_cycle=1),
                   FrameSpec(f"TPDO1_{node}", 0x180 + node, 8, Direction.MODULE_TO_HOST, frames_per_cycle=1),
                   FrameSpec(f"TPDO2_{node}", 0x280 + node, 8, Direction.MODULE_TO_HOST, **status)]
    if force_sensor:
        frames.append(FrameSpec(f"TPDO1_{sensor_node}", 0x180 + sensor_node, 8, Direction.MODULE_TO_HOST,
                                frames_per_cycle=1))
    frames += [FrameSpec(f"HEARTBEAT_{node}", 0x700 + node, 1, Direction.MODULE_TO_HOST, rate_hz=HEARTBEAT_HZ)
               for node in nodes + ([sensor_node] if force_sensor else [])]
    frames.append(FrameSpec("HEARTBEAT_HOST", 0x700 + HOST_NODE, 1, Direction.HOST_TO_MODULE, rate_hz=HEARTBEAT_HZ))
    return frames


def busload(n_joints: int, force_sensor: bool, rate_hz: float, bitrate: float, node_ids: Sequence[int] | None = None,
            status_every_syncs: int = 1) -> BusLoad:
    """Worst-case bus load of the schedule at control rate `rate_hz` and `bitrate` bit/s."""
    return busload_of_frames(cycle_frames(n_joints, force_sensor, node_ids, rate_hz, status_every_syncs), rate_hz,
                             bitrate)
