"""Physics of mrm-hil: kinematics, compliance law, emulated plant, human.

Every test asserts against a closed form (an elliptic-integral period, a mode frequency, eq. 12,
finite differences of an independently written energy), not against the code's own output.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import ellipk

from mrm_hil.config import load_profile
from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.emulator.arm import EmulatedArm
from mrm_hil.emulator.human import HumanParams, human_force, intention, make_human
from mrm_hil.emulator.plant import DEFAULT_DRIVE, Plant, PlantParams, default_plant_params

G = 9.81
GEOMS = {
    1: ArmGeometry((0.30,), (2.0,), (0.4,), (0.0, -G)),
    2: ArmGeometry((0.30, 0.30), (2.0, 1.5), (0.3, 0.5), (0.0, -G)),
    3: ArmGeometry((0.30, 0.30, 0.15), (2.0, 1.5, 0.8), (0.3, 0.2, 0.5), (0.0, -G)),
}
LOSSLESS = dict(
    friction_b_nms_per_rad=0.0,
    friction_fc_nm=0.0,
    friction_fs_nm=0.0,
    link_viscous_nms_per_rad=0.0,
    structural_damping_nms_per_rad=0.0,
    hysteresis_nm=0.0,
)
NO_BRAKE = (False, False, False)


# ------------------------------------------------------------------ independent reference model
def mass_points(geom: ArmGeometry, q):
    """(x, y, mass, rotational inertia, absolute angle index) of every mass, written from scratch."""
    pts = []
    x = y = a = 0.0
    for i, (l, m, mt) in enumerate(zip(geom.link_length_m, geom.link_mass_kg, geom.tip_mass_kg)):
        a += q[i]
        pts.append((x + 0.5 * l * math.cos(a), y + 0.5 * l * math.sin(a), m, m * l * l / 12.0, i))
        x += l * math.cos(a)
        y += l * math.sin(a)
        pts.append((x, y, mt, 0.0, i))
    return pts


def ref_kinetic(geom, q, qd, h=1e-5):
    """Kinetic energy from finite-difference velocities of every mass point plus rod spin."""
    qp = [q[i] + h * qd[i] for i in range(len(q))]
    qm = [q[i] - h * qd[i] for i in range(len(q))]
    e = 0.0
    for (p1, p0) in zip(mass_points(geom, qp), mass_points(geom, qm)):
        vx = (p1[0] - p0[0]) / (2 * h)
        vy = (p1[1] - p0[1]) / (2 * h)
        w = sum(qd[: p1[4] + 1])
        e += 0.5 * p1[2] * (vx * vx + vy * vy) + 0.5 * p1[3] * w * w
    return e


def ref_potential(geom, q):
    gx, gy = geom.gravity_mps2
    return -sum(m * (gx * x + gy * y) for (x, y, m, _i, _k) in mass_points(geom, q))


def rand_q(rng, n):
    return tuple(rng.uniform(-math.pi, math.pi, n).tolist())


# ------------------------------------------------------------------ kinematics
@pytest.mark.parametrize("n", [1, 2, 3])
def test_jacobian_matches_finite_differences_of_fk(n):
    geom = GEOMS[n]
    rng = np.random.default_rng(n)
    h = 1e-6
    for _ in range(20):
        q = rand_q(rng, n)
        jac = np.array(kinematics.jacobian(geom, q))
        fd = np.zeros_like(jac)
        for j in range(n):
            dq = np.zeros(n)
            dq[j] = h
            fp = np.array(kinematics.forward_kinematics(geom, tuple(np.add(q, dq))))
            fm = np.array(kinematics.forward_kinematics(geom, tuple(np.subtract(q, dq))))
            fd[:, j] = (fp - fm) / (2 * h)
        assert jac.shape == (geom.task_dim, n)
        np.testing.assert_allclose(jac, fd, atol=1e-8)
        # J_dot q_d = d/dt (J) q_d along q_d
        qd = rng.uniform(-3, 3, n)
        jp = np.array(kinematics.jacobian(geom, tuple(np.add(q, h * qd))))
        jm = np.array(kinematics.jacobian(geom, tuple(np.subtract(q, h * qd))))
        np.testing.assert_allclose(
            kinematics.jacobian_dot_times_qd(geom, q, tuple(qd)), (jp - jm) / (2 * h) @ qd, atol=1e-7
        )


@pytest.mark.parametrize("n", [1, 2, 3])
def test_mass_matrix_spd_and_kinetic_energy(n):
    geom = GEOMS[n]
    rng = np.random.default_rng(10 + n)
    for _ in range(20):
        q = rand_q(rng, n)
        qd = tuple(rng.uniform(-3, 3, n).tolist())
        m = np.array(kinematics.mass_matrix(geom, q))
        np.testing.assert_allclose(m, m.T, atol=0.0)
        assert np.linalg.eigvalsh(m).min() > 0.0
        assert 0.5 * np.array(qd) @ m @ np.array(qd) == pytest.approx(ref_kinetic(geom, q, qd), rel=1e-8)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_coriolis_and_gravity_from_lagrangian(n):
    """C q_d = M_dot q_d - dT/dq (Lagrange) and g = dV/dq, all by finite differences."""
    geom = GEOMS[n]
    rng = np.random.default_rng(20 + n)
    h = 1e-4  # outer difference of an inner one (ref_kinetic): larger step against round-off
    for _ in range(20):
        q = np.array(rand_q(rng, n))
        qd = rng.uniform(-3, 3, n)
        mdot = (np.array(kinematics.mass_matrix(geom, tuple(q + h * qd)))
                - np.array(kinematics.mass_matrix(geom, tuple(q - h * qd)))) / (2 * h)
        dtdq = np.zeros(n)
        dvdq = np.zeros(n)
        for j in range(n):
            e = np.zeros(n)
            e[j] = h
            dtdq[j] = (ref_kinetic(geom, tuple(q + e), tuple(qd)) - ref_kinetic(geom, tuple(q - e), tuple(qd))) / (2 * h)
            dvdq[j] = (ref_potential(geom, tuple(q + e)) - ref_potential(geom, tuple(q - e))) / (2 * h)
        np.testing.assert_allclose(kinematics.coriolis_times_qd(geom, tuple(q), tuple(qd)), mdot @ qd - dtdq, atol=2e-5)
        np.testing.assert_allclose(kinematics.gravity_torque(geom, tuple(q)), dvdq, atol=1e-7)
        assert kinematics.potential_energy(geom, tuple(q)) == pytest.approx(ref_potential(geom, tuple(q)), abs=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_inverse_kinematics_round_trip(n):
    geom = GEOMS[n]
    rng = np.random.default_rng(30 + n)
    for _ in range(50):
        q = np.array(rand_q(rng, n))
        if n >= 2:
            # keep away from the stretched/folded singularity, where the elbow branch is ambiguous
            q[1] = math.copysign(rng.uniform(0.2, math.pi - 0.2), q[1])
        guess = q + rng.uniform(-0.1, 0.1, n)
        q_ik = kinematics.inverse_kinematics(geom, kinematics.forward_kinematics(geom, tuple(q)), tuple(guess))
        np.testing.assert_allclose(q_ik, q, atol=1e-9)
    # the 2*pi branch follows the guess
    q = (2 * math.pi + 0.3,) + (0.5,) * (n - 1)
    q_ik = kinematics.inverse_kinematics(geom, kinematics.forward_kinematics(geom, q), q)
    np.testing.assert_allclose(q_ik, q, atol=1e-9)
    if n == 3:
        # out of reach: the wrist lands on the boundary along its bearing, the orientation is kept
        reach = sum(geom.link_length_m[:2])
        q_ik = kinematics.inverse_kinematics(geom, (3 * reach, 0.0, 0.4), (0.1, 0.5, -0.2))
        x, y, phi = kinematics.forward_kinematics(geom, q_ik)
        assert phi == pytest.approx(0.4, abs=1e-12)
        wrist = (x - geom.link_length_m[2] * math.cos(phi), y - geom.link_length_m[2] * math.sin(phi))
        assert math.hypot(*wrist) == pytest.approx(reach, rel=1e-9)
        target_wrist = (3 * reach - geom.link_length_m[2] * math.cos(0.4), -geom.link_length_m[2] * math.sin(0.4))
        assert math.atan2(wrist[1], wrist[0]) == pytest.approx(math.atan2(target_wrist[1], target_wrist[0]), abs=1e-9)


def test_solve_small_and_damped_transpose_solve():
    rng = np.random.default_rng(40)
    for n in (1, 2, 3):
        a = rng.normal(size=(n, n)) + 3 * np.eye(n)
        b = rng.normal(size=n)
        np.testing.assert_allclose(kinematics.solve_small(a.tolist(), b.tolist()), np.linalg.solve(a, b), rtol=1e-12)
    geom = GEOMS[2]
    q = (0.4, 1.1)
    jac = kinematics.jacobian(geom, q)
    tau = (1.5, -0.7)
    f = kinematics.dls_solve_transpose(jac, tau, 0.0)
    np.testing.assert_allclose(np.array(jac).T @ np.array(f), tau, atol=1e-12)
    # with the fade-in damping a regular pose still gets the exact inverse
    f2 = kinematics.dls_solve_transpose(jac, tau, 0.05, manipulability_threshold=0.01)
    np.testing.assert_allclose(f2, f, atol=1e-12)
    # at the stretched singularity the damped force stays bounded
    jac_s = kinematics.jacobian(geom, (0.4, 0.0))
    f_s = kinematics.dls_solve_transpose(jac_s, tau, 0.05)
    assert np.all(np.isfinite(f_s)) and np.linalg.norm(f_s) < 1e3
    with pytest.raises(ZeroDivisionError):
        kinematics.dls_solve_transpose(jac_s, tau, 0.0)


# ------------------------------------------------------------------ compliance law
drive_st = st.builds(
    DriveParams,
    gear_ratio=st.sampled_from([50.0, 80.0, 100.0, 160.0]),
    k_f0_nm_per_rad=st.floats(1.3e4, 2.5e4),
    c_f_per_nm=st.floats(0.018, 0.036),
    k_w0_nm_per_rad=st.floats(14.0, 26.0),
    c_w_per_nm=st.floats(2.8, 5.2),
)


@settings(max_examples=300, deadline=None)
@given(p=drive_st, tau=st.floats(-400.0, 400.0), guess=st.floats(-100.0, 100.0))
def test_compliance_inverse_round_trip(p, tau, guess):
    dth = compliance.torsion_from_torque(p, tau)
    assert abs(dth) < compliance.max_torsion_rad(p)
    tau_back = compliance.torque_from_torsion(p, dth, guess)
    assert tau_back == pytest.approx(tau, rel=1e-12, abs=1e-12)
    # odd
    assert compliance.torque_from_torsion(p, -dth) == pytest.approx(-tau_back, rel=1e-13, abs=1e-13)
    # eq. 13 with the true wave-generator torque tau_f/gamma is the exact inverse
    tau_hat, clamped = compliance.estimate_torque_eq13(p, dth, tau / p.gear_ratio)
    inside = math.atan(p.c_f_per_nm * abs(tau)) < 1.5  # the default clamp of the tan argument
    assert clamped is not inside
    if inside:
        assert tau_hat == pytest.approx(tau, rel=1e-9, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(p=drive_st, a=st.floats(-0.003, 0.003), b=st.floats(-0.003, 0.003))
def test_compliance_inverse_strictly_monotonic(p, a, b):
    limit = compliance.max_torsion_rad(p)
    a = max(min(a, 0.999 * limit), -0.999 * limit)
    b = max(min(b, 0.999 * limit), -0.999 * limit)
    if a < b:
        assert compliance.torque_from_torsion(p, a) < compliance.torque_from_torsion(p, b)


def test_compliance_closed_forms():
    p = DEFAULT_DRIVE
    # low-torque stiffness: 1/(1/k_f0 + 1/(gamma^2 k_w0)) = 17352 N·m/rad with the section-8 values
    k = compliance.low_torque_stiffness(p)
    assert k == pytest.approx(1.0 / (1 / 1.9e4 + 1 / (100.0**2 * 20.0)), rel=1e-15)
    h = 1e-9
    assert (compliance.torque_from_torsion(p, h) - compliance.torque_from_torsion(p, -h)) / (2 * h) == pytest.approx(k, rel=1e-6)
    # eq. 12 at 40 N·m, written out
    tau = 40.0
    eq12 = math.atan(0.027 * tau) / (0.027 * 1.9e4) + (1 - math.exp(-4.0 * tau / 100)) / (100 * 4.0 * 20.0)
    assert compliance.torsion_from_torque(p, tau) == pytest.approx(eq12, rel=1e-15)
    # complementary energy = integral of dtheta(tau) d tau (Simpson)
    ts = np.linspace(0.0, 60.0, 2001)
    vals = np.array([compliance.torsion_from_torque(p, t) for t in ts])
    simpson = (ts[1] - ts[0]) / 3 * (vals[0] + vals[-1] + 4 * vals[1:-1:2].sum() + 2 * vals[2:-1:2].sum())
    assert compliance.complementary_energy_j(p, 60.0) == pytest.approx(simpson, rel=1e-9)
    # outside the law's range there is no torque; eq. 13 clamps and flags
    with pytest.raises(ValueError):
        compliance.torque_from_torsion(p, 1.01 * compliance.max_torsion_rad(p))
    tau_hat, clamped = compliance.estimate_torque_eq13(p, 0.0031, 0.4)
    assert clamped and tau_hat == pytest.approx(math.tan(1.5) / 0.027)


# ------------------------------------------------------------------ plant
def test_numba_dynamics_match_python_kinematics():
    for n in (1, 2, 3):
        params = PlantParams(geometry=GEOMS[n])
        rng = np.random.default_rng(50 + n)
        plant = Plant(params, (0.0,) * n)
        for _ in range(10):
            q = rand_q(rng, n)
            qd = tuple(rng.uniform(-3, 3, n).tolist())
            plant.set_state(q_rad=q, qd_rad_s=qd, theta_m_rad=[100 * v for v in q])
            m, cqd, g = plant.dynamics_terms()
            np.testing.assert_allclose(m, kinematics.mass_matrix(GEOMS[n], q), rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(cqd, kinematics.coriolis_times_qd(GEOMS[n], q, qd), rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(g, kinematics.gravity_torque(GEOMS[n], q), rtol=1e-12, atol=1e-13)


def test_initial_state_is_static_equilibrium():
    params = default_plant_params(2, kinematic_error_rad=2.9e-4)
    q0 = (-math.pi / 2, math.pi / 2)  # upper arm hanging, forearm level
    plant = Plant(params, q0)
    tau_g = kinematics.gravity_torque(params.geometry, q0)
    # torsion is a difference of ~157 rad motor-side angles: resolution ~3e-16 rad ~ 5e-12 N·m
    np.testing.assert_allclose(plant.tau_f_nm, tau_g, rtol=1e-10, atol=1e-10)
    for i in range(2):
        assert plant.torsion_rad[i] == pytest.approx(compliance.torsion_from_torque(DEFAULT_DRIVE, tau_g[i]), rel=1e-10)
    hold = plant.holding_torque_nm
    for _ in range(200):
        plant.advance(1e-3, hold, NO_BRAKE[:2])
    np.testing.assert_allclose(plant.q_rad, q0, atol=1e-9)


def test_static_torsion_equals_eq12():
    """Horizontal plane, the hand held by a stiff damped spring; constant motor torques. At rest
    tau_f = gamma * tau_m and the torsion must be eq. 12 of the TRUE drive."""
    drives = (
        replace(DEFAULT_DRIVE, k_f0_nm_per_rad=1.9e4 * 1.08, c_f_per_nm=0.027 * 0.93),
        replace(DEFAULT_DRIVE, k_w0_nm_per_rad=20.0 * 0.9, c_w_per_nm=4.0 * 1.1),
    )
    params = default_plant_params(
        2, vertical=False, drive=drives, friction_fc_nm=0.0, friction_fs_nm=0.0, hysteresis_nm=0.0,
        link_viscous_nms_per_rad=2.0,
    )
    q0 = (0.3, 1.2)
    z0 = kinematics.forward_kinematics(params.geometry, q0)
    holder = HumanParams(G_H_n_per_m=2000.0, C_H_ns_per_m=150.0, amplitude_m=0.0, z0_x_m=z0[0], z0_y_m=z0[1])
    plant = Plant(params, q0, human=holder)
    tau_m = (0.15, -0.08)  # motor side: 15 and -8 N·m at the links
    for _ in range(6000):
        plant.advance(1e-3, tau_m, (False, False))
    assert max(abs(v) for v in plant.qd_rad_s) < 1e-9
    for i in range(2):
        tau_f = drives[i].gear_ratio * tau_m[i]
        assert plant.tau_f_nm[i] == pytest.approx(tau_f, rel=1e-6)
        dth_eq12 = (math.atan(drives[i].c_f_per_nm * tau_f) / (drives[i].c_f_per_nm * drives[i].k_f0_nm_per_rad)
                    + math.copysign(1 - math.exp(-drives[i].c_w_per_nm * abs(tau_m[i])), tau_m[i])
                    / (drives[i].gear_ratio * drives[i].c_w_per_nm * drives[i].k_w0_nm_per_rad))
        rel = abs(plant.torsion_rad[i] - dth_eq12) / abs(dth_eq12)
        print(f"joint {i}: static torsion {plant.torsion_rad[i]:.9e} rad, eq. 12 {dth_eq12:.9e} rad, rel. error {rel:.1e}")
        assert rel <= 1e-6


def test_energy_conserved_two_joint_vertical():
    """Friction, damping, hysteresis off, no input, pre-twisted drives: RK4 at 0.2 ms conserves
    total energy (links, rotors, gravity, springs) to << 1 % of the peak kinetic + spring energy
    over 10 s. The rotor coupling must act both ways (Lagrangian form) for this to hold."""
    params = default_plant_params(2, **LOSSLESS)
    plant = Plant(params, (-math.pi / 2 + 0.6, 1.0))
    th = list(plant.theta_m_rad)
    th[0] += 100 * 1.5e-3  # +26 N·m of extra twist on joint 1
    th[1] -= 100 * 8e-4  # -14 N·m on joint 2
    plant.set_state(theta_m_rad=th)
    e0 = plant.energy_j()
    peak = 0.0
    drift = 0.0
    for _ in range(10_000):
        plant.advance(1e-3, (0.0, 0.0), (False, False))
        kin, pot, spring = plant.energy_parts_j()
        peak = max(peak, kin + spring)
        drift = max(drift, abs(kin + pot + spring - e0))
    print(f"energy drift {100 * drift / peak:.4f} % of peak kinetic+spring {peak:.3f} J")
    assert peak > 1.0  # the arm really swings
    assert drift <= 0.01 * peak


def test_losses_make_the_arm_passive():
    """Default friction, damping and link viscosity (hysteresis off: its state stores energy the
    energy function does not count), 3 joints with kinematic error, no input, released from rest:
    the mechanical energy never increases (beyond round-off) and ends far below where it started."""
    params = default_plant_params(3, kinematic_error_rad=2.9e-4, kinematic_error_phase_rad=0.4,
                                  hysteresis_nm=0.0, link_viscous_nms_per_rad=0.05)
    plant = Plant(params, (-math.pi / 2 + 1.6, 0.5, 0.3))
    e0 = e_prev = plant.energy_j()
    worst_rise = 0.0
    for _ in range(3000):
        plant.advance(1e-3, (0.0, 0.0, 0.0), NO_BRAKE)
        e = plant.energy_j()
        worst_rise = max(worst_rise, e - e_prev)
        e_prev = e
    assert worst_rise < 1e-6
    assert e_prev < e0 - 5.0


def _crossing_times(ts, ys, level):
    """Times of upward crossings of level, linearly interpolated."""
    out = []
    for k in range(1, len(ys)):
        if ys[k - 1] < level <= ys[k]:
            f = (level - ys[k - 1]) / (ys[k] - ys[k - 1])
            out.append(ts[k - 1] + f * (ts[k] - ts[k - 1]))
    return out


def test_pendulum_period_one_joint():
    """Large-amplitude pendulum, stiff drive, lossless, motor free: T = 4 sqrt(J/(m g l_c)) K(k),
    k = sin(theta0/2), J = m l^2/3 + gamma^2 I_m (the rotor turns with the link)."""
    stiff = replace(DEFAULT_DRIVE, k_f0_nm_per_rad=1.9e5, k_w0_nm_per_rad=200.0)
    geom = ArmGeometry((0.30,), (2.0,), (0.0,), (0.0, -G))
    params = PlantParams(geometry=geom, drive=(stiff,), **LOSSLESS)
    amplitude = 2.0  # rad from hanging (115 deg)
    plant = Plant(params, (-math.pi / 2 + amplitude,))
    ts, qs = [0.0], [plant.q_rad[0]]
    for _ in range(7000):
        plant.advance(1e-3, (0.0,), (False,))
        ts.append(plant.t_s)
        qs.append(plant.q_rad[0])
    ups = _crossing_times(ts, qs, -math.pi / 2)
    assert len(ups) >= 2
    period = (ups[-1] - ups[0]) / (len(ups) - 1)
    inertia = 2.0 * 0.3**2 / 3 + 100.0**2 * 2.5e-5
    expected = 4 * math.sqrt(inertia / (2.0 * G * 0.15)) * ellipk(math.sin(amplitude / 2) ** 2)
    err = period / expected - 1
    print(f"pendulum period {period:.6f} s, closed form {expected:.6f} s, error {100 * err:.5f} %")
    assert abs(err) <= 1e-3


def test_drive_mode_frequency_one_joint():
    """Small twist, gravity off, lossless: the motor and the link oscillate against each other at
    omega = sqrt(k (1/J_m + 1/J_l)), J_m = gamma^2 I_m (link-referred), k the low-torque stiffness."""
    geom = ArmGeometry((0.30,), (2.0,), (0.0,), (0.0, 0.0))
    params = PlantParams(geometry=geom, **LOSSLESS)
    plant = Plant(params, (0.0,))
    plant.set_state(theta_m_rad=(100.0 * 2e-6,))
    ts, ds = [0.0], [plant.torsion_rad[0]]
    for _ in range(1000):
        plant.advance(2e-4, (0.0,), (False,))
        ts.append(plant.t_s)
        ds.append(plant.torsion_rad[0])
    ups = _crossing_times(ts, ds, 0.0)
    omega = 2 * math.pi * (len(ups) - 1) / (ups[-1] - ups[0])
    k = compliance.low_torque_stiffness(DEFAULT_DRIVE)
    expected = math.sqrt(k * (1 / (100.0**2 * 2.5e-5) + 1 / (2.0 * 0.3**2 / 3)))
    err = omega / expected - 1
    print(f"drive mode {omega / (2 * math.pi):.3f} Hz, closed form {expected / (2 * math.pi):.3f} Hz, error {100 * err:.4f} %")
    assert abs(err) <= 0.01


def _fall(params, q0, brake_cmd, braked=False, duration_s=2.0):
    plant = Plant(params, q0, braked=braked)
    qs, qds = [], []
    for _ in range(int(duration_s * 1000)):
        plant.advance(1e-3, (0.0,) * params.n, brake_cmd)
        qs.append(plant.q_rad)
        qds.append(plant.qd_rad_s)
    return plant, np.array(qs), np.array(qds)


def test_brake_holds_vertical_arm_and_arm_falls_without_it():
    params = default_plant_params(2)
    q0 = (-math.pi / 2 + 1.0, 0.8)  # ~10 N·m of gravity on joint 1
    # torque off, no brake: gravity beats the motor friction, the arm falls
    _, qs, _ = _fall(params, q0, (False, False), duration_s=0.5)
    print(f"no brake: fell {qs[-1, 0] - q0[0]:.3f} rad in 0.5 s")
    assert abs(qs[-1, 0] - q0[0]) > 0.3
    # torque off, brake commanded at t = 0: the arm sags during the engage delay, then is held
    plant = Plant(params, q0)
    engaged_at = None
    for k in range(2000):
        plant.advance(1e-3, (0.0, 0.0), (True, True))
        if engaged_at is None and all(plant.brake_engaged):
            engaged_at = plant.t_s
    assert engaged_at == pytest.approx(params.brake_engage_delay_s, abs=1.01e-3)
    assert max(abs(v) for v in plant.qd_rad_s) < 5e-3
    assert abs(plant.q_rad[0] - q0[0]) < 0.05
    speeds = []
    for _ in range(500):
        plant.advance(1e-3, (0.0, 0.0), (True, True))
        speeds.append(max(abs(v) for v in plant.qd_rad_s))
    print(f"brake: engaged at {engaged_at * 1e3:.0f} ms, sag {plant.q_rad[0] - q0[0]:.4f} rad, "
          f"max link speed 2-2.5 s {max(speeds):.1e} rad/s")
    assert max(speeds) < 5e-3
    assert plant.theta_m_d_rad_s == (0.0, 0.0) or max(abs(v) for v in plant.theta_m_d_rad_s) < 1e-6
    # released again, it falls after the release delay
    for _ in range(300):
        plant.advance(1e-3, (0.0, 0.0), (False, False))
    assert abs(plant.q_rad[0] - q0[0]) > 0.1


def test_weak_brake_slips_with_its_holding_torque():
    """A brake weaker than the load slips; the motor-side friction it applies is its holding torque."""
    params = default_plant_params(2, brake_holding_torque_nm=0.03)  # 3 N·m link side < ~10 N·m load
    q0 = (-math.pi / 2 + 1.0, 0.8)
    plant, qs, _ = _fall(params, q0, (True, True), braked=True, duration_s=0.3)
    assert qs[-1, 0] < q0[0] - 0.05
    assert plant.theta_m_d_rad_s[0] < 0.0
    # friction on the slipping rotor = Stribeck + holding torque (opposing the motion)
    v = plant.theta_m_d_rad_s[0] / 100.0
    expected = 0.01 * v - (0.02 + 0.008 * math.exp(-400 * v * v) + 0.03)
    assert plant.friction_nm[0] == pytest.approx(expected, rel=1e-9)


def test_hysteresis_state_bounded_and_loop_has_width():
    params = default_plant_params(1, vertical=False)
    plant = Plant(params, (0.0,))
    hyst = []
    for k in range(2000):
        tau = 0.15 * math.sin(2 * math.pi * 2.0 * k * 1e-3)
        plant.advance(1e-3, (tau,), (False,))
        hyst.append(plant.hysteresis_nm[0])
    assert max(abs(v) for v in hyst) <= 0.3 * (1 + 1e-4)  # RK4 may overshoot the bound by ~1e-5
    assert max(hyst) > 0.2 and min(hyst) < -0.2


@pytest.mark.parametrize("speed_rad_s", [0.5, 2.0, 5.0])
def test_braking_a_spinning_rotor_stays_finite_and_the_hysteresis_bounded(speed_rad_s):
    """The brake stops the rotor while the link swings on: the drive twists fast, the Dahl state's
    rate constant is sigma*|twist rate|/H (h*lambda ~ 46 at 0.7 rad/s). Integrated by RK4 it went
    to NaN within a millisecond at 2 and 5 rad/s; it must stay finite and within [-H, H]."""
    from mrm_hil.config import load_profile
    from mrm_hil.emulator.build import build_plant

    plant = build_plant(load_profile("mrm2"), None)  # the shipped arm's true drives
    params = plant.params
    for _ in range(5000):
        if abs(plant.qd_rad_s[1]) >= speed_rad_s:
            break
        plant.advance(1e-3, (0.0, 0.4), (False, False))
    assert abs(plant.qd_rad_s[1]) >= speed_rad_s
    h_max = max(params.hysteresis_nm) if isinstance(params.hysteresis_nm, tuple) else params.hysteresis_nm
    for _ in range(300):
        plant.advance(1e-3, (0.0, 0.0), (True, True))
        assert np.all(np.isfinite(plant.plant_state_vector()))
        assert max(abs(v) for v in plant.hysteresis_nm) <= h_max * (1 + 1e-9)
    assert max(abs(v) for v in plant.qd_rad_s) < 0.2 * speed_rad_s  # the brakes took the motion out


# ------------------------------------------------------------------ human
def test_a_human_started_later_follows_the_same_trajectory_shifted_and_waits_before():
    """start_human(t0): the handshake of a human started at t0 is the one started at 0, shifted;
    before t0 it rests at z0 (an emulator process waits for its host with the human holding)."""
    from mrm_hil.config import load_profile
    from mrm_hil.emulator.arm import EmulatedArm

    z0 = (0.3, -0.1)
    a = make_human(7, z0)
    late = replace(a, t_origin_s=2.5).as_array()
    for tau in (0.0, 0.4, 1.3, 4.0):
        assert intention(2.5 + tau, late) == pytest.approx(intention(tau, a.as_array()), abs=1e-12)
    assert intention(1.0, late) == pytest.approx(z0, abs=0.0)
    # the emulated arm's human holds while it waits: the braked arm stays in its equilibrium
    arm = EmulatedArm(load_profile("mrm2"), 0)
    arm.hold_human()
    torsion0 = np.subtract(np.divide(arm.plant.theta_m_rad, 100.0), arm.plant.q_rad)
    arm.advance_to(3_000_000_000)
    assert max(abs(v) for v in arm.plant.f_h_n) < 1e-9
    torsion = np.subtract(np.divide(arm.plant.theta_m_rad, 100.0), arm.plant.q_rad)
    assert np.abs(torsion - torsion0).max() < 1e-9
    arm.start_human(3_000_000_000)
    arm.advance_to(3_500_000_000)
    assert 0.0 < max(abs(v) for v in arm.plant.f_h_n) < 2.0  # ramping in from rest


def test_human_is_seeded_closed_form_and_follows_eq26():
    z0 = (0.3, -0.1)
    a = make_human(7, z0)
    b = make_human(7, z0)
    c = make_human(8, z0)
    assert a == b and a != c
    pa = a.as_array()
    assert intention(0.0, pa) == pytest.approx(z0, abs=0.0)
    ts = np.linspace(0.0, 10.0, 1001)
    path = np.array([intention(float(t), pa) for t in ts])
    again = np.array([intention(float(t), b.as_array()) for t in ts[::-1]])[::-1]
    assert np.array_equal(path, again)  # bit for bit, whatever the evaluation order
    dy = path[:, 1] - z0[1]
    dx = path[:, 0] - z0[0]
    assert np.abs(dy).max() > 2 * np.abs(dx).max()  # mostly vertical pumping
    assert 0.03 < np.abs(dy[ts > 2]).max() < 0.07
    # eq. 26 with the impedance in force at t
    t = 3.3
    z, zd = (0.31, -0.08), (0.02, -0.1)
    xd, yd = intention(t, pa)
    fx, fy = human_force(t, z, zd, pa)
    g_h = a.G_H_n_per_m * (1 + a.G_H_variation_rel * math.sin(2 * math.pi * a.G_H_variation_hz * t + a.G_H_variation_phase_rad))
    c_h = a.C_H_ns_per_m * (1 + a.C_H_variation_rel * math.sin(2 * math.pi * a.C_H_variation_hz * t + a.C_H_variation_phase_rad))
    assert fx == pytest.approx(g_h * (xd - z[0]) - c_h * zd[0], rel=1e-12)
    assert fy == pytest.approx(g_h * (yd - z[1]) - c_h * zd[1], rel=1e-12)


def test_plant_with_human_is_reproducible():
    params = default_plant_params(2)
    q0 = (-math.pi / 2, math.pi / 2)
    z0 = kinematics.forward_kinematics(params.geometry, q0)
    runs = []
    for _ in range(2):
        plant = Plant(params, q0, human=make_human(3, z0))
        hold = plant.holding_torque_nm
        for _ in range(1500):
            plant.advance(1e-3, hold, (False, False))
        runs.append((plant.plant_state_vector(), plant.f_h_n, plant.z_hd))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1] and runs[0][2] == runs[1][2]
    assert abs(runs[0][1][1]) > 0.1  # the human pushes


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_force_sensor_reports_the_hand_force_of_delay_cycles_ago_rounded_and_saturated(delay):
    # noise and bias drift off: the frame is the hand force `delay` frames back (the oldest one
    # while fewer exist), rounded to 0.01 N, saturating at the int16 range (327.67 N)
    profile = load_profile("mrm2").with_overrides(
        emulator={"force_sensor": {"noise_n": 0.0, "bias_drift_n": 0.0, "delay_cycles": delay}}
    )
    arm = EmulatedArm(profile, 1)
    force = arm.plant.force_array()
    sent = [(1.234, -5.678), (2.0, 0.004), (-0.006, 3.3351), (400.0, -400.0), (-400.0, 400.0), (7.0, 8.0), (-1.0, 0.0)]
    for k, f in enumerate(sent):
        force[:] = f
        arbitration_id, data = arm._ft_feedback(k % 16)
        msg = codec.decode(arbitration_id, data)
        fx, fy = sent[max(0, k - delay)]
        expect = tuple(max(-327.68, min(327.67, round(v / 0.01) * 0.01)) for v in (fx, fy))
        assert msg.counter == k % 16
        assert (msg.fx_n, msg.fy_n) == pytest.approx(expect, abs=1e-9), k
