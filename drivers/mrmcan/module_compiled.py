"""mrmcan's module side, compiled (numba): the batch encoders and the torque-command decoder of
MrmcanModuleLink, for the emulator's steady path. Frames travel as (node, 56-bit payload, CRC
byte): compiled_crc.py. The same layouts as codec.py (tests compare them frame for frame)."""

from __future__ import annotations

from numba import njit

from . import codec
from .compiled_crc import crc

_TORQUE_STEP = codec.TORQUE_STEP_NM
_FORCE_STEP = codec.FORCE_STEP_N
_FT_MIN, _FT_MAX = codec.FT_RAW_MIN, codec.FT_RAW_MAX
_MASK24 = (1 << 24) - 1


@njit(cache=True)
def decode_torque_command(payload, crc_byte, register, group, node_ids, table, torque, enable, addressed):
    """TORQUE_CMD of `group` (its payload, CRC byte and id's CRC register) into per-joint arrays;
    returns its counter, or -1 for a bad CRC (nothing written)."""
    if crc(register, payload, table) != crc_byte:
        return -1
    for i in range(node_ids.shape[0]):
        slot = node_ids[i] - 1
        if slot // 4 != group:
            addressed[i] = 0
            continue
        s = slot % 4
        raw = (payload >> (12 * s)) & 0xFFF
        if raw >> 11:
            raw -= 1 << 12
        torque[i] = raw * _TORQUE_STEP
        enable[i] = (payload >> (48 + s)) & 1
        addressed[i] = 1
    return (payload >> 52) & 0xF


@njit(cache=True)
def feedback_rows(rows, count, counter, node_ids, registers, table, out):
    """FEEDBACK of rows[k] = (joint, motor count, link count, flags) into out[k] = (node, payload, CRC)."""
    for k in range(count):
        i = rows[k, 0]
        bits = (rows[k, 1] & _MASK24) | (rows[k, 2] << 24) | ((counter & 0xF) << 44) | (rows[k, 3] << 48)
        out[k, 0] = node_ids[i]
        out[k, 1] = bits
        out[k, 2] = crc(registers[i], bits, table)


@njit(cache=True)
def status_rows(rows, count, node_ids, registers, table, out):
    """STATUS of rows[k] = (joint, state, fault code, flags, uptime ms, counter) into out[k]."""
    for k in range(count):
        i = rows[k, 0]
        bits = (rows[k, 1] | (rows[k, 2] << 8) | (rows[k, 3] << 16) | ((rows[k, 4] & _MASK24) << 24)
                | ((rows[k, 5] & 0xFF) << 48))
        out[k, 0] = node_ids[i]
        out[k, 1] = bits
        out[k, 2] = crc(registers[i], bits, table)


@njit(cache=True)
def ft_payload(fx, fy, counter, register, table):
    """FT_FEEDBACK's payload and CRC of a finite force (codec.ft_feedback_data's rounding and
    saturation: saturated before rounding, the same result, and a huge force never leaves int64)."""
    raw_x = round(min(float(_FT_MAX), max(float(_FT_MIN), fx / _FORCE_STEP)))
    raw_y = round(min(float(_FT_MAX), max(float(_FT_MIN), fy / _FORCE_STEP)))
    payload = (raw_x & 0xFFFF) | ((raw_y & 0xFFFF) << 16) | ((counter & 0xF) << 48)
    return payload, crc(register, payload, table)
