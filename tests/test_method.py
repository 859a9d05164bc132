"""The method in the loop (lock-step, emulated arm, truth from /truth): the joint-torque estimate,
the interaction force, the intention's sign, the proposed controller in the handshake, the force
dead zone with the intention frozen, and every controller on three joints.

Cost: two calibrations (the default profile, and the profile without hysteresis), cached for the
whole test process (tests/_method_support.py), and ~120 s of simulated sessions: all marked slow
but for the two tests on the gravity-model table (the fast loop's share, -m "not slow").
"""

from __future__ import annotations


import numpy as np
import pytest

import _method_support as ms
from mrm_hil.model import kinematics
from mrm_hil.tools.metrics import inspect_log
from mrm_hil.model.nominal import nominal_geometry
from mrm_hil.control.factory import make_controller

SEEDS = (0, 1, 2, 3, 4)
# one xdist worker for the modules that share tests/_method_support.py's calibrations (cached per process)
pytestmark = pytest.mark.xdist_group("calibration")


@pytest.fixture(autouse=True)
def _no_stray_tables(tmp_path, monkeypatch):
    """Nothing in this module may write ./calibration or calibrate behind the test's back."""
    monkeypatch.setenv("MRM_HIL_CALIBRATION_DIR", str(tmp_path / "calibration"))
    monkeypatch.setenv("MRM_HIL_AUTO_CALIBRATE", "0")


@pytest.fixture(scope="module")
def default_table():
    return ms.calibrated("default").database


@pytest.fixture(scope="module")
def handshakes(tmp_path_factory, default_table):
    """The proposed controller in the default profile's handshake (deviations and hysteresis on,
    calibrated table): seed 0 for 20 s, seeds 1-4 for 8 s."""
    out = {}
    folder = tmp_path_factory.mktemp("handshakes")
    for seed in SEEDS:
        p = ms.profile(tag=f"hs{seed}")
        log = folder / f"proposed-{seed}.mcap"
        ms.run(p, log, "proposed", duration_s=20.0 if seed == 0 else 8.0, seed=seed,
               calibration=default_table)
        out[seed] = (ms.Logged(log), inspect_log(log)["metrics"], p)
    return out


# ============================================================================ joint torque


def _torque_bounds(err, tau_true, rel, floor):
    peak = np.max(np.abs(tau_true), axis=0)
    return np.maximum(rel * peak, floor), peak


def _reversal_peaks(lg: ms.Logged, err: np.ndarray, window: np.ndarray, gamma: float):
    thm = lg.truth("theta_m_rad")
    out = []
    for i in range(err.shape[1]):
        revs = [k for k in ms.motor_reversals(thm[:, i], gamma) if window[k]]
        out.append([float(np.max(np.abs(err[k:k + 20, i]))) for k in revs])
    return out


def test_torque_estimate_with_the_true_drive_nominal_is_within_3_percent(tmp_path):
    """Matched drive (no deviation, no hysteresis, no kinematic error; quantization on): RMS of
    tau_f_hat - tau_f <= max(3 % of the joint's peak |tau_f|, 0.15 N*m); in the 20 ms after each
    motor reversal the error stays within twice that. Table: the gravity model (the estimator
    is the subject; the nominal drive law is the true one)."""
    p = ms.profile(tag="matched", **ms.MATCHED)
    log = tmp_path / "matched.mcap"
    ms.run(p, log, "proposed", duration_s=8.0, calibration=ms.gravity_table(p))
    lg = ms.Logged(log)
    w = lg.t >= p.human.ramp_in_s
    err = lg.c("tau_f_hat_nm") - lg.truth("tau_f_nm")
    bound, peak = _torque_bounds(err[w], lg.truth("tau_f_nm")[w], 0.03, 0.15)
    e_rms = ms.rms(err[w])
    assert np.all(e_rms <= bound), (e_rms, bound, peak)
    peaks = _reversal_peaks(lg, err, w, p.joints[0].gear_ratio)
    assert sum(len(x) for x in peaks) >= 4, "the handshake should reverse the motors"
    for i, pk in enumerate(peaks):
        assert not pk or max(pk) <= 2 * bound[i], (i, max(pk), bound[i])


@pytest.mark.slow
def test_torque_estimate_default_profile_after_calibration(handshakes):
    """Deviations (+-10 %) and 0.3 N*m hysteresis on, calibrated drive law and table: RMS error
    <= max(10 % of peak, 0.3 N*m); <= twice that in the 20 ms after each motor reversal."""
    for seed in (0, 1):
        lg, _, p = handshakes[seed]
        w = lg.t >= p.human.ramp_in_s
        err = lg.c("tau_f_hat_nm") - lg.truth("tau_f_nm")
        bound, peak = _torque_bounds(err[w], lg.truth("tau_f_nm")[w], 0.10, 0.30)
        e_rms = ms.rms(err[w])
        assert np.all(e_rms <= bound), (seed, e_rms, bound, peak)
        peaks = _reversal_peaks(lg, err, w, p.joints[0].gear_ratio)
        assert sum(len(x) for x in peaks) >= 4
        for i, pk in enumerate(peaks):
            assert not pk or max(pk) <= 2 * bound[i], (seed, i, max(pk), bound[i])


