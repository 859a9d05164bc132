"""Estimator: eq. 13 against a quantized synthetic truth, the torque database, f_ext, stiffness fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.control.torque_table import DatabaseRecorder, TorqueDatabase
from mrm_hil.control.estimator import InteractionEstimator, InverseDynamics, TorqueEstimator, interaction_force, interaction_torque
from mrm_hil.control.stiffness import StiffnessIdentifier
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.errors import ConfigError

DRIVE = DriveParams(100.0, 1.9e4, 0.027, 20.0, 4.0)
GEOM = ArmGeometry((0.30, 0.30), (2.0, 1.5), (0.0, 0.0))
GEOM3 = ArmGeometry((0.30, 0.25, 0.10), (2.0, 1.5, 0.5), (0.3, 0.2, 0.1))
START = (-math.pi / 2, math.pi / 2)
MOTOR_CPR = 16384
LINK_BITS = 19


def quantize(angle: float, counts_per_rev: int) -> float:
    """An encoder floors; the host centres the reading in its count (mrm_hil/host/measurement.py)."""
    step = 2 * math.pi / counts_per_rev
    return (math.floor(angle / step) + 0.5) * step


def measured_torsion(q: float, torsion: float, gamma: float = 100.0) -> float:
    theta_m = gamma * (q + torsion)
    return quantize(theta_m, MOTOR_CPR) / gamma - quantize(q, 2**LINK_BITS)


# half a count of each encoder, link side
QUANT_BOUND_RAD = math.pi / MOTOR_CPR / 100.0 + math.pi / 2**LINK_BITS


def local_stiffness_max(p: DriveParams, tau: float, dtheta: float) -> float:
    """Largest d tau/d dtheta over the torsion interval the quantization can reach."""
    t_lo = compliance.torque_from_torsion(p, compliance.torsion_from_torque(p, tau) - dtheta)
    t_hi = compliance.torque_from_torsion(p, compliance.torsion_from_torque(p, tau) + dtheta)
    return max(1.0 / compliance.torsion_torque_derivative(p, t) for t in np.linspace(t_lo, t_hi, 9))


# ----------------------------------------------------------------------------- eq. 13


@pytest.mark.parametrize("iterations", [1, 2, 3])
def test_eq13_exact_torsion_error_is_the_tau_w_lag_only(iterations):
    """tau_w = previous estimate/gamma makes eq. 13 a fixed-point iteration whose contraction is
    the wave generator's share of the compliance, k_f0/(gamma^2 k_w0) ~ 0.095 at low torque."""
    est = TorqueEstimator([DRIVE], iterations=iterations)
    taus = np.concatenate([np.linspace(0, 30, 300), np.linspace(30, -30, 600), np.linspace(-30, 5, 350)])
    step = 0.1  # N*m per cycle, a fast torque change (100 N*m/s)
    est.reset(tau_f_nm=[0.0])
    worst = 0.0
    for tau in taus:
        out = est.update([compliance.torsion_from_torque(DRIVE, float(tau))])[0]
        worst = max(worst, abs(out - tau))
    rho = DRIVE.k_f0_nm_per_rad / (DRIVE.gear_ratio**2 * DRIVE.k_w0_nm_per_rad)
    assert worst <= 1.05 * rho**iterations * step
    # a steady torque converges to the exact inverse
    for _ in range(20):
        out = est.update([compliance.torsion_from_torque(DRIVE, 5.0)])[0]
    assert out == pytest.approx(5.0, abs=1e-10)


