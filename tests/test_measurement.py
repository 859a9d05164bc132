"""Host-side encoder reconstruction: unwrapping, wrap-free tracking, homing arithmetic."""

from __future__ import annotations

import math

from hypothesis import given, strategies as st

from mrm_hil.host.measurement import EncoderSpec, JointTracker, home_count
from mrm_hil.host.sample_rules import unwrap_sample

SPEC = EncoderSpec(motor_counts_per_rev=16384, link_bits=19, link_zero_count=123457, gear_ratio=100.0)


@given(st.integers(-(1 << 40), 1 << 40), st.integers(-(1 << 22) + 1, (1 << 22) - 1))
def test_nearest_unwrap_recovers_any_step_under_half_the_range(previous, step):
    new = previous + step
    full = unwrap_sample(new & 0xFFFFFF, 0, previous, float("nan"), 0, 1 << 24, 0, 1 << 19, 1e-3, 1e-5)[0]
    assert full == new


def _raw(theta_m: float, q: float, offset: int) -> tuple[int, int]:
    motor = (math.floor(theta_m * SPEC.motor_counts_per_rev / (2 * math.pi)) + offset) % (1 << 32)
    link = (math.floor(q * SPEC.link_counts_per_rev / (2 * math.pi)) + SPEC.link_zero_count) % SPEC.link_counts_per_rev
    return motor & 0xFFFFFF, link


def test_tracker_is_continuous_across_both_wraps_in_both_directions():
    # the link crosses +-pi and the 24-bit motor field wraps many times (100 motor turns per link turn)
    offset = (1 << 32) - 5000  # near the 32-bit boundary too
    tracker = JointTracker(SPEC, motor_field_bits=24)  # mrmcan carries the low 24 bits
    path = [3.0 + 0.001 * k for k in range(400)] + [3.4 - 0.001 * k for k in range(800)]
    tracker.update(*_raw(path[0] * 100.0, path[0], offset))
    previous = q_previous = None
    for q in path:
        theta_m, q_hat = tracker.update(*_raw(q * 100.0, q, offset))
        assert abs(q_hat - q) <= SPEC.link_rad_per_count
        if previous is not None:  # each step the path's own, +-1 mrad, the right way (no wrap shows)
            assert abs((theta_m - previous) / 100.0 - (q - q_previous)) < 1e-4, (q, theta_m - previous)
        previous, q_previous = theta_m, q


def test_homing_makes_the_measured_torsion_the_true_one():
    offset = 987654321
    q_true, torsion_true = -1.5707963, 1.16e-4
    theta_true = 100.0 * (q_true + torsion_true)
    tracker = JointTracker(SPEC, motor_field_bits=24)  # mrmcan carries the low 24 bits
    motor, link = _raw(theta_true, q_true, offset)
    q_meas = tracker.update(motor, link)[1]  # the first sample: the single-turn link angle
    value = home_count(SPEC, q_meas, torsion_true)
    # the module latches `value` as its counter: offset' = value - floor(theta * cpr / 2pi)
    true_counts = math.floor(theta_true * SPEC.motor_counts_per_rev / (2 * math.pi))
    new_offset = (value - true_counts) % (1 << 32)
    tracker.set_home(value)
    theta_m, q = tracker.update(*_raw(theta_true, q_true, new_offset))
    assert abs((theta_m / 100.0 - q) - torsion_true) <= 2 * SPEC.link_rad_per_count