# ============================================================================ interaction force

POSE_2 = (-1.65, 1.75)  # inside the calibrated box: hand 4 cm left of and 3 cm above the start


def _force_run(monkeypatch, tmp_path, p, table, pose, direction, peak_n=12.0):
    q0 = tuple(p.arm.start_pose_rad)
    ms.use_human(monkeypatch, ms.steady_push_human(p, pose, direction, peak_n))
    ctrl = make_controller("pd-estimator", p, table)  # JointPD with the estimate logged
    if max(abs(a - b) for a, b in zip(pose, q0)) > 1e-9:
        ctrl.core.set_trajectory(ms.move_then_hold(q0, pose))
    log = tmp_path / "force.mcap"
    ms.run(p, log, "pd", duration_s=5.4, injected=ctrl)
    return ms.Logged(log)


def _force_at(lg: ms.Logged, level_n: float, half_window: int = 150):
    """Mean true and estimated force over +-0.15 s around where |f_h| first reaches level_n."""
    fh = lg.truth("f_h_n")[:, :2]
    fe = lg.c("f_ext_hat_n")[:, :2]
    k = int(np.nonzero(np.linalg.norm(fh, axis=1) >= level_n)[0][0])
    sl = slice(k - half_window, k + half_window)
    return fh[sl].mean(axis=0), fe[sl].mean(axis=0)


@pytest.mark.slow
@pytest.mark.parametrize("pose", ["start", "pose2"])
@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0)], ids=["x", "y"])
def test_constant_force_recovered_within_10_percent(monkeypatch, tmp_path, pose, direction):
    """5 N and 10 N along x and along y at two poses, held by the joint PD: f_ext_hat (eq. 13,
    calibrated table, J^-T) within 10 % of the true force. Profile: the default one without
    hysteresis (drive deviations on, so the calibration's stiffness matters); the estimator has
    no hysteresis model, see the next test for what 0.3 N*m of it costs. At rest the 19-bit link
    encoder resolves ~0.2 N*m: 5 N is near that limit (docs/METHOD.md §8)."""
    cal = ms.calibrated("nohyst", **ms.NO_HYSTERESIS)
    p = ms.profile(tag="force", **ms.NO_HYSTERESIS)
    q = tuple(p.arm.start_pose_rad) if pose == "start" else POSE_2
    lg = _force_run(monkeypatch, tmp_path, p, cal.database, q, direction)
    for level in (5.0, 10.0):
        f_true, f_est = _force_at(lg, level)
        err = np.linalg.norm(f_est - f_true)
        assert err <= 0.10 * np.linalg.norm(f_true), (level, f_true, f_est)


@pytest.mark.slow
@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0)], ids=["x", "y"])
def test_constant_force_with_hysteresis_on(monkeypatch, tmp_path, direction, default_table):
    """The default profile (0.3 N*m hysteresis): the estimate lags a monotonic load by about the
    hysteresis torque (~0.3 N*m per joint, up to ~1.6 N at the hand); measured 4-20 % at 5 N. Bound: 10 % of
    |f| + 1.5 N."""
    p = ms.profile(tag="force-h")
    lg = _force_run(monkeypatch, tmp_path, p, default_table, tuple(p.arm.start_pose_rad), direction)
    for level in (5.0, 10.0):
        f_true, f_est = _force_at(lg, level)
        assert np.linalg.norm(f_est - f_true) <= 0.10 * np.linalg.norm(f_true) + 1.5, (level, f_true, f_est)


# ============================================================================ intention sign


@pytest.mark.slow
@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0)], ids=["+x", "+y"])
def test_steady_push_moves_the_intention_along_the_push(monkeypatch, tmp_path, direction, default_table):
    """A push along +x (+y) moves z_Hd_hat along +x (+y): the sign-corrected update law."""
    p = ms.profile(tag="sign")
    q0 = tuple(p.arm.start_pose_rad)
    ms.use_human(monkeypatch, ms.steady_push_human(p, q0, direction, 12.0))
    log = tmp_path / "sign.mcap"
    ms.run(p, log, "proposed", duration_s=4.0, calibration=default_table)
    lg = ms.Logged(log)
    z0 = np.asarray(kinematics.forward_kinematics(nominal_geometry(p), q0))[:2]
    dz = lg.c("z_hd_hat_m")[:, :2] - z0
    u = np.asarray(direction)
    along = dz @ u
    across = dz @ np.array([-u[1], u[0]])
    assert along[-1] > 0.01, along[-1]  # > 1 cm along the push after 4 s
    assert np.min(along[lg.t > 1.0]) > -0.002  # never against it
    assert abs(across[-1]) < 0.3 * along[-1]
    # and the hand followed: the true hand moved along the push too
    z = lg.truth("z_m")[:, :2] - z0
    assert z[-1] @ u > 0.5 * along[-1]


