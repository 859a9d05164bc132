"""Offline calibration: drive stiffness from static holds, and the torque table tau_db(q, sgn q_d).

``run_calibration(profile)`` drives the arm (emulated, or real) without a human under joint
position control through one trajectory, as a lock-step :class:`~mrm_hil.host.session.Session` with an
injected controller (the core :class:`~mrm_hil.control.joint_pd.JointPD` in a recording adapter),
so it goes over the same protocol, homing and emulator as every session:

1. **Static holds** at poses spread over the joint ranges (:func:`default_plan`; joint-1
   gravity torque about -9..+7 N*m, joint 2 about -2..+2 N*m for mrm2), each visited twice, once
   from each side, so that the drive's hysteresis (the Dahl state, whose sign follows the
   direction of the last torque change) averages out. Per hold the torsion and the link angle are
   averaged over the last ``hold_average_s`` of the dwell. The reference torque is the
   rigid-body gravity torque g(q) of the nominal model: at rest the link carries exactly its
   weight (the link side has no Coulomb friction; the motor's stiction acts on the motor side).
   :class:`~mrm_hil.control.stiffness.StiffnessIdentifier` fits per joint the compliance scale
   (k_f0 and k_w0 together: the low-torque stiffness), c_f where the torque range resolves it,
   and the torsion offset (the homing's motor-to-link offset error).
2. **Workspace sweep** around the handshake workspace: a smooth Lissajous motion
   q_i = q0_i + a_i e(t) sin(w_i t) (e: C2 envelope in and out, incommensurate w_i) that covers
   the box q0 +- a with both signs of every joint velocity at <= ``sweep_speed_rad_s``. The joint
   torque is re-estimated offline from the recorded torsion with the *identified* drive law and
   offsets (the same estimator as the runtime: eq. 13 with two fixed-point passes), the model
   inertial torque M(q) q_ref_dd + C(q, q_d) q_d is removed, and the residual against g(q) is
   fitted on a grid (:meth:`~mrm_hil.control.torque_table.TorqueDatabase.from_samples`), one table per
   direction of each joint's velocity (index (q, sgn q_d), blended across |q_d| < 0.02 rad/s).
   Outside the box the table continues at its edge (clamped).

The result is one :class:`~mrm_hil.control.torque_table.TorqueDatabase` tagged with the profile's
``plant_hash`` and carrying the identified drives, the torsion offsets and a JSON report; the
runtime refuses it for any other plant hash. Default file: ``profile.calibration_path`` if the
profile names one (``{name}`` and ``{plant_hash}`` are substituted; a relative path is relative
to the working directory), else ``$MRM_HIL_CALIBRATION_DIR/<name>-<plant_hash>.npz`` with the
user's cache folder (platformdirs: ``~/.cache/mrm-hil/calibration`` on Linux) as the default
directory: the same table whatever folder a command runs from (shipped profiles live inside the
package, which may be read-only: the table never goes there).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from mrm_hil.config import Profile
from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.control.trajectories import HoldTrajectory, MinimumJerkTrajectory, Trajectory
from mrm_hil.control.joint_pd import JointPD, JointPDGains
from mrm_hil.control.stiffness import StiffnessFit, StiffnessIdentifier
from mrm_hil.control.torque_table import TorqueDatabase
from mrm_hil.control.estimator import TorqueEstimator
# the table files are the controllers' (control/tables.py); named here too, where users find them
from mrm_hil.control.tables import (  # noqa: F401
    calibration_dir,
    calibration_path,
    check_table,
    database_from_bytes,
    find_table,
    load_calibration,
    missing_message,
    save_calibration,
)
from mrm_hil.errors import ConfigError, MrmHilError
from mrm_hil.model.nominal import nominal_geometry

__all__ = [
    "CalibrationError",
    "CalibrationPlan",
    "CalibrationResult",
    "LissajousSweep",
    "PiecewiseTrajectory",
    "default_plan",
    "calibration_dir",
    "calibration_path",
    "find_table",
    "missing_message",
    "check_table",
    "database_from_bytes",
    "load_calibration",
    "save_calibration",
    "run_calibration",
    "ensure_calibration",
    "auto_calibration_allowed",
]

NAN = float("nan")


class CalibrationError(MrmHilError):
    """The calibration run did not end normally; exit code that of the stopped session (3 bus,
    4 safety stop, 5 log), 4 when the recorded data cannot be fitted."""

    exit_code = 4

    def __init__(self, message: str, exit_code: int = 4):
        super().__init__(message)
        self.exit_code = int(exit_code)


class CalibrationStopped(CalibrationError):
    """The calibration session ended on a stop request (SIGINT/SIGTERM) before its trajectory was
    done: the arm was brought to rest, nothing was fitted or written. Exit 0, as every requested stop."""

    def __init__(self, message: str):
        super().__init__(message, exit_code=0)


# ============================================================================ trajectories


class LissajousSweep(Trajectory):
    """q_i = c_i + a_i e(t) sin(w_i t + phi_i); e a C2 smoothstep envelope in over ``ramp_s`` and
    out over the last ``ramp_s``: starts and ends at c at rest."""

    def __init__(self, centre, amplitude, omega, duration_s: float, ramp_s: float = 1.5, phase=None):
        self.c = tuple(float(v) for v in centre)
        self.a = tuple(float(v) for v in amplitude)
        self.w = tuple(float(v) for v in omega)
        self.ph = tuple(float(v) for v in (phase or (0.0,) * len(self.c)))
        self._T = float(duration_s)
        self.ramp = float(ramp_s)
        if not (self._T > 2 * self.ramp > 0):
            raise ValueError("duration_s must exceed twice ramp_s")

    @property
    def duration_s(self) -> float:
        return self._T

    def _env(self, t: float) -> tuple[float, float, float]:
        r, T = self.ramp, self._T
        if t <= 0.0 or t >= T:
            return 0.0, 0.0, 0.0
        if t < r:
            u, sgn = t / r, 1.0
        elif t > T - r:
            u, sgn = (T - t) / r, -1.0
        else:
            return 1.0, 0.0, 0.0
        e = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
        de = 30.0 * u * u * (1.0 - u) * (1.0 - u) / r * sgn
        dde = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / (r * r)
        return e, de, dde

    def __call__(self, t_s):
        e, de, dde = self._env(t_s)
        q, qd, qdd = [], [], []
        for c, a, w, ph in zip(self.c, self.a, self.w, self.ph):
            s = math.sin(w * t_s + ph)
            co = math.cos(w * t_s + ph)
            q.append(c + a * e * s)
            qd.append(a * (de * s + e * w * co))
            qdd.append(a * (dde * s + 2.0 * de * w * co - e * w * w * s))
        return tuple(q), tuple(qd), tuple(qdd)


class PiecewiseTrajectory(Trajectory):
    """Segments one after another, each (trajectory, duration_s, label); t past the end holds the
    last segment's end. ``segment_at(t)`` gives (index, label, time into the segment)."""

    def __init__(self, segments: Sequence[tuple[Trajectory, float, str]]):
        if not segments:
            raise ValueError("need at least one segment")
        self.segments = [(traj, float(dur), str(label)) for traj, dur, label in segments]
        self.starts = []
        t = 0.0
        for _, dur, _ in self.segments:
            self.starts.append(t)
            t += dur
        self._T = t
        self._k = 0

    @property
    def duration_s(self) -> float:
        return self._T

    def segment_at(self, t_s: float) -> tuple[int, str, float]:
        k = self._k
        if t_s < self.starts[k]:
            k = 0
        while k + 1 < len(self.segments) and t_s >= self.starts[k + 1]:
            k += 1
        self._k = k
        return k, self.segments[k][2], t_s - self.starts[k]

    def __call__(self, t_s):
        k, _, tl = self.segment_at(t_s)
        traj, dur, _ = self.segments[k]
        return traj(min(tl, dur) if k == len(self.segments) - 1 else tl)


