"""mrmcan's host side compiled (numba): the decoder of an ordinary running cycle and the cycle's
TORQUE_CMD frames, the fast half of MrmcanHostLink.

The frames of a cycle travel as rows (id, 56-bit payload, CRC byte, arrival ns). An ordinary cycle
holds one readable, current FEEDBACK of every joint and perhaps the force sensor's FT_FEEDBACK;
its samples go into the host's array and the host's compiled measurement step takes them. Anything
else (STATUS, CONTROL_ACK, a bad CRC, a reserved bit, a stale, lost or duplicated answer, an
unknown id) returns FALL_BACK with nothing written, and MrmcanHostLink.absorb reads the cycle.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import codec
from .layout import crc, feedback_fields, ft_fields, torque_counter_bits, torque_raw, torque_slot_bits

DONE, FALL_BACK = 0, -1
FRAME_ROWS = 64  # more frames than this in one cycle: absorb
_RESERVED = codec.STATUS_RESERVED_MASK


@njit(cache=True)
def steady_decode(frames, count, cmd_counter, t_cmd_ns, joint_of_id, registers, sensor, table, samples, force):
    """frames[r] = (id, payload, CRC, arrival ns), r < count. Returns 1 (sensor fresh) or 0 with
    samples[i] = (motor count 24 bits, link count, flags, arrival) of every joint and force = (fx, fy)
    if fresh, or FALL_BACK with nothing written. sensor = (FT_FEEDBACK id or -1, its CRC register)."""
    n = samples.shape[0]
    row_of = np.full(n, -1, np.int64)
    sensor_fresh = 0
    fx = 0.0
    fy = 0.0
    for r in range(count):
        aid = frames[r, 0]
        payload = frames[r, 1]
        if aid < 0 or aid >= joint_of_id.shape[0]:
            return FALL_BACK
        i = joint_of_id[aid]
        if i >= 0:
            if crc(registers[i], payload, table) != frames[r, 2]:
                return FALL_BACK
            _, _, counter, flags = feedback_fields(payload)
            if flags & _RESERVED:
                return FALL_BACK
            if counter != cmd_counter or row_of[i] >= 0 or frames[r, 3] < t_cmd_ns:
                return FALL_BACK  # stale, reordered or duplicated: absorb counts it
            row_of[i] = r
        elif aid == sensor[0]:
            if crc(sensor[1], payload, table) != frames[r, 2]:
                return FALL_BACK
            sensor_fx, sensor_fy, _, counter, _ = ft_fields(payload)
            if counter == cmd_counter and frames[r, 3] >= t_cmd_ns:
                fx = sensor_fx
                fy = sensor_fy
                sensor_fresh = 1
        else:
            return FALL_BACK  # STATUS, CONTROL_ACK, other nodes, unknown ids
    for i in range(n):
        if row_of[i] < 0:
            return FALL_BACK
    for i in range(n):
        r = row_of[i]
        motor, link, _, flags = feedback_fields(frames[r, 1])
        samples[i, 0] = motor
        samples[i, 1] = link
        samples[i, 2] = flags
        samples[i, 3] = frames[r, 3]
    if sensor_fresh:
        force[0] = fx
        force[1] = fy
    return sensor_fresh




@njit(cache=True)
def command_payloads(torque, enable, group_index, slot, counter, registers, table, out):
    """Every TORQUE_CMD of one cycle: out[g] = (payload, CRC) of group g (group_index[i], slot[i]:
    where joint i's torque goes), torques rounded to the 0.0005 N·m step and clamped as
    codec.encode_torque_command does. Returns 0, or -1 for a torque that is not finite (nothing
    usable written: the codec's encoder then names it)."""
    for g in range(out.shape[0]):
        out[g, 0] = 0
    for i in range(torque.shape[0]):
        t = torque[i]
        if not math.isfinite(t):
            return -1
        raw, _ = torque_raw(t)
        out[group_index[i], 0] |= torque_slot_bits(raw, enable[i], slot[i])
    for g in range(out.shape[0]):
        out[g, 0] |= torque_counter_bits(counter)
        out[g, 1] = crc(registers[g], out[g, 0], table)
    return 0
