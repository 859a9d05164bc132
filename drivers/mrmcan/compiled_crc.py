"""The mrmcan frame CRC (codec.py) for the compiled paths of both sides (host_compiled.py, module_compiled.py).

Frames travel there as their 56-bit payload (data bytes 0..6, little-endian) and their CRC byte
(byte 7), apart: a 64-bit word would not fit numba's int64 with the CRC's top bit set.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import codec

CRC_TABLE = np.array(codec._CRC_TABLE, dtype=np.int64)


def crc_registers(base_id: int, nodes) -> np.ndarray:
    """The CRC register after the id bytes of base_id + node, per node (codec's per-id start)."""
    return np.array([codec._crc_register_after_id(base_id + int(n)) for n in nodes], dtype=np.int64)


@njit(cache=True)
def crc(register, payload56, table):
    """The CRC byte of a payload, from the register after its id's bytes."""
    value = register
    for k in range(7):
        value = table[value ^ ((payload56 >> (8 * k)) & 0xFF)]
    return value ^ 0xFF
