"""The method's comparison controllers (METHOD.md 6), fed by the six-axis force sensor: decentralized
robust control (DRC, raw sign robust terms) and the integral sliding-mode controller with a
super-twisting term (DISMC). The interface they share with the proposed one is controllers.py's."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from mrm_hil.model.compliance import DriveParams
from mrm_hil.control.torque_table import TorqueDatabase
from mrm_hil.control.intention import IntentionParams
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.control.stability import LinearJointLaw
from mrm_hil.control.controllers import (
    ControlInput, ControlOutput, ESTIMATOR_ITERATIONS, MotorParams, VelocitySource, _InteractionBase,
    _axis_names, _common_terms, _friction_direction, _sgn,
)


@dataclass(frozen=True)
class DRCGains:
    """Gains of :class:`DRC` (decentralized robust control, METHOD.md 6, reconstructed)."""

    kp_per_s: float = 15.0
    k_lin_nm_s_per_rad: float = 0.3  # linear -K*s term (the robust terms alone cannot hold gravity)
    eps_v_rad_per_s: float = 0.03  # boundary layer of the friction model's sgn(v) (u1)
    friction_reference_weight: float = 0.0  # as ProposedGains
    rho_viscous_nm_s_per_rad: float = 0.003
    rho_coulomb_nm: float = 0.006
    rho_stribeck_nm: float = 0.0024
    rho_coupling_nm: float = 0.002
    static_feedforward: bool = True  # + tau_db(q)/gamma (gravity) in u1; False: the robust terms carry it
    velocity_source: VelocitySource = VelocitySource.MOTOR

    def __post_init__(self) -> None:
        if not (self.kp_per_s > 0.0 and self.eps_v_rad_per_s > 0.0):
            raise ValueError("DRCGains: kp_per_s and eps_v_rad_per_s must be positive")


class _SensorBaseline(_InteractionBase):
    """What DRC and DISMC share: their construction (gains of their own kind, the sensor's f_ext
    and the intention estimator; logged terms: the common ones and extra_terms)."""

    extra_terms: tuple[str, ...] = ()

    def __init__(
        self,
        geometry: ArmGeometry,
        drives: Sequence[DriveParams],
        motors: Sequence[MotorParams],
        gains: DRCGains | DISMCGains | None = None,  # None: the class's gains_type() defaults
        intention: IntentionParams = IntentionParams(),
        database: TorqueDatabase | None = None,
        dt_s: float = 1e-3,
    ):
        super().__init__(geometry, drives, motors, intention, database, dt_s, ESTIMATOR_ITERATIONS)
        self.gains = gains if gains is not None else self.gains_type()
        m = self.task_dim
        self.term_names = _common_terms() + self.extra_terms
        self.scalar_names = _axis_names("f_ext", m) + _axis_names("z", m) + _axis_names("z_hd_hat", m) + ("f_norm",)
        self._resync_integrals()

    def _sliding_terms(self, i, inp: ControlInput, qh, qhd, tdb, kp, inv_ev, motor_vel):
        """Joint i's velocity v (theta_m_d / gamma), tracking errors e and e_d, sliding variable
        s = e_d + kp e (without an integral term), friction direction, Stribeck factor and the
        feed-forward u1 (friction compensation and the static torque): what both laws begin with."""
        mo = self.motors[i]
        g = self.gammas[i]
        v = inp.theta_m_d_rad_s[i] / g
        vs = v if motor_vel else inp.qd_rad_s[i]
        e = inp.q_rad[i] - qh[i]
        ed = vs - qhd[i]
        s = ed + kp * e
        sv = _friction_direction(v, qhd[i], inv_ev, self.gains.friction_reference_weight)
        ex = math.exp(-mo.stribeck_s2_per_rad2 * v * v)
        u1 = mo.viscous_nm_s_per_rad * v + (mo.coulomb_nm + mo.stribeck_nm * ex) * sv + tdb[i] / g
        return v, e, ed, s, sv, ex, u1

    def _sliding_linear_law(self, joint: int, gravity_stiffness_nm_per_rad: float, ki_per_s2: float,
                            excluded: str) -> LinearJointLaw:
        """The linear part of both laws for joint i (stability analysis): -K s with
        s = e_d + kp e + ki int(e) (ki 0: DRC), u3's inertial terms and the friction
        compensation's viscous term; what is not linear (named by excluded) is left out."""
        gn = self.gains
        mo = self.motors[joint]
        g = self.gammas[joint]
        img = mo.motor_inertia_kg_m2 * g
        k = gn.k_lin_nm_s_per_rad
        kp, ki = gn.kp_per_s, ki_per_s2
        motor = gn.velocity_source is VelocitySource.MOTOR
        vel_fb = -k - img * kp
        return LinearJointLaw(
            torsion_gain=0.0,
            position_gain=(gravity_stiffness_nm_per_rad / g if gn.static_feedforward else 0.0) - k * kp - img * ki,
            motor_velocity_gain=mo.viscous_nm_s_per_rad + (vel_fb if motor else 0.0),
            link_velocity_gain=0.0 if motor else vel_fb,
            integral_gain=-k * ki if ki else 0.0,
            ref_position_gain=k * kp + img * ki,
            ref_velocity_gain=k + img * kp,
            ref_accel_gain=img,
            label=f"{self.name} joint {joint} ({excluded})",
        )


