"""Bus schedule of the mrmcan protocol and its worst-case bus load.

One control cycle carries one TORQUE_CMD per group of 4 joints, one FEEDBACK per joint and,
with a force sensor, one FT_FEEDBACK. STATUS (every 100 ms per module) and HOST_HEARTBEAT
(every 100 ms) run on their own clocks and are averaged over the cycles. CONTROL and
CONTROL_ACK are sent on demand (setup, homing, fault reset), not in the control loop, so they
are not part of the cycle.

The bit arithmetic is every protocol's (mrm_hil/protocol/schedule.py).
"""

from __future__ import annotations

from collections.abc import Sequence

from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.schedule import BusLoad, BusLoadRow, Direction, FrameSpec, busload_of_frames, frame_bits, worst_case_bits

from . import codec

# Bus-load limits (docs/TARGETS.md; keep the worst case at or below 70 %): the runtime warns above the first and refuses a
# profile above the second.
WARN_LOAD_FRACTION = 0.70
MAX_LOAD_FRACTION = 1.00

STATUS_RATE_HZ = 10.0  # every 100 ms per module
HOST_HEARTBEAT_RATE_HZ = 10.0

__all__ = ["BusLoad", "BusLoadRow", "Direction", "FrameSpec", "busload", "cycle_frames", "frame_bits", "worst_case_bits"]


def cycle_frames(n_joints: int, force_sensor: bool, node_ids: Sequence[int] | None = None) -> list[FrameSpec]:
    """Every frame the protocol puts on the bus in steady state for joints on `node_ids` (default
    nodes 1..n_joints), and the force-sensor node codec.FT_SENSOR_NODE when `force_sensor`. The
    TORQUE_CMD groups are those the node ids fall in: nodes 1 and 5 need two command frames."""
    max_joints = codec.FT_SENSOR_NODE - 1 if force_sensor else codec.MAX_NODE
    is_int = isinstance(n_joints, int) and not isinstance(n_joints, bool)
    if not is_int or not 1 <= n_joints <= max_joints:
        raise ProtocolError(
            f"n_joints must be 1..{max_joints}"
            f"{' (the force sensor is node 0x20)' if force_sensor else ''}, got {n_joints!r}"
        )
    nodes = list(range(1, n_joints + 1)) if node_ids is None else sorted(node_ids)
    if len(nodes) != n_joints or len(set(nodes)) != n_joints or not all(codec.MIN_NODE <= n <= max_joints for n in nodes):
        raise ProtocolError(f"node_ids must be {n_joints} distinct ids in 1..{max_joints}, got {list(nodes)!r}")
    length = codec.FRAME_LENGTH
    groups = sorted({(node - codec.MIN_NODE) // codec.JOINTS_PER_GROUP for node in nodes})
    frames = [
        FrameSpec(f"TORQUE_CMD_G{group}", codec.TORQUE_CMD_BASE_ID + group, length,
                  Direction.HOST_TO_MODULE, frames_per_cycle=1)
        for group in groups
    ]
    frames += [
        FrameSpec(f"FEEDBACK_{node}", codec.FEEDBACK_BASE_ID + node, length,
                  Direction.MODULE_TO_HOST, frames_per_cycle=1)
        for node in nodes
    ]
    if force_sensor:
        frames.append(
            FrameSpec("FT_FEEDBACK", codec.FT_FEEDBACK_BASE_ID + codec.FT_SENSOR_NODE, length,
                      Direction.MODULE_TO_HOST, frames_per_cycle=1)
        )
    frames += [
        FrameSpec(f"STATUS_{node}", codec.STATUS_BASE_ID + node, length,
                  Direction.MODULE_TO_HOST, rate_hz=STATUS_RATE_HZ)
        for node in nodes
    ]
    frames.append(
        FrameSpec("HOST_HEARTBEAT", codec.HOST_HEARTBEAT_ID, length,
                  Direction.HOST_TO_MODULE, rate_hz=HOST_HEARTBEAT_RATE_HZ)
    )
    return frames


def busload(n_joints: int, force_sensor: bool, rate_hz: float, bitrate: float,
            node_ids: Sequence[int] | None = None) -> BusLoad:
    """Worst-case bus load of the schedule at control rate `rate_hz` and `bitrate` bit/s."""
    return busload_of_frames(cycle_frames(n_joints, force_sensor, node_ids), rate_hz, bitrate)
