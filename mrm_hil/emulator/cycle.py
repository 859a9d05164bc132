"""The emulated modules' per-cycle work without faults, compiled (numba): taking a torque command
(its counter rules) and sampling the encoders for the answers, the periodic state reports, the
module side of a physics step (command timeout, host heartbeat, speed limit, applied torques), and
the force sensor's reading: the only implementation of the modules' rules for these, with and
without injected faults (emulator/faults.py sets the encoder faults' rows and masks the modules
that hear nothing). Requests (enable, home, ...) are EmulatedArm's Python. Frames are the
protocol's (its ModuleLink encodes these kernels' rows).

Module state is ModuleArrays.ints / .floats (emulator/modules.py: its rows), the plant's state its
arrays x and aux (emulator/plant.py): few arguments, as each costs numba's dispatch ~0.1-0.2 us.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mrm_hil.emulator import plant_kernels
from mrm_hil.emulator.modules import NO_COUNTER, NO_TIME_NS, ROW
from mrm_hil.protocol.types import DriveFault, DriveFlag, DriveState

_DISABLED = int(DriveState.DISABLED)
_ENABLED = int(DriveState.ENABLED)
_FAULT = int(DriveState.FAULT)
_F_ENABLED = int(DriveFlag.ENABLED)
_F_BRAKE = int(DriveFlag.BRAKE_ENGAGED)
_F_FAULT = int(DriveFlag.FAULT)
_F_HOMED = int(DriveFlag.HOMED)
_F_TIMEOUT = int(DriveFlag.COMMAND_TIMEOUT)
_F_LIMITED = int(DriveFlag.TORQUE_LIMITED)
_TIMEOUT_CODE = int(DriveFault.COMMAND_TIMEOUT)
_HOST_LOST_CODE = int(DriveFault.HOST_LOST)
_OVERSPEED_CODE = int(DriveFault.OVERSPEED)
_FOREIGN_CODE = int(DriveFault.FOREIGN_COMMAND)
_TWO_PI = 2 * math.pi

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
_JUMP, _STUCK, _STUCK_COUNT = ROW["link_jump_rad"], ROW["link_stuck"], ROW["link_stuck_count"]
_SPEED_LIMIT = ROW["speed_limit_rad_s"]
_BRAKE_ACTUAL = plant_kernels._A_BACT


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
def accept_setpoints(counter, modulus, key, now_ns, torque, enable, addressed, ints, floats, x, aux, rows):
    """A readable torque command at now_ns (its counter, the counter's modulus, the key an exact
    repetition repeats; per joint its torque, enable and whether it addresses the joint): the
    modules' state changes and their samples as rows[k] = (joint, motor count, link count,
    flags) for their answers; returns how many."""
    n = ints.shape[1]
    count = 0
    for i in range(n):
        if not addressed[i]:
            continue
        # counter rules: newer (within half the
        # counter's modulus ahead), or anything after a command timeout's silence, is accepted
        last = ints[_LAST_COUNTER, i]
        since_ns = 0 if last == NO_COUNTER else now_ns - ints[_ACCEPTED_NS, i]
        if last == NO_COUNTER or since_ns > ints[_TIMEOUT, i] or 0 < (counter - last) % modulus < modulus // 2:
            ints[_LAST_COUNTER, i] = counter
            ints[_LAST_PAYLOAD, i] = key
            ints[_LAST_NS, i] = now_ns
            ints[_ACCEPTED_NS, i] = now_ns
            if ints[_STATE, i] == _ENABLED:
                requested = torque[i]
                lim = floats[_LIMIT, i]
                ints[_LIMITED, i] = 1 if abs(requested) > lim else 0
                floats[_TORQUE, i] = max(-lim, min(lim, requested))
                ints[_ENABLE, i] = enable[i]
                ints[_TIMED_OUT, i] = 0
        elif ints[_STATE, i] == _ENABLED and (counter != last or key != ints[_LAST_PAYLOAD, i]):
            _fail(ints, floats, i, _FOREIGN_CODE)  # not the host's: stale, or its counter with other data
        else:
            ints[_REJECTED, i] += 1  # an exact duplicate (a CAN retransmission), or not ENABLED
        motor = (np.int64(math.floor(x[2 * n + i] * ints[_CPR, i] / _TWO_PI)) + ints[_OFFSET, i]) % (np.int64(1) << 32)
        modulus_link = np.int64(1) << ints[_LINK_BITS, i]
        q = x[i]
        jump = floats[_JUMP, i]
        if jump != 0.0:  # an injected encoder jump (emulator/faults.py)
            q = q + jump
        link = (np.int64(math.floor(q * modulus_link / _TWO_PI)) + ints[_LINK_ZERO, i]) % modulus_link
        if link < 0:
            link += modulus_link
        stuck = ints[_STUCK, i]
        if stuck == 2:  # an injected stuck encoder: frozen at this count from now on
            ints[_STUCK_COUNT, i] = link
            ints[_STUCK, i] = 1
        elif stuck == 1:
            link = ints[_STUCK_COUNT, i]
        if motor < 0:
            motor += np.int64(1) << 32
        rows[count, 0] = i
        rows[count, 1] = motor
        rows[count, 2] = link
        rows[count, 3] = _flags(ints, i, aux[i, _BRAKE_ACTUAL])
        count += 1
    return count


@njit(cache=True)
def status_due(now_ns, period_ns, modulus, ints, aux, silent, rows):
    """The state reports due at now_ns (period_ns since the last, or state, fault code or flags
    changed) as rows[k] = (joint, state, fault code, flags, uptime ms, counter); returns how many.
    A silent module (an injected fault) reports nothing and keeps its report state."""
    count = 0
    uptime = now_ns // 1_000_000
    for i in range(ints.shape[1]):
        if silent[i]:
            continue
        flags = _flags(ints, i, aux[i, _BRAKE_ACTUAL])
        state = ints[_STATE, i]
        fault = ints[_FAULT_CODE, i]
        if (now_ns >= ints[_NEXT_STATUS, i] or ints[_KEY_STATE, i] != state or ints[_KEY_FAULT, i] != fault
                or ints[_KEY_FLAGS, i] != flags):
            ints[_KEY_STATE, i] = state
            ints[_KEY_FAULT, i] = fault
            ints[_KEY_FLAGS, i] = flags
            ints[_NEXT_STATUS, i] = now_ns + period_ns
            c = (ints[_STATUS_COUNTER, i] + 1) % modulus
            ints[_STATUS_COUNTER, i] = c
            rows[count, 0] = i
            rows[count, 1] = state
            rows[count, 2] = fault
            rows[count, 3] = flags
            rows[count, 4] = uptime
            rows[count, 5] = c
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
        tau_out[i] = applied_torque(ints, floats, i, t_ns, x[3 * n + i])
        brake_out[i] = 1.0 if ints[_BRAKE_CMD, i] else 0.0


@njit(cache=True)
def applied_torque(ints, floats, i, t_ns, theta_m_d_rad_s):
    """The torque module i applies at t_ns: its command while ENABLED with its enable bit, less
    the silence damping of theta_m_d once the host has been silent for silence_ns (clamped)."""
    if ints[_STATE, i] != _ENABLED or not ints[_ENABLE, i]:
        return 0.0
    tau = floats[_TORQUE, i]
    last = ints[_LAST_NS, i]
    damping = floats[_DAMPING, i]
    if damping > 0.0 and last != NO_TIME_NS and t_ns - last > ints[_SILENCE_NS, i]:
        tau -= damping * theta_m_d_rad_s
        lim = floats[_LIMIT, i]
        tau = max(-lim, min(lim, tau))
    return tau


@njit(cache=True)
def sensor_force(t_s, f_h, history, ints, noise, bias):
    """The force sensor's reading at t_s: (finite, fx, fy), the hand force of `delay` cycles ago
    (history: a ring of delay + 1 rows, ints[0] rows used, ints[1] the oldest), plus bias drift and
    noise (noise[ints[2]], a block the caller refills). bias = (drift N, angular rate rad/s,
    phase x, phase y, noise on). The only implementation (both paths of EmulatedArm)."""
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
    return math.isfinite(fx) and math.isfinite(fy), fx, fy
