"""mrmcan's frame layouts, once: the CRC and the packing and unpacking of the cyclic frames'
fields (TORQUE_CMD, FEEDBACK, FT_FEEDBACK, STATUS), compiled (numba).

The codec (codec.py: validation, dataclasses, the one-line errors) packs and unpacks through these
functions, and so do the compiled steady steps of both sides (host_compiled.py,
module_compiled.py): one implementation of each layout, which the codec's tests check against the
DBC as cantools reads it. Frames travel here as their 56-bit payload (data bytes 0..6,
little-endian) and their CRC byte (byte 7) apart: a 64-bit word would not fit numba's int64 with
the CRC's top bit set.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Signal widths and scales (docs: drivers/mrmcan/PROTOCOL.md)
TORQUE_BITS = 12
TORQUE_STEP_NM = 0.0005  # motor side; 0.05 N·m link side at gamma 100
TORQUE_RAW_LIMIT = 2047  # symmetric clamp: +-1.0235 N·m
MOTOR_COUNT_BITS = 24  # low 24 bits of the module's 32-bit motor counter; the host unwraps
LINK_COUNT_BITS = 20
UPTIME_BITS = 24
FORCE_STEP_N = 0.01
FT_TORQUE_STEP_NM = 0.001
FT_RAW_MIN = -(1 << 15)
FT_RAW_MAX = (1 << 15) - 1
STATUS_RESERVED_MASK = 0xC0  # FEEDBACK.status / STATUS.flags bits 6-7

_MASK24 = (1 << 24) - 1
_MASK20 = (1 << 20) - 1

# CRC-8/SAE-J1850: poly 0x1D, init 0xFF, xorout 0xFF, not reflected (check "123456789" -> 0x4B)
CRC_POLY = 0x1D
CRC_INIT = 0xFF
CRC_XOROUT = 0xFF


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        value = byte
        for _ in range(8):
            value = ((value << 1) ^ CRC_POLY) & 0xFF if value & 0x80 else (value << 1) & 0xFF
        table.append(value)
    return tuple(table)


CRC_TABLE_BYTES = _make_crc_table()
CRC_TABLE = np.array(CRC_TABLE_BYTES, dtype=np.int64)


def crc_register_after_id(arbitration_id: int) -> int:
    """CRC register after the two id bytes (id & 0xFF, id >> 8); the same for every frame of an
    id, so it is computed once per id instead of per frame."""
    value = CRC_INIT
    for byte in (arbitration_id & 0xFF, arbitration_id >> 8):
        value = CRC_TABLE_BYTES[value ^ byte]
    return value


def crc_registers(base_id: int, nodes) -> np.ndarray:
    """The CRC register after the id bytes of base_id + node, per node."""
    return np.array([crc_register_after_id(base_id + int(n)) for n in nodes], dtype=np.int64)


@njit(cache=True)
def crc(register, payload56, table):
    """The CRC byte of a payload, from the register after its id's bytes."""
    value = register
    for k in range(7):
        value = table[value ^ ((payload56 >> (8 * k)) & 0xFF)]
    return value ^ CRC_XOROUT


# ------------------------------------------------------------------------------ TORQUE_CMD
@njit(cache=True)
def torque_raw(torque_nm):
    """(raw, clamped) of a finite motor torque: rounded to the nearest step (half to even) and
    clamped to +-TORQUE_RAW_LIMIT. Saturated before rounding, the same raw, and a huge torque
    never leaves int64."""
    x = torque_nm / TORQUE_STEP_NM
    if x >= TORQUE_RAW_LIMIT + 0.5:
        return TORQUE_RAW_LIMIT, True
    if x <= -TORQUE_RAW_LIMIT - 0.5:
        return -TORQUE_RAW_LIMIT, True
    return round(x), False


@njit(cache=True)
def torque_slot_bits(raw, enable, slot):
    """A slot's torque (12 bits at 12*slot) and enable (bit 48 + slot) in TORQUE_CMD's payload."""
    bits = (raw & 0xFFF) << (TORQUE_BITS * slot)
    if enable:
        bits |= 1 << (48 + slot)
    return bits


@njit(cache=True)
def torque_counter_bits(counter):
    return (counter & 0xF) << 52


@njit(cache=True)
def torque_slot(bits, slot):
    """(torque N·m, enabled) of a slot of TORQUE_CMD's payload."""
    raw = (bits >> (TORQUE_BITS * slot)) & 0xFFF
    if raw >> 11:
        raw -= 1 << 12
    return raw * TORQUE_STEP_NM, (bits >> (48 + slot)) & 1 == 1


@njit(cache=True)
def torque_counter(bits):
    return (bits >> 52) & 0xF


# -------------------------------------------------------------------------------- FEEDBACK
@njit(cache=True)
def feedback_bits(motor_count, link_count, counter, flags):
    """FEEDBACK's payload: motor count (its low 24 bits), link count (20), counter (4), flags (8)."""
    return (motor_count & _MASK24) | (link_count << 24) | ((counter & 0xF) << 44) | (flags << 48)


@njit(cache=True)
def feedback_fields(bits):
    """(motor count 24 bits, link count, counter, flags) of FEEDBACK's payload."""
    return bits & _MASK24, (bits >> 24) & _MASK20, (bits >> 44) & 0xF, (bits >> 48) & 0xFF


# ----------------------------------------------------------------------------- FT_FEEDBACK
@njit(cache=True)
def ft_raw(value, step):
    """A finite force or torque in steps, saturated to the int16 range, then rounded."""
    return round(min(float(FT_RAW_MAX), max(float(FT_RAW_MIN), value / step)))


@njit(cache=True)
def ft_bits(fx_raw, fy_raw, mz_raw, counter, status):
    return ((fx_raw & 0xFFFF) | ((fy_raw & 0xFFFF) << 16) | ((mz_raw & 0xFFFF) << 32) | ((counter & 0xF) << 48)
            | (status << 52))


@njit(cache=True)
def _signed16(raw):
    return raw - 0x10000 if raw >> 15 else raw


@njit(cache=True)
def ft_fields(bits):
    """(fx N, fy N, mz N·m, counter, status) of FT_FEEDBACK's payload."""
    return (_signed16(bits & 0xFFFF) * FORCE_STEP_N, _signed16((bits >> 16) & 0xFFFF) * FORCE_STEP_N,
            _signed16((bits >> 32) & 0xFFFF) * FT_TORQUE_STEP_NM, (bits >> 48) & 0xF, (bits >> 52) & 0xF)


# ---------------------------------------------------------------------------------- STATUS
@njit(cache=True)
def status_bits(state, fault_code, flags, uptime_ms, counter):
    """STATUS's payload: state, fault code, flags (8 bits each), uptime (its low 24 bits), counter."""
    return state | (fault_code << 8) | (flags << 16) | ((uptime_ms & _MASK24) << 24) | ((counter & 0xFF) << 48)


@njit(cache=True)
def status_fields(bits):
    """(state, fault code, flags, uptime ms, counter) of STATUS's payload."""
    return bits & 0xFF, (bits >> 8) & 0xFF, (bits >> 16) & 0xFF, (bits >> 24) & _MASK24, (bits >> 48) & 0xFF