@settings(max_examples=300, deadline=None)
@given(
    tau=st.floats(-35.0, 35.0),
    q=st.floats(-3.0, 3.0),
    step=st.floats(-0.05, 0.05),
)
def test_eq13_quantized_within_quantization_bound(tau, q, step):
    """True torque -> torsion (compliance law) -> 19-bit link / 16,384-count motor encoders ->
    eq. 13 (previous cycle's estimate at tau - step) within the quantization bound."""
    est = TorqueEstimator([DRIVE], iterations=2)
    est.reset(tau_f_nm=[tau - step])
    d = measured_torsion(q, compliance.torsion_from_torque(DRIVE, tau))
    assert abs(d - compliance.torsion_from_torque(DRIVE, tau)) <= QUANT_BOUND_RAD * (1 + 1e-9)
    tau_hat = est.update([d])[0]
    bound = local_stiffness_max(DRIVE, tau, QUANT_BOUND_RAD) * QUANT_BOUND_RAD + 1e-3
    assert abs(tau_hat - tau) <= bound
    assert est.clamped == (False,)


def test_eq13_quantization_bound_is_about_0p14_nm_at_low_torque():
    # METHOD.md 3: ~0.2 N*m torque resolution from the 19-bit encoder; our centred reading halves it
    k0 = compliance.low_torque_stiffness(DRIVE)
    assert 0.10 < k0 * QUANT_BOUND_RAD < 0.16


def test_eq13_clamps_and_flags_out_of_range_torsion():
    est = TorqueEstimator([DRIVE, DRIVE])
    est.reset()
    out = est.update([1.0, -1.0])  # far beyond any torque
    assert all(math.isfinite(v) for v in out)
    assert est.clamped == (True, True)


def test_estimator_reset_from_torsion_uses_exact_inverse():
    est = TorqueEstimator([DRIVE])
    est.reset(torsion_rad=[compliance.torsion_from_torque(DRIVE, 12.0)])
    assert est.tau[0] == pytest.approx(12.0, abs=1e-9)


# ----------------------------------------------------------------------------- model torque


@pytest.mark.parametrize("geom", [GEOM, GEOM3, ArmGeometry((0.3,), (2.0,), (0.5,))])
def test_inverse_dynamics_matches_mass_matrix_and_coriolis(geom):
    rng = np.random.default_rng(3)
    inv = InverseDynamics(geom)
    n = geom.n
    for _ in range(50):
        q, qd, qdd = (tuple(rng.uniform(-3, 3, n)) for _ in range(3))
        m = kinematics.mass_matrix(geom, q)
        c = kinematics.coriolis_times_qd(geom, q, qd)
        ref = [sum(m[i][j] * qdd[j] for j in range(n)) + c[i] for i in range(n)]
        assert inv(q, qd, qdd) == pytest.approx(ref, abs=1e-12)


@pytest.mark.parametrize("geom", [GEOM3, ArmGeometry((0.30, 0.25, 0.10), (2.0, 0.0, 0.5), (0.0, 0.2, 0.0))])
def test_inverse_dynamics_three_link_path_is_the_general_pass_bit_for_bit(geom):
    rng = np.random.default_rng(4)
    inv = InverseDynamics(geom)
    for _ in range(300):
        q, qd = (tuple(float(v) for v in rng.uniform(-3, 3, 3)) for _ in range(2))
        qdd = tuple(float(v) for v in rng.uniform(-30, 30, 3))
        assert inv(q, qd, qdd) == inv._general(q, qd, qdd)


# ----------------------------------------------------------------------------- f_ext


def _gravity_db(geom: ArmGeometry, lo, hi, pts=(41, 41)) -> TorqueDatabase:
    return TorqueDatabase.from_function(lo, hi, pts, lambda q: kinematics.gravity_torque(geom, q), profile_hash="test")


