"""The force/torque sensor as a CANopen node, the same on every CANopen bus of the drivers: its
TPDO1 (0x180 + node) on each SYNC carries fx and fy at the hand, signed 16 bits little-endian in
0.01 N (bytes 0-1, 2-3; 4-7 zero), as a sensor's CANopen interface maps them."""

from __future__ import annotations

TPDO1_BASE = 0x180
FORCE_STEP_N = 0.01
LENGTH = 8


def encode_force(fx_n: float, fy_n: float) -> bytes:
    """The sensor's TPDO1 data (each force clamped to what 16 bits in 0.01 N hold)."""
    raw = [max(-32768, min(32767, round(f / FORCE_STEP_N))) for f in (fx_n, fy_n)]
    return b"".join(r.to_bytes(2, "little", signed=True) for r in raw) + bytes(4)


def decode_force(data: bytes) -> tuple[float, float]:
    """(fx, fy) in N of the sensor's TPDO1 data."""
    return (int.from_bytes(data[0:2], "little", signed=True) * FORCE_STEP_N,
            int.from_bytes(data[2:4], "little", signed=True) * FORCE_STEP_N)
