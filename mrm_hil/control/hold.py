"""The safety layer's own hold law: keep the arm where it is, against gravity.

Used while enabling (the brake lets go under a torque that already carries the arm), during the
controlled stop (ramp to rest before the brakes engage), and for a safe hold. It depends on
nothing but the nominal model so that it works whatever controller the session runs:

    tau_link = g(q_m) + K_p (q_hold - q_m) - K_d * v_m,    q_m = theta_m / gamma, v_m = theta_m_d / gamma

Position and velocity come from the motor encoder, link-referred: collocated with the motor
torque (link-side velocity feedback through the drive spring is what destabilizes the paper's
loop, METHOD.md 9.1), and still valid when the link encoder is the thing that failed (a stuck
link encoder would otherwise make the hold law let the arm sink). q_m differs from q by the
drive's torsion (~1e-4 rad), which a hold does not care about.
"""

from __future__ import annotations

from mrm_hil.config import Profile
from mrm_hil.model import kinematics
from mrm_hil.model.nominal import nominal_geometry

HOLD_STIFFNESS_NM_PER_RAD = 200.0  # ~20 rad/s with ~0.5 kg·m² (rotor reflected + link)
HOLD_DAMPING_NM_S_PER_RAD = 10.0  # damping ratio ~0.5 at that stiffness


class HoldOutput:
    __slots__ = ("torque_nm",)

    def __init__(self, torque_nm: tuple[float, ...]):
        self.torque_nm = torque_nm


class HoldController:
    name = "hold"

    def __init__(self, profile: Profile, q_hold_rad, stiffness=HOLD_STIFFNESS_NM_PER_RAD, damping=HOLD_DAMPING_NM_S_PER_RAD):
        self.geometry = nominal_geometry(profile)
        self.gammas = tuple(j.gear_ratio for j in profile.joints)
        self.q_hold = tuple(float(v) for v in q_hold_rad)
        self.kp = stiffness
        self.kd = damping

    def reset(self, inp) -> None:
        pass

    def update(self, inp) -> HoldOutput:
        gammas = self.gammas
        q_m = [theta / gamma for theta, gamma in zip(inp.theta_m_rad, gammas)]
        g = kinematics.gravity_torque(self.geometry, q_m)
        kp, kd = self.kp, self.kd
        # per joint: (g + K_p (q_hold - q_m) - K_d v_motor) / gamma, v_motor = theta_m_d / gamma
        return HoldOutput(tuple([
            (g_i + kp * (hold - q) - kd * (theta_d / gamma)) / gamma
            for g_i, hold, q, theta_d, gamma in zip(g, self.q_hold, q_m, inp.theta_m_d_rad_s, gammas)
        ]))
