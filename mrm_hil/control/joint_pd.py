"""The method's joint PD: joint PD + gravity feed-forward with a settable target or trajectory
(trajectories.py), for the calibration sweeps, holds and the pd-estimator controller."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from mrm_hil.model import kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.control.estimator import TorqueEstimator
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.control.stability import LinearJointLaw
from mrm_hil.control.controllers import ControlInput, ControlOutput, Controller, MotorParams, _sat
from mrm_hil.control.trajectories import HoldTrajectory, Trajectory


@dataclass(frozen=True)
class JointPDGains:
    """Gains of :class:`JointPD`, link side (the command is divided by gamma).

    Velocity from the motor encoder (collocated damping, METHOD.md 9.1).
    """

    kp_nm_per_rad: float = 600.0
    kd_nm_s_per_rad: float = 40.0
    gravity_feedforward: bool = True  # model gravity at the reference pose
    friction_compensation: bool = False
    eps_v_rad_per_s: float = 0.03
    inertia_feedforward: bool = True  # I_m gamma q_ref_dd + M_ii q_ref_dd / gamma


class JointPD(Controller):
    """Joint PD + gravity feed-forward, for homing, holds and calibration sweeps::

        u_i = [g_i(q_ref) + kp (q_ref_i - q_i) + kd (qd_ref_i - v_i)] / gamma
              + I_m gamma qdd_ref_i + [M(q_ref) qdd_ref]_i / gamma   (inertia feed-forward)
              [+ friction compensation]

    The reference is a :class:`Trajectory` started at a period index (time = (k - k0) dt_s) or
    a fixed target; with no target it holds the pose of ``reset``. tau_f_hat (eq. 13) is computed
    and reported for the calibration recorder.
    """

    name = "pd"

    def __init__(
        self,
        geometry: ArmGeometry,
        drives: Sequence[DriveParams],
        motors: Sequence[MotorParams],
        gains: JointPDGains = JointPDGains(),
        estimator_iterations: int = 2,
    ):
        super().__init__(geometry, drives, motors)
        self.gains = gains
        self.torque_estimator = TorqueEstimator(drives, estimator_iterations)
        self.term_names = ("tau_f_hat", "q_ref", "qd_ref", "qdd_ref", "e_q", "u_pd", "u_ff")
        self.scalar_names = ("trajectory_t_s",)
        self._traj: Trajectory | None = None
        self._k0: int | None = None
        self._pending_start = False

    def set_target(self, q_ref: Sequence[float]) -> None:
        """Hold q_ref from now on."""
        if len(q_ref) != self.n:
            raise ValueError(f"q_ref needs {self.n} entries")
        self._traj = HoldTrajectory(q_ref)
        self._pending_start = True

    def set_trajectory(self, trajectory: Trajectory, start_period_index: int | None = None) -> None:
        """Follow trajectory; t = 0 at start_period_index (None: at the next update)."""
        self._traj = trajectory
        if start_period_index is None:
            self._pending_start = True
        else:
            self._k0 = int(start_period_index)
            self._pending_start = False

    def trajectory_done(self, period_index: int, dt_s: float) -> bool:
        if self._traj is None or self._k0 is None:
            return True
        return (period_index - self._k0) * dt_s >= self._traj.duration_s

    def reset(self, inp: ControlInput) -> None:
        self.torque_estimator.reset(inp.torsion_rad)
        if self._traj is None:
            self._traj = HoldTrajectory(inp.q_rad)
            self._pending_start = True

    def update(self, inp: ControlInput) -> ControlOutput:
        gn = self.gains
        n = self.n
        if self._traj is None:
            self._traj = HoldTrajectory(inp.q_rad)
            self._pending_start = True
        if self._pending_start:
            self._k0 = inp.period_index
            self._pending_start = False
        t = (inp.period_index - self._k0) * inp.dt_s
        qr, qdr, qddr = self._traj(t)
        tau = self.torque_estimator.update(inp.torsion_rad)
        gff = kinematics.gravity_torque(self.geometry, qr) if gn.gravity_feedforward else (0.0,) * n
        if gn.inertia_feedforward:
            mm = kinematics.mass_matrix(self.geometry, qr)
            mq = [sum(mm[i][j] * qddr[j] for j in range(n)) for i in range(n)]
        else:
            mq = [0.0] * n
        u_raw, t_e, t_pd, t_ff = [], [], [], []
        inv_ev = 1.0 / gn.eps_v_rad_per_s
        for i in range(n):
            mo = self.motors[i]
            g = self.gammas[i]
            v = inp.theta_m_d_rad_s[i] / g
            e = inp.q_rad[i] - qr[i]
            upd = (-gn.kp_nm_per_rad * e + gn.kd_nm_s_per_rad * (qdr[i] - v)) / g
            uff = gff[i] / g
            if gn.inertia_feedforward:
                uff += mo.motor_inertia_kg_m2 * g * qddr[i] + mq[i] / g
            if gn.friction_compensation:
                ex = math.exp(-mo.stribeck_s2_per_rad2 * v * v)
                uff += mo.viscous_nm_s_per_rad * v + (mo.coulomb_nm + mo.stribeck_nm * ex) * _sat(v * inv_ev)
            u_raw.append(upd + uff)
            t_e.append(e)
            t_pd.append(upd)
            t_ff.append(uff)
        u, sat = self._clamp(u_raw)
        terms = (tau, tuple(qr), tuple(qdr), tuple(qddr), tuple(t_e), tuple(t_pd), tuple(t_ff))
        return ControlOutput(u, terms, (t,), sat, None)

    def linear_law(self, joint, stiffness_estimate_nm_per_rad, gravity_stiffness_nm_per_rad=0.0,
                   link_inertia_kgm2=0.0, adaptive_at_bound=True) -> LinearJointLaw:
        gn = self.gains
        mo = self.motors[joint]
        g = self.gammas[joint]
        return LinearJointLaw(
            torsion_gain=0.0,
            position_gain=-gn.kp_nm_per_rad / g,
            motor_velocity_gain=-gn.kd_nm_s_per_rad / g + (mo.viscous_nm_s_per_rad if gn.friction_compensation else 0.0),
            ref_position_gain=gn.kp_nm_per_rad / g,
            ref_velocity_gain=gn.kd_nm_s_per_rad / g,
            ref_accel_gain=(mo.motor_inertia_kg_m2 * g + link_inertia_kgm2 / g) if gn.inertia_feedforward else 0.0,
            label=f"pd joint {joint}",
        )