class DRC(_SensorBaseline):
    """Decentralized robust control (the paper's ref. [43], form reconstructed in METHOD.md 6).

    f_ext from the six-axis sensor (``f_sensor_n``) feeds the same intention estimator; the arm
    tracks q_hat only (no force term)::

        s  = e_q_d + kp e_q                  (e_q_d from the motor encoder by default)
        u1 = b v + (f_c + f_s exp(-f_tau v^2)) sat(v/eps_v) [+ tau_db/gamma]   (no tau_f_hat)
        u2 = -K s - (rho_b|v| + rho_c + rho_s exp(-f_tau v^2) + rho_z) sgn(s)   (raw sign: chatters)
        u3 = I_m gamma (q_hat_dd - kp e_q_d)

    tau_f_hat is still computed (eq. 13) and reported, for the comparison of METHOD.md 7.
    """

    name = "drc"
    gains_type = DRCGains

    def reset(self, inp: ControlInput) -> None:
        self._reset_common(inp)

    def update(self, inp: ControlInput) -> ControlOutput:
        gn = self.gains
        n = self.n
        tau, fs, jac, z, ref, tdb = self._sensor_front_end(inp, gn.static_feedforward)
        qh, qhd, qhdd = ref.q_hat, ref.q_hat_d, ref.q_hat_dd
        kp = gn.kp_per_s
        inv_ev = 1.0 / gn.eps_v_rad_per_s
        motor_vel = gn.velocity_source is VelocitySource.MOTOR
        u_raw = []
        rows = []  # per joint: (e_q, e_q_d, s, u1, u2, u3)
        for i in range(n):
            v, e, ed, s, sv, ex, u1 = self._sliding_terms(i, inp, qh, qhd, tdb, kp, inv_ev, motor_vel)
            rho = gn.rho_viscous_nm_s_per_rad * abs(v) + gn.rho_coulomb_nm + gn.rho_stribeck_nm * ex + gn.rho_coupling_nm
            u2 = -gn.k_lin_nm_s_per_rad * s - rho * _sgn(s)
            u3 = self._img[i] * (qhdd[i] - kp * ed)
            u_raw.append(u1 + u2 + u3)
            rows.append((e, ed, s, u1, u2, u3))
        u, sat = self._clamp(u_raw)
        self._sat_prev = sat
        t_eq, t_eqd, t_s, t_u1, t_u2, t_u3 = zip(*rows)
        fn = math.sqrt(fs[0] * fs[0] + fs[1] * fs[1])
        terms = (tau, qh, qhd, qhdd, tuple(t_eq), tuple(t_eqd), tuple(t_s), tuple(t_u1), tuple(t_u2), tuple(t_u3))
        scalars = tuple(fs) + tuple(z) + ref.z_hd_hat + (fn,)
        return ControlOutput(u, terms, scalars, sat, fn)

    def linear_law(self, joint, stiffness_estimate_nm_per_rad, gravity_stiffness_nm_per_rad=0.0,
                   link_inertia_kgm2=0.0, adaptive_at_bound=True) -> LinearJointLaw:
        return self._sliding_linear_law(joint, gravity_stiffness_nm_per_rad, 0.0, "raw-sign terms excluded")


@dataclass(frozen=True)
class DISMCGains:
    """Gains of :class:`DISMC` (integral sliding mode + super-twisting, METHOD.md 6)."""

    kp_per_s: float = 15.0
    ki_per_s2: float = 56.0  # ~kp^2/4: critically damped sliding dynamics
    k_lin_nm_s_per_rad: float = 0.25
    k1_nm_per_sqrt_rad_per_s: float = 0.02  # -k1 |s|^0.5 sgn(s)
    k2_nm_per_s: float = 0.5  # v_dot = -k2 sgn(s)
    v_max_nm: float = 0.05  # bound of the super-twisting integral state
    int_e_q_max_rad_s: float = 0.2
    eps_v_rad_per_s: float = 0.03
    friction_reference_weight: float = 0.0  # as ProposedGains
    static_feedforward: bool = True
    velocity_source: VelocitySource = VelocitySource.MOTOR

    def __post_init__(self) -> None:
        if not (self.kp_per_s > 0.0 and self.eps_v_rad_per_s > 0.0):
            raise ValueError("DISMCGains: kp_per_s and eps_v_rad_per_s must be positive")


