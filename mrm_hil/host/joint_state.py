"""The host's per-joint measurement state: one numpy row per field, one column per joint.

The compiled feedback step (host/feedback_cycle.py) reads and writes these rows directly; the
Python paths (the runtime's frame handling outside the steady state, JointTracker, the
supervisor's counters, the velocity filters) see the same rows, through views. One store, so the
two paths never disagree. Fields that are None in Python have a sentinel here: NO_INT for
integers, NaN for floats (an encoder never yields NaN).
"""

from __future__ import annotations

import math

import numpy as np

from mrm_hil.field_rows import FieldRows

NO_INT = np.iinfo(np.int64).min

# Rows of JointState.ints, in this order (the compiled step's row indices).
INT_FIELDS = (
    # JointTracker (host/measurement.py)
    "motor_full",  # the unwrapped motor counter, NO_INT before the first frame
    "link_turns",
    "tracker_homed",
    # the supervisor's JointCounters (host/supervisor.py)
    "consecutive_lost",
    "lost_total",
    "rejected_total",
    "crc_errors",
    "consecutive_implausible",
    "implausible_total",
    "saturated_total",
    "consecutive_mismatch",
    # the runtime
    "last_ok_k",  # the period index of the last accepted sample
    "feedback_seen",
    "sample_t_ns",  # arrival of the last accepted sample (NO_INT: none yet)
    "vel_t_ns",  # ... and of the one the velocity filters last saw
    "status_flags",
    "fresh_home",  # SET_HOME confirmed: the next sample re-bases theta_m (no plausibility step)
)
# Rows of JointState.floats.
FLOAT_FIELDS = (
    "link_last_rad",  # JointTracker: the last single-turn link angle, NaN before the first frame
    "filtered_mismatch_nm",  # JointCounters
    "theta_m_rad",  # the runtime's accepted motor angle ...
    "q_rad",  # ... and link angle
    "vel_last_q_rad",  # the sample the velocity filters last saw (NaN: none)
    "vel_last_m_rad",  # ... its link-referred motor angle
    "q_vel_x_prev",  # link velocity filter (DifferentiatorVector), NaN: no previous sample
    "q_vel_v",
    "m_vel_x_prev",  # link-referred motor velocity filter
    "m_vel_v",
    "u_acting_nm",  # the motor torque that drove the plant up to the sample now arriving
)
INT_ROW = {name: k for k, name in enumerate(INT_FIELDS)}
FLOAT_ROW = {name: k for k, name in enumerate(FLOAT_FIELDS)}


class JointState(FieldRows):
    """ints[row, joint], floats[row, joint]; each field also an attribute (a view of its row)."""

    def __init__(self, n: int):
        super().__init__(n, INT_FIELDS, FLOAT_FIELDS)
        for name in ("motor_full", "sample_t_ns", "vel_t_ns"):
            getattr(self, name)[:] = NO_INT
        for name in ("link_last_rad", "vel_last_q_rad", "vel_last_m_rad", "q_vel_x_prev", "m_vel_x_prev"):
            getattr(self, name)[:] = math.nan


def int_or_none(value) -> int | None:
    return None if value == NO_INT else int(value)


def float_or_none(value) -> float | None:
    return None if value != value else float(value)
