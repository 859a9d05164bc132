"""Joint controllers behind one small interface (pure: no I/O, no time reads, plain floats).

Interface
---------
The runtime builds a :class:`ControlInput` every cycle and calls ``update``; a controller returns a
:class:`ControlOutput`. ``reset`` (with the first input) starts it. A controller is deterministic:
the same sequence of inputs gives the same outputs bit for bit (replay depends on it); it never
reads a clock (time is ``period_index * dt_s``).

Per-joint values it reports are ``ControlOutput.terms``: one tuple per name in ``term_names``,
each holding the n joint values (``terms[k][i]`` is term k at joint i). Scalars (task-space
estimates, flags as 0.0/1.0) are ``ControlOutput.scalars`` in ``scalar_names`` order.
``torque_nm`` is the motor-side command after the controller's own clamp to the module's
torque limit (:class:`MotorParams`); ``saturated[i]`` says that joint i was clamped (every
integral of joint i is frozen in that cycle: conditional-integration anti-windup).
``interaction_force_n`` is |f_ext| in N (or None) for the safety supervisor.

Conventions (METHOD.md 1): torsion = theta_m/gamma - q; tau_f > 0 drives q positive; motor
torques are motor side; v = theta_m_d/gamma is the link-referred motor velocity.

Controllers
-----------
* :class:`ProposedController` - METHOD.md 5 with the section 9 fixes (see its docstring).
* :class:`~mrm_hil.control.baselines.DRC` - decentralized robust control (METHOD.md 6), raw sign
  robust terms; :class:`~mrm_hil.control.baselines.DISMC` - integral sliding surface +
  super-twisting (METHOD.md 6): baselines.py.
* :class:`~mrm_hil.control.joint_pd.JointPD` - joint PD + gravity feed-forward with a settable
  target/trajectory (calibration sweeps, homing, holds): joint_pd.py, trajectories.py.

Each controller's ``linear_law`` gives the linear part of its law per joint for
:mod:`mrm_hil.control.stability`.
"""

from __future__ import annotations

import abc
import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from mrm_hil.model import kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.control.estimator import InverseDynamics, TorqueEstimator, dls_transpose
from mrm_hil.control.torque_table import TorqueDatabase
from mrm_hil.control.intention import IntentionParams, IntentionReference
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.control.stability import LinearJointLaw

__all__ = [
    "VelocitySource",
    "MotorParams",
    "force_dead_zone",
    "ControlInput",
    "ControlOutput",
    "Controller",
    "ProposedGains",
    "ProposedController",
]


# =============================================================================== data


class VelocitySource(enum.Enum):
    """Which velocity the sliding variable uses."""

    MOTOR = "motor"  # theta_m_d/gamma from the motor encoder: collocated, stable (METHOD.md 9.1)
    LINK = "link"  # q_d from the link encoder: the paper's literal form, non-collocated (unstable)


@dataclass(frozen=True)
class MotorParams:
    """Nominal motor-side parameters of one module (profile: motor_inertia, friction, torque limit).

    Friction f_m = b*v + (f_c + f_s*exp(-f_tau*v^2))*sgn(v), v = theta_m_d/gamma (METHOD.md 3).
    """

    motor_inertia_kg_m2: float = 2.5e-5
    viscous_nm_s_per_rad: float = 0.01
    coulomb_nm: float = 0.02
    stribeck_nm: float = 0.008
    stribeck_s2_per_rad2: float = 400.0
    torque_limit_nm: float = 0.4

    def __post_init__(self) -> None:
        if not self.motor_inertia_kg_m2 > 0.0:
            raise ValueError("motor_inertia_kg_m2 must be positive")
        if not self.torque_limit_nm > 0.0:
            raise ValueError("torque_limit_nm must be positive")
        for name in ("viscous_nm_s_per_rad", "coulomb_nm", "stribeck_nm", "stribeck_s2_per_rad2"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"MotorParams.{name} must be >= 0")


