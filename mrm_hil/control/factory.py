"""From a profile and a controller name to the controller the session runs, and its log fields.

The runtime sees one small interface: reset(ControlInput), update(ControlInput) -> an output
with .torque_nm (motor side), log_fields() (the /cycle fields it adds) and log_values(output)
(their values, in that order). Every controller logs the same estimate fields, so that inspect
and experiment compare them by name: q_hat_rad (the reference it tracks), tau_f_hat_nm,
f_ext_hat_n, z_hd_hat_m (NaN where a controller has no such estimate).
"""

from __future__ import annotations

import math

from mrm_hil.config import Profile
from mrm_hil.errors import ConfigError
from mrm_hil.control.hold import HoldController
from mrm_hil.log.schema import Field
from mrm_hil.control.paper import estimate_fields
from mrm_hil.model.nominal import nominal_drive, nominal_geometry

__all__ = ["make_controller", "HoldController", "nominal_geometry", "nominal_drive", "CONTROLLERS"]

CONTROLLERS = ("proposed", "drc", "dismc", "pd")
NAN = float("nan")


def _gains(profile: Profile, name: str, allowed: dict[str, float]) -> dict[str, float]:
    """The profile's [controllers.NAME] table over the defaults; unknown keys are an error."""
    given = profile.controllers.get(name, {})
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ConfigError(
            f"profile {profile.name}: controllers.{name}.{unknown[0]}: unknown gain (known: {', '.join(sorted(allowed))})"
        )
    return {**allowed, **given}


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
    sweeps); None holds the pose it was reset at.
    """

    name = "pd"

    def __init__(self, profile: Profile, stiffness_nm_per_rad: float, damping_nm_s_per_rad: float, trajectory=None):
        self.n = profile.n_joints
        self._hold = HoldController(profile, profile.arm.start_pose_rad, stiffness_nm_per_rad, damping_nm_s_per_rad)
        self.trajectory = trajectory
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


#: run's pd (JointPdController): its two gains and their defaults, N*m/rad and N*m*s/rad
PD_GAIN_DEFAULTS = {"stiffness_nm_per_rad": 200.0, "damping_nm_s_per_rad": 10.0}


def pd_gains(profile: Profile) -> dict[str, float]:
    """run's pd gains: [controllers.pd] over PD_GAIN_DEFAULTS (unknown keys refused)."""
    return _gains(profile, "pd", PD_GAIN_DEFAULTS)


def make_controller(name: str, profile: Profile, calibration=None, *, emulated: bool | None = None):
    """emulated: whether the session drives the emulated arm (only then may a missing
    calibration table be made automatically, on the emulator)."""
    if name not in CONTROLLERS:
        raise ConfigError(f"controller {name!r}: choose one of {', '.join(CONTROLLERS)}")
    if name == "pd":
        g = pd_gains(profile)
        for key, value in g.items():
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"profile {profile.name}: controllers.pd.{key}: must be a finite number >= 0")
        return JointPdController(profile, g["stiffness_nm_per_rad"], g["damping_nm_s_per_rad"])
    from mrm_hil.control.paper import make_paper_controller

    return make_paper_controller(name, profile, calibration, emulated=emulated)
