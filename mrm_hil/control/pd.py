"""run's joint PD (`mrm-hil run --controller pd`): the safety layer's hold law with settable gains.

The registry (:mod:`mrm_hil.control.registry`) names it; this module is the law only: its gains
model (:class:`PdGains`: stiffness_nm_per_rad, damping_nm_s_per_rad), how a profile's table sets
them, and :class:`JointPdController`. It needs no torque table and estimates nothing (the four
estimate fields are logged as NaN, q_hat_rad as the pose it holds). The method's other PD (the
core :class:`~mrm_hil.control.joint_pd.JointPD` with kp/kd gains and the estimator chain) is
:class:`mrm_hil.control.paper.PdEstimatorController`, a different law under a different name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from mrm_hil.config import Profile
from mrm_hil.control.hold import HoldController
from mrm_hil.control.paper import estimate_fields
from mrm_hil.errors import ConfigError
from mrm_hil.log.schema import Field

__all__ = ["PdGains", "PD_GAIN_DEFAULTS", "pd_gains", "make_pd", "JointPdController", "PdOutput"]

NAN = float("nan")


@dataclass(frozen=True)
class PdGains:
    """Gains of run's pd, link side (the command is divided by the gear ratio)."""

    stiffness_nm_per_rad: float = 200.0  # ~20 rad/s with ~0.5 kg·m² (rotor reflected + link)
    damping_nm_s_per_rad: float = 10.0  # damping ratio ~0.5 at that stiffness


#: run's pd (JointPdController): its two gains and their defaults, N*m/rad and N*m*s/rad
PD_GAIN_DEFAULTS = {f.name: f.default for f in fields(PdGains)}


def pd_gains(profile: Profile, name: str) -> dict[str, float]:
    """The gains from the profile's [controllers.NAME] table over PD_GAIN_DEFAULTS (unknown keys
    refused). `name`: the name the registry gives the law (the table's key)."""
    given = profile.controllers.get(name, {})
    unknown = sorted(set(given) - set(PD_GAIN_DEFAULTS))
    if unknown:
        raise ConfigError(
            f"profile {profile.name}: controllers.{name}.{unknown[0]}: unknown gain "
            f"(known: {', '.join(sorted(PD_GAIN_DEFAULTS))})"
        )
    return {**PD_GAIN_DEFAULTS, **given}


def checked_pd_gains(profile: Profile, name: str) -> dict[str, float]:
    """pd_gains, each value finite and >= 0 (ConfigError naming controllers.NAME.key)."""
    g = pd_gains(profile, name)
    for key, value in g.items():
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"profile {profile.name}: controllers.{name}.{key}: must be a finite number >= 0")
    return g


def make_pd(profile: Profile, name: str) -> "JointPdController":
    """The controller `run --controller NAME` runs for this law (no table, nothing estimated)."""
    g = checked_pd_gains(profile, name)
    return JointPdController(profile, g["stiffness_nm_per_rad"], g["damping_nm_s_per_rad"])


class PdOutput:
    __slots__ = ("torque_nm", "q_ref", "interaction_force_n")

    def __init__(self, torque_nm, q_ref):
        self.torque_nm = torque_nm
        self.q_ref = q_ref
        self.interaction_force_n = None


class JointPdController:
    """Joint PD with gravity feed-forward: holds the start pose, or follows a joint trajectory.

    tau_link = g(q_ref) + K_p (q_ref - q) + K_d (qd_ref - v_motor); the damping uses the motor
    encoder (collocated). `trajectory(t_s) -> (q_ref, qd_ref)` makes it move the arm (calibration
    sweeps, tests); None holds the pose it was reset at. Only the holding one is the registry's
    "pd": one with a trajectory is code's own (injected into a Session) and says so in its name,
    which the log records (replay refuses to rebuild it).
    """

    name = "pd"

    def __init__(self, profile: Profile, stiffness_nm_per_rad: float, damping_nm_s_per_rad: float, trajectory=None):
        self.n = profile.n_joints
        self._hold = HoldController(profile, profile.arm.start_pose_rad, stiffness_nm_per_rad, damping_nm_s_per_rad)
        self.trajectory = trajectory
        if trajectory is not None:
            self.name = f"injected:{type(self).__name__}"
        self._t0_index = 0
        self.q_ref = tuple(profile.arm.start_pose_rad)

    def log_fields(self) -> list[Field]:
        return estimate_fields(self.n)

    def log_values(self, out) -> tuple:
        q_ref = list(out.q_ref) if out is not None else list(self.q_ref)
        return (q_ref, [NAN] * self.n, [NAN, NAN] if self.n < 3 else [NAN] * 3, [NAN, NAN] if self.n < 3 else [NAN] * 3)

    def reset(self, inp) -> None:
        self._t0_index = inp.period_index
        self.q_ref = tuple(inp.theta_m_rad[i] / g for i, g in enumerate(self._hold.gammas))
        self._hold.q_hold = self.q_ref

    def update(self, inp) -> PdOutput:
        h = self._hold
        qd_ref = (0.0,) * self.n
        if self.trajectory is not None:
            t = (inp.period_index - self._t0_index) * inp.dt_s
            q_ref, qd_ref = self.trajectory(t)
            h.q_hold = tuple(q_ref)
        base = h.update(inp).torque_nm
        kd = h.kd
        torque = tuple([b + kd * v / g for b, v, g in zip(base, qd_ref, h.gammas)])
        return PdOutput(torque, h.q_hold)
