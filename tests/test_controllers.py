"""Controller interface, the proposed controller's force term, anti-windup, determinism, PD."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.control.baselines import DISMC, DRC, DISMCGains
from mrm_hil.control.controllers import ControlInput, ControlOutput, MotorParams, ProposedController, ProposedGains, VelocitySource, force_dead_zone
from mrm_hil.control.joint_pd import JointPD
from mrm_hil.control.trajectories import MinimumJerkTrajectory, WaypointTrajectory, calibration_waypoints
from mrm_hil.control.filters import DEFAULT_LINK_VELOCITY_CUTOFF_HZ, DEFAULT_MOTOR_VELOCITY_CUTOFF_HZ, DifferentiatorVector
from mrm_hil.control.intention import IntentionParams
from mrm_hil.model.kinematics import ArmGeometry

DRIVE = DriveParams(100.0, 1.9e4, 0.027, 20.0, 4.0)
GEOM = ArmGeometry((0.30, 0.30), (2.0, 1.5), (0.0, 0.0))
GEOM3 = ArmGeometry((0.30, 0.25, 0.10), (2.0, 1.5, 0.5), (0.0, 0.0, 0.0))
START = (-math.pi / 2, math.pi / 2)
DT = 1e-3
FRICTIONLESS = MotorParams(coulomb_nm=0.0, stribeck_nm=0.0, viscous_nm_s_per_rad=0.0, torque_limit_nm=1.0)


def make(cls, n=2, motor=MotorParams(), **kw):
    geom = GEOM if n == 2 else GEOM3
    return cls(geom, [DRIVE] * n, [motor] * n, **kw)


def static_input(q=START, f_sensor=None, k=0, torsion=None, n=2, geom=GEOM) -> ControlInput:
    tau = kinematics.gravity_torque(geom, q)
    tors = tuple(compliance.torsion_from_torque(DRIVE, t) for t in tau) if torsion is None else torsion
    return ControlInput(
        period_index=k,
        dt_s=DT,
        q_rad=tuple(q),
        qd_rad_s=(0.0,) * n,
        theta_m_rad=tuple(100.0 * (q[i] + tors[i]) for i in range(n)),
        theta_m_d_rad_s=(0.0,) * n,
        torsion_rad=tors,
        f_sensor_n=f_sensor,
        last_torque_cmd_nm=tuple(t / 100.0 for t in tau),
    )


def random_inputs(n_cycles, seed, n=2):
    rng = np.random.default_rng(seed)
    q0 = np.array(START if n == 2 else (-1.3, 1.2, 0.3))
    out = []
    for k in range(n_cycles):
        q = q0 + 0.05 * np.sin(0.01 * k + np.arange(n)) + rng.normal(0, 1e-5, n)
        tors = 2e-4 * np.cos(0.02 * k + np.arange(n)) + rng.normal(0, 5e-6, n)
        out.append(
            ControlInput(
                k, DT, tuple(q.tolist()), tuple(rng.normal(0, 0.05, n).tolist()), tuple((100 * (q + tors)).tolist()),
                tuple(rng.normal(0, 5.0, n).tolist()), tuple(tors.tolist()),
                tuple(rng.normal(0, 3.0, 3 if n == 3 else 2).tolist()), tuple(rng.normal(0, 0.02, n).tolist()),
            )
        )
    return out


class FlexArm:
    """Test plant: rigid links (kinematics' M, C, g), harmonic-drive springs (the compliance law),
    structural damping, frictionless rotors, a human spring at the hand; semi-implicit Euler."""

    def __init__(self, q0, human_stiffness=300.0, human_damping=12.0, substeps=10, damping=1.0):
        self.n = len(q0)
        self.q = list(q0)
        self.qd = [0.0] * self.n
        self.h = DT / substeps
        self.substeps = substeps
        self.gh = human_stiffness
        self.ch = human_damping
        self.dt_damp = damping
        self.z_target = kinematics.forward_kinematics(GEOM, q0)
        tau = kinematics.gravity_torque(GEOM, q0)
        self.th = [q0[i] + compliance.torsion_from_torque(DRIVE, tau[i]) for i in range(self.n)]
        self.thd = [0.0] * self.n
        self.tau_f = list(tau)
        self.f_h = (0.0, 0.0)

    def human(self):
        z = kinematics.forward_kinematics(GEOM, self.q)
        jac = kinematics.jacobian(GEOM, self.q)
        zd = [sum(jac[k][j] * self.qd[j] for j in range(self.n)) for k in range(2)]
        return tuple(self.gh * (self.z_target[k] - z[k]) - self.ch * zd[k] for k in range(2)), jac

    def advance(self, u):
        g_ = DRIVE.gear_ratio
        im = FRICTIONLESS.motor_inertia_kg_m2
        for _ in range(self.substeps):
            f, jac = self.human()
            self.f_h = f
            tau_f = []
            for i in range(self.n):
                el = compliance.torque_from_torsion(DRIVE, self.th[i] - self.q[i], self.tau_f[i])
                tau_f.append(el + self.dt_damp * (self.thd[i] - self.qd[i]))
            self.tau_f = tau_f
            m = kinematics.mass_matrix(GEOM, self.q)
            c = kinematics.coriolis_times_qd(GEOM, self.q, self.qd)
            gv = kinematics.gravity_torque(GEOM, self.q)
            rhs = [tau_f[i] + jac[0][i] * f[0] + jac[1][i] * f[1] - c[i] - gv[i] for i in range(self.n)]
            qdd = kinematics.solve_small(m, rhs)
            for i in range(self.n):
                thdd = (u[i] - tau_f[i] / g_) / (im * g_)
                self.qd[i] += self.h * qdd[i]
                self.q[i] += self.h * self.qd[i]
                self.thd[i] += self.h * thdd
                self.th[i] += self.h * self.thd[i]


def run_closed_loop(ctrl, plant: FlexArm, seconds, target_fn=None, on_output=None):
    """Lock-step like the runtime: measure at t_k, command computed then acts over [t_k+1, t_k+2)."""
    n = plant.n
    g_ = DRIVE.gear_ratio
    qv = DifferentiatorVector(n, DEFAULT_LINK_VELOCITY_CUTOFF_HZ, DT)
    mv = DifferentiatorVector(n, DEFAULT_MOTOR_VELOCITY_CUTOFF_HZ, DT)

    def measure(k, u_last):
        q = tuple(plant.q)
        th = tuple(plant.th)
        qd = qv.update(q)
        md = mv.update(th)
        return ControlInput(
            k, DT, q, qd, tuple(g_ * v for v in th), tuple(g_ * v for v in md),
            tuple(th[i] - q[i] for i in range(n)), plant.f_h, tuple(u_last),
        )

    qv.reset(tuple(plant.q))
    mv.reset(tuple(plant.th))
    tau0 = kinematics.gravity_torque(GEOM, plant.q)
    u_applied = [t / g_ for t in tau0]
    ctrl.reset(measure(0, u_applied))
    u_next = list(u_applied)
    for k in range(1, int(round(seconds / DT)) + 1):
        if target_fn is not None:
            plant.z_target = target_fn(k * DT)
        plant.advance(u_applied)
        u_applied = u_next
        out = ctrl.update(measure(k, u_applied))
        u_next = list(out.torque_nm)
        if on_output is not None:
            on_output(k, out)
    return out


def bits(out: ControlOutput) -> bytes:
    flat = list(out.torque_nm) + [v for t in out.terms for v in t] + list(out.scalars)
    return struct.pack(f"<{len(flat)}d", *flat) + bytes(out.saturated)


# ----------------------------------------------------------------------------- interface


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("cls", [ProposedController, DRC, DISMC, JointPD])
def test_output_layout_matches_declared_names(cls, n):
    ctrl = make(cls, n)
    inputs = random_inputs(20, 1, n)
    ctrl.reset(inputs[0])
    for inp in inputs[1:]:
        out = ctrl.update(inp)
    assert isinstance(out, ControlOutput)
    assert ctrl.name in ("proposed", "drc", "dismc", "pd")
    assert len(out.torque_nm) == n and len(out.saturated) == n
    assert len(out.terms) == len(ctrl.term_names)
    assert all(len(t) == n for t in out.terms)
    assert len(out.scalars) == len(ctrl.scalar_names)
    assert all(isinstance(v, float) for v in out.torque_nm)
    assert all(isinstance(v, float) for t in out.terms for v in t)
    assert all(math.isfinite(v) for v in out.torque_nm)
    assert len(set(ctrl.term_names)) == len(ctrl.term_names)


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("cls", [ProposedController, DRC, DISMC, JointPD])
def test_same_inputs_give_the_same_outputs_bit_for_bit(cls, n):
    inputs = random_inputs(400, 7, n)
    runs = []
    for _ in range(2):
        ctrl = make(cls, n)
        ctrl.reset(inputs[0])
        runs.append([bits(ctrl.update(inp)) for inp in inputs[1:]])
    assert runs[0] == runs[1]
    # and a reset restarts the same sequence
    ctrl.reset(inputs[0])
    assert [bits(ctrl.update(inp)) for inp in inputs[1:]] == runs[0]


def test_force_dead_zone_norm_saturation_is_exact():
    f = (30.0, 40.0)
    fd, fn = force_dead_zone(f, 7.5)
    assert fn == 50.0
    assert math.hypot(*fd) == pytest.approx(7.5, rel=1e-15)
    assert fd[0] / fd[1] == pytest.approx(30.0 / 40.0, rel=1e-15)
    assert fd == pytest.approx((4.5, 6.0), rel=1e-15)
    # a per-axis clamp would stop at 7.5*sqrt(2) = 10.6 N; the norm saturation stops at 7.5 N
    fd2, _ = force_dead_zone((16.0, 16.0), 7.5)
    assert math.hypot(*fd2) == pytest.approx(7.5, rel=1e-15)
    inside = (3.0, -4.0)
    assert force_dead_zone(inside, 7.5)[0] is inside
    fd3, fn3 = force_dead_zone((12.0, -16.0, 0.7), 7.5)  # 3 joints: the moment passes
    assert fn3 == 20.0 and fd3[2] == 0.7 and math.hypot(fd3[0], fd3[1]) == pytest.approx(7.5, rel=1e-15)


def test_proposed_reports_saturated_force_and_zero_e_tau_inside_the_band():
    ctrl = make(ProposedController)
    names = ctrl.scalar_names
    ctrl.reset(static_input())
    out = ctrl.update(static_input(k=1))
    f = (out.scalars[names.index("f_ext_x")], out.scalars[names.index("f_ext_y")])
    assert math.hypot(*f) < 7.5
    assert out.terms[ctrl.term_names.index("e_tau")] == (0.0, 0.0)
    assert out.scalars[names.index("force_limited")] == 0.0


def test_baselines_take_the_force_from_the_sensor():
    ctrl = make(DRC)
    ctrl.reset(static_input())
    out = ctrl.update(static_input(k=1, f_sensor=(3.0, -2.0)))
    assert out.scalars[:2] == (3.0, -2.0)
    out = ctrl.update(static_input(k=2, f_sensor=None))
    assert out.scalars[:2] == (0.0, 0.0)


def test_gains_are_validated():
    with pytest.raises(ValueError):
        ProposedGains(kappa=1.5)
    with pytest.raises(ValueError):
        ProposedGains(eps_s_rad_per_s=0.0)
    with pytest.raises(ValueError):
        make(ProposedController, motor=MotorParams(torque_limit_nm=0.0))


# ----------------------------------------------------------------------------- closed loop


def test_proposed_holds_the_arm_without_a_human():
    ctrl = ProposedController(GEOM, [DRIVE] * 2, [FRICTIONLESS] * 2)
    plant = FlexArm(START, human_stiffness=0.0, human_damping=0.0)
    worst = [0.0]

    def watch(k, out):
        worst[0] = max(worst[0], max(abs(plant.q[i] - START[i]) for i in range(2)))

    out = run_closed_loop(ctrl, plant, 1.5, on_output=watch)
    assert worst[0] < 2e-3
    assert not any(out.saturated)


@pytest.mark.slow
@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0)])
def test_force_term_yields_along_a_push_above_f_safe(direction):
    """Intention frozen (alpha = 0), a steady push that would hold 16 N at the hand: e_tau =
    J^T(f_d - f) moves the arm along the push and the force comes down toward F_safe; with the
    force term off (k_tau = 0) the arm holds and the force stays at ~16 N."""
    results = {}
    for k_tau in (0.1, 0.0):
        ctrl = ProposedController(
            GEOM, [DRIVE] * 2, [FRICTIONLESS] * 2, ProposedGains(k_tau_rad_per_nm_s2=k_tau),
            IntentionParams(alpha_m_per_n_s=0.0),
        )
        plant = FlexArm(START)
        z0 = kinematics.forward_kinematics(GEOM, START)
        push = 16.0 / 300.0

        def target(t):
            r = min(1.0, t / 0.5)
            return (z0[0] + r * push * direction[0], z0[1] + r * push * direction[1])

        forces = []
        run_closed_loop(ctrl, plant, 5.0, target, on_output=lambda k, out: forces.append(math.hypot(*plant.f_h)))
        z = kinematics.forward_kinematics(GEOM, plant.q)
        moved = (z[0] - z0[0]) * direction[0] + (z[1] - z0[1]) * direction[1]
        zh = ctrl.reference.estimator.z_hd_hat
        assert zh == z0  # intention frozen at the start
        results[k_tau] = (moved, forces[-1], max(forces))
    moved, f_end, f_max = results[0.1]
    # yield rate ~ (k_tau/kp) J J^T: at this pose 6e-4 m/(N*s) along x, 1.2e-3 along y
    assert moved > 0.005  # the hand went along the push
    assert f_end < f_max - 3.0
    assert f_end > 7.0  # the dead zone stops the yield at the band's edge
    held, f_end0, _ = results[0.0]
    assert abs(held) < 0.004 and f_end0 > 14.0


def test_anti_windup_freezes_integrals_while_saturated():
    tiny = MotorParams(torque_limit_nm=0.001)
    ctrl = make(ProposedController, motor=tiny)
    base = static_input()
    ctrl.reset(base)
    # far from the reference (big s) with a 40 N push in the estimate: e_tau != 0, u saturates
    jac = kinematics.jacobian(GEOM, START)
    g = kinematics.gravity_torque(GEOM, START)
    tau = [g[i] - (jac[0][i] * 40.0) for i in range(2)]
    tors = tuple(compliance.torsion_from_torque(DRIVE, t) for t in tau)
    q = (START[0] + 0.2, START[1] - 0.2)
    ix = ctrl.scalar_names.index("z_hd_hat_x")
    first = None
    for k in range(1, 1500):
        out = ctrl.update(static_input(q=q, torsion=tors, k=k))
        assert all(out.saturated)
        assert all(abs(u) <= 0.001 for u in out.torque_nm)
        if first is None:
            first = out.scalars[ix]
        # the intention (an integral too) is frozen from the cycle after the first saturation
        assert out.scalars[ix] == first
    st = ctrl.adaptive_state
    assert all(v == 0.0 for values in st.values() for v in values)
    # same inputs with a torque limit that is not reached: the integrals move
    free = make(ProposedController, motor=MotorParams(torque_limit_nm=1e3))
    free.reset(base)
    for k in range(1, 200):
        out = free.update(static_input(q=q, torsion=tors, k=k))
    assert not any(out.saturated)
    assert any(abs(v) > 0 for v in free.adaptive_state["int_e_tau"])
    assert all(abs(v) <= ProposedGains().int_e_tau_max_nm_s for v in free.adaptive_state["int_e_tau"])


def test_dismc_integrals_frozen_while_saturated():
    ctrl = make(DISMC, motor=MotorParams(torque_limit_nm=0.001))
    ctrl.reset(static_input())
    q = (START[0] + 0.1, START[1] + 0.1)
    for k in range(1, 500):
        out = ctrl.update(static_input(q=q, k=k))
    assert all(out.saturated)
    i_int = ctrl.term_names.index("int_e_q")
    i_w = ctrl.term_names.index("w_st")
    assert out.terms[i_int] == (0.0, 0.0) and out.terms[i_w] == (0.0, 0.0)
    free = make(DISMC, motor=MotorParams(torque_limit_nm=1e3))
    free.reset(static_input())
    for k in range(1, 500):
        out = free.update(static_input(q=q, k=k))
    gains = DISMCGains()
    assert all(0 < abs(v) <= gains.int_e_q_max_rad_s for v in out.terms[i_int])
    assert all(abs(v) <= gains.v_max_nm for v in out.terms[i_w])


def test_joint_pd_moves_to_a_target_and_follows_a_trajectory():
    pd = JointPD(GEOM, [DRIVE] * 2, [FRICTIONLESS] * 2)
    plant = FlexArm(START, human_stiffness=0.0, human_damping=0.0)
    target = (START[0] + 0.1, START[1] - 0.15)
    pd.set_trajectory(MinimumJerkTrajectory(START, target, 1.0))
    errs = []

    def watch(k, out):
        errs.append(max(abs(v) for v in out.terms[pd.term_names.index("e_q")]))

    run_closed_loop(pd, plant, 2.0, on_output=watch)
    assert max(errs) < 0.02  # tracking during the move (gravity feed-forward, no integrator)
    assert max(abs(plant.q[i] - target[i]) for i in range(2)) < 2e-3
    assert pd.trajectory_done(2000, DT)


def test_joint_pd_time_comes_from_the_period_index():
    pd = make(JointPD)
    traj = MinimumJerkTrajectory(START, (0.0, 1.0), 2.0)
    pd.set_trajectory(traj, start_period_index=100)
    pd.reset(static_input(k=100))
    out = pd.update(static_input(k=600))
    assert out.scalars == (0.5,)
    assert out.terms[pd.term_names.index("q_ref")] == traj(0.5)[0]


def test_calibration_waypoints_sweep_each_joint_both_ways():
    lo, hi = (-2.0, 0.5), (-1.0, 2.5)
    pts = calibration_waypoints(lo, hi, lines_per_joint=4, margin_rad=0.0)
    traj = WaypointTrajectory(pts, max_speed_rad_s=0.5)
    t = np.arange(0.0, traj.duration_s, 0.01)
    qd = np.array([traj(x)[1] for x in t])
    assert np.max(np.abs(qd)) <= 0.5 + 1e-9
    for j in range(2):
        assert (qd[:, j] > 0.05).any() and (qd[:, j] < -0.05).any()
    q = np.array([traj(x)[0] for x in t])
    assert q.min(axis=0) == pytest.approx(lo, abs=1e-9) and q.max(axis=0) == pytest.approx(hi, abs=1e-9)


def test_velocity_source_link_changes_only_the_velocity_feedback():
    motor = make(ProposedController)
    link = make(ProposedController, gains=ProposedGains(velocity_source=VelocitySource.LINK))
    lm = motor.linear_law(0, 1.7e4)
    ll = link.linear_law(0, 1.7e4)
    assert lm.link_velocity_gain == 0.0 and ll.link_velocity_gain < 0.0
    assert ll.motor_velocity_gain + ll.link_velocity_gain == pytest.approx(lm.motor_velocity_gain)
    assert lm.position_gain == ll.position_gain and lm.torsion_gain == ll.torsion_gain


def test_friction_direction_uses_the_reference_only_near_rest():
    from mrm_hil.control.controllers import _friction_direction

    inv = 1.0 / 0.03
    assert _friction_direction(0.0, 0.5, inv, 0.0) == 0.0  # w = 0: a stuck rotor gets none
    assert _friction_direction(0.0, 0.5, inv, 1.0) == 1.0  # w = 1: the reference leads the reversal
    assert _friction_direction(0.0, -0.01, inv, 1.0) == pytest.approx(-1.0 / 3.0)
    assert _friction_direction(0.05, -0.5, inv, 1.0) == 1.0  # moving: the measured velocity rules
    assert _friction_direction(-0.2, 0.5, inv, 1.0) == -1.0


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.floats(-7.0, 7.0), min_size=2, max_size=2),
    st.lists(st.floats(0.05, 1.5), min_size=2, max_size=2),
    st.lists(st.sampled_from([0.0, 0.7, 3.1]), min_size=4, max_size=4),
    st.sampled_from([(0.0, -9.81), (1.3, -9.7), (-2.0, 0.5)]),
)
def test_two_link_gravity_is_the_general_pass_bit_for_bit(q, lengths, masses, gravity):
    # zero masses included: the general pass skips a body without mass, and so must the closed form
    geom = kinematics.ArmGeometry(tuple(lengths), tuple(masses[:2]), tuple(masses[2:]), gravity)
    assert kinematics.gravity_torque(geom, q) == kinematics._gravity_general(geom, q, *geom.gravity_mps2)
