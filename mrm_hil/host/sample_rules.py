"""The host's per-sample rules, once: how one joint's sample becomes angles, when a step of them
is implausible, how the torque mismatch is filtered, how the velocity filters advance over the
time since the last sample, and whether a joint is inside its limits.

They are compiled (numba) because the steady-state step (host/feedback_cycle.py) runs them inside
its kernel; the Python path (JointTracker, the Supervisor's checks, host/measuring.py) calls the
same functions, so both paths compute every number with the same code. Each function is pure:
values in, values out; the callers own the state and the counting.
"""

from __future__ import annotations

import math

from numba import njit

from mrm_hil.host.joint_state import NO_INT
MISMATCH_FILTER_GAIN = 0.05  # first-order low-pass per back-to-back sample: ~20 ms at 1 kHz
_TWO_PI = 2.0 * math.pi
_PI = math.pi
_MAX_INTERPOLATED_PERIODS = 1000  # a longer gap is differentiated in 1000 steps, not more


@njit(cache=True)
def unwrap_sample(raw_motor, raw_link, motor_full, link_last_rad, link_turns, motor_modulus, link_zero_count,
                  link_counts_per_rev, motor_rad_per_count, link_rad_per_count):
    """One joint's raw counts -> (motor_full, link_single_rad, link_turns, theta_m_rad, q_rad).

    The motor count (the low bits its protocol carries: motor_modulus = 2**bits) is unwrapped to
    the nearest full count (motor_full NO_INT: none yet, the raw count is taken); the link angle
    is the single-turn angle in (-pi, pi], centred in its count (an encoder floors), unwrapped
    across the turn from the last one (NaN: none yet); both angles are centred in their count."""
    if motor_full == NO_INT:
        full = raw_motor
    else:
        delta = (raw_motor - motor_full) % motor_modulus
        if delta >= motor_modulus // 2:
            delta -= motor_modulus
        full = motor_full + delta
    counts = (raw_link - link_zero_count) % link_counts_per_rev
    single = (counts + 0.5) * link_rad_per_count
    if single > _PI:
        single -= _TWO_PI
    turns = link_turns
    if link_last_rad == link_last_rad:
        step = single - link_last_rad
        turns += -1 if step > _PI else (1 if step < -_PI else 0)
    return full, single, turns, (full + 0.5) * motor_rad_per_count, single + _TWO_PI * turns


@njit(cache=True)
def sample_elapsed_s(k, last_ok_k, dt_s, last_sample_t_ns, arrival_ns):
    """The time a step of the angles may span: since the last accepted sample, counted in periods
    and in arrival times (after a host stall the first answer read is old and the next one new, a
    period apart in the cycle count but the stall apart on the arm)."""
    elapsed_s = (k - last_ok_k) * dt_s
    if last_sample_t_ns != NO_INT:
        elapsed_s = max(elapsed_s, (arrival_ns - last_sample_t_ns) * 1e-9)
    return elapsed_s


STEP_PLAUSIBLE, LINK_STEP, MOTOR_STEP = 0, 1, 2


@njit(cache=True)
def implausible_step(dq_rad, dtheta_link_rad, rate_rad_s, quantization_rad, elapsed_s):
    """Which encoder's step is not motion (LINK_STEP, MOTOR_STEP; STEP_PLAUSIBLE: neither): a step
    of the link angle or the link-referred motor angle larger than the rate bound (4x the speed
    limit, Supervisor.step_bounds) allows over elapsed_s, plus quantization."""
    allowed = rate_rad_s * elapsed_s + quantization_rad
    if abs(dq_rad) > allowed:
        return LINK_STEP
    if abs(dtheta_link_rad) > allowed:
        return MOTOR_STEP
    return STEP_PLAUSIBLE


@njit(cache=True)
def filtered_mismatch(previous_nm, low_stiffness_nm_per_rad, torsion_rad, gear_ratio, motor_torque_nm):
    """The low-passed disagreement between the drive's torsion torque and the motor's torque
    (gamma * u): one step of the filter, per back-to-back sample."""
    tau_drive = low_stiffness_nm_per_rad * torsion_rad
    return previous_nm + MISMATCH_FILTER_GAIN * ((tau_drive - gear_ratio * motor_torque_nm) - previous_nm)


@njit(cache=True)
def _differentiate(x_prev, v, x, b, gain):
    """One step of the filtered differentiator (control/filters.py FilteredDifferentiator): the
    new (previous sample, velocity)."""
    if x_prev != x_prev:
        return x, v
    return x, b * v + gain * (x - x_prev)


@njit(cache=True)
def advance_velocity(x_prev, v, last_x, last_t_ns, x, t_ns, period_ns, b, gain):
    """One velocity filter's (previous sample, velocity) after a new sample x arriving at t_ns.

    The filter runs over the time that really passed since its last sample (last_x at last_t_ns;
    NaN / NO_INT: none yet): the step is spread over the periods in between by linear
    interpolation, instead of being differentiated over one period (a 79 ms stall at 0.28 rad/s
    read 4 rad/s)."""
    if last_x == last_x and last_t_ns != NO_INT:
        gap = max(1, round((t_ns - last_t_ns) / period_ns))
        for j in range(1, min(gap, _MAX_INTERPOLATED_PERIODS)):
            a = j / gap
            x_prev, v = _differentiate(x_prev, v, last_x + (x - last_x) * a, b, gain)
    return _differentiate(x_prev, v, x, b, gain)


WITHIN_LIMITS, POSITION_OUTSIDE, SPEED_ABOVE = 0, 1, 2


@njit(cache=True)
def limit_violation(q_rad, qd_rad_s, position_min_rad, position_max_rad, speed_limit_rad_s):
    """WITHIN_LIMITS, or which limit a joint is beyond (POSITION_OUTSIDE, SPEED_ABOVE; a NaN is
    beyond)."""
    if not position_min_rad <= q_rad <= position_max_rad:
        return POSITION_OUTSIDE
    if not abs(qd_rad_s) <= speed_limit_rad_s:
        return SPEED_ABOVE
    return WITHIN_LIMITS
