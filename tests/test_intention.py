"""Intention estimator (RBF, corrected sign, offset form, freezing) and the filters it uses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mrm_hil.model import kinematics
from mrm_hil.control.filters import CriticalFilter2, FilteredDifferentiator, LowPass1, LowPassVector
from mrm_hil.control.intention import IntentionEstimator, IntentionParams, IntentionReference, RBFAxis
from mrm_hil.model.kinematics import ArmGeometry

GEOM = ArmGeometry((0.30, 0.30), (2.0, 1.5), (0.0, 0.0))
GEOM3 = ArmGeometry((0.30, 0.25, 0.10), (2.0, 1.5, 0.5), (0.0, 0.0, 0.0))
START = (-math.pi / 2, math.pi / 2)
DT = 1e-3


# ----------------------------------------------------------------------------- filters


def test_lowpass_step_reaches_63_percent_at_one_time_constant():
    f = LowPass1(5.0, DT)
    tau_steps = round(1.0 / (2 * math.pi * 5.0) / DT)
    y = [f.update(1.0) for _ in range(tau_steps)]
    assert y[-1] == pytest.approx(1 - math.exp(-tau_steps * DT * 2 * math.pi * 5.0), rel=1e-12)
    assert 0.6 < y[-1] < 0.66
    f.reset(2.0)
    assert f.value == 2.0


def test_critical_filter_no_overshoot_and_consistent_derivatives():
    f = CriticalFilter2(30.0, DT)
    ys, yds, ydds = [], [], []
    for _ in range(1000):
        y, yd, ydd = f.update(1.0)
        ys.append(y)
        yds.append(yd)
        ydds.append(ydd)
    ys = np.array(ys)
    assert ys.max() <= 1.0 + 1e-12 and ys[-1] == pytest.approx(1.0, abs=1e-9)
    assert np.all(np.diff(ys) >= -1e-15)  # monotone: critically damped
    # derivative states agree with the analytic response 1 - e^{-wt}(1 + wt)
    t = (np.arange(1000) + 1) * DT
    w = 30.0
    assert ys == pytest.approx(1 - np.exp(-w * t) * (1 + w * t), abs=1e-12)
    assert yds == pytest.approx(w * w * t * np.exp(-w * t), abs=1e-9)
    assert ydds == pytest.approx(w * w * np.exp(-w * t) * (1 - w * t), abs=1e-7)


def test_differentiator_ramp_slope_and_wrap():
    d = FilteredDifferentiator(200.0, DT)
    d.reset(0.0)
    v = [d.update(0.5 * k * DT) for k in range(1, 100)]
    assert v[-1] == pytest.approx(0.5, rel=1e-9)
    w = FilteredDifferentiator(None, DT, wrap_rad=2 * math.pi)
    w.reset(math.pi - 0.001)
    assert w.update(-math.pi + 0.001) == pytest.approx(2.0, rel=1e-6)  # 0.002 rad in 1 ms across the wrap


def test_a_step_over_two_periods_equals_two_steps_of_one():
    """set_dt gives the exact discretization of the longer step (a skipped period): with the input
    held, one step of 2*dt lands where two steps of dt do, so a filter stepped over the time that
    really passed keeps time."""
    one, two = CriticalFilter2(30.0, DT), CriticalFilter2(30.0, DT)
    lp1, lp2 = LowPassVector(2, 8.0, DT), LowPassVector(2, 8.0, DT)
    for f in (one, two):
        f.reset(0.2, -0.5)
    for x in (1.0, -0.3, 0.7):
        one.update(x)
        a = one.update(x)
        lp1.update((x, 2 * x))
        a_lp = lp1.update((x, 2 * x))
        two.set_dt(2 * DT)
        lp2.set_dt(2 * DT)
        b = two.update(x)
        b_lp = lp2.update((x, 2 * x))
        two.set_dt(DT)
        lp2.set_dt(DT)
        assert b == pytest.approx(a, rel=1e-12, abs=1e-12)
        assert b_lp == pytest.approx(a_lp, rel=1e-12)


def test_the_reference_keeps_time_across_skipped_periods():
    """IntentionReference.update(x, dt_s=2*dt) once follows the same trajectory as the two updates
    of dt a loop that kept running would have made: the first on the inputs it had (held), the
    second on the new ones (to the first order the adaptation's step is exact too). The new inputs
    stand for one period, not for the periods that passed without them; the period stays dt."""
    ref_each, ref_skip = IntentionReference(GEOM, dt_s=DT), IntentionReference(GEOM, dt_s=DT)
    for r in (ref_each, ref_skip):
        r.reset(START)
        r.set_alpha(0.0)  # the RBF step is forward Euler; the filters are exact
    z = kinematics.forward_kinematics(GEOM, START)
    f_last = None
    for k in range(200):
        f = (3.0 * math.sin(k * 0.02), -1.0)
        ref_each.update(f if f_last is None else f_last, z, (0.0, 0.0))  # nothing held yet: the new input
        a = ref_each.update(f, z, (0.0, 0.0))
        b = ref_skip.update(f, z, (0.0, 0.0), dt_s=2 * DT)
        assert b.f_filtered == pytest.approx(a.f_filtered, rel=1e-9, abs=1e-12)
        assert b.q_hat == pytest.approx(a.q_hat, abs=1e-12)
        f_last = f
    assert ref_skip.dt_s == DT


def test_filters_reject_bad_dt():
    with pytest.raises(ValueError):
        LowPass1(5.0, 0.0)
    with pytest.raises(ValueError):
        CriticalFilter2(-1.0, DT)
    with pytest.raises(ValueError):
        LowPassVector(2, 5.0, DT).reset((1.0,))


# ----------------------------------------------------------------------------- RBF


def test_offset_form_starts_at_the_hand():
    est = IntentionEstimator()
    z0 = kinematics.forward_kinematics(GEOM, START)
    est.reset(z0)
    out = est.update((0.0, 0.0), z0, (0.0, 0.0), DT)
    assert out == z0


def test_effective_admittance_is_alpha_times_sum_of_h_squared():
    est = IntentionEstimator(IntentionParams(alpha_m_per_n_s=0.01))
    est.reset((0.3, -0.3))
    ax = est.axes[0]
    h = ax.nodes(0.0, ax.z0, 0.0)
    assert len(h) == 27
    assert est.effective_admittance() == pytest.approx(0.01 * sum(v * v for v in h), rel=1e-12)
    # width 1.5, centres -1/0/1: sum(H^2) = (1 + 2 exp(-1/2.25))^3 ~ 11.9 -> ~0.12 m/(N*s)
    assert est.effective_admittance() == pytest.approx(0.01 * (1 + 2 * math.exp(-1 / 2.25)) ** 3, rel=1e-12)


@pytest.mark.parametrize("axis,sign", [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)])
def test_steady_push_moves_the_intention_along_the_push(axis, sign):
    """The sign test of METHOD.md 4.5: W_dot = +alpha f H."""
    est = IntentionEstimator()
    z0 = (0.3, -0.3)
    est.reset(z0)
    f = [0.0, 0.0]
    f[axis] = 5.0 * sign
    out = z0
    for _ in range(1000):
        out = est.update(tuple(f), z0, (0.0, 0.0), DT)
    moved = out[axis] - z0[axis]
    assert sign * moved > 0.01  # > 1 cm after 1 s at 5 N
    assert out[1 - axis] == z0[1 - axis]  # no force on the other axis: no motion


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0), (-0.6, 0.8)])
def test_push_moves_the_joint_reference_so_the_hand_goes_along_the_push(direction):
    ref = IntentionReference(GEOM, IntentionParams(), DT)
    ref.reset(START)
    z0 = kinematics.forward_kinematics(GEOM, START)
    f = (2.0 * direction[0], 2.0 * direction[1])
    for _ in range(400):
        out = ref.update(f, z0, (0.0, 0.0))
    for _ in range(400):  # let the reference filter settle on the intention
        out = ref.update((0.0, 0.0), z0, (0.0, 0.0), learn=False)
    zq = kinematics.forward_kinematics(GEOM, out.q_hat)
    dz = (zq[0] - z0[0], zq[1] - z0[1])
    along = dz[0] * direction[0] + dz[1] * direction[1]
    across = -dz[0] * direction[1] + dz[1] * direction[0]
    assert along > 0.02
    assert abs(across) < 0.02 * along


def test_alpha_zero_freezes_the_intention_bit_for_bit():
    ref = IntentionReference(GEOM, IntentionParams(), DT)
    ref.reset(START)
    z0 = kinematics.forward_kinematics(GEOM, START)
    for k in range(300):
        ref.update((2.0, -1.5), z0, (0.0, 0.0))
    ref.set_alpha(0.0)
    held = ref.estimator.z_hd_hat
    weights = [list(ax.w) for ax in ref.estimator.axes]
    rng = np.random.default_rng(0)
    for _ in range(600):
        f = tuple(rng.normal(0, 10, 2))
        z = (z0[0] + rng.normal(0, 0.02), z0[1] + rng.normal(0, 0.02))
        out = ref.update(f, z, tuple(rng.normal(0, 0.2, 2)))
        assert out.z_hd_hat == held
    assert [list(ax.w) for ax in ref.estimator.axes] == weights
    # the joint reference settles on the frozen intention
    zq = kinematics.forward_kinematics(GEOM, out.q_hat)
    assert zq == pytest.approx(held, abs=1e-6)


def test_intention_frozen_from_the_start_stays_at_the_hand():
    est = IntentionEstimator(IntentionParams(alpha_m_per_n_s=0.0))
    z0 = (0.3, -0.3)
    est.reset(z0)
    for _ in range(100):
        out = est.update((15.0, 15.0), (0.31, -0.29), (0.1, 0.1), DT)
    assert out == z0


def test_resume_after_hold_is_continuous():
    est = IntentionEstimator()
    z0 = (0.3, -0.3)
    est.reset(z0)
    for _ in range(300):
        out = est.update((5.0, 2.0), z0, (0.0, 0.0), DT)
    held = out
    for _ in range(50):  # e.g. a torque saturates: learn=False holds the output
        assert est.update((9.0, -9.0), (0.35, -0.25), (0.3, 0.0), DT, learn=False) == held
    nxt = est.update((5.0, 2.0), (0.35, -0.25), (0.3, 0.0), DT)
    # continues from the held value: the only change is one step of the update law
    assert abs(nxt[0] - held[0]) < 1e-3 and abs(nxt[1] - held[1]) < 1e-3


def test_intention_is_bounded_around_the_start():
    est = IntentionEstimator(IntentionParams(max_offset_m=0.05, leak_per_s=0.0))
    z0 = (0.3, -0.3)
    est.reset(z0)
    for _ in range(20000):
        out = est.update((20.0, 0.0), z0, (0.0, 0.0), DT)
    assert out[0] == pytest.approx(0.35)
    # pulling back integrates inwards at once (no wind-up beyond the bound)
    out2 = est.update((-20.0, 0.0), z0, (0.0, 0.0), DT)
    assert out2[0] < 0.35


def test_leak_bounds_weights_under_an_oscillating_force():
    """f is also an input of H, so E[f H(f)] != 0 under an oscillating force: the pure integral
    grows W (and its direct feed-through) without bound; the leak keeps it bounded."""
    z0 = (0.3, -0.3)
    peaks = {}
    for leak in (0.0, 0.5):
        est = IntentionEstimator(IntentionParams(leak_per_s=leak, max_offset_m=10.0))
        est.reset(z0)
        w_at = []
        for k in range(40000):
            f = 10.0 * math.sin(2 * math.pi * 1.0 * k * DT)
            est.update((0.0, f), z0, (0.0, 0.0), DT)
            if k % 10000 == 9999:
                w_at.append(max(abs(w) for w in est.axes[1].w))
        peaks[leak] = w_at
    grow = peaks[0.0]
    assert grow[-1] > 3.0 * grow[0]  # keeps growing
    bounded = peaks[0.5]
    assert bounded[-1] < 1.2 * bounded[1]


def test_three_joint_orientation_intention_stays_at_start_without_rotational_stiffness():
    q0 = (-1.3, 1.2, 0.3)
    z0 = kinematics.forward_kinematics(GEOM3, q0)
    ref = IntentionReference(GEOM3, IntentionParams(), DT)
    ref.reset(q0)
    for _ in range(500):
        out = ref.update((3.0, 0.0, 0.5), z0, (0.0, 0.0, 0.0))
    assert out.z_hd_hat[2] == z0[2]
    assert out.z_hd_hat[0] > z0[0]
    # the reference keeps the hand's orientation
    assert kinematics.forward_kinematics(GEOM3, out.q_target)[2] == pytest.approx(z0[2], abs=1e-5)
    rot = IntentionReference(GEOM3, IntentionParams(rotational=True), DT)
    rot.reset(q0)
    for _ in range(500):
        out = rot.update((0.0, 0.0, 0.5), z0, (0.0, 0.0, 0.0))
    assert out.z_hd_hat[2] > z0[2]


def test_rbf_axis_nodes_are_separable_gaussians():
    ax = RBFAxis((-1.0, 0.0, 1.0), 1.5, (20.0, 0.3, 1.0), 0.5)
    ax.reset(0.0)
    h = ax.nodes(10.0, 0.06, -0.2)
    l = (0.5, 0.2, -0.2)
    k = 0
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):
            for c in (-1, 0, 1):
                d2 = (l[0] - a) ** 2 + (l[1] - b) ** 2 + (l[2] - c) ** 2
                assert h[k] == pytest.approx(math.exp(-d2 / (2 * 1.5**2)), rel=1e-12)
                k += 1
