"""Shared helpers of the method tests (test_method, test_calibration, test_experiment).

Calibrations are cached once per test process (a module-level cache: a session fixture defined
in one test module is not shared with another), so the suite calibrates each profile variant at
most once; the modules using it (test_calibration, test_experiment, test_method) run on one
pytest-xdist worker (xdist_group "calibration", --dist loadgroup). Every session runs in
lock-step on a virtual channel no other test uses.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from mrm_hil.calibration import CalibrationResult, PiecewiseTrajectory, run_calibration
from mrm_hil.config import Profile, load_profile
from mrm_hil.model import kinematics
from mrm_hil.control.trajectories import HoldTrajectory, MinimumJerkTrajectory
from mrm_hil.control.torque_table import TorqueDatabase
from mrm_hil.emulator.human import HumanParams
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.tools.metrics import sample_times_ns
from mrm_hil.model.nominal import nominal_geometry
from mrm_hil.host.session import Session, SessionOptions

_channels = itertools.count()
_calibrations: dict[str, CalibrationResult] = {}

#: Profile variants of the tests (overrides of the shipped mrm2).
MATCHED = {"emulator": {"drive_deviation_rel": 0.0, "hysteresis_nm": 0.0, "kinematic_error_rad": 0.0}}
NO_HYSTERESIS = {"emulator": {"hysteresis_nm": 0.0}}


def channel(tag: str) -> str:
    return f"test-method-{tag}-{next(_channels)}"


def profile(name: str = "mrm2", tag: str = "p", **overrides) -> Profile:
    return load_profile(name).with_overrides(bus={"channel": channel(tag)}, **overrides)


def calibrated(key: str = "default", name: str = "mrm2", **overrides) -> CalibrationResult:
    """The calibration of a profile variant, run once per test process (lock-step, ~6 s wall)."""
    if key not in _calibrations:
        _calibrations[key] = run_calibration(profile(name, f"cal-{key}", **overrides))
    return _calibrations[key]


def gravity_table(p: Profile) -> TorqueDatabase:
    """An uncalibrated table (the rigid-body gravity model), tagged for p: for tests whose subject
    is not the table (stability, the estimator with a matched drive)."""
    geom = nominal_geometry(p)
    lo = tuple(j.position_min_rad for j in p.joints)
    hi = tuple(j.position_max_rad for j in p.joints)
    return TorqueDatabase.from_function(lo, hi, (25,) * p.n_joints if p.n_joints < 3 else (13,) * 3,
                                        lambda q: kinematics.gravity_torque(geom, q), profile_hash=p.plant_hash)


def run(p: Profile, log: Path, controller="proposed", duration_s=8.0, seed=0, calibration=None, injected=None,
        human=None):
    opts = SessionOptions(controller=controller, duration_s=duration_s, lockstep=True, seed=seed, log_path=log,
                          calibration=calibration, human=human)
    result = Session(p, opts, controller=injected).run()
    assert result.exit_code == 0, result.reason
    return result


class Logged:
    """/cycle and /truth of a lock-step log joined by time; arrays over the running phase."""

    def __init__(self, path: Path):
        log = open_log(path)
        c = log.columns(topics.TOPIC_CYCLE)
        t = log.columns(topics.TOPIC_TRUTH)
        tc = np.asarray(c["t_ns"], dtype=np.int64)
        running = np.nonzero(np.asarray(c["state"]) == "running")[0][1:]  # the first logs the reset
        tt = np.asarray(t["t_ns"], dtype=np.int64)
        j = np.clip(np.searchsorted(tt, sample_times_ns(c)[running], side="right") - 1, 0, len(tt) - 1)
        self.t = (tc[running] - tc[running][0]) * 1e-9
        self.plant_t = tt[j] * 1e-9
        self._c, self._t, self._k, self._j = c, t, running, j

    def c(self, key: str) -> np.ndarray:
        return np.asarray(self._c[key], dtype=float)[self._k]

    def truth(self, key: str) -> np.ndarray:
        return np.asarray(self._t[key], dtype=float)[self._j]


def rms(x, axis=0):
    return np.sqrt(np.mean(np.square(x), axis=axis))


# ----------------------------------------------------------------------------- test-only humans


def steady_push_human(p: Profile, pose, direction, peak_force_n: float, stiffness_n_per_m: float = 300.0,
                      ramp_hz: float = 0.08) -> HumanParams:
    """A human whose rest point sits a fixed distance from the hand at `pose` along `direction`,
    with a stiffness that rises smoothly from ~0 at power-up (homing sees no force):

        G(t) = G (1 - 0.999 cos(2 pi ramp_hz t)),   f_h = G(t) (z0 - z) - C z_dot

    so a hand held at `pose` feels a force along `direction` rising from 0 to peak_force_n at
    t = 1/(2 ramp_hz) (quasi-static: a few N/s). No oscillation (amplitude 0)."""
    geom = nominal_geometry(p)
    z = kinematics.forward_kinematics(geom, tuple(pose))
    d = peak_force_n / (2.0 * stiffness_n_per_m)
    ux, uy = direction
    norm = math.hypot(ux, uy)
    return HumanParams(
        G_H_n_per_m=stiffness_n_per_m, C_H_ns_per_m=12.0, G_H_variation_rel=0.999, G_H_variation_hz=ramp_hz,
        G_H_variation_phase_rad=-0.5 * math.pi, amplitude_m=0.0, ramp_in_s=1.0,
        z0_x_m=z[0] + d * ux / norm, z0_y_m=z[1] + d * uy / norm,
    )


def use_human(monkeypatch, human: HumanParams) -> None:
    """Make the in-process emulator use this human (test-only; the profile's human otherwise)."""
    import mrm_hil.emulator.arm as arm

    monkeypatch.setattr(arm, "build_human", lambda profile, seed: human)


def move_then_hold(q0, q1, move_s: float = 1.2) -> PiecewiseTrajectory:
    return PiecewiseTrajectory([(MinimumJerkTrajectory(q0, q1, move_s), move_s, "move"),
                                (HoldTrajectory(q1), 1e6, "hold")])


def motor_reversals(theta_m: np.ndarray, gamma: float, min_speed: float = 0.01, gap: int = 20) -> list[int]:
    """Indices where the motor's velocity changes sign (from >min_speed one way 10 ms before to
    >min_speed the other way 10 ms after), at least `gap` samples apart."""
    v = np.gradient(theta_m, 1e-3) / gamma
    s = np.sign(v)
    idx = np.nonzero((s[:-1] != s[1:]) & (s[:-1] != 0))[0]
    out, last = [], -10 * gap
    for k in idx:
        if k - last < gap or k < 10 or k + 25 >= len(v):
            continue
        if abs(v[k - 10]) > min_speed and abs(v[k + 10]) > min_speed and np.sign(v[k - 10]) != np.sign(v[k + 10]):
            out.append(int(k))
            last = k
    return out
