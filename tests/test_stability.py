"""Discretized joint-loop stability (1 ms, one period of delay, ZOH) and the intention loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mrm_hil.model.compliance import DriveParams
from mrm_hil.control.baselines import DISMC, DRC
from mrm_hil.control.joint_pd import JointPD
from mrm_hil.control.controllers import MotorParams, ProposedController, ProposedGains, VelocitySource
from mrm_hil.control.filters import FilteredDifferentiator
from mrm_hil.control.intention import IntentionEstimator, IntentionParams
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.control.stability import (
    JointPlant,
    LinearJointLaw,
    analyse_joint_loop,
    closed_loop_matrix,
    discretize_zoh,
    expm,
    intention_loop_margins,
    loop_cases,
    plant_matrices,
    spectral_radius,
    stability_report,
    sweep_joint_loop,
    tracking_response,
)

# METHOD.md section 8: the 2-joint vertical arm
DRIVE = DriveParams(100.0, 1.9e4, 0.027, 20.0, 4.0)
GEOM = ArmGeometry((0.30, 0.30), (2.0, 1.5), (0.0, 0.0))
MOTORS = [MotorParams(motor_inertia_kg_m2=2.5e-5, torque_limit_nm=0.4)] * 2
START = (-math.pi / 2, math.pi / 2)
# start pose, arm stretched (largest joint-1 inertia), folded, and two handshake poses
POSES = [START, (-math.pi / 2, 0.15), (-math.pi / 2, 2.8), (-0.5, 1.0), (-2.0, 1.9)]


def proposed(**kw) -> ProposedController:
    return ProposedController(GEOM, [DRIVE] * 2, MOTORS, ProposedGains(**kw))


# ----------------------------------------------------------------------------- numerics


def test_expm_matches_scipy():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    rng = np.random.default_rng(0)
    for scale in (1e-3, 1.0, 10.0, 30.0):
        a = rng.normal(size=(6, 6)) * scale
        ref = scipy_linalg.expm(a)
        assert np.allclose(expm(a), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


def test_zoh_of_a_double_integrator_is_exact():
    ad, bd = discretize_zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), 0.01)
    assert np.allclose(ad, [[1, 0.01], [0, 1]], atol=1e-15)
    assert np.allclose(bd[:, 0], [0.5e-4, 0.01], atol=1e-15)


def test_closed_loop_matrix_matches_a_step_by_step_simulation():
    """The matrix assembly (hold register, delay, filter states) against an explicit loop that uses
    the real FilteredDifferentiator and applies each command one period after its measurement."""
    plant = JointPlant(100.0, 2.5e-5, 0.24, 1.7e4, 1.0, 0.01, gravity_stiffness_nm_per_rad=3.0)
    law = LinearJointLaw(torsion_gain=85.0, position_gain=-7.0, motor_velocity_gain=-0.5, link_velocity_gain=-0.02,
                         integral_gain=-2.0)
    dt = 1e-3
    ac, bc = plant_matrices(plant)
    ad, bd = discretize_zoh(ac, bc, dt)
    x = np.array([1e-4, 0.0, 0.0, 0.0])
    vm = FilteredDifferentiator(law.motor_velocity_cutoff_hz, dt)
    vq = FilteredDifferentiator(law.link_velocity_cutoff_hz, dt)
    vm.reset(x[0])
    vq.reset(x[2])
    xi = 0.0
    u_applied = 0.0  # acting over [t_k, t_k+1): computed from the measurement at t_k-1
    a = closed_loop_matrix(plant, law, dt, 1)
    # augmented state: x(4), register (the command applied now), theta_prev, v_m, q_prev, v_q, xi
    big = np.concatenate([x, [0.0, x[0], 0.0, x[2], 0.0, 0.0]])
    vm.update(x[0])
    vq.update(x[2])
    for _ in range(300):
        # measure at t_k and compute the command that acts from t_k+1
        th, q = x[0], x[2]
        v_m = vm.update(th)
        v_q = vq.update(q)
        u_new = (law.torsion_gain * (th - q) + law.position_gain * q + law.motor_velocity_gain * v_m
                 + law.link_velocity_gain * v_q + law.integral_gain * xi)
        xi += dt * q
        x = ad @ x + bd[:, 0] * u_applied
        u_applied = u_new
        big = a @ big
        assert np.allclose(big[:4], x, rtol=1e-9, atol=1e-18)
        assert big[4] == pytest.approx(u_applied, rel=1e-9, abs=1e-18)
    assert np.abs(x).max() > 0.0


def test_spectral_radius_of_the_open_motor_is_one():
    plant = JointPlant(100.0, 2.5e-5, 0.24, 1.7e4, 0.0, 0.0)
    assert spectral_radius(closed_loop_matrix(plant, LinearJointLaw(), 1e-3, 1)) == pytest.approx(1.0, abs=1e-6)


# ----------------------------------------------------------------------------- default gains


def test_default_proposed_gains_are_stable_with_margin_nominal_and_pm10_percent():
    rep = stability_report(proposed(), POSES, stiffness_factors=(0.9, 1.0, 1.1))
    assert rep.stable, rep.markdown()
    assert rep.spectral_radius_nominal < 0.99
    assert rep.spectral_radius_at(0.9) < 0.99
    assert rep.spectral_radius_at(1.1) < 0.99
    for a in rep.nominal:
        assert a.gain_margin_upper > 1.6, a.summary()
        assert a.phase_margin_deg > 40.0, a.summary()
        assert a.delay_margin_s > 2e-3, a.summary()
        assert a.min_damping_ratio > 0.05, a.summary()


def test_default_gains_tolerate_gain_errors_and_an_extra_period_of_delay():
    cases = loop_cases(proposed(), POSES)
    sw = sweep_joint_loop(cases, (0.9, 1.0, 1.1), gain_scales=(0.5, 1.0, 1.5))
    assert sw.all_stable, sw.worst()
    sw2 = sweep_joint_loop(cases, (0.9, 1.1), delay_periods=(2,))
    assert sw2.all_stable, sw2.worst()


def test_adaptive_terms_at_their_bounds_are_included():
    c = proposed()
    lo = c.linear_law(0, 1.7e4, adaptive_at_bound=False)
    hi = c.linear_law(0, 1.7e4, adaptive_at_bound=True)
    assert hi.position_gain < lo.position_gain  # more robust-term slope at the bound
    plants = loop_cases(c, [START], adaptive_at_bound=True)
    assert all(analyse_joint_loop(p, law, margins=False).stable for _, p, law in plants)


@pytest.mark.parametrize("cls", [DRC, DISMC, JointPD])
def test_baselines_and_pd_are_stable_nominal_and_pm10_percent(cls):
    ctrl = cls(GEOM, [DRIVE] * 2, MOTORS)
    rep = stability_report(ctrl, POSES, margins=False)
    assert rep.stable
    assert max(r.spectral_radius for r in rep.sweep.rows) < 1.0


# ----------------------------------------------------------------------------- METHOD.md 9.1 findings


@pytest.mark.parametrize("kappa", [1.0, 0.5, 0.0])
def test_literal_link_side_velocity_feedback_is_unstable(kappa):
    """The paper's s uses the link encoder's q_d: non-collocated; unstable at useful gains
    whatever the feed-forward weight (METHOD.md 9.1)."""
    c = proposed(kappa=kappa, velocity_source=VelocitySource.LINK)
    rep = stability_report(c, [START, (-0.5, 1.0)], stiffness_factors=(1.0,), margins=False)
    joint1 = [a for a in rep.nominal if " j0 " in a.label]
    assert all(not a.stable for a in joint1), [a.spectral_radius for a in joint1]
    assert max(a.spectral_radius for a in joint1) > 1.005
    # the same gains with the motor encoder's velocity are stable (kappa = 1, the paper's full
    # feed-forward, only at a moderate gain: no linear -K s term)
    kw = {"kappa": kappa} if kappa < 1.0 else {"kappa": kappa, "k_lin_nm_s_per_rad": 0.0}
    ok = stability_report(proposed(**kw), [START, (-0.5, 1.0)], margins=False)
    assert ok.stable
    bad = stability_report(proposed(velocity_source=VelocitySource.LINK, **kw), [START, (-0.5, 1.0)],
                           stiffness_factors=(1.0,), margins=False)
    assert not bad.stable


@pytest.mark.slow
def test_full_torque_feedforward_has_less_margin_than_half():
    half = stability_report(proposed(kappa=0.5), POSES)
    full = stability_report(proposed(kappa=1.0), POSES)
    assert min(a.gain_margin_upper for a in full.nominal) < min(a.gain_margin_upper for a in half.nominal)
    # kappa = 1 with twice the robust-term gain loses stability; kappa = 0.5 keeps it
    big = dict(k_lin_nm_s_per_rad=0.8)
    assert not stability_report(proposed(kappa=1.0, **big), POSES, margins=False).stable
    assert stability_report(proposed(kappa=0.5, **big), POSES, margins=False).stable


def test_delay_costs_phase():
    c = proposed()
    _, plant, law = loop_cases(c, [START])[0]
    with_delay = analyse_joint_loop(plant, law, delay_periods=1)
    two = analyse_joint_loop(plant, law, delay_periods=2)
    assert two.phase_margin_deg < with_delay.phase_margin_deg
    assert two.gain_margin_upper < with_delay.gain_margin_upper


# ----------------------------------------------------------------------------- intention loop


def test_intention_rate_formula_and_phase_margin():
    a = IntentionEstimator(IntentionParams()).effective_admittance()
    assert a == pytest.approx(0.119, abs=0.002)
    c = proposed()
    _, plant, law = loop_cases(c, [START])[0]

    def pos(f):
        return tracking_response(plant, law, f)

    r = intention_loop_margins(a, 300.0, 12.0, position_loop=pos, include_reference_filter=False, delay_s=1e-3,
                               leak_per_s=0.5)
    assert r.rate_rad_s == pytest.approx(a * 300 / (1 + a * 12), rel=1e-12)
    assert r.rate_rad_s < r.cap_rad_s == 25.0
    assert r.phase_margin_deg > 15.0 and r.gain_margin > 1.5
    # METHOD.md 9.2: alpha = 0.03 is far less robust
    a3 = IntentionEstimator(IntentionParams(alpha_m_per_n_s=0.03)).effective_admittance()
    r3 = intention_loop_margins(a3, 300.0, 12.0, position_loop=pos, include_reference_filter=False, delay_s=1e-3)
    assert r3.phase_margin_deg < r.phase_margin_deg - 20.0


def test_tracking_response_is_unity_at_low_frequency():
    c = proposed()
    _, plant, law = loop_cases(c, [START])[0]
    t = tracking_response(plant, law, np.array([0.01, 1.0]))
    assert abs(t[0]) == pytest.approx(1.0, abs=1e-3)
    assert 0.9 < abs(t[1]) < 1.05