class ControlInput(NamedTuple):
    """One cycle's measurements (plain floats/tuples, one entry per joint)."""

    period_index: int
    dt_s: float
    q_rad: tuple[float, ...]  # link angle, unwrapped
    qd_rad_s: tuple[float, ...]  # link velocity (FilteredDifferentiator, link cut-off)
    theta_m_rad: tuple[float, ...]  # motor angle, homed, motor side
    theta_m_d_rad_s: tuple[float, ...]  # motor velocity, motor side (FilteredDifferentiator, motor cut-off)
    torsion_rad: tuple[float, ...]  # theta_m/gamma - q
    f_sensor_n: tuple[float, ...] | None  # six-axis sensor, planar (fx, fy[, mz]) in the base frame; None: absent
    last_torque_cmd_nm: tuple[float, ...]  # motor side, what was sent last


class ControlOutput(NamedTuple):
    torque_nm: tuple[float, ...]
    terms: tuple[tuple[float, ...], ...]
    scalars: tuple[float, ...]
    saturated: tuple[bool, ...]
    interaction_force_n: float | None = None


#: eq. 13 fixed-point passes of the torque estimate that DRC and DISMC report (they do not use it
#: for control); the same as ProposedGains.estimator_iterations so that METHOD.md 7's torque
#: estimation error compares one estimator across the three controllers.
ESTIMATOR_ITERATIONS = 2


def _sat(x: float) -> float:
    return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)


def _friction_direction(v: float, v_ref: float, inv_ev: float, weight: float) -> float:
    """sat(v_f/eps_v), v_f = v + w (1 - min(1, |v|/eps_v)) v_ref: the direction of the Coulomb and
    Stribeck compensation. With w = 0 the measured velocity alone (a stuck rotor gets none);
    with w > 0 the reference velocity takes over near rest, so the compensation of the breakaway
    friction leads a reversal instead of waiting for the error to build (reference-velocity
    friction feed-forward, blended out as the rotor moves)."""
    if weight != 0.0:
        a = v * inv_ev
        a = a if a >= 0.0 else -a
        if a < 1.0:
            v = v + weight * (1.0 - a) * v_ref
    x = v * inv_ev
    return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)


