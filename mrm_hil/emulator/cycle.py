"""The emulated modules' per-cycle work without faults, compiled (numba): answering a torque
command (its counter rules), the periodic STATUS frames, and the module side of a physics step
(command timeout, host heartbeat, speed limit, applied torques); and the force sensor's frame
(both paths). The same rules, in the same arithmetic, as the Python paths of EmulatedArm,
which handle everything else (control frames, faults); tests compare the two frame for frame.

Frames travel as (node, 56-bit payload, CRC byte): mrm_hil/compiled_crc.py. Module state is
ModuleArrays.ints / .floats (emulator/modules.py: its rows), the plant's state its arrays x and
aux (emulator/plant.py): few arguments, as each costs numba's dispatch ~0.1-0.2 us.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mrm_hil.compiled_crc import crc as _crc
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.emulator import plant
from mrm_hil.emulator.modules import NO_COUNTER, NO_TIME_NS, ROW

_DISABLED = int(codec.ModuleState.DISABLED)
_ENABLED = int(codec.ModuleState.ENABLED)
_FAULT = int(codec.ModuleState.FAULT)
_F_ENABLED = int(codec.StatusFlag.ENABLED)
_F_BRAKE = int(codec.StatusFlag.BRAKE_ENGAGED)
_F_FAULT = int(codec.StatusFlag.FAULT)
_F_HOMED = int(codec.StatusFlag.HOMED)
_F_TIMEOUT = int(codec.StatusFlag.COMMAND_TIMEOUT)
_F_LIMITED = int(codec.StatusFlag.TORQUE_LIMITED)
_TIMEOUT_CODE = int(codec.FaultCode.COMMAND_TIMEOUT)
_HOST_LOST_CODE = int(codec.FaultCode.HOST_LOST)
_OVERSPEED_CODE = int(codec.FaultCode.OVERSPEED)
_FOREIGN_CODE = int(codec.FaultCode.FOREIGN_COMMAND)
_TORQUE_STEP = codec.TORQUE_STEP_NM
_FORCE_STEP = codec.FORCE_STEP_N
_FT_MIN, _FT_MAX = codec.FT_RAW_MIN, codec.FT_RAW_MAX
_TWO_PI = 2 * math.pi
_MASK24 = (1 << 24) - 1

# rows of ModuleArrays.ints / .floats, and the plant's layout
_NODE, _TIMEOUT, _SILENCE_NS, _CPR, _LINK_BITS, _LINK_ZERO, _OFFSET = (ROW[k] for k in (
    "node_id", "timeout_ns", "silence_ns", "counts_per_rev", "link_bits", "link_zero", "counter_offset"))
_STATE, _BRAKE_CMD, _ENABLE, _LIMITED, _LAST_NS, _LAST_COUNTER, _HOMED, _FAULT_CODE = (ROW[k] for k in (
    "state", "brake_engaged_cmd", "enable_bit", "torque_limited", "last_cmd_ns", "last_cmd_counter", "homed",
    "fault_code"))
_TIMED_OUT, _REJECTED, _STATUS_COUNTER, _NEXT_STATUS, _KEY_STATE, _KEY_FAULT, _KEY_FLAGS = (ROW[k] for k in (
    "command_timeout", "rejected_commands", "status_counter", "next_status_ns", "status_key_state",
    "status_key_fault", "status_key_flags"))
_HB_TIMEOUT, _LAST_PAYLOAD, _ACCEPTED_NS, _LAST_HB = (ROW[k] for k in (
    "heartbeat_timeout_ns", "last_cmd_payload", "accepted_cmd_ns", "last_heartbeat_ns"))
_DAMPING, _LIMIT, _TORQUE = ROW["silence_damping"], ROW["limit_nm"], ROW["torque_nm"]
_SPEED_LIMIT = ROW["speed_limit_rad_s"]
_BRAKE_ACTUAL = plant._A_BACT


@njit(cache=True)
def _put_frame(out, k, node, payload, register, table):
    out[k, 0] = node
    out[k, 1] = payload
    out[k, 2] = _crc(register, payload, table)


@njit(cache=True)
def _fail(ints, floats, i, code):
    """Module.fail: FAULT with `code`, brake engaged, torque off."""
    ints[_STATE, i] = _FAULT
    ints[_FAULT_CODE, i] = code
    ints[_BRAKE_CMD, i] = 1
    ints[_ENABLE, i] = 0
    floats[_TORQUE, i] = 0.0


@njit(cache=True)
def _flags(ints, i, brake_actual):
    flags = _F_BRAKE if brake_actual > 0.5 else 0
    state = ints[_STATE, i]
    if state == _ENABLED:
        flags |= _F_ENABLED
    elif state == _FAULT:
        flags |= _F_FAULT
    if ints[_HOMED, i]:
        flags |= _F_HOMED
    if ints[_TIMED_OUT, i]:
        flags |= _F_TIMEOUT
    if ints[_LIMITED, i]:
        flags |= _F_LIMITED
    return flags


@njit(cache=True)
def answer_torque_command(payload, crc, register, group, now_ns, ints, floats, x, aux, fb_registers, table, out):
    """TORQUE_CMD (payload, CRC, its id's CRC register, its group) at now_ns: the modules' state
    changes and their FEEDBACK frames as out[k] = (node, payload, CRC); returns how many, or -1
    for a bad CRC (nothing changed: the Python path rejects and counts it)."""
    if _crc(register, payload, table) != crc:
        return -1
    n = ints.shape[1]
    counter = (payload >> 52) & 0xF
    count = 0
    for i in range(n):
        slot = ints[_NODE, i] - 1
        if slot // 4 != group:
            continue
        # counter rules (PROTOCOL.md, Counters; EmulatedArm._on_torque_command the same): newer
        # (codec.counter_is_newer), or anything after a command timeout's silence, is accepted
        last = ints[_LAST_COUNTER, i]
        since_ns = 0 if last == NO_COUNTER else now_ns - ints[_ACCEPTED_NS, i]
        if last == NO_COUNTER or since_ns > ints[_TIMEOUT, i] or 0 < (counter - last) % 16 < 8:
            ints[_LAST_COUNTER, i] = counter
            ints[_LAST_PAYLOAD, i] = payload
            ints[_LAST_NS, i] = now_ns
            ints[_ACCEPTED_NS, i] = now_ns
            if ints[_STATE, i] == _ENABLED:
                s = slot % 4
                raw = (payload >> (12 * s)) & 0xFFF
                if raw >> 11:
                    raw -= 1 << 12
                requested = raw * _TORQUE_STEP
                lim = floats[_LIMIT, i]
                ints[_LIMITED, i] = 1 if abs(requested) > lim else 0
                floats[_TORQUE, i] = max(-lim, min(lim, requested))
                ints[_ENABLE, i] = (payload >> (48 + s)) & 1
                ints[_TIMED_OUT, i] = 0
        elif ints[_STATE, i] == _ENABLED and (counter != last or payload != ints[_LAST_PAYLOAD, i]):
            _fail(ints, floats, i, _FOREIGN_CODE)  # not the host's: stale, or its counter with other data
        else:
            ints[_REJECTED, i] += 1  # an exact duplicate (a CAN retransmission), or not ENABLED
        motor = np.int64(math.floor(x[2 * n + i] * ints[_CPR, i] / _TWO_PI)) + ints[_OFFSET, i]
        modulus = np.int64(1) << ints[_LINK_BITS, i]
        link = (np.int64(math.floor(x[i] * modulus / _TWO_PI)) + ints[_LINK_ZERO, i]) % modulus
        if link < 0:
            link += modulus
        flags = _flags(ints, i, aux[i, _BRAKE_ACTUAL])
        bits = (motor & _MASK24) | (link << 24) | (counter << 44) | (flags << 48)
        _put_frame(out, count, ints[_NODE, i], bits, fb_registers[i], table)
        count += 1
    return count


@njit(cache=True)
def status_due(now_ns, period_ns, ints, aux, st_registers, table, out):
    """The STATUS frames due at now_ns (period_ns since the last, or state, fault code or flags
    changed) as out[k] = (node, payload, CRC); returns how many."""
    count = 0
    uptime = (now_ns // 1_000_000) & _MASK24
    for i in range(ints.shape[1]):
        flags = _flags(ints, i, aux[i, _BRAKE_ACTUAL])
        state = ints[_STATE, i]
        fault = ints[_FAULT_CODE, i]
        if (now_ns >= ints[_NEXT_STATUS, i] or ints[_KEY_STATE, i] != state or ints[_KEY_FAULT, i] != fault
                or ints[_KEY_FLAGS, i] != flags):
            ints[_KEY_STATE, i] = state
            ints[_KEY_FAULT, i] = fault
            ints[_KEY_FLAGS, i] = flags
            ints[_NEXT_STATUS, i] = now_ns + period_ns
            c = (ints[_STATUS_COUNTER, i] + 1) % 256
            ints[_STATUS_COUNTER, i] = c
            bits = state | (fault << 8) | (flags << 16) | (uptime << 24) | (c << 48)
            _put_frame(out, count, ints[_NODE, i], bits, st_registers[i], table)
            count += 1
    return count


@njit(cache=True)
def module_step(t_ns, ints, floats, x, tau_out, brake_out):
    """At t_ns, before a physics step: an ENABLED module's supervision (command timeout, host
    heartbeat, link speed: fault, brake, torque off), then each motor's applied torque and brake
    command for the step (EmulatedArm._advance_once)."""
    n = ints.shape[1]
    for i in range(n):
        if ints[_STATE, i] != _ENABLED:
            continue
        last = ints[_LAST_NS, i]
        heartbeat = ints[_LAST_HB, i]
        if last != NO_TIME_NS and t_ns - last > ints[_TIMEOUT, i]:
            _fail(ints, floats, i, _TIMEOUT_CODE)
            ints[_TIMED_OUT, i] = 1
        elif heartbeat == NO_TIME_NS or t_ns - heartbeat > ints[_HB_TIMEOUT, i]:
            _fail(ints, floats, i, _HOST_LOST_CODE)
        elif not abs(x[n + i]) <= floats[_SPEED_LIMIT, i]:  # NaN too
            _fail(ints, floats, i, _OVERSPEED_CODE)
    for i in range(n):
        tau = 0.0
        if ints[_STATE, i] == _ENABLED and ints[_ENABLE, i]:
            tau = floats[_TORQUE, i]
            last = ints[_LAST_NS, i]
            damping = floats[_DAMPING, i]
            if damping > 0.0 and last != NO_TIME_NS and t_ns - last > ints[_SILENCE_NS, i]:
                tau -= damping * x[3 * n + i]
                lim = floats[_LIMIT, i]
                tau = max(-lim, min(lim, tau))
        tau_out[i] = tau
        brake_out[i] = 1.0 if ints[_BRAKE_CMD, i] else 0.0


@njit(cache=True)
def ft_feedback(counter, t_s, f_h, history, ints, noise, bias, register, table):
    """The force sensor's FT_FEEDBACK payload and CRC for the TORQUE_CMD counter at t_s: the
    hand force of `delay` cycles ago (history: a ring of delay + 1 rows, ints[0] rows used,
    ints[1] the oldest), plus bias drift and noise (noise[ints[2]], a block the caller refills).
    bias = (drift N, angular rate rad/s, phase x, phase y, noise on). The only implementation
    (both paths of EmulatedArm): codec.ft_feedback_data's rounding and saturation."""
    depth = history.shape[0]
    used = ints[0]
    oldest = ints[1]
    if used < depth:
        history[(oldest + used) % depth, 0] = f_h[0]
        history[(oldest + used) % depth, 1] = f_h[1]
        ints[0] = used + 1
    else:
        history[oldest, 0] = f_h[0]
        history[oldest, 1] = f_h[1]
        oldest = (oldest + 1) % depth
        ints[1] = oldest
    fx = history[oldest, 0]
    fy = history[oldest, 1]
    wt = bias[1] * t_s
    nx = 0.0
    ny = 0.0
    if bias[4] > 0.0:
        nx = noise[ints[2], 0]
        ny = noise[ints[2], 1]
        ints[2] += 1
    fx += bias[0] * math.sin(wt + bias[2]) + nx
    fy += bias[0] * math.sin(wt + bias[3]) + ny
    if not (math.isfinite(fx) and math.isfinite(fy)):
        return -1, 0  # the caller raises
    # saturated before rounding (the same result; a huge force never leaves int64)
    raw_x = round(min(float(_FT_MAX), max(float(_FT_MIN), fx / _FORCE_STEP)))
    raw_y = round(min(float(_FT_MAX), max(float(_FT_MIN), fy / _FORCE_STEP)))
    payload = (raw_x & 0xFFFF) | ((raw_y & 0xFFFF) << 16) | ((counter & 0xF) << 48)
    return payload, _crc(register, payload, table)