@pytest.mark.parametrize("pose", [START, (-0.8, 1.2)])
@pytest.mark.parametrize("force", [(5.0, 0.0), (10.0, 0.0), (0.0, 5.0), (0.0, 10.0), (-10.0, 0.0), (0.0, -5.0)])
def test_f_ext_recovers_constant_force_from_exact_torques(pose, force):
    """Static hold, human force f on the hand: tau_f = g(q) - J^T f (M q_dd + C q_d + g = tau_f + J^T f)."""
    lo = (pose[0] - 0.3, pose[1] - 0.3)
    hi = (pose[0] + 0.3, pose[1] + 0.3)
    db = _gravity_db(GEOM, lo, hi)
    est = InteractionEstimator(GEOM, [DRIVE, DRIVE], db, iterations=3)
    jac = kinematics.jacobian(GEOM, pose)
    g = kinematics.gravity_torque(GEOM, pose)
    tau_f = [g[i] - (jac[0][i] * force[0] + jac[1][i] * force[1]) for i in range(2)]
    torsion = [compliance.torsion_from_torque(DRIVE, t) for t in tau_f]
    est.reset(torsion)
    for _ in range(3):
        out = est.update(pose, (0.0, 0.0), torsion, (0.0, 0.0))
    fmag = math.hypot(*force)
    assert math.hypot(out.f_ext[0] - force[0], out.f_ext[1] - force[1]) <= 0.10 * fmag
    # the table is bilinear in q, gravity is not: the residual is the interpolation error only
    assert math.hypot(out.f_ext[0] - force[0], out.f_ext[1] - force[1]) <= 0.05


def test_f_ext_inertial_terms_are_subtracted_with_the_right_sign():
    """Moving arm: tau_f = M q_dd + C q_d + g - J^T f. With q_dd_ref = q_dd the force is recovered;
    without the model terms the inertial torque leaks into f_ext."""
    q = (-1.2, 1.4)
    qd = (0.8, -1.1)
    qdd = (6.0, -9.0)
    force = (5.0, -3.0)
    m = kinematics.mass_matrix(GEOM, q)
    c = kinematics.coriolis_times_qd(GEOM, q, qd)
    g = kinematics.gravity_torque(GEOM, q)
    jac = kinematics.jacobian(GEOM, q)
    tau_f = [sum(m[i][j] * qdd[j] for j in range(2)) + c[i] + g[i] - (jac[0][i] * force[0] + jac[1][i] * force[1]) for i in range(2)]
    text = interaction_torque(GEOM, q, qd, tau_f, g, qdd)
    f = interaction_force(GEOM, q, text)
    assert f == pytest.approx(force, abs=1e-9)
    f_no_model = interaction_force(GEOM, q, interaction_torque(GEOM, q, qd, tau_f, g, None))
    assert math.hypot(f_no_model[0] - force[0], f_no_model[1] - force[1]) > 1.0


def test_f_ext_three_joints_planar_force_and_moment():
    q = (-1.3, 1.2, 0.4)
    wrench = (6.0, -4.0, 0.3)  # fx, fy, moment about z
    jac = kinematics.jacobian(GEOM3, q)
    g = kinematics.gravity_torque(GEOM3, q)
    tau_f = [g[i] - sum(jac[k][i] * wrench[k] for k in range(3)) for i in range(3)]
    f = interaction_force(GEOM3, q, interaction_torque(GEOM3, q, (0, 0, 0), tau_f, g, None))
    assert f == pytest.approx(wrench, abs=1e-9)


# ----------------------------------------------------------------------------- database


def test_database_reproduces_a_bilinear_function_exactly_and_blends_direction():
    lo, hi = (-2.0, 0.0), (0.0, 2.5)

    def fpos(q):
        return (1.0 + 2 * q[0] - q[1] + 0.5 * q[0] * q[1], -3.0 + q[1])

    def fneg(q):
        return (fpos(q)[0] - 0.4, fpos(q)[1] + 0.2)

    db = TorqueDatabase.from_function(lo, hi, (9, 7), fpos, fneg, blend_velocity_rad_s=0.02)
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = (rng.uniform(*(-2.0, 0.0)), rng.uniform(0.0, 2.5))
        assert db.lookup(q, (1.0, 1.0)) == pytest.approx(fpos(q), abs=1e-12)
        assert db.lookup(q, (-1.0, -1.0)) == pytest.approx(fneg(q), abs=1e-12)
        mid = db.lookup(q, (0.0, 0.0))
        assert mid[0] == pytest.approx(fpos(q)[0] - 0.2, abs=1e-12)
        half = db.lookup(q, (0.01, -0.01))  # w = 0.75 for joint 0, 0.25 for joint 1
        assert half[0] == pytest.approx(fpos(q)[0] - 0.1, abs=1e-12)
        assert half[1] == pytest.approx(fpos(q)[1] + 0.15, abs=1e-12)
    # outside the grid: clamped to the edge
    assert db.lookup((-5.0, 9.0), (1, 1)) == pytest.approx(fpos((-2.0, 2.5)), abs=1e-12)


