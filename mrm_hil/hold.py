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
from mrm_hil.core import kinematics
from mrm_hil.model import nominal_geometry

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
        q_m = [inp.theta_m_rad[i] / gamma for i, gamma in enumerate(self.gammas)]
        g = kinematics.gravity_torque(self.geometry, q_m)
        out = []
        for i, gamma in enumerate(self.gammas):
            v_motor = inp.theta_m_d_rad_s[i] / gamma
            tau_link = g[i] + self.kp * (self.q_hold[i] - q_m[i]) - self.kd * v_motor
            out.append(tau_link / gamma)
        return HoldOutput(tuple(out))
