"""A third-party controller as a plugin writes one (tests/test_registry.py): found by its
MODULE:ATTR path, `--controller _plugin_controller:HoldStill`, with tests/ on the path.

HoldStill holds the joints where the running phase found them: a joint-space PD on the motor
encoder (link-referred), with gravity feed-forward from the nominal model, motor-side command
tau_i = (g_i(q_hold) + K (q_hold_i - q_m_i) - D v_m_i) / gamma_i. Its gains model is `Gains`.
"""

from __future__ import annotations

from dataclasses import dataclass

from mrm_hil.control.registry import Estimation, estimate_fields
from mrm_hil.model import kinematics
from mrm_hil.model.nominal import nominal_geometry

NAN = float("nan")


class _Output:
    __slots__ = ("torque_nm", "interaction_force_n")

    def __init__(self, torque_nm):
        self.torque_nm = torque_nm
        self.interaction_force_n = None


class HoldStill:
    """hold the joints where the running phase found them (a test's plugin)"""

    @dataclass(frozen=True)
    class Gains:
        stiffness_nm_per_rad: float = 300.0
        damping_nm_s_per_rad: float = 12.0

    estimation = Estimation()

    def __init__(self, profile, gains: "HoldStill.Gains"):
        self.gains = gains
        self.n = profile.n_joints
        self.gammas = tuple(j.gear_ratio for j in profile.joints)
        self.geometry = nominal_geometry(profile)
        self.q_hold = tuple(profile.arm.start_pose_rad)
        self._g = kinematics.gravity_torque(self.geometry, self.q_hold)

    def reset(self, inp) -> None:
        self.q_hold = tuple(theta / g for theta, g in zip(inp.theta_m_rad, self.gammas))
        self._g = kinematics.gravity_torque(self.geometry, self.q_hold)

    def update(self, inp) -> _Output:
        k, d = self.gains.stiffness_nm_per_rad, self.gains.damping_nm_s_per_rad
        return _Output(tuple(
            (g_i + k * (hold - theta / gamma) - d * theta_d / gamma) / gamma
            for g_i, hold, theta, theta_d, gamma in zip(self._g, self.q_hold, inp.theta_m_rad, inp.theta_m_d_rad_s,
                                                         self.gammas)
        ))

    def log_fields(self):
        return estimate_fields(self.n)

    def log_values(self, out) -> tuple:
        c = 3 if self.n == 3 else 2
        return (list(self.q_hold), [NAN] * self.n, [NAN] * c, [NAN] * c)


NOT_A_CONTROLLER = 42


class Exploding(HoldStill):
    """a plugin whose constructor fails"""

    def __init__(self, profile, gains):
        raise RuntimeError("the plugin's own bug")
