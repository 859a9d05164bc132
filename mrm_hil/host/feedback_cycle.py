"""The host's steady-state measurement step, compiled (numba).

A running session's cycle normally reads one fresh FEEDBACK frame of every joint (and the force
sensor's FT_FEEDBACK), all plausible: this kernel decodes them, unwraps the encoders
(JointTracker), runs the supervisor's per-sample checks (encoder step, torsion, torque
consistency) and the velocity filters, with the same rules in the same arithmetic as the Python
path in runtime.Session._process. It works in two passes: the first computes everything and
checks it; only when the whole cycle is ordinary does the second write the JointState. Anything
else (a STATUS or CONTROL_ACK frame, a bad CRC, a stale, lost or duplicated answer, an
implausible sample, a fault flag, a limit, a mismatch above its limit) returns FALL_BACK with
nothing changed, and the Python path handles the cycle as it always did. Tests run sessions both
ways and compare the logs record for record.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mrm_hil.compiled_crc import CRC_TABLE, crc, crc_registers
from mrm_hil.host.joint_state import FLOAT_ROW, INT_ROW, NO_INT
from mrm_hil.host.supervisor import MISMATCH_FILTER_GAIN
from mrm_hil.drivers.mrmcan import codec

DONE, FALL_BACK = 0, 1
FRAME_ROWS = 64  # more frames than this in one cycle: the Python path
_FEEDBACK_BASE = codec.FEEDBACK_BASE_ID
_NODE_MASK = 0x7F
_ID_BASE_MASK = 0x780
_F_BRAKE = int(codec.StatusFlag.BRAKE_ENGAGED)
_F_FAULT = int(codec.StatusFlag.FAULT)
# running or holding (the only states this step serves): enabled and homed, no brake, fault or timeout
RUN_FLAGS_MASK = int(codec.StatusFlag.ENABLED | codec.StatusFlag.BRAKE_ENGAGED | codec.StatusFlag.FAULT
                      | codec.StatusFlag.HOMED | codec.StatusFlag.COMMAND_TIMEOUT)
RUN_FLAGS = int(codec.StatusFlag.ENABLED | codec.StatusFlag.HOMED)
_RESERVED = codec.STATUS_RESERVED_MASK
_FORCE_STEP = codec.FORCE_STEP_N
_MASK24 = (1 << 24) - 1
_MASK20 = (1 << 20) - 1
_TWO_PI = 2.0 * math.pi
_PI = math.pi

# JointState rows
_FULL, _TURNS, _HOMED = INT_ROW["motor_full"], INT_ROW["link_turns"], INT_ROW["tracker_homed"]
_LOST, _IMPLAUSIBLE, _MISMATCHES = INT_ROW["consecutive_lost"], INT_ROW["consecutive_implausible"], INT_ROW["consecutive_mismatch"]
_OK_K, _SEEN, _SAMPLE_T, _VEL_T = INT_ROW["last_ok_k"], INT_ROW["feedback_seen"], INT_ROW["sample_t_ns"], INT_ROW["vel_t_ns"]
_FLAGS, _FRESH_HOME = INT_ROW["status_flags"], INT_ROW["fresh_home"]
_LINK_LAST, _MISMATCH = FLOAT_ROW["link_last_rad"], FLOAT_ROW["filtered_mismatch_nm"]
_THETA, _Q = FLOAT_ROW["theta_m_rad"], FLOAT_ROW["q_rad"]
_VEL_LAST_Q, _VEL_LAST_M = FLOAT_ROW["vel_last_q_rad"], FLOAT_ROW["vel_last_m_rad"]
_QX, _QV, _MX, _MV = FLOAT_ROW["q_vel_x_prev"], FLOAT_ROW["q_vel_v"], FLOAT_ROW["m_vel_x_prev"], FLOAT_ROW["m_vel_v"]
_U = FLOAT_ROW["u_acting_nm"]

# rows of the per-joint constants (FeedbackConstants)
C_I_ROWS = ("link_counts_per_rev", "link_zero_count", "crc_register")
C_F_ROWS = ("motor_rad_per_count", "link_rad_per_count", "gear_ratio", "step_rate_rad_s", "step_quantization_rad",
            "max_torsion_rad", "low_stiffness_nm_per_rad", "position_min_rad", "position_max_rad", "speed_limit_rad_s")
_CPR, _ZERO, _REGISTER = range(3)
_MRAD, _LRAD, _GEAR, _RATE, _QUANT, _MAX_TORSION, _LOW_K, _POS_MIN, _POS_MAX, _SPEED = range(10)
# scalars (FeedbackConstants.scalars)
S_ROWS = ("dt_s", "q_vel_b", "q_vel_gain", "m_vel_b", "m_vel_gain", "mismatch_limit_nm")
_DT, _QB, _QG, _MB, _MG, _MISMATCH_LIMIT = range(6)
# glob: the session-wide values of the step (int64)
G_FRESH_T, G_BLACKOUT, G_SENSOR_FRESH = range(3)


class FeedbackConstants:
    """What the step needs of the profile and the filters, as arrays (built once a session)."""

    def __init__(self, profile, q_vel, m_vel, supervisor, dt_s: float):
        joints = profile.joints
        n = len(joints)
        self.ints = np.zeros((len(C_I_ROWS), n), np.int64)
        self.floats = np.zeros((len(C_F_ROWS), n), np.float64)
        registers = crc_registers(_FEEDBACK_BASE, [j.node_id for j in joints])
        for i, j in enumerate(joints):
            rate, quantization = supervisor.step_bounds[i]
            self.ints[:, i] = (1 << j.link_encoder_bits, j.link_encoder_zero_count, registers[i])
            self.floats[:, i] = (_TWO_PI / j.motor_encoder_counts_per_rev, _TWO_PI / (1 << j.link_encoder_bits),
                                 j.gear_ratio, rate, quantization, supervisor.max_torsion_rad[i],
                                 supervisor.low_stiffness[i], j.position_min_rad, j.position_max_rad,
                                 j.speed_limit_rad_s)
        self.scalars = np.array([dt_s, q_vel.b, q_vel.gain, m_vel.b, m_vel.gain,
                                 profile.safety.torque_mismatch_limit_nm], np.float64)
        # FEEDBACK id -> joint index (-1: not a joint of this profile); the force sensor's id, or -1
        self.joint_of_id = np.full(0x800, -1, np.int64)
        for i, j in enumerate(joints):
            self.joint_of_id[_FEEDBACK_BASE + j.node_id] = i
        fs = profile.emulator.force_sensor
        sensor_id = codec.FT_FEEDBACK_BASE_ID + fs.node_id if fs.present else -1
        self.sensor = np.array([sensor_id, crc_registers(codec.FT_FEEDBACK_BASE_ID, [fs.node_id])[0] if fs.present else 0], np.int64)
        self.crc_table = CRC_TABLE


@njit(cache=True)
def steady_feedback(frames, count, k, prev_k, cmd_counter, t_cmd_ns, period_ns, ints, floats, glob, sensor_out,
                    c_i, c_f, scalars, joint_of_id, sensor, table):
    """frames[r] = (id, 56-bit payload, CRC, arrival ns), r < count, of a running or holding
    session's cycle k (prev_k: the cycle before it; cmd_counter and t_cmd_ns: the command the
    answers must echo and follow). Returns DONE (the JointState written, glob and sensor_out
    set) or FALL_BACK (nothing written)."""
    n = ints.shape[1]
    row_of = np.full(n, -1, np.int64)
    sensor_fresh = False
    fx = 0.0
    fy = 0.0
    for r in range(count):
        aid = frames[r, 0]
        payload = frames[r, 1]
        if aid < 0 or aid >= joint_of_id.shape[0]:
            return FALL_BACK
        i = joint_of_id[aid]
        if i >= 0:
            if crc(c_i[_REGISTER, i], payload, table) != frames[r, 2]:
                return FALL_BACK
            if (payload >> 48) & _RESERVED:
                return FALL_BACK
            if ((payload >> 44) & 0xF) != cmd_counter or row_of[i] >= 0 or frames[r, 3] < t_cmd_ns:
                return FALL_BACK  # stale, reordered or duplicated: counted by the Python path
            row_of[i] = r
        elif aid == sensor[0]:
            if crc(sensor[1], payload, table) != frames[r, 2]:
                return FALL_BACK
            if ((payload >> 48) & 0xF) == cmd_counter and frames[r, 3] >= t_cmd_ns:
                raw_x = payload & 0xFFFF
                raw_y = (payload >> 16) & 0xFFFF
                fx = (raw_x - 0x10000 if raw_x >> 15 else raw_x) * _FORCE_STEP
                fy = (raw_y - 0x10000 if raw_y >> 15 else raw_y) * _FORCE_STEP
                sensor_fresh = True
        else:
            return FALL_BACK  # STATUS, CONTROL_ACK, other nodes, unknown ids
    # pass 1: every joint's new values, checked
    full = np.empty(n, np.int64)
    turns = np.empty(n, np.int64)
    single = np.empty(n, np.float64)
    theta = np.empty(n, np.float64)
    q = np.empty(n, np.float64)
    mismatch = np.empty(n, np.float64)
    consistency = np.zeros(n, np.bool_)
    qx = np.empty(n, np.float64)
    qv = np.empty(n, np.float64)
    mx = np.empty(n, np.float64)
    mv = np.empty(n, np.float64)
    dt_s = scalars[_DT]
    qb = scalars[_QB]
    qg = scalars[_QG]
    mb = scalars[_MB]
    mg = scalars[_MG]
    fresh_t = NO_INT
    for i in range(n):
        r = row_of[i]
        if r < 0 or not ints[_HOMED, i] or not ints[_SEEN, i] or ints[_FRESH_HOME, i]:
            return FALL_BACK
        payload = frames[r, 1]
        arrival = frames[r, 3]
        flags = (payload >> 48) & 0xFF
        if flags & RUN_FLAGS_MASK != RUN_FLAGS:
            return FALL_BACK  # not enabled, not homed, braked, faulted, timed out: the Python path stops
        # JointTracker.peek
        delta = ((payload & _MASK24) - ints[_FULL, i]) % (1 << 24)
        if delta >= 1 << 23:
            delta -= 1 << 24
        full[i] = ints[_FULL, i] + delta
        counts = (((payload >> 24) & _MASK20) - c_i[_ZERO, i]) % c_i[_CPR, i]
        s = (counts + 0.5) * c_f[_LRAD, i]
        if s > _PI:
            s -= _TWO_PI
        single[i] = s
        t = ints[_TURNS, i]
        last = floats[_LINK_LAST, i]
        if last == last:
            step = s - last
            t += -1 if step > _PI else (1 if step < -_PI else 0)
        turns[i] = t
        theta[i] = (full[i] + 0.5) * c_f[_MRAD, i]
        q[i] = s + _TWO_PI * t
        # Supervisor.encoder_step
        gear = c_f[_GEAR, i]
        elapsed_s = (k - ints[_OK_K, i]) * dt_s
        if ints[_SAMPLE_T, i] != NO_INT:
            elapsed_s = max(elapsed_s, (arrival - ints[_SAMPLE_T, i]) * 1e-9)
        allowed = c_f[_RATE, i] * elapsed_s + c_f[_QUANT, i]
        if abs(q[i] - floats[_Q, i]) > allowed or abs((theta[i] - floats[_THETA, i]) / gear) > allowed:
            return FALL_BACK
        # Supervisor.torsion and .torque_consistency
        torsion = theta[i] / gear - q[i]
        if abs(torsion) > c_f[_MAX_TORSION, i]:
            return FALL_BACK
        m = floats[_MISMATCH, i]
        if not flags & _F_BRAKE and ints[_OK_K, i] == k - 1 and prev_k == k - 1:
            m += MISMATCH_FILTER_GAIN * ((c_f[_LOW_K, i] * torsion - gear * floats[_U, i]) - m)
            if abs(m) > scalars[_MISMATCH_LIMIT]:
                return FALL_BACK
            consistency[i] = True
        mismatch[i] = m
        # Session._update_velocities: the filters over the time since the joint's last sample
        xq = q[i]
        xm = theta[i] / gear
        a_qx = floats[_QX, i]
        a_qv = floats[_QV, i]
        a_mx = floats[_MX, i]
        a_mv = floats[_MV, i]
        if arrival != ints[_VEL_T, i]:
            pq = floats[_VEL_LAST_Q, i]
            pm = floats[_VEL_LAST_M, i]
            if pq == pq and ints[_VEL_T, i] != NO_INT:
                gap = max(1, round((arrival - ints[_VEL_T, i]) / period_ns))
                for j in range(1, min(gap, 1000)):
                    a = j / gap
                    a_qx, a_qv = _differentiate(a_qx, a_qv, pq + (xq - pq) * a, qb, qg)
                    a_mx, a_mv = _differentiate(a_mx, a_mv, pm + (xm - pm) * a, mb, mg)
            a_qx, a_qv = _differentiate(a_qx, a_qv, xq, qb, qg)
            a_mx, a_mv = _differentiate(a_mx, a_mv, xm, mb, mg)
        qx[i] = a_qx
        qv[i] = a_qv
        mx[i] = a_mx
        mv[i] = a_mv
        # Supervisor.limits
        if not c_f[_POS_MIN, i] <= q[i] <= c_f[_POS_MAX, i] or abs(a_qv) > c_f[_SPEED, i]:
            return FALL_BACK
        if fresh_t == NO_INT or arrival < fresh_t:
            fresh_t = arrival
    # pass 2: the cycle is ordinary; write it
    for i in range(n):
        r = row_of[i]
        arrival = frames[r, 3]
        ints[_FULL, i] = full[i]
        ints[_TURNS, i] = turns[i]
        floats[_LINK_LAST, i] = single[i]
        floats[_THETA, i] = theta[i]
        floats[_Q, i] = q[i]
        ints[_FLAGS, i] = (frames[r, 1] >> 48) & 0xFF
        ints[_OK_K, i] = k
        ints[_IMPLAUSIBLE, i] = 0
        if consistency[i]:
            floats[_MISMATCH, i] = mismatch[i]
            ints[_MISMATCHES, i] = 0
        ints[_SAMPLE_T, i] = arrival
        ints[_LOST, i] = 0
        if arrival != ints[_VEL_T, i]:
            floats[_QX, i] = qx[i]
            floats[_QV, i] = qv[i]
            floats[_MX, i] = mx[i]
            floats[_MV, i] = mv[i]
            ints[_VEL_T, i] = arrival
            floats[_VEL_LAST_Q, i] = q[i]
            floats[_VEL_LAST_M, i] = theta[i] / c_f[_GEAR, i]
    glob[G_BLACKOUT] = fresh_t - glob[G_FRESH_T] if glob[G_FRESH_T] != NO_INT else 0
    glob[G_FRESH_T] = fresh_t
    glob[G_SENSOR_FRESH] = 1 if sensor_fresh else 0
    sensor_out[0] = fx
    sensor_out[1] = fy
    return DONE


@njit(cache=True)
def _differentiate(x_prev, v, x, b, gain):
    """DifferentiatorVector.update_channel on one channel's (previous sample, velocity)."""
    if x_prev != x_prev:
        return x, v
    return x, b * v + gain * (x - x_prev)
