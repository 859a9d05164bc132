"""The force/torque sensor as a CANopen node, the same on every CANopen bus of the drivers: its
TPDO1 (0x180 + node) on each SYNC carries fx and fy at the hand, signed 16 bits little-endian in
0.01 N (bytes 0-1, 2-3; 4-7 zero), as a sensor's CANopen interface maps them. Like every CANopen
device it sends PDOs only in NMT operational: the host starts it (`start_frame`) with its first
bring-up, and the emulated sensor (`SensorNmt`) answers a SYNC only once started."""

from __future__ import annotations

import struct

TPDO1_BASE = 0x180
FORCE_STEP_N = 0.01
LENGTH = 8
_FORCE = struct.Struct("<hh4x")


def encode_force(fx_n: float, fy_n: float) -> bytes:
    """The sensor's TPDO1 data (each force clamped to what 16 bits in 0.01 N hold)."""
    return _FORCE.pack(max(-32768, min(32767, round(fx_n / FORCE_STEP_N))),
                       max(-32768, min(32767, round(fy_n / FORCE_STEP_N))))


def decode_force(data: bytes) -> tuple[float, float]:
    """(fx, fy) in N of the sensor's TPDO1 data."""
    return (int.from_bytes(data[0:2], "little", signed=True) * FORCE_STEP_N,
            int.from_bytes(data[2:4], "little", signed=True) * FORCE_STEP_N)


NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL = 0x01, 0x02, 0x80
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x81, 0x82


def start_frame(node_id: int) -> tuple[int, bytes]:
    """The NMT command that starts the sensor node (it then sends its TPDO on each SYNC)."""
    return 0x000, bytes((NMT_START, node_id))


class SensorNmt:
    """The emulated sensor's NMT state: operational after a start addressed to it (or to all),
    out of it after a stop, pre-operational or a reset."""

    def __init__(self, node_id: int):
        self.node_id = node_id
        self.operational = False

    def command(self, data: bytes) -> None:
        """An NMT frame (0x000): command, node id (0: all)."""
        if len(data) == 2 and data[1] in (0, self.node_id):
            if data[0] == NMT_START:
                self.operational = True
            elif data[0] in (NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
                self.operational = False