def test_database_three_joints_matches_numpy_interpolation():
    lo, hi, pts = (-1.0, 0.0, -0.5), (1.0, 2.0, 0.5), (5, 6, 4)
    rng = np.random.default_rng(1)
    tp = rng.normal(size=(3, *pts))
    db = TorqueDatabase(lo, hi, pts, tp, tp)
    axes = db.grid_axes()
    for _ in range(30):
        q = [rng.uniform(a, b) for a, b in zip(lo, hi)]
        got = db.lookup(q, (1, 1, 1))
        # reference trilinear interpolation
        idx = [min(int((q[d] - lo[d]) / (axes[d][1] - axes[d][0])), pts[d] - 2) for d in range(3)]
        w = [(q[d] - axes[d][idx[d]]) / (axes[d][1] - axes[d][0]) for d in range(3)]
        for j in range(3):
            ref = 0.0
            for c in range(8):
                b = [(c >> (2 - d)) & 1 for d in range(3)]
                wt = np.prod([w[d] if b[d] else 1 - w[d] for d in range(3)])
                ref += wt * tp[j][idx[0] + b[0], idx[1] + b[1], idx[2] + b[2]]
            assert got[j] == pytest.approx(ref, abs=1e-12)


def test_database_round_trip_bytes_and_hash_checks():
    db = _gravity_db(GEOM, (-2.5, 0.2), (-0.5, 2.6), (11, 13))
    blob = db.to_bytes()
    back = TorqueDatabase.from_bytes(blob, expected_profile_hash="test")
    assert back.profile_hash == "test"
    assert back.content_hash() == db.content_hash()
    for q in [(-1.5, 1.5), (-2.0, 0.5), (-0.7, 2.4)]:
        assert back.lookup(q, (0.1, -0.1)) == db.lookup(q, (0.1, -0.1))
    with pytest.raises(ConfigError, match="profile hash"):
        TorqueDatabase.from_bytes(blob, expected_profile_hash="other")
    with pytest.raises(ConfigError):
        TorqueDatabase.from_bytes(b"not a database")
    with pytest.raises(ConfigError):
        TorqueDatabase.from_bytes(blob[: len(blob) // 2])


@pytest.mark.slow
def test_database_from_samples_removes_inertia_and_separates_directions():
    """A synthetic calibration sweep: tau_f = g(q) + sgn(q_d)*0.3 + M q_dd + C q_d."""
    lo, hi = (-2.0, 0.6), (-1.0, 2.4)
    rec = DatabaseRecorder(2)
    t = np.arange(0, 120.0, 0.002)
    # a fast Lissajous sweep covers the grid in both directions; its inertial torque (~1 N*m)
    # must be removed by the model
    w0, w1 = 2 * np.pi * 0.5, 2 * np.pi * 0.173
    q0 = -1.5 + 0.5 * np.sin(w0 * t)
    q1 = 1.5 + 0.9 * np.sin(w1 * t + 0.3)
    qd0 = 0.5 * w0 * np.cos(w0 * t)
    qd1 = 0.9 * w1 * np.cos(w1 * t + 0.3)
    qdd0 = -0.5 * w0**2 * np.sin(w0 * t)
    qdd1 = -0.9 * w1**2 * np.sin(w1 * t + 0.3)
    inv = InverseDynamics(GEOM)
    for k in range(len(t)):
        q = (q0[k], q1[k])
        qd = (qd0[k], qd1[k])
        qdd = (qdd0[k], qdd1[k])
        g = kinematics.gravity_torque(GEOM, q)
        dyn = inv(q, qd, qdd)
        tau = tuple(g[i] + 0.3 * math.copysign(1.0, qd[i]) + dyn[i] for i in range(2))
        rec.add(q, qd, tau, qdd)
    db = rec.build(lo, hi, (11, 11), geometry=GEOM, profile_hash="sweep", static_velocity_rad_s=1e-4)
    assert db.coverage[0] > 0.9 and db.coverage[1] > 0.9
    rng = np.random.default_rng(2)
    errs = []
    for _ in range(200):
        q = (rng.uniform(-1.8, -1.2), rng.uniform(0.9, 2.1))
        g = kinematics.gravity_torque(GEOM, q)
        up = db.lookup(q, (1.0, 1.0))
        down = db.lookup(q, (-1.0, -1.0))
        for i in range(2):
            errs += [up[i] - (g[i] + 0.3), down[i] - (g[i] - 0.3)]
    errs = np.abs(errs)
    assert errs.max() < 0.1
    assert np.sqrt(np.mean(errs**2)) < 0.03
    # without the model subtraction the inertial torque stays in the table
    db_raw = TorqueDatabase.from_samples(np.array(rec.q), np.array(rec.qd), np.array(rec.tau), lo, hi, (11, 11),
                                         geometry=None, static_velocity_rad_s=1e-4)
    raw = [db_raw.lookup((-1.5, 1.5), (1.0, 1.0))[i] - kinematics.gravity_torque(GEOM, (-1.5, 1.5))[i] - 0.3 for i in range(2)]
    assert max(abs(v) for v in raw) > 0.1


def test_database_fills_nodes_without_data_from_the_gravity_model():
    lo, hi = (-2.0, 0.5), (-1.0, 2.5)
    q = np.array([[-1.5, 1.5]] * 20)
    tau = np.array([kinematics.gravity_torque(GEOM, (-1.5, 1.5))] * 20) + 0.1
    db = TorqueDatabase.from_samples(q, np.zeros_like(q), tau, lo, hi, (5, 5), geometry=GEOM)
    assert db.coverage[0] < 0.5
    far = (-2.0, 2.5)
    g = kinematics.gravity_torque(GEOM, far)
    # the residual (+0.1) spreads over the empty nodes
    assert db.lookup(far, (0, 0)) == pytest.approx([g[0] + 0.1, g[1] + 0.1], abs=1e-6)


# ----------------------------------------------------------------------------- stiffness


def _holds(true_drive, offsets, poses, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    ident = StiffnessIdentifier(GEOM, [DRIVE, DRIVE])
    for q in poses:
        g = kinematics.gravity_torque(GEOM, q)
        torsion = [compliance.torsion_from_torque(true_drive, g[i]) + offsets[i] + rng.normal(0, noise) for i in range(2)]
        ident.add_hold(q, torsion)
    return ident


def test_stiffness_fit_recovers_low_torque_stiffness_and_offset():
    true = DriveParams(100.0, 1.9e4 * 1.08, 0.027, 20.0 * 1.08, 4.0)
    poses = [(a, b) for a in np.linspace(-2.8, -0.4, 5) for b in np.linspace(0.3, 2.6, 4)]
    ident = _holds(true, (3e-5, -2e-5), poses, noise=1e-6)
    fit = ident.fit()
    k_true = compliance.low_torque_stiffness(true)
    for i, off in enumerate((3e-5, -2e-5)):
        j = fit.joints[i]
        assert j.low_torque_stiffness_nm_per_rad == pytest.approx(k_true, rel=0.03)
        assert j.offset_rad == pytest.approx(off, abs=3e-6)
    # the gravity torques of this arm (< 12 N*m) do not resolve the arctan shape
    assert not fit.joints[1].c_f_resolved
    assert "not resolved" in fit.joints[1].message
    drives = fit.drives([DRIVE, DRIVE])
    assert compliance.low_torque_stiffness(drives[0]) == pytest.approx(k_true, rel=0.03)


def test_stiffness_fit_resolves_c_f_over_a_wide_torque_range():
    true = DriveParams(100.0, 1.9e4, 0.035, 20.0, 4.0)
    ident = StiffnessIdentifier(GEOM, [DRIVE, DRIVE])
    for tau in np.linspace(-40.0, 40.0, 17):
        torsion = [compliance.torsion_from_torque(true, tau) + 1e-5] * 2
        ident.add_hold(START, torsion, tau_reference_nm=(tau, tau))
    fit = ident.fit()
    j = fit.joints[0]
    assert j.c_f_resolved
    assert j.c_f_per_nm == pytest.approx(0.035, rel=0.05)
    assert j.offset_rad == pytest.approx(1e-5, abs=1e-7)


def test_stiffness_fit_needs_two_torques():
    ident = StiffnessIdentifier(GEOM, [DRIVE, DRIVE])
    ident.add_hold(START, (1e-4, 1e-4))
    with pytest.raises(ValueError):
        ident.fit()


# ------------------------------------------------------------------ calibration additions (issue 3)


def test_torsion_offsets_are_subtracted_before_eq13():
    from mrm_hil.control.estimator import TorqueEstimator

    tau = 5.0
    tors = compliance.torsion_from_torque(DRIVE, tau)
    plain = TorqueEstimator([DRIVE], 2)
    shifted = TorqueEstimator([DRIVE], 2, offsets_rad=(1e-5,))
    plain.reset((tors,))
    shifted.reset((tors + 1e-5,))
    for _ in range(5):
        a = plain.update((tors,))
        b = shifted.update((tors + 1e-5,))
    assert b[0] == pytest.approx(a[0], abs=1e-9) and a[0] == pytest.approx(tau, rel=1e-6)
    with pytest.raises(ValueError):
        shifted.set_offsets((math.nan,))


def test_database_carries_calibrated_drives_offsets_and_report():
    fitted = DriveParams(100.0, 2.0e4, 0.027, 21.0, 4.0)
    db = TorqueDatabase.from_function((-2.0, 0.5), (-1.0, 2.5), (5, 5), lambda q: kinematics.gravity_torque(GEOM, q),
                                      profile_hash="abc")
    cal = db.with_calibration((fitted, fitted), (1e-5, -2e-5), '{"joints": []}')
    back = TorqueDatabase.from_bytes(cal.to_bytes(), expected_profile_hash="abc")
    assert back.drives == (fitted, fitted) and back.torsion_offset_rad == (1e-5, -2e-5)
    assert back.info == {"joints": []}
    assert back.content_hash() == cal.content_hash() != db.content_hash()
    assert back.with_profile_hash("xyz").drives == back.drives
    # a plain table stays what it was (no calibration keys)
    plain = TorqueDatabase.from_bytes(db.to_bytes())
    assert plain.drives is None and plain.torsion_offset_rad is None and plain.info == {}


def test_dls_transpose_closed_form_matches_the_general_solver():
    import random

    from mrm_hil.control.estimator import dls_transpose

    rng = random.Random(4)
    for _ in range(500):
        q = (rng.uniform(-3, 0), rng.uniform(0.0, 3.0))  # includes near-singular (straight) poses
        j = kinematics.jacobian(GEOM, q)
        t = (rng.uniform(-5, 5), rng.uniform(-5, 5))
        a = kinematics.dls_solve_transpose(j, t, 0.02, 0.01)
        b = dls_transpose(j, t, 0.02, 0.01)
        assert b == pytest.approx(a, rel=1e-9, abs=1e-9)


def test_dls_transpose_3x3_closed_form_matches_the_general_solver():
    import random

    from mrm_hil.control.estimator import dls_transpose

    rng = random.Random(5)
    for k in range(2000):
        q = (rng.uniform(-3, 0), rng.uniform(-0.3, 3.0), rng.uniform(-3, 3))
        if k % 5 == 0:  # straight elbow or wrist: the damping's region, and the fallback's
            q = (q[0], rng.choice([0.0, 1e-4, -1e-6]), rng.choice([0.0, 1e-5, q[2]]))
        j = kinematics.jacobian(GEOM3, q)
        t = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-1, 1))
        for damping, w0 in ((0.02, 0.01), (0.02, 0.0), (0.0, 0.01)):
            if damping == 0.0 and k % 5 == 0:
                continue  # undamped at a singularity: ill-posed, any two solvers differ there
            try:
                a = kinematics.dls_solve_transpose(j, t, damping, w0)
            except ZeroDivisionError:
                continue
            assert dls_transpose(j, t, damping, w0) == pytest.approx(a, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("lo,hi,pts", [((-1.0,), (1.0,), (7,)), ((-1.0, 0.0), (1.0, 2.0), (5, 9)),
                                        ((-1.0, 0.0, -0.5), (1.0, 2.0, 0.5), (5, 6, 4))])
def test_database_lookup_is_scipys_multilinear_interpolation_blended(lo, hi, pts):
    # an independent interpolator (scipy's regular-grid, linear) on the same tables, q clamped to
    # the grid as the lookup does, the two directions blended by (1 + sat(q_d / blend)) / 2
    from scipy.interpolate import RegularGridInterpolator

    rng = np.random.default_rng(2)
    n = len(lo)
    db = TorqueDatabase(lo, hi, pts, rng.normal(size=(n, *pts)), rng.normal(size=(n, *pts)))
    axes = db.grid_axes()
    pos = [RegularGridInterpolator(axes, db.table_pos_array[j]) for j in range(n)]
    neg = [RegularGridInterpolator(axes, db.table_neg_array[j]) for j in range(n)]
    for _ in range(300):
        q = [float(rng.uniform(a - 0.3, b + 0.3)) for a, b in zip(lo, hi)]  # edges and beyond too
        qd = [float(v) for v in rng.normal(scale=0.05, size=n)]
        clamped = np.clip(q, lo, hi)
        want = []
        for j in range(n):
            w = 0.5 + 0.5 * float(np.clip(qd[j] / db.blend_velocity_rad_s, -1.0, 1.0))
            vp, vn = float(pos[j](clamped)[0]), float(neg[j](clamped)[0])
            want.append(vn + w * (vp - vn))
        assert db.lookup(q, qd) == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_pose_jacobian_velocity_of_three_joints_is_the_three_calls():
    rng = np.random.default_rng(3)
    for _ in range(300):
        q = tuple(float(v) for v in rng.uniform(-3, 3, 3))
        qd = tuple(float(v) for v in rng.normal(size=3))
        jac = kinematics.jacobian(GEOM3, q)
        z, j, zd = kinematics.pose_jacobian_velocity(GEOM3, q, qd)
        assert (z, j) == (kinematics.forward_kinematics(GEOM3, q), jac)
        # J q_d: sum() compensates its rounding from Python 3.12 on; the plain sum is left to right
        assert zd == pytest.approx([sum(r[k] * qd[k] for k in range(3)) for r in jac], rel=1e-12, abs=1e-15)


def test_stiffness_of_a_lightly_loaded_joint_is_reported_not_identified():
    ident = StiffnessIdentifier(GEOM, [DRIVE, DRIVE])
    for tau in (-0.2, -0.1, 0.0, 0.1, 0.2):  # < 25 torsion-noise steps of span
        t = compliance.torsion_from_torque(DRIVE, tau)
        ident.add_hold(START, (t, t), tau_reference_nm=(tau * 40, tau))
    fit = ident.fit()
    assert fit.joints[0].stiffness_identified
    assert not fit.joints[1].stiffness_identified and "not identified" in fit.joints[1].stiffness_message
    assert fit.joints[1].low_torque_stiffness_nm_per_rad == compliance.low_torque_stiffness(DRIVE)
