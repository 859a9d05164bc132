"""mrmcan's module side, compiled (numba): the batch encoders and the torque-command decoder of
MrmcanModuleLink, for the emulator's steady path. Frames travel as (node, 56-bit payload, CRC
byte); the fields are packed by layout.py, as the codec packs them."""

from __future__ import annotations

from numba import njit

from .layout import (
    FORCE_STEP_N, crc, feedback_bits, ft_bits, ft_raw, status_bits, torque_counter, torque_slot,
)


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
        torque[i], on = torque_slot(payload, slot % 4)
        enable[i] = 1 if on else 0
        addressed[i] = 1
    return torque_counter(payload)


@njit(cache=True)
def feedback_rows(rows, count, counter, node_ids, registers, table, out):
    """FEEDBACK of rows[k] = (joint, motor count, link count, flags) into out[k] = (node, payload, CRC)."""
    for k in range(count):
        i = rows[k, 0]
        bits = feedback_bits(rows[k, 1], rows[k, 2], counter, rows[k, 3])
        out[k, 0] = node_ids[i]
        out[k, 1] = bits
        out[k, 2] = crc(registers[i], bits, table)


@njit(cache=True)
def status_rows(rows, count, node_ids, registers, table, out):
    """STATUS of rows[k] = (joint, state, fault code, flags, uptime ms, counter) into out[k]."""
    for k in range(count):
        i = rows[k, 0]
        bits = status_bits(rows[k, 1], rows[k, 2], rows[k, 3], rows[k, 4], rows[k, 5])
        out[k, 0] = node_ids[i]
        out[k, 1] = bits
        out[k, 2] = crc(registers[i], bits, table)


@njit(cache=True)
def ft_payload(fx, fy, counter, register, table):
    """FT_FEEDBACK's payload and CRC of a finite force (no moment, status 0)."""
    payload = ft_bits(ft_raw(fx, FORCE_STEP_N), ft_raw(fy, FORCE_STEP_N), 0, counter, 0)
    return payload, crc(register, payload, table)
