"""The host's steady-state measurement step, compiled (numba).

A running session's cycle normally brings one fresh sample of every joint (a protocol's compiled
decoder, HostLink.steady_decode, has put them into an array: motor count, link count, flags,
arrival), all plausible: this kernel unwraps the encoders, runs the supervisor's per-sample checks
(encoder step, torsion, torque consistency, limits) and the velocity filters, with the rules of
host/sample_rules.py, which the Python path (host/measuring.py) calls too. It works in two passes:
the first computes everything and checks it; only when the whole cycle is ordinary does the second
write the JointState. Anything else (a flag, an implausible sample, a limit, a mismatch above its
limit) returns FALL_BACK with nothing changed, and the Python path handles the cycle as it always
did. Tests run sessions both ways and compare the logs record for record.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mrm_hil.host.joint_state import FLOAT_ROW, INT_ROW, NO_INT
from mrm_hil.host import sample_rules as rules
from mrm_hil.protocol.types import RUN_FLAGS, RUN_FLAGS_MASK, DriveFlag

DONE, FALL_BACK = 0, 1
_F_BRAKE = int(DriveFlag.BRAKE_ENGAGED)
_TWO_PI = 2.0 * math.pi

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
C_I_ROWS = ("link_counts_per_rev", "link_zero_count", "motor_field_modulus")
C_F_ROWS = ("motor_rad_per_count", "link_rad_per_count", "gear_ratio", "step_rate_rad_s", "step_quantization_rad",
            "max_torsion_rad", "low_stiffness_nm_per_rad", "position_min_rad", "position_max_rad", "speed_limit_rad_s")
_CPR, _ZERO, _MOTOR_MODULUS = range(3)
_MRAD, _LRAD, _GEAR, _RATE, _QUANT, _MAX_TORSION, _LOW_K, _POS_MIN, _POS_MAX, _SPEED = range(10)
# scalars (FeedbackConstants.scalars)
S_ROWS = ("dt_s", "q_vel_b", "q_vel_gain", "m_vel_b", "m_vel_gain", "mismatch_limit_nm")
_DT, _QB, _QG, _MB, _MG, _MISMATCH_LIMIT = range(6)
# glob: the session-wide values of the step (int64)
G_FRESH_T, G_BLACKOUT = range(2)


class FeedbackConstants:
    """What the step needs of the profile and the filters, as arrays (built once a session)."""

    def __init__(self, profile, q_vel, m_vel, supervisor, dt_s: float, motor_count_bits: int):
        joints = profile.joints
        n = len(joints)
        self.ints = np.zeros((len(C_I_ROWS), n), np.int64)
        self.floats = np.zeros((len(C_F_ROWS), n), np.float64)
        for i, j in enumerate(joints):
            rate, quantization = supervisor.step_bounds[i]
            self.ints[:, i] = (1 << j.link_encoder_bits, j.link_encoder_zero_count, 1 << motor_count_bits)
            self.floats[:, i] = (_TWO_PI / j.motor_encoder_counts_per_rev, _TWO_PI / (1 << j.link_encoder_bits),
                                 j.gear_ratio, rate, quantization, supervisor.max_torsion_rad[i],
                                 supervisor.low_stiffness[i], j.position_min_rad, j.position_max_rad,
                                 j.speed_limit_rad_s)
        self.scalars = np.array([dt_s, q_vel.b, q_vel.gain, m_vel.b, m_vel.gain,
                                 profile.safety.torque_mismatch_limit_nm], np.float64)


@njit(cache=True)
def steady_measurement(samples, k, prev_k, period_ns, ints, floats, glob, c_i, c_f, scalars):
    """samples[i] = (motor count, link count, flags, arrival ns) of every joint, as a protocol's
    steady_decode wrote them, in a running or holding session's cycle k (prev_k: the cycle before
    it). Returns DONE (the JointState written, glob set) or FALL_BACK (nothing written)."""
    n = ints.shape[1]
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
        if not ints[_HOMED, i] or not ints[_SEEN, i] or ints[_FRESH_HOME, i]:
            return FALL_BACK
        arrival = samples[i, 3]
        flags = samples[i, 2]
        if flags & RUN_FLAGS_MASK != RUN_FLAGS:
            return FALL_BACK  # not enabled, not homed, braked, faulted, timed out: the Python path stops
        full[i], single[i], turns[i], theta[i], q[i] = rules.unwrap_sample(
            samples[i, 0], samples[i, 1], ints[_FULL, i], floats[_LINK_LAST, i], ints[_TURNS, i],
            c_i[_MOTOR_MODULUS, i], c_i[_ZERO, i], c_i[_CPR, i], c_f[_MRAD, i], c_f[_LRAD, i])
        gear = c_f[_GEAR, i]
        elapsed_s = rules.sample_elapsed_s(k, ints[_OK_K, i], dt_s, ints[_SAMPLE_T, i], arrival)
        if rules.implausible_step(q[i] - floats[_Q, i], (theta[i] - floats[_THETA, i]) / gear, c_f[_RATE, i],
                                  c_f[_QUANT, i], elapsed_s) != rules.STEP_PLAUSIBLE:
            return FALL_BACK
        torsion = theta[i] / gear - q[i]
        if abs(torsion) > c_f[_MAX_TORSION, i]:
            return FALL_BACK
        m = floats[_MISMATCH, i]
        if not flags & _F_BRAKE and ints[_OK_K, i] == k - 1 and prev_k == k - 1:
            m = rules.filtered_mismatch(m, c_f[_LOW_K, i], torsion, gear, floats[_U, i])
            if abs(m) > scalars[_MISMATCH_LIMIT]:
                return FALL_BACK
            consistency[i] = True
        mismatch[i] = m
        qx[i], qv[i] = floats[_QX, i], floats[_QV, i]
        mx[i], mv[i] = floats[_MX, i], floats[_MV, i]
        if arrival != ints[_VEL_T, i]:
            qx[i], qv[i] = rules.advance_velocity(qx[i], qv[i], floats[_VEL_LAST_Q, i], ints[_VEL_T, i], q[i],
                                                  arrival, period_ns, qb, qg)
            mx[i], mv[i] = rules.advance_velocity(mx[i], mv[i], floats[_VEL_LAST_M, i], ints[_VEL_T, i],
                                                  theta[i] / gear, arrival, period_ns, mb, mg)
        if rules.limit_violation(q[i], qv[i], c_f[_POS_MIN, i], c_f[_POS_MAX, i], c_f[_SPEED, i]) != rules.WITHIN_LIMITS:
            return FALL_BACK
        if fresh_t == NO_INT or arrival < fresh_t:
            fresh_t = arrival
    # pass 2: the cycle is ordinary; write it
    for i in range(n):
        arrival = samples[i, 3]
        ints[_FULL, i] = full[i]
        ints[_TURNS, i] = turns[i]
        floats[_LINK_LAST, i] = single[i]
        floats[_THETA, i] = theta[i]
        floats[_Q, i] = q[i]
        ints[_FLAGS, i] = samples[i, 2]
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
    return DONE