def _sgn(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def force_dead_zone(f: tuple[float, ...], f_safe_n: float) -> tuple[tuple[float, ...], float]:
    """(f_d, |f|): f_d = f * min(1, F_safe/|f|) with |f| the norm of the force components (x, y);
    a moment component (3 joints) passes unchanged. Returns f itself (same object) inside the band.
    """
    f0 = f[0]
    f1 = f[1]
    fn = math.sqrt(f0 * f0 + f1 * f1)
    if fn > f_safe_n:
        sc = f_safe_n / fn
        return (f0 * sc, f1 * sc) + tuple(f[2:]), fn
    return f, fn


def _axis_names(prefix: str, dim: int) -> tuple[str, ...]:
    return tuple(f"{prefix}_{a}" for a in ("x", "y", "phi")[:dim])


class Controller(abc.ABC):
    """Interface every controller implements (see the module docstring)."""

    name: str = ""
    term_names: tuple[str, ...] = ()
    scalar_names: tuple[str, ...] = ()

    def __init__(self, geometry: ArmGeometry, drives: Sequence[DriveParams], motors: Sequence[MotorParams]):
        if len(drives) != geometry.n or len(motors) != geometry.n:
            raise ValueError("one DriveParams and one MotorParams per joint are needed")
        self.geometry = geometry
        self.n = geometry.n
        self.task_dim = geometry.task_dim
        self.drives = tuple(drives)
        self.motors = tuple(motors)
        self.gammas = tuple(p.gear_ratio for p in self.drives)
        self.limits_nm = tuple(m.torque_limit_nm for m in self.motors)

    @abc.abstractmethod
    def reset(self, inp: ControlInput) -> None:
        """Start from the state in inp (no motion assumed; integrals zero)."""

    @abc.abstractmethod
    def update(self, inp: ControlInput) -> ControlOutput:
        """One cycle."""

    @abc.abstractmethod
    def linear_law(
        self,
        joint: int,
        stiffness_estimate_nm_per_rad: float,
        gravity_stiffness_nm_per_rad: float = 0.0,
        link_inertia_kgm2: float = 0.0,
        adaptive_at_bound: bool = True,
    ) -> LinearJointLaw:
        """Linear part of the law for joint i (stability analysis)."""

    # helpers shared by the implementations ---------------------------------------------
    def _clamp(self, u: list[float]) -> tuple[tuple[float, ...], tuple[bool, ...]]:
        out = []
        sat = []
        for i, ui in enumerate(u):
            lim = self.limits_nm[i]
            if ui > lim:
                out.append(lim)
                sat.append(True)
            elif ui < -lim:
                out.append(-lim)
                sat.append(True)
            elif ui != ui:  # NaN passes through for the supervisor to catch
                out.append(ui)
                sat.append(False)
            else:
                out.append(ui)
                sat.append(False)
        return tuple(out), tuple(sat)


# =============================================================================== proposed


@dataclass(frozen=True)
class ProposedGains:
    """Gains of :class:`ProposedController`. s in rad/s (link side); torques motor side.

    Defaults: METHOD.md section 8 values for the 2-joint vertical arm, checked by
    :func:`mrm_hil.control.stability.stability_report` (nominal and +-10 % stiffness, 1 ms, one
    period of delay).
    """

    kp_per_s: float = 15.0  # s = e_q_d + kp e_q + k_tau int(e_tau)
    k_tau_rad_per_nm_s2: float = 0.1  # force dead-zone integral gain
    kappa: float = 0.5  # feed-forward weight of tau_f_hat vs the model torque (METHOD.md 9.1)
    k_lin_nm_s_per_rad: float = 0.25  # documented option: linear -K*s term (0 = the paper's law)
    eps_s_rad_per_s: float = 0.04  # boundary layer of the robust terms on s
    eps_v_rad_per_s: float = 0.03  # boundary layer of sgn(v) in the friction model/regressor
    friction_reference_weight: float = 0.0  # w of _friction_direction: reference velocity near rest
    rho_viscous_nm_s_per_rad: float = 0.003  # friction uncertainty bounds (~30 % of nominal)
    rho_coulomb_nm: float = 0.006
    rho_stribeck_nm: float = 0.0024
    k_adapt_viscous_nm_s2_per_rad3: float = 0.1  # theta_b_dot = -k * v * s
    k_adapt_coulomb_nm_per_rad: float = 0.2  # theta_c_dot = -k * sat(v/eps_v) * s
    k_adapt_stribeck_nm_per_rad: float = 0.1  # theta_s_dot = -k * exp(-f_tau v^2) sat(v/eps_v) * s
    rho_coupling_nm: float = 0.002  # robust bound on the residual coupling / estimation error
    k_adapt_coupling_nm_per_rad: float = 0.05  # rho_z_hat_dot = k*|s| - leak*rho_z_hat
    rho_coupling_adapt_max_nm: float = 0.004
    adapt_leak_per_s: float = 0.5
    coupling_feedforward_weight: float = 1.0  # I_m * w * sum_{j<i} q_hat_dd_j (rotor coupling)
    inertial_feedforward: bool = True  # (1-kappa) part uses tau_db + M q_hat_dd + C q_d, not tau_db alone
    f_safe_n: float = 7.5
    int_e_tau_max_nm_s: float = 20.0
    velocity_source: VelocitySource = VelocitySource.MOTOR
    estimator_iterations: int = 2
    model_inertia_in_f_ext: bool = True  # METHOD.md 9.4
    dls_damping_m: float = 0.02
    dls_manipulability_threshold_m2: float = 0.01

    def __post_init__(self) -> None:
        for name in ("kp_per_s", "eps_s_rad_per_s", "eps_v_rad_per_s", "f_safe_n"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ProposedGains.{name} must be positive")
        if not 0.0 <= self.kappa <= 1.0:
            raise ValueError("ProposedGains.kappa must lie in [0, 1]")
        if not isinstance(self.velocity_source, VelocitySource):
            raise ValueError("ProposedGains.velocity_source must be a VelocitySource")


def _common_terms() -> tuple[str, ...]:
    return ("tau_f_hat", "q_hat", "q_hat_d", "q_hat_dd", "e_q", "e_q_d", "s", "u1", "u2", "u3")


class _InteractionBase(Controller):
    """Shared machinery: eq. 13 estimate, static table, kinematics, intention reference."""

    def __init__(
        self,
        geometry: ArmGeometry,
        drives: Sequence[DriveParams],
        motors: Sequence[MotorParams],
        intention: IntentionParams,
        database: TorqueDatabase | None,
        dt_s: float,
        estimator_iterations: int,
    ):
        super().__init__(geometry, drives, motors)
        if geometry.n < 2:
            raise ValueError("the interaction controllers need 2 or 3 joints")
        if database is not None and database.n != self.n:
            raise ValueError("database and geometry disagree on the number of joints")
        self.database = database
        self.intention_params = intention
        self.dt_s = float(dt_s)
        self.torque_estimator = TorqueEstimator(drives, estimator_iterations)
        self.reference = IntentionReference(geometry, intention, self.dt_s)
        self._invdyn = InverseDynamics(geometry)
        self._im = tuple(m.motor_inertia_kg_m2 for m in self.motors)
        self._img = tuple(m.motor_inertia_kg_m2 * g for m, g in zip(self.motors, self.gammas))
        self._sat_prev = (False,) * self.n

    @property
    def calibration_bytes(self) -> bytes | None:
        return None if self.database is None else self.database.to_bytes()

    def set_alpha(self, alpha_m_per_n_s: float) -> None:
        """Intention adaptation gain; 0 freezes the intention."""
        self.reference.set_alpha(alpha_m_per_n_s)

    def _static(self, q, qd) -> tuple[float, ...]:
        db = self.database
        if db is not None:
            return db.lookup(q, qd)
        return kinematics.gravity_torque(self.geometry, q)

    def _reset_common(self, inp: ControlInput) -> None:
        alpha = self.reference.estimator.alpha  # keep a gain set by set_alpha across resets
        self.dt_s = float(inp.dt_s)
        self.reference.set_dt(self.dt_s)
        self.reference.reset(inp.q_rad)
        self.reference.set_alpha(alpha)
        self.torque_estimator.reset(inp.torsion_rad)
        self._sat_prev = (False,) * self.n

    def resync(self, inp: ControlInput) -> None:
        """After a loop blackout (skipped periods or lost feedback long enough for the arm to have
        moved away from the reference): continue from the measured state, bumpless. The intention
        and the reference restart at the measured pose and velocity and the tracking integrals
        at zero; what was identified (friction and coupling adaptation, offsets) is kept. Without
        it, the first cycle after a 60 ms stall saw a 0.14 rad tracking error and saturated."""
        alpha = self.reference.estimator.alpha
        self.reference.resync(inp.q_rad, inp.qd_rad_s)
        self.reference.set_alpha(alpha)
        self._sat_prev = (False,) * self.n
        self._resync_integrals()

    def _resync_integrals(self) -> None:
        """Zero the integrals of the tracking error (subclasses that have them)."""

    def _sensor_front_end(self, inp: ControlInput, static_feedforward: bool):
        """What both sensor-fed baselines compute first: the drive-torque estimate, the sensor's
        force, the hand's pose and the intention reference, and the static feed-forward."""
        n, q, qd = self.n, inp.q_rad, inp.qd_rad_s
        tau = self.torque_estimator.update(inp.torsion_rad)
        fs = self._sensor_force(inp)
        z, jac, zd = kinematics.pose_jacobian_velocity(self.geometry, q, qd)
        ref = self.reference.update(fs, z, zd, not any(self._sat_prev), inp.dt_s)
        tdb = self._static(q, qd) if static_feedforward else (0.0,) * n
        return tau, fs, jac, z, ref, tdb

    def _sensor_force(self, inp: ControlInput) -> tuple[float, ...]:
        f = inp.f_sensor_n
        m = self.task_dim
        if f is None:
            return (0.0,) * m
        if len(f) >= m:
            return tuple(f[:m])
        return tuple(f) + (0.0,) * (m - len(f))


class ProposedController(_InteractionBase):
    """The proposed torque-sensorless interaction controller (METHOD.md 5 + section 9).

    Per cycle, joint i (v = theta_m_d/gamma, the link-referred motor velocity)::

        tau_f_hat  eq. 13, tau_w = previous tau_f_hat/gamma            (estimator.TorqueEstimator)
        tau_ext    tau_db(q, q_d) - (tau_f_hat - M(q) q_hat_dd - C(q, q_d) q_d)   (q_hat_dd of the
                   previous cycle: the reference of this cycle depends on f_ext; one recursive
                   pass, estimator.InverseDynamics)
        f_ext      J^-T tau_ext (DLS), low-passed (8 Hz) -> f
        q_hat...   intention(f, z, z_dot) -> IK -> critically damped filter
        f_d        f * min(1, F_safe/|f|)   (norm of the force components; a moment passes)
        e_tau      [J^T (f_d - f)]_i        (zero inside the band: force dead zone)
        e_q        q - q_hat;  e_q_d = v - q_hat_d   (velocity from the MOTOR encoder, METHOD.md 9.1)
        s          e_q_d + kp e_q + k_tau int(e_tau)
        u1         b v + (f_c + f_s exp(-f_tau v^2)) sat(v/eps_v)
                   + kappa tau_f_hat/gamma + (1-kappa) tau_model/gamma
                   tau_model = tau_db (+ the same M q_hat_dd + C q_d with inertial_feedforward)
        u2         - K s                                           (documented linear option)
                   - (rho_b|v| + rho_c + rho_s exp(-f_tau v^2)) sat(s/eps_s)   (friction, robust)
                   + Y(v) . theta_hat,  theta_hat_dot = -k (.) Y(v) s,  |theta_hat_j| <= rho_j
                   - (rho_z + rho_z_hat) sat(s/eps_s),  rho_z_hat_dot = k_z|s| - leak rho_z_hat
                   + I_m w sum_{j<i} q_hat_dd_j                    (rotor coupling compensator;
                   w = coupling_feedforward_weight = 1: the rotor's coupling I_m sum_{j<i} q_dd_j
                   has no factor gamma in the Lagrangian form the emulator implements)
                   Y(v) = (v, sat(v/eps_v), exp(-f_tau v^2) sat(v/eps_v))
        u3         I_m gamma (q_hat_dd - kp e_q_d - k_tau e_tau)           (eq. 51 without
                   "- tau_ext": that compensated the double-counted eq. 17 term, and u1 already
                   carries tau_f_hat/gamma in the consistent model)
        u          u1 + u2 + u3, clamped to the torque limit

    The robust/adaptive part u2 is a reconstruction of eqs. 42-48 in this form (the paper's
    equations for them are only summarized in METHOD.md). All integrals (int e_tau, theta_hat,
    rho_z_hat, the intention weights) are frozen for a joint while its torque saturates (the
    intention is held, from the next cycle on, while any joint saturates).
    The velocity of s is theta_m_d/gamma by default (VelocitySource.LINK gives the paper's
    literal q_d, which the stability analysis shows unstable); the position error stays on q.
    Sign of the force term: e_tau = J^T(f_d - f) makes an excess push move the arm along the
    push (it yields), METHOD.md 5.
    """

    name = "proposed"

    def __init__(
        self,
        geometry: ArmGeometry,
        drives: Sequence[DriveParams],
        motors: Sequence[MotorParams],
        gains: ProposedGains = ProposedGains(),
        intention: IntentionParams = IntentionParams(),
        database: TorqueDatabase | None = None,
        dt_s: float = 1e-3,
    ):
        super().__init__(geometry, drives, motors, intention, database, dt_s, gains.estimator_iterations)
        self.gains = gains
        m = self.task_dim
        self.term_names = (
            "tau_f_hat", "tau_db", "tau_ext", "q_hat", "q_hat_d", "q_hat_dd", "e_q", "e_q_d",
            "e_tau", "int_e_tau", "s", "u1", "u2", "u3",
        )
        self.scalar_names = (
            _axis_names("f_ext", m) + _axis_names("f_d", m) + _axis_names("z", m) + _axis_names("z_hd_hat", m)
            + ("f_norm", "force_limited", "eq13_clamped")
        )
        self._precompute()
        self._reset_states()

    def _reset_states(self) -> None:
        n = self.n
        self._int_etau = [0.0] * n
        self._th_b = [0.0] * n
        self._th_c = [0.0] * n
        self._th_s = [0.0] * n
        self._rz = [0.0] * n
        self._qhdd = (0.0,) * n
        self._held = None  # the last cycle's integrands (see _catch_up); None: none since the reset

    def reset(self, inp: ControlInput) -> None:
        self._reset_common(inp)
        self._reset_states()

    def _resync_integrals(self) -> None:
        self._int_etau = [0.0] * self.n
        self._qhdd = (0.0,) * self.n
        self._held = None  # re-anchored: nothing from before the blackout is integrated over it

    @property
    def adaptive_state(self) -> dict[str, tuple[float, ...]]:
        return {
            "int_e_tau": tuple(self._int_etau),
            "theta_b": tuple(self._th_b),
            "theta_c": tuple(self._th_c),
            "theta_s": tuple(self._th_s),
            "rho_z_hat": tuple(self._rz),
        }

    def _precompute(self) -> None:
        """Constants of the per-cycle law (from the gains, motors and the period dt_s), so that
        update reads them with one tuple unpacking instead of some 25 attribute loads."""
        gn = self.gains
        self._pj = tuple(
            (
                1.0 / g,
                mo.viscous_nm_s_per_rad,
                mo.coulomb_nm,
                mo.stribeck_nm,
                mo.stribeck_s2_per_rad2,
                mo.torque_limit_nm,
                mo.motor_inertia_kg_m2 * gn.coupling_feedforward_weight,
                mo.motor_inertia_kg_m2 * g,
            )
            for g, mo in zip(self.gammas, self.motors)
        )
        self._law = (
            gn.kp_per_s,
            gn.k_tau_rad_per_nm_s2,
            gn.kappa,
            1.0 - gn.kappa,
            gn.k_lin_nm_s_per_rad,
            1.0 / gn.eps_s_rad_per_s,
            1.0 / gn.eps_v_rad_per_s,
            gn.velocity_source is VelocitySource.MOTOR,
            gn.friction_reference_weight,
            gn.inertial_feedforward,
            gn.rho_viscous_nm_s_per_rad,
            gn.rho_coulomb_nm,
            gn.rho_stribeck_nm,
            gn.rho_coupling_nm,
            gn.rho_coupling_adapt_max_nm,
            gn.int_e_tau_max_nm_s,
        )
        self._set_rates(self.dt_s)

    def _catch_up(self, gap_s: float) -> None:
        """The integrals over the part of a longer step that no sample covered (skipped periods,
        lost feedback), with the last cycle's integrands held, as its command was; a joint that
        was saturated then stays frozen (conditional integration). The new samples then count for
        one period (update), like the intention reference's (IntentionReference.update): the
        tracking error of the first samples after a blackout is the largest of all, and
        integrating it over the whole gap gave it the gap's weight."""
        gn = self.gains
        rho_b, rho_c, rho_s = gn.rho_viscous_nm_s_per_rad, gn.rho_coulomb_nm, gn.rho_stribeck_nm
        rmax, imax = gn.rho_coupling_adapt_max_nm, gn.int_e_tau_max_nm_s
        ka_b = gn.k_adapt_viscous_nm_s2_per_rad3 * gap_s
        ka_c = gn.k_adapt_coulomb_nm_per_rad * gap_s
        ka_s = gn.k_adapt_stribeck_nm_per_rad * gap_s
        ka_z = gn.k_adapt_coupling_nm_per_rad * gap_s
        leak = gn.adapt_leak_per_s * gap_s
        int_e, th_b, th_c, th_s, rz = self._int_etau, self._th_b, self._th_c, self._th_s, self._rz
        # the same laws as update's conditional integration, over gap_s
        for i, (sat, etau, v, s, sv, ex) in enumerate(zip(*self._held)):
            if sat:
                continue
            x = int_e[i] + etau * gap_s
            int_e[i] = imax if x > imax else (-imax if x < -imax else x)
            x = th_b[i] - ka_b * v * s
            th_b[i] = rho_b if x > rho_b else (-rho_b if x < -rho_b else x)
            x = th_c[i] - ka_c * sv * s
            th_c[i] = rho_c if x > rho_c else (-rho_c if x < -rho_c else x)
            x = th_s[i] - ka_s * ex * sv * s
            th_s[i] = rho_s if x > rho_s else (-rho_s if x < -rho_s else x)
            x = rz[i] + ka_z * (s if s >= 0.0 else -s) - leak * rz[i]
            rz[i] = rmax if x > rmax else (0.0 if x < 0.0 else x)

    def _set_rates(self, dt_s: float) -> None:
        """Adaptation rates times the period (update recomputes them if inp.dt_s differs)."""
        gn = self.gains
        self._rates_dt_s = dt_s
        self._rates = (
            gn.k_adapt_viscous_nm_s2_per_rad3 * dt_s,
            gn.k_adapt_coulomb_nm_per_rad * dt_s,
            gn.k_adapt_stribeck_nm_per_rad * dt_s,
            gn.k_adapt_coupling_nm_per_rad * dt_s,
            gn.adapt_leak_per_s * dt_s,
        )

    def update(self, inp: ControlInput) -> ControlOutput:
        gn = self.gains
        geom = self.geometry
        dt = inp.dt_s
        q = inp.q_rad
        qd = inp.qd_rad_s
        tmd = inp.theta_m_d_rad_s

        # --- estimation (METHOD.md 4.1-4.4)
        tau = self.torque_estimator.update(inp.torsion_rad)
        db = self.database
        tdb = db.lookup(q, qd) if db is not None else kinematics.gravity_torque(geom, q)
        # model torque M(q) q_hat_dd + C(q, q_d) q_d with the previous cycle's q_hat_dd (the
        # reference of this cycle depends on f_ext); the same term feeds the feed-forward
        model = self._invdyn(q, qd, self._qhdd)
        if gn.model_inertia_in_f_ext:
            text = tuple([a - b + c for a, b, c in zip(tdb, tau, model)])
        else:
            text = tuple([a - b for a, b in zip(tdb, tau)])
        z, jac, zd = kinematics.pose_jacobian_velocity(geom, q, qd)
        f_raw = dls_transpose(jac, text, gn.dls_damping_m, gn.dls_manipulability_threshold_m2)

        # --- intention -> reference (frozen while a torque saturates)
        ref = self.reference.update(f_raw, z, zd, not (True in self._sat_prev), dt)
        f, z_hd_hat, _, qh, qhd, qhdd = ref

        # --- force dead zone with norm saturation
        fd, fnorm = force_dead_zone(f, gn.f_safe_n)
        if fd is not f:
            limited = 1.0
            d0 = fd[0] - f[0]
            d1 = fd[1] - f[1]
            etau = tuple([a * d0 + b * d1 for a, b in zip(jac[0], jac[1])])
        else:
            limited = 0.0
            etau = (0.0,) * self.n

        # --- per joint law
        (kp, ktau, kap, kap1, klin, inv_es, inv_ev, motor_vel, fr_w, inertial_ff,
         rho_b, rho_c, rho_s, rho_z, rmax, imax) = self._law
        if dt > self.dt_s:
            # a longer step: the gap with the last integrands, then this cycle's over one period
            if self._held is not None:
                self._catch_up(dt - self.dt_s)
            dt = self.dt_s
        if dt != self._rates_dt_s:
            self._set_rates(dt)
        ka_b, ka_c, ka_s, ka_z, leak = self._rates
        exp = math.exp
        int_e = self._int_etau
        th_b = self._th_b
        th_c = self._th_c
        th_s = self._th_s
        rz = self._rz
        rows = []  # per joint: (u, e_q, e_q_d, s, u1, u2, u3, saturated)
        coupling = 0.0
        for i, (inv_g, b_v, f_c, f_s, f_tau, lim, im_c, img) in enumerate(self._pj):
            v = tmd[i] * inv_g
            e = q[i] - qh[i]
            ed = (v if motor_vel else qd[i]) - qhd[i]
            s = ed + kp * e + ktau * int_e[i]
            sv = _friction_direction(v, qhd[i], inv_ev, fr_w)
            ex = exp(-f_tau * v * v)
            tmod = tdb[i] + model[i] if inertial_ff else tdb[i]
            u1 = b_v * v + (f_c + f_s * ex) * sv + (kap * tau[i] + kap1 * tmod) * inv_g
            ss = s * inv_es
            if ss > 1.0:
                ss = 1.0
            elif ss < -1.0:
                ss = -1.0
            av = v if v >= 0.0 else -v
            u2 = (
                -klin * s
                - (rho_b * av + rho_c + rho_s * ex + rho_z + rz[i]) * ss
                + th_b[i] * v + (th_c[i] + th_s[i] * ex) * sv
                + im_c * coupling
            )
            coupling += qhdd[i]
            u3 = img * (qhdd[i] - kp * ed - ktau * etau[i])
            u = u1 + u2 + u3
            if u > lim:
                u = lim
                sat = True
            elif u < -lim:
                u = -lim
                sat = True
            else:
                sat = False
                # conditional integration (anti-windup): integrals move only while not saturated
                x = int_e[i] + etau[i] * dt
                int_e[i] = imax if x > imax else (-imax if x < -imax else x)
                vs_ = v * s
                x = th_b[i] - ka_b * vs_
                th_b[i] = rho_b if x > rho_b else (-rho_b if x < -rho_b else x)
                svs = sv * s
                x = th_c[i] - ka_c * svs
                th_c[i] = rho_c if x > rho_c else (-rho_c if x < -rho_c else x)
                x = th_s[i] - ka_s * ex * svs
                th_s[i] = rho_s if x > rho_s else (-rho_s if x < -rho_s else x)
                x = rz[i] + ka_z * (s if s >= 0.0 else -s) - leak * rz[i]
                rz[i] = rmax if x > rmax else (0.0 if x < 0.0 else x)
            rows.append((u, e, ed, s, u1, u2, u3, sat, v, sv, ex))
        # one tuple per quantity, joints in order
        u_t, e_t, ed_t, s_t, u1_t, u2_t, u3_t, sat, v_t, sv_t, ex_t = zip(*rows)
        self._sat_prev = sat
        self._held = (sat, etau, v_t, s_t, sv_t, ex_t)
        self._qhdd = qhdd
        terms = (tau, tdb, text, qh, qhd, qhdd, e_t, ed_t, etau, tuple(int_e), s_t, u1_t, u2_t, u3_t)
        scalars = f + fd + z + z_hd_hat + (fnorm, limited, float(sum(self.torque_estimator.clamped)))
        return ControlOutput(u_t, terms, scalars, sat, fnorm)

    def linear_law(
        self,
        joint: int,
        stiffness_estimate_nm_per_rad: float,
        gravity_stiffness_nm_per_rad: float = 0.0,
        link_inertia_kgm2: float = 0.0,
        adaptive_at_bound: bool = True,
    ) -> LinearJointLaw:
        gn = self.gains
        mo = self.motors[joint]
        g = self.gammas[joint]
        img = mo.motor_inertia_kg_m2 * g
        rz = gn.rho_coupling_nm + (gn.rho_coupling_adapt_max_nm if adaptive_at_bound else 0.0)
        big_g = gn.k_lin_nm_s_per_rad + (gn.rho_coulomb_nm + gn.rho_stribeck_nm + rz) / gn.eps_s_rad_per_s
        kp = gn.kp_per_s
        b_comp = mo.viscous_nm_s_per_rad + (gn.rho_viscous_nm_s_per_rad if adaptive_at_bound else 0.0)
        vel_fb = -big_g - img * kp
        motor = gn.velocity_source is VelocitySource.MOTOR
        kap = gn.kappa
        return LinearJointLaw(
            torsion_gain=kap * stiffness_estimate_nm_per_rad / g,
            position_gain=(1.0 - kap) * gravity_stiffness_nm_per_rad / g - big_g * kp,
            motor_velocity_gain=b_comp + (vel_fb if motor else 0.0),
            link_velocity_gain=0.0 if motor else vel_fb,
            ref_position_gain=big_g * kp,
            ref_velocity_gain=big_g + img * kp,
            ref_accel_gain=img + ((1.0 - kap) * link_inertia_kgm2 / g if gn.inertial_feedforward else 0.0),
            label=f"proposed joint {joint} ({gn.velocity_source.value} velocity, kappa {kap:g})",
        )


# =============================================================================== DRC


# =============================================================================== DISMC


# =============================================================================== trajectories


# =============================================================================== PD