@pytest.mark.slow
def test_frozen_intention_yields_to_a_push_above_the_band(monkeypatch, tmp_path, default_table):
    """alpha = 0 (intention frozen at the start) and a push that would reach 16 N: the force
    dead-zone term e_tau = J^T (f_d - f) moves the hand along the push and brings the force back
    toward F_safe; without it (k_tau = 0) the arm holds and the force keeps rising."""
    results = {}
    for k_tau in (None, 0.0):
        gains = {} if k_tau is None else {"k_tau_rad_per_nm_s2": k_tau}
        p = ms.profile(tag="yield", controllers={"proposed": gains})
        q0 = tuple(p.arm.start_pose_rad)
        ms.use_human(monkeypatch, ms.steady_push_human(p, q0, (1.0, 0.0), 16.0, ramp_hz=0.1))
        ctrl = make_controller("proposed", p, default_table)
        ctrl.set_alpha(0.0)
        log = tmp_path / f"yield-{k_tau}.mcap"
        ms.run(p, log, "proposed", duration_s=6.0, injected=ctrl)
        results[k_tau] = ms.Logged(log)
    lg, held = results[None], results[0.0]
    f_safe = 7.5
    fn = np.linalg.norm(lg.truth("f_h_n")[:, :2], axis=1)
    fn_held = np.linalg.norm(held.truth("f_h_n")[:, :2], axis=1)
    x = lg.truth("z_m")[:, 0] - lg.truth("z_m")[0, 0]
    x_held = held.truth("z_m")[:, 0] - held.truth("z_m")[0, 0]
    # the intention stayed frozen in both runs
    zh = lg.c("z_hd_hat_m")
    assert np.max(np.abs(zh[:, :2] - zh[0, :2])) < 1e-9
    assert np.max(fn_held) > 15.0  # held: the force follows the push (16 N)
    assert x[-1] > x_held[-1] + 0.01  # e_tau moved the hand > 1 cm along the push
    assert np.max(fn) < np.max(fn_held) - 3.0  # and kept > 3 N off the peak force ...
    assert fn[-1] < fn_held[-1] - 2.0
    assert np.max(fn) < 1.6 * f_safe  # ... near the band's edge (10.6 N, with the estimate's lag)
    assert np.max(lg.c("force_limited")) == 1.0  # the dead zone was active


# ============================================================================ the controller


@pytest.mark.slow
def test_proposed_keeps_the_force_in_the_safe_band_for_five_seeds(handshakes):
    """After the 1 s ramp-in the true |f_h| stays <= F_safe for >= 99 % of the time, every seed."""
    for seed, (_, m, p) in handshakes.items():
        assert m["force_safe_n"] == p.safety.force_safe_n
        assert m["force_above_safe_share"] <= 0.01, (seed, m["force_above_safe_share"], m["force_peak_n"])


@pytest.mark.slow
def test_proposed_tracking_error_does_not_grow_over_20_s(handshakes):
    lg, _, p = handshakes[0]
    e = lg.c("q_rad") - lg.c("q_hat_rad")
    early = (lg.t >= 1.0) & (lg.t < 6.0)
    late = lg.t >= lg.t[-1] - 5.0
    assert lg.t[-1] > 19.9
    assert np.all(ms.rms(e[late]) <= 1.2 * ms.rms(e[early])), (ms.rms(e[late]), ms.rms(e[early]))


@pytest.mark.parametrize("name", ["proposed", pytest.param("drc", marks=pytest.mark.slow),
                                  pytest.param("dismc", marks=pytest.mark.slow)])
def test_every_controller_runs_three_joints_without_instability(tmp_path, name):
    """mrm3 (shoulder, elbow, wrist; task space x, y, phi), gravity-model table: the handshake runs
    to its end, the tracking error stays bounded and does not grow, the force stays bounded."""
    p = ms.profile("mrm3", tag=f"mrm3-{name}")
    log = tmp_path / f"{name}.mcap"
    ms.run(p, log, name, duration_s=5.0, calibration=ms.gravity_table(p))
    lg = ms.Logged(log)
    e = lg.c("q_rad") - lg.c("q_hat_rad")
    assert np.all(np.isfinite(e))
    assert np.max(np.abs(e)) < 0.02
    early = (lg.t >= 1.0) & (lg.t < 3.0)
    late = lg.t >= 3.0
    assert np.all(ms.rms(e[late]) <= 1.5 * ms.rms(e[early]) + 2e-4)
    f = np.linalg.norm(lg.truth("f_h_n")[:, :2], axis=1)
    assert np.max(f[lg.t > 1.0]) < 12.0
    u = lg.c("tau_cmd_nm")
    assert np.max(np.abs(u)) < 0.9 * max(j.torque_limit_nm for j in p.joints)