class DISMC(_SensorBaseline):
    """Decentralized integral sliding mode control (the paper's ref. [44], reconstructed)::

        s   = e_q_d + kp e_q + ki int(e_q)
        u1  = b v + (f_c + f_s exp(-f_tau v^2)) sat(v/eps_v) [+ tau_db/gamma]
        u2  = -K s - k1 |s|^0.5 sgn(s) + w,   w_dot = -k2 sgn(s),  |w| <= w_max   (super-twisting)
        u3  = I_m gamma (q_hat_dd - kp e_q_d - ki e_q)

    f_ext from the six-axis sensor, same intention estimator, no force term. int(e_q) and w are
    frozen while the torque saturates.
    """

    name = "dismc"
    gains_type = DISMCGains
    extra_terms = ("int_e_q", "w_st")

    def reset(self, inp: ControlInput) -> None:
        self._reset_common(inp)
        self._resync_integrals()

    def _resync_integrals(self) -> None:
        self._int_e = [0.0] * self.n
        self._w = [0.0] * self.n
        self._held = None  # the last cycle's (saturated, e_q, sgn s): see ProposedController._catch_up

    def _catch_up(self, gap_s: float) -> None:
        """int(e_q) and the super-twisting state over the unseen part of a longer step, with the
        last cycle's integrands held (ProposedController._catch_up says why)."""
        gn = self.gains
        im, wm = gn.int_e_q_max_rad_s, gn.v_max_nm
        for i, (sat, e, sg) in enumerate(self._held):
            if sat:
                continue
            ie = self._int_e[i] + e * gap_s
            self._int_e[i] = im if ie > im else (-im if ie < -im else ie)
            w = self._w[i] - gn.k2_nm_per_s * sg * gap_s
            self._w[i] = wm if w > wm else (-wm if w < -wm else w)

    def update(self, inp: ControlInput) -> ControlOutput:
        gn = self.gains
        n = self.n
        dt = inp.dt_s
        tau, fs, jac, z, ref, tdb = self._sensor_front_end(inp, gn.static_feedforward)
        if dt > self.dt_s:
            # a longer step: the gap with the last integrands, then this cycle's over one period
            if self._held is not None:
                self._catch_up(dt - self.dt_s)
            dt = self.dt_s
        qh, qhd, qhdd = ref.q_hat, ref.q_hat_d, ref.q_hat_dd
        kp, ki = gn.kp_per_s, gn.ki_per_s2
        inv_ev = 1.0 / gn.eps_v_rad_per_s
        motor_vel = gn.velocity_source is VelocitySource.MOTOR
        u_out, sat, held = [], [], []
        rows = []  # per joint: (e_q, e_q_d, s, u1, u2, u3)
        for i in range(n):
            mo = self.motors[i]
            v, e, ed, s, sv, ex, u1 = self._sliding_terms(i, inp, qh, qhd, tdb, kp, inv_ev, motor_vel)
            s += ki * self._int_e[i]
            sg = _sgn(s)
            u2 = -gn.k_lin_nm_s_per_rad * s - gn.k1_nm_per_sqrt_rad_per_s * math.sqrt(abs(s)) * sg + self._w[i]
            u3 = self._img[i] * (qhdd[i] - kp * ed - ki * e)
            u = u1 + u2 + u3
            lim = mo.torque_limit_nm
            st = False
            if u > lim:
                u = lim
                st = True
            elif u < -lim:
                u = -lim
                st = True
            else:
                ie = self._int_e[i] + e * dt
                im = gn.int_e_q_max_rad_s
                self._int_e[i] = im if ie > im else (-im if ie < -im else ie)
                w = self._w[i] - gn.k2_nm_per_s * sg * dt
                wm = gn.v_max_nm
                self._w[i] = wm if w > wm else (-wm if w < -wm else w)
            u_out.append(u)
            sat.append(st)
            held.append((st, e, sg))
            rows.append((e, ed, s, u1, u2, u3))
        self._sat_prev = tuple(sat)
        self._held = held
        t_eq, t_eqd, t_s, t_u1, t_u2, t_u3 = zip(*rows)
        fn = math.sqrt(fs[0] * fs[0] + fs[1] * fs[1])
        terms = (tau, qh, qhd, qhdd, tuple(t_eq), tuple(t_eqd), tuple(t_s), tuple(t_u1), tuple(t_u2), tuple(t_u3),
                 tuple(self._int_e), tuple(self._w))
        scalars = tuple(fs) + tuple(z) + ref.z_hd_hat + (fn,)
        return ControlOutput(tuple(u_out), terms, scalars, self._sat_prev, fn)

    def linear_law(self, joint, stiffness_estimate_nm_per_rad, gravity_stiffness_nm_per_rad=0.0,
                   link_inertia_kgm2=0.0, adaptive_at_bound=True) -> LinearJointLaw:
        return self._sliding_linear_law(joint, gravity_stiffness_nm_per_rad, self.gains.ki_per_s2,
                                        "super-twisting excluded")