# ============================================================================ the plan


@dataclass(frozen=True)
class CalibrationPlan:
    """What the calibration run does (times in s, angles in rad)."""

    hold_poses: tuple[tuple[float, ...], ...]
    hold_dwell_s: float = 0.5  # time at each hold pose ...
    hold_average_s: float = 0.3  # ... of which the last part is averaged
    move_speed_rad_s: float = 2.0  # peak joint speed of the moves between holds
    sweep_centre_rad: tuple[float, ...] = ()
    sweep_amplitude_rad: tuple[float, ...] = ()
    sweep_speed_rad_s: float = 0.5  # peak speed of each joint in the sweep
    sweep_duration_s: float = 10.0
    sweep_ramp_s: float = 1.5
    grid_points: tuple[int, ...] = ()
    pd_kp_nm_per_rad: float = 600.0
    pd_kd_nm_s_per_rad: float = 40.0

    def to_json(self) -> dict:
        return asdict(self)


def _clip_pose(profile: Profile, q: Sequence[float], margin: float = 0.05) -> tuple[float, ...]:
    out = []
    for j, v in zip(profile.joints, q):
        out.append(min(max(v, j.position_min_rad + margin), j.position_max_rad - margin))
    return tuple(out)


def _handshake_box(profile: Profile) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Centre and half-widths of the joint box the handshake uses, from the human's amplitude.

    The hand moves +- amplitude*(1 + drift) along a direction tilted up to tilt_max from the
    vertical, plus an allowance for the intention estimate's error; mapped to joint space with
    the Jacobian at the start pose (for 3 joints the orientation axis gets +-0.25 rad), with a
    floor of 0.12 rad per joint.
    """
    geom = nominal_geometry(profile)
    q0 = tuple(profile.arm.start_pose_rad)
    n = profile.n_joints
    h = profile.human
    reach = h.amplitude_m * (1.0 + h.drift_rel) + 0.02
    dx = reach * math.sin(min(h.tilt_max_rad, 1.0)) + 0.02
    dy = reach
    box = [dx, dy] + ([0.25] if n == 3 else [])
    jac = np.array(kinematics.jacobian(geom, q0))
    if n == 2:
        jinv = np.linalg.inv(jac)
    else:
        jinv = np.linalg.pinv(jac)
    half = np.abs(jinv) @ np.asarray(box[: jac.shape[0]])
    half = np.maximum(half, 0.12)
    lo = []
    hi = []
    for i, j in enumerate(profile.joints):
        lo.append(max(q0[i] - half[i], j.position_min_rad + 0.05))
        hi.append(min(q0[i] + half[i], j.position_max_rad - 0.05))
    centre = tuple(0.5 * (a + b) for a, b in zip(lo, hi))
    amp = tuple(0.5 * (b - a) for a, b in zip(lo, hi))
    return centre, amp


def _hold_poses(profile: Profile) -> tuple[tuple[float, ...], ...]:
    """Hold poses whose gravity torques spread over each joint's range (both signs where the
    geometry allows), each interior pose visited from both sides along a closed tour."""
    q0 = tuple(profile.arm.start_pose_rad)
    n = profile.n_joints
    if n == 1:
        base = [(-1.2,), (-0.4,), (0.4,), (1.2,)]
    else:
        # absolute link angles: upper arm from hanging to +-50 deg off the vertical, forearm
        # level either way or hanging/raised: joint-1 torque from ~-8 to ~+8 N*m, joint 2 +-2 N*m
        # (joint-1, joint-2 gravity torque of mrm2): (2.2, 2.2) (6.8, 2.2) (5.6, 0.3) (-1.6, 2.1)
        # (-9.1, -2.0) (0.6, 0.6)
        base = [q0[:2], (-0.90, 0.90), (-0.75, 2.20), (-2.10, 2.40), (-2.90, 0.20), (-1.571, 0.30)]
        if n == 3:
            base = [tuple(q0)] + [p + (w,) for p, w in zip(base[1:], (0.8, -0.8, 0.8, -0.6, 0.5))]
    poses = [_clip_pose(profile, p) for p in base]
    # a closed tour there and back: every pose is reached once from each neighbour
    tour = poses + poses[-2::-1]
    if max(abs(a - b) for a, b in zip(tour[0], q0)) > 1e-9:
        tour = [tuple(q0)] + tour
    return tuple(tour)


def default_plan(profile: Profile, **changes) -> CalibrationPlan:
    centre, amp = _handshake_box(profile)
    n = profile.n_joints
    # node spacing ~0.07 rad for 2 joints (bilinear error of g(q) ~ h^2/8 |g''| < 0.01 N*m);
    # 3 joints: ~0.15 rad (a 10 s sweep cannot visit a finer 3-D grid; the table stores the gravity
    # model plus a smooth residual, so coarse nodes cost little)
    spacing = 0.07 if n <= 2 else 0.15
    grid = tuple(max(3 if n == 3 else 5, min(13, int(math.ceil(2 * a / spacing)) + 1)) for a in amp)
    plan = CalibrationPlan(
        hold_poses=_hold_poses(profile),
        sweep_centre_rad=centre,
        sweep_amplitude_rad=amp,
        grid_points=grid if n > 1 else (9,),
    )
    if changes:
        from dataclasses import replace

        plan = replace(plan, **changes)
    return plan


def _build_trajectory(profile: Profile, plan: CalibrationPlan):
    q0 = tuple(profile.arm.start_pose_rad)
    segs: list[tuple[Trajectory, float, str]] = []
    cur = q0
    segs.append((HoldTrajectory(cur), 0.3, "settle"))

    def move(target, label):
        nonlocal cur
        dist = max(abs(a - b) for a, b in zip(cur, target))
        if dist > 1e-9:
            dur = max(0.4, 1.875 * dist / plan.move_speed_rad_s)
            segs.append((MinimumJerkTrajectory(cur, target, dur), dur, f"move:{label}"))
        cur = tuple(target)

    for k, pose in enumerate(plan.hold_poses):
        move(pose, f"hold{k}")
        segs.append((HoldTrajectory(pose), plan.hold_dwell_s, f"hold{k}"))
    if plan.sweep_amplitude_rad:
        centre = plan.sweep_centre_rad
        move(centre, "sweep")
        amp = plan.sweep_amplitude_rad
        # incommensurate frequencies (golden-ratio steps), each joint at sweep_speed at its peak
        ratios = [1.0, 0.618034, 0.381966][: len(amp)]
        base_w = plan.sweep_speed_rad_s / max(amp[0], 1e-3)
        omegas = []
        for a, r in zip(amp, ratios):
            w = plan.sweep_speed_rad_s / max(a, 1e-3)
            omegas.append(min(w, base_w * r) if r < 1.0 else w)
        sweep = LissajousSweep(centre, amp, omegas, plan.sweep_duration_s, plan.sweep_ramp_s)
        segs.append((sweep, plan.sweep_duration_s, "sweep"))
    move(q0, "home")
    segs.append((HoldTrajectory(q0), 0.2, "end"))
    return PiecewiseTrajectory(segs)


# ============================================================================ the recorder


class _Recorder:
    """Injected controller of the calibration session: JointPD on the trajectory, every running
    cycle's measurements kept in lists (plain appends) for the offline fit. Its log names it
    (replay refuses it: the registry does not build it)."""

    name = "calibration-sweep"

    def __init__(self, profile: Profile, plan: CalibrationPlan, trajectory: PiecewiseTrajectory):
        from mrm_hil.control.paper import PaperController, motor_params, nominal_drives

        self.trajectory = trajectory
        geom = nominal_geometry(profile)
        core = JointPD(
            geom, nominal_drives(profile), motor_params(profile),
            JointPDGains(kp_nm_per_rad=plan.pd_kp_nm_per_rad, kd_nm_s_per_rad=plan.pd_kd_nm_s_per_rad),
        )
        core.set_trajectory(trajectory)
        self.core = core
        self._adapter = PaperController(core, None)
        self.calibration_bytes = None
        self.t: list[float] = []
        self.q: list[tuple] = []
        self.qd: list[tuple] = []
        self.torsion: list[tuple] = []
        self.qdd_ref: list[tuple] = []
        self.seg: list[int] = []

    def reset(self, inp) -> None:
        self._adapter.reset(inp)

    def update(self, inp):
        out = self._adapter.update(inp)
        t = out.scalars[0]
        k, _, _ = self.trajectory.segment_at(t)
        self.t.append(t)
        self.q.append(inp.q_rad)
        self.qd.append(inp.qd_rad_s)
        self.torsion.append(inp.torsion_rad)
        self.qdd_ref.append(out.terms[3])
        self.seg.append(k)
        return out

    def log_fields(self):
        return self._adapter.log_fields()

    def log_values(self, out):
        return self._adapter.log_values(out)

    def done(self) -> bool:
        return bool(self.t) and self.t[-1] >= self.trajectory.duration_s


# ============================================================================ the run


@dataclass
class CalibrationResult:
    database: TorqueDatabase
    fit: StiffnessFit
    nominal_drives: tuple[DriveParams, ...]
    drives: tuple[DriveParams, ...]
    true_drives: tuple[DriveParams, ...] | None
    plan: CalibrationPlan
    simulated_s: float
    wall_s: float
    holds: list[dict] = field(default_factory=list)
    log_path: Path | None = None

    @property
    def info(self) -> dict:
        return self.database.info

    def summary_line(self) -> str:
        parts = []
        for j in self.info["joints"]:
            txt = f"joint {j['joint'] + 1}: k {j['identified_stiffness_nm_per_rad']:.0f} N*m/rad"
            if j.get("true_stiffness_nm_per_rad"):
                txt += f" ({100 * j['stiffness_error_vs_true_rel']:+.1f} % vs true)"
            parts.append(txt)
        return "; ".join(parts) + f"; {self.simulated_s:.1f} s simulated in {self.wall_s:.1f} s"

    def report_lines(self) -> list[str]:
        info = self.info
        lines = [
            f"calibration of profile {info['profile']} (plant hash {info['plant_hash']}): "
            f"{self.simulated_s:.1f} s of lock-step session in {self.wall_s:.1f} s wall, {len(self.holds)} static holds",
            "drive stiffness (low-torque, link side, N*m/rad; from static holds against the gravity torque):",
        ]
        hdr = f"  {'joint':<8}{'nominal':>10}{'identified':>12}"
        emulated = any(j.get("true_stiffness_nm_per_rad") for j in info["joints"])
        if emulated:
            hdr += f"{'true':>10}{'id-true':>9}{'nom-true':>10}"
        hdr += f"{'c_f 1/(N*m)':>13}  {'torsion offset':>15}"
        lines.append(hdr)
        for j in info["joints"]:
            row = f"  {j['name']:<8}{j['nominal_stiffness_nm_per_rad']:>10.0f}{j['identified_stiffness_nm_per_rad']:>12.0f}"
            if emulated:
                row += (
                    f"{j['true_stiffness_nm_per_rad']:>10.0f}{100 * j['stiffness_error_vs_true_rel']:>+8.2f}%"
                    f"{100 * j['nominal_error_vs_true_rel']:>+9.2f}%"
                )
            row += f"{j['c_f_per_nm']:>13.4g}  {j['torsion_offset_rad']:>+12.2e} rad"
            lines.append(row)
            lines.append(f"  {'':<8}{j['stiffness_message']}")
            lines.append(f"  {'':<8}{j['c_f_message']}" + (f" (true c_f {j['true_c_f_per_nm']:.4g})" if emulated else ""))
        g = info["grid"]
        lines.append(
            "torque table tau_db(q, sgn q_d): "
            + " x ".join(f"{m} nodes over [{lo:+.3f}, {hi:+.3f}] rad" for m, lo, hi in zip(g["n_points"], g["q_min"], g["q_max"]))
            + f"; data at {100 * g['coverage'][0]:.0f} % / {100 * g['coverage'][1]:.0f} % of the nodes (q_d > 0 / < 0);"
            f" fit residual RMS {', '.join(f'{v:.3f}' for v in g['residual_rms_nm'])} N*m"
        )
        return lines


def planned_duration_s(profile: Profile, plan: CalibrationPlan | None = None) -> float:
    """Session time of the calibration run_calibration would make (for progress and estimates)."""
    return _build_trajectory(profile, plan or default_plan(profile)).duration_s


def _announce(progress, message):
    if progress is not None:
        progress(message)


def run_calibration(
    profile: Profile,
    plan: CalibrationPlan | None = None,
    *,
    progress: Callable[[str], None] | None = None,
    log_path: Path | None = None,
    seed: int = 0,
    bus: str | None = None,
    on_step: Callable[[float, float, str], None] | None = None,
) -> CalibrationResult:
    """Run the calibration session and fit; see the module docstring. Raises CalibrationError.

    ``on_step(t_s, total_s, what)``: where the trajectory is, every 100 running cycles (the
    CLI's progress bar): the session time, the trajectory's length and e.g. "hold 3 of 12"."""
    from mrm_hil.host.session import Session, SessionOptions

    plan = plan or default_plan(profile)
    traj = _build_trajectory(profile, plan)
    rec = _Recorder(profile, plan, traj)
    _announce(
        progress,
        f"calibrating {profile.name}: {len(plan.hold_poses)} static holds, then a {plan.sweep_duration_s:.0f} s sweep of "
        + ", ".join(f"q{i + 1} {c:+.2f}+-{a:.2f}" for i, (c, a) in enumerate(zip(plan.sweep_centre_rad, plan.sweep_amplitude_rad)))
        + f" rad: {traj.duration_s:.1f} s of lock-step session",
    )
    t_wall = time.perf_counter()
    options = SessionOptions(
        controller="pd", duration_s=traj.duration_s + 0.05, lockstep=True, human=False, seed=seed,
        log_path=log_path, bus=bus,
    )
    sink = None
    if on_step is not None:
        holds = sum(1 for _, _, label in traj.segments if label.startswith("hold"))
        rate_hz = profile.control.rate_hz

        def sink(status: dict) -> None:
            t_s = status["cycles"] / rate_hz
            on_step(t_s, traj.duration_s, _segment_text(traj.segment_at(t_s)[1], holds))

    result = Session(profile, options, controller=rec, status_sink=sink, status_every=100).run()
    wall = time.perf_counter() - t_wall
    if result.exit_code == 0 and result.reason.startswith("stop requested") and not rec.done():
        raise CalibrationStopped(f"calibration of {profile.name}: {result.reason}; the arm is at rest, no table written")
    if result.exit_code != 0:
        raise CalibrationError(f"calibration of {profile.name}: the session stopped: {result.reason}", result.exit_code)
    if not rec.done():
        raise CalibrationError(f"calibration of {profile.name}: the trajectory did not finish ({result.reason})")
    return _fit(profile, plan, traj, rec, wall, log_path)


def _segment_text(label: str, holds: int) -> str:
    """A trajectory segment's label for people: hold3 -> "hold 4 of 12", move:sweep -> "to the sweep"."""
    moving, _, target = label.rpartition(":")
    if target.startswith("hold") and target[4:].isdigit():
        text = f"hold {int(target[4:]) + 1} of {holds}"
    else:
        text = {"settle": "settling", "sweep": "workspace sweep", "home": "the start pose", "end": "at rest"}.get(target, target)
    return f"moving to {text}" if moving else text


def auto_calibration_allowed(profile: Profile, emulated: bool | None) -> bool:
    """Only an emulated arm is moved without being asked: the session says so (emulated), or, when
    it does not, the profile's bus is virtual; MRM_HIL_AUTO_CALIBRATE=0 forbids it."""
    if os.environ.get("MRM_HIL_AUTO_CALIBRATE", "1").strip().lower() in ("0", "no", "false", "off"):
        return False
    if emulated is not None:
        return bool(emulated)
    return profile.bus.interface == "virtual"


def ensure_calibration(
    profile: Profile,
    *,
    emulated: bool | None = None,
    progress: Callable[[str], None] | None = None,
    on_step: Callable[[float, float, str], None] | None = None,
) -> TorqueDatabase:
    """The profile's torque table: the one found (control/tables.py find_table), else, on an
    emulated arm (auto_calibration_allowed), a calibration made now and saved at the profile's
    table path (lock-step, no human, on a private virtual channel); on a real arm a ConfigError
    naming `mrm-hil calibrate`. What `mrm-hil run` does before a model-based controller starts;
    a Session never calibrates by itself."""
    found = find_table(profile)
    if found is not None:
        return load_calibration(profile, found)
    path = calibration_path(profile)
    if not auto_calibration_allowed(profile, emulated):
        raise ConfigError(missing_message(profile, path))
    _announce(progress, f"no calibration table for profile {profile.name} (plant hash {profile.plant_hash}) at {path}: "
                        "calibrating the emulated arm first (lock-step, no human; `mrm-hil calibrate` does this on its own)")
    # on a private virtual channel: the channel is not part of the plant hash, and a session's
    # own bus (--bus) may be one that other processes hear
    private = profile.with_overrides(bus={"interface": "virtual", "channel": f"{profile.bus.channel}-calibration-{os.getpid()}"})
    result = run_calibration(private, progress=progress, on_step=on_step)
    save_calibration(result.database, path)
    _announce(progress, f"calibration written to {path} ({result.summary_line()})")
    return result.database


def _fit(profile: Profile, plan: CalibrationPlan, traj: PiecewiseTrajectory, rec: _Recorder, wall: float,
         log_path) -> CalibrationResult:
    geom = nominal_geometry(profile)
    n = profile.n_joints
    from mrm_hil.control.paper import nominal_drives

    nominal = nominal_drives(profile)
    t = np.asarray(rec.t)
    q = np.asarray(rec.q)
    qd = np.asarray(rec.qd)
    tors = np.asarray(rec.torsion)
    qdd = np.asarray(rec.qdd_ref)
    seg = np.asarray(rec.seg)
    # --- static holds
    ident = StiffnessIdentifier(geom, nominal)
    holds = []
    for k, (_, dur, label) in enumerate(traj.segments):
        if not label.startswith("hold"):
            continue
        t_end = traj.starts[k] + dur
        sel = (seg == k) & (t >= t_end - plan.hold_average_s)
        if sel.sum() < 10:
            continue
        qm = q[sel].mean(axis=0)
        dm = tors[sel].mean(axis=0)
        speed = float(np.max(np.abs(qd[sel])))
        ident.add_hold(tuple(qm), tuple(dm))
        holds.append({"pose_rad": qm.tolist(), "torsion_rad": dm.tolist(),
                      "gravity_nm": list(kinematics.gravity_torque(geom, tuple(qm))), "max_speed_rad_s": speed,
                      "samples": int(sel.sum())})
    if len(holds) < 2:
        raise CalibrationError(f"calibration of {profile.name}: only {len(holds)} static holds recorded")
    fit = ident.fit()
    drives = fit.drives(nominal)
    offsets = fit.offsets_rad
    # --- the table: re-estimate with the identified law over the whole recorded sequence
    est = TorqueEstimator(drives, 2, offsets_rad=offsets)
    est.reset(tuple(tors[0]))
    tau = np.empty_like(tors)
    for k in range(len(tors)):
        tau[k] = est.update(tuple(tors[k]))
    sweep_k = [k for k, s in enumerate(traj.segments) if s[2] == "sweep"]
    plant_hash = profile.plant_hash
    if sweep_k:
        sel = seg == sweep_k[0]
        lo = tuple(c - a for c, a in zip(plan.sweep_centre_rad, plan.sweep_amplitude_rad))
        hi = tuple(c + a for c, a in zip(plan.sweep_centre_rad, plan.sweep_amplitude_rad))
        db = TorqueDatabase.from_samples(q[sel], qd[sel], tau[sel], lo, hi, plan.grid_points, geometry=geom,
                                         qdd=qdd[sel], profile_hash=plant_hash)
        # residual of the table on its own samples (static part only)
        pred = np.array([db.lookup(tuple(a), tuple(b)) for a, b in zip(q[sel], qd[sel])])
        from mrm_hil.control.estimator import InverseDynamics

        inv = InverseDynamics(geom)
        model = np.array([inv(tuple(a), tuple(b), tuple(c)) for a, b, c in zip(q[sel], qd[sel], qdd[sel])])
        resid = tau[sel] - model - pred
        resid_rms = np.sqrt(np.mean(resid**2, axis=0)).tolist()
    else:
        lo = tuple(j.position_min_rad for j in profile.joints)
        hi = tuple(j.position_max_rad for j in profile.joints)
        db = TorqueDatabase.from_function(lo, hi, (5,) * n, lambda qq: kinematics.gravity_torque(geom, qq),
                                          profile_hash=plant_hash)
        resid_rms = [NAN] * n
    # --- the report that travels with the table
    true = None
    emulated = profile.bus.interface == "virtual"
    if emulated:
        from mrm_hil.emulator.build import true_drives

        true = true_drives(profile)
    joints = []
    for i, jf in enumerate(fit.joints):
        k_nom = compliance.low_torque_stiffness(nominal[i])
        entry = {
            "joint": i,
            "name": profile.joints[i].name,
            "n_holds": jf.n_holds,
            "torque_range_nm": list(jf.torque_range_nm),
            "nominal_stiffness_nm_per_rad": k_nom,
            "identified_stiffness_nm_per_rad": jf.low_torque_stiffness_nm_per_rad,
            "identified_stiffness_std": jf.low_torque_stiffness_std,
            "k_f0_nm_per_rad": jf.k_f0_nm_per_rad,
            "k_w0_nm_per_rad": jf.k_w0_nm_per_rad,
            "c_f_per_nm": jf.c_f_per_nm,
            "c_f_resolved": jf.c_f_resolved,
            "c_f_message": jf.message,
            "stiffness_identified": jf.stiffness_identified,
            "stiffness_message": jf.stiffness_message,
            "torsion_offset_rad": jf.offset_rad,
            "torsion_offset_std_rad": jf.offset_std_rad,
            "hold_residual_rms_rad": jf.residual_rms_rad,
        }
        if true is not None:
            k_true = compliance.low_torque_stiffness(true[i])
            entry.update(
                true_stiffness_nm_per_rad=k_true,
                stiffness_error_vs_true_rel=jf.low_torque_stiffness_nm_per_rad / k_true - 1.0,
                nominal_error_vs_true_rel=k_nom / k_true - 1.0,
                true_c_f_per_nm=true[i].c_f_per_nm,
            )
        joints.append(entry)
    info = {
        "format": "mrm-hil/calibration-report",
        "profile": profile.name,
        "plant_hash": plant_hash,
        "emulated": emulated,
        "simulated_s": float(traj.duration_s),
        "wall_s": float(wall),
        "joints": joints,
        "holds": holds,
        "grid": {"q_min": list(db.q_min), "q_max": list(db.q_max), "n_points": list(db.n_points),
                 "coverage": list(db.coverage), "residual_rms_nm": resid_rms,
                 "index": "(q, sgn q_d) with M(q) q_ref_dd + C(q, q_d) q_d removed"},
        "plan": plan.to_json(),
    }
    db = db.with_calibration(drives, offsets, json.dumps(info, sort_keys=True))
    return CalibrationResult(db, fit, nominal, drives, true, plan, float(traj.duration_s), wall, holds, log_path)
