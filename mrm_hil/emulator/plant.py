"""The emulated arm's physics (METHOD.md section 3): the truth the estimator is tested against.

State per joint i: link angle q and rate q_d, motor angle theta_m and rate theta_m_d (motor side,
relative to the module's housing), the Dahl hysteresis torque z_hyst; per joint also the brake
(commanded, actual, time of the last command change); plus time.

Link side (planar chain, kinematics as mrm_hil/model/kinematics.py):

    M(q) q_dd + C(q, q_d) q_d + g(q) + b_link q_d + S^T I_m w_r_dot = tau_f + J(q)^T f_h

Motor side of module i:

    I_m (theta_m_dd_i + sum_{j<i} q_dd_j) + f_m,i + f_brake,i + r_i tau_f,i = tau_m,i

Transmission: dtheta_i = theta_m_i/gamma - q_i + e_i(theta_m_i) (e: kinematic error, amplitude
kinematic_error_rad at twice the wave-generator angle), tau_f = tau_el(dtheta) + d_t * dtheta_dot
+ z_hyst with tau_el the exact inverse of the compliance law (mrm_hil/model/compliance.py) with
the TRUE drive parameters, and r_i = d dtheta_i / d theta_m_i = 1/gamma + e_i'(theta_m_i) the
motor-side lever of tau_f (1/gamma without kinematic error), so the drive does no work of its own.

DEVIATION from METHOD.md 3 (deliberate): METHOD.md writes the rotor coupling as
I_m*gamma*sum_{j<i} q_dd_j, on the motor side only. The rotor of module i sits in a housing on
link i-1, so its absolute angle is theta_m_i + sum_{j<i} q_j and its absolute rate is
w_r,i = theta_m_d_i + (S q_d)_i, S the strictly lower-triangular matrix of ones: the coupling has
no factor gamma. The rotor's kinetic energy 0.5 I_m w_r^2 then also puts the reaction S^T I_m w_r_dot
on the link side (Lagrange's equations); leaving it out, or keeping gamma, makes the model gain or
lose energy. This module implements the Lagrangian form. Block elimination: the motor equation
gives I_m w_r_dot,i = R_i (its net torque) directly, so substituting it into the link equation
leaves one n x n solve with M for q_dd, then theta_m_dd_i = R_i/I_m - (S q_dd)_i.

Friction, motor side (Stribeck, eq. 19), in the link-referred velocity v = theta_m_d/gamma:
f_m = b v + (f_c + f_s exp(-f_tau v^2)) sgn(v). DEVIATION (treatment of sgn, which METHOD.md leaves
open: "smooth or stick-slip"): a stick-slip (Karnopp-type) model, not tanh(v/v_eps). With
v_eps = 1e-4 rad/s the tanh's slope is (f_c+f_s)/(v_eps gamma) = 2.8 N·m·s/rad on a 2.5e-5 kg·m^2
rotor, an eigenvalue of -1.1e5 1/s: explicit RK4 at 0.2 ms (stable to h*|lambda| < 2.8) would be
unstable by a factor 8 and chatter. Instead, at the start of each sub-step the mode of each rotor
is decided and held for the four RK4 stages:
- slipping (|v| > stiction_velocity_rad_s, or the friction needed to stick exceeds its capacity):
  f_m with sgn(v) fixed to the direction of motion (or of the net torque, starting from rest);
- stuck (|v| <= stiction_velocity_rad_s and the friction torque needed to keep the rotor still,
  computed from the coupled equations, is within f_c + f_s): the rotor's rate relaxes to 0 with
  time constant stick_relax_s (theta_m_dd = -theta_m_d/stick_relax_s, a non-stiff constraint);
- a slipping rotor whose rate crosses zero within a sub-step is set to rest at its end, so the next
  sub-step decides between sticking and slipping the other way (no sign chatter).
The brake (on the motor shaft) adds its holding torque to the friction capacity while engaged: it
holds the rotor (stuck mode) unless the holding torque needed exceeds brake_holding_torque_nm,
then slips with friction equal to the holding torque. Commands take effect after
brake_engage_delay_s / brake_release_delay_s; a command reverted before then is dropped.

Kinematic error (optional, default 0): e_i = A sin(2 theta_m + phase). It forces the drive at
twice the rotor speed, so it excites the drive resonance when 2*theta_m_d crosses it (rotor at
~170-330 rad/s for 55-105 Hz): with 1 arcmin and the default 1 N·m·s/rad damping a free fall
through that speed rang the 2-joint arm's drive to ~300 N·m, as a real lightly damped drive would.

Hysteresis: Dahl torque state dz/dt = sigma dtheta_dot (1 - (z/H) sgn(dtheta_dot)), here sgn is
tanh(dtheta_dot / 1e-6 rad/s). Its rate constant is sigma |dtheta_dot| / H, stiff when the drive
twists fast: a braked rotor under a link swinging at 0.7 rad/s gives h*lambda ~ 46 at 0.2 ms, and
RK4 blew up to NaN within a millisecond. So z is not an RK4 state: each sub-step integrates the
other states with z held, then moves z exactly along the sub-step's torsion change (the ODE is
linear in z for a constant twist rate: z(h) = z0 e^-b + a (1 - e^-b)/b), which stays in [-H, H].

Beyond drive_torque_cap_nm (default 250 N·m, ~6x rated) the compliance law continues linearly
with its stiffness at the cap. The law itself is bounded in torsion (its torque goes to infinity
at a finite twist); the continuation only keeps the emulator finite and stable (stiffness below
~1e6 N·m/rad, for RK4 at 0.2 ms) after a gross fault, never in normal operation.

Integrator: classical RK4 on fixed sub-steps (default 0.2 ms, 5 per 1 ms control period). The
drive modes of the default 2-joint arm are ~55 Hz and 110-210 Hz depending on the pose (210 Hz
with the arm hanging straight), omega*h <= 0.26. RK4 is 4th order and, on an oscillator, loses
(omega h)^6/72 of the mode's energy per step: an equivalent damping ratio of ~1e-5 for the
stiffest mode, 3 orders of magnitude below the structural damping's (~0.03), and its period
error is smaller still. tests/test_physics.py measures it: the energy drift (friction, damping,
hysteresis off) of the 2-joint vertical arm over 10 s (0.15 % of the peak kinetic + spring
energy, 0.01 % at 0.1 ms: the h^4-h^5 convergence of truncation error), a large-amplitude
pendulum period and the drive-mode frequency (errors ~1e-5 of the closed forms).

Everything in the hot path is numba-compiled (@njit(cache=True)) and allocation-free: the Plant
class preallocates every array once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.emulator.human import HUMAN_PARAM_COUNT, HumanParams, human_force, intention
from mrm_hil.emulator.plant_kernels import (
    _NA, _NG, _NJ, _NO, _NW, _advance, _dynamics_terms, _energy_parts, _fill_time_terms, _rhs,
)
from mrm_hil.emulator.plant_kernels import (
    _A_BACT, _A_BCMD, _A_BTCHG, _A_SWARM, _B, _BLINK, _BRAKE, _CF, _CW, _DCAP, _DT, _ENG_DELAY, _FC, _FS, _FTAU,
    _GAMMA, _GX, _GY, _HUMAN_ON, _HYST, _IM, _KCAP, _KEA, _KEP, _KF0, _KW0, _L, _M, _MT, _O_DTH, _O_FREQ,
    _O_TAUEL, _O_TAUF, _REL_DELAY, _SCAP, _SIGMA, _SUB, _TCAP, _TSTICK, _UCAP, _VBAND,
)

__all__ = ["PlantParams", "Plant", "default_plant_params", "DEFAULT_DRIVE"]

DEFAULT_DRIVE = DriveParams(
    gear_ratio=100.0, k_f0_nm_per_rad=1.9e4, c_f_per_nm=0.027, k_w0_nm_per_rad=20.0, c_w_per_nm=4.0
)


def _per_joint(value, n: int, name: str) -> tuple:
    """Broadcast a scalar to n joints, or check a sequence has n entries; floats out."""
    if isinstance(value, (int, float)):
        return (float(value),) * n
    out = tuple(float(v) for v in value)
    if len(out) != n:
        raise ValueError(f"PlantParams.{name} needs {n} entries (one per joint), got {len(out)}")
    return out


_SCALAR_FIELDS = frozenset(
    ("brake_engage_delay_s", "brake_release_delay_s", "stiction_velocity_rad_s", "stick_relax_s", "substep_s")
)


@dataclass(frozen=True)
class PlantParams:
    """TRUE parameters of the emulated arm (they differ from the runtime's nominal ones).

    Per-joint fields take one value per joint or a scalar (broadcast). Torques of friction and
    brake are motor side (N·m), friction velocities link-referred (v = theta_m_d/gamma);
    link_viscous, structural damping, hysteresis are link side.
    """

    geometry: ArmGeometry
    drive: tuple = ()  # DriveParams per joint; empty -> DEFAULT_DRIVE for every joint
    motor_inertia_kgm2: tuple | float = 2.5e-5
    friction_b_nms_per_rad: tuple | float = 0.01
    friction_fc_nm: tuple | float = 0.02
    friction_fs_nm: tuple | float = 0.008
    friction_ftau_s2_per_rad2: tuple | float = 400.0
    link_viscous_nms_per_rad: tuple | float = 0.0
    structural_damping_nms_per_rad: tuple | float = 1.0
    hysteresis_nm: tuple | float = 0.3
    hysteresis_slope_nm_per_rad: tuple | float = 9.5e3  # Dahl sigma, ~ k_f0 / 2
    kinematic_error_rad: tuple | float = 0.0
    kinematic_error_phase_rad: tuple | float = 0.0
    brake_holding_torque_nm: tuple | float = 0.4  # motor side: 40 N·m link side at gamma 100
    brake_engage_delay_s: float = 0.015
    brake_release_delay_s: float = 0.010
    stiction_velocity_rad_s: float = 1e-4  # link-referred stick band of the motor friction
    stick_relax_s: float = 1e-3
    drive_torque_cap_nm: tuple | float = 250.0
    substep_s: float = 2e-4

    def __post_init__(self) -> None:
        n = self.geometry.n
        drive = tuple(self.drive) if self.drive else (DEFAULT_DRIVE,) * n
        if len(drive) != n or not all(isinstance(d, DriveParams) for d in drive):
            raise ValueError(f"PlantParams.drive needs {n} DriveParams (one per joint)")
        object.__setattr__(self, "drive", drive)
        for f in fields(self):
            if f.name in ("geometry", "drive"):
                continue
            if f.name in _SCALAR_FIELDS:
                object.__setattr__(self, f.name, float(getattr(self, f.name)))
            else:
                object.__setattr__(self, f.name, _per_joint(getattr(self, f.name), n, f.name))
        if not 0.0 < self.substep_s <= 1e-3:
            raise ValueError("substep_s must lie in (0, 1 ms]")
        if self.stick_relax_s < 2.0 * self.substep_s:
            raise ValueError("stick_relax_s must be at least two sub-steps (RK4 stability)")
        if any(v <= 0.0 for v in self.motor_inertia_kgm2):
            raise ValueError("motor inertia must be positive")
        for name in ("friction_b_nms_per_rad", "friction_fc_nm", "friction_fs_nm", "friction_ftau_s2_per_rad2",
                     "link_viscous_nms_per_rad", "structural_damping_nms_per_rad", "hysteresis_nm",
                     "hysteresis_slope_nm_per_rad", "brake_holding_torque_nm", "kinematic_error_rad"):
            if any(v < 0.0 for v in getattr(self, name)):
                raise ValueError(f"PlantParams.{name} must be non-negative")
        if any(v <= 0.0 for v in self.drive_torque_cap_nm):
            raise ValueError("drive_torque_cap_nm must be positive")

    @property
    def n(self) -> int:
        return self.geometry.n


def default_plant_params(n_joints: int = 2, vertical: bool = True, **overrides) -> PlantParams:
    """METHOD.md section 8 values: links 0.30/0.30 m, 2.0/1.5 kg (third link 0.15 m, 0.8 kg),
    CSF-20-100 class drive, Stribeck friction, 1 N·m·s/rad structural damping, 0.3 N·m Dahl
    hysteresis; vertical plane (gravity -y) unless vertical=False. overrides: PlantParams fields."""
    lengths = (0.30, 0.30, 0.15)[:n_joints]
    masses = (2.0, 1.5, 0.8)[:n_joints]
    geom = ArmGeometry(
        link_length_m=lengths,
        link_mass_kg=masses,
        tip_mass_kg=(0.0,) * n_joints,
        gravity_mps2=(0.0, -kinematics.STANDARD_GRAVITY_MPS2) if vertical else (0.0, 0.0),
    )
    return PlantParams(geometry=geom, **overrides)

# ---------------------------------------------------------------------------------------------
# Python-facing class


def _pack(params: PlantParams, human: HumanParams | None):
    n = params.n
    geom = params.geometry
    jp = np.zeros((n, _NJ), dtype=np.float64)
    for i in range(n):
        d = params.drive[i]
        jp[i, _GAMMA] = d.gear_ratio
        jp[i, _KF0] = d.k_f0_nm_per_rad
        jp[i, _CF] = d.c_f_per_nm
        jp[i, _KW0] = d.k_w0_nm_per_rad
        jp[i, _CW] = d.c_w_per_nm
        jp[i, _IM] = params.motor_inertia_kgm2[i]
        jp[i, _B] = params.friction_b_nms_per_rad[i]
        jp[i, _FC] = params.friction_fc_nm[i]
        jp[i, _FS] = params.friction_fs_nm[i]
        jp[i, _FTAU] = params.friction_ftau_s2_per_rad2[i]
        jp[i, _BLINK] = params.link_viscous_nms_per_rad[i]
        jp[i, _DT] = params.structural_damping_nms_per_rad[i]
        jp[i, _HYST] = params.hysteresis_nm[i]
        jp[i, _SIGMA] = params.hysteresis_slope_nm_per_rad[i]
        jp[i, _KEA] = params.kinematic_error_rad[i]
        jp[i, _KEP] = params.kinematic_error_phase_rad[i]
        jp[i, _BRAKE] = params.brake_holding_torque_nm[i]
        jp[i, _L] = geom.link_length_m[i]
        jp[i, _M] = geom.link_mass_kg[i]
        jp[i, _MT] = geom.tip_mass_kg[i]
        cap = params.drive_torque_cap_nm[i]
        jp[i, _TCAP] = cap
        jp[i, _SCAP] = math.atan(d.c_f_per_nm * cap)
        jp[i, _DCAP] = compliance.torsion_from_torque(d, cap)
        jp[i, _KCAP] = 1.0 / compliance.torsion_torque_derivative(d, cap)
        jp[i, _UCAP] = cap * jp[i, _DCAP] - compliance.complementary_energy_j(d, cap)
    gp = np.zeros(_NG, dtype=np.float64)
    gp[_GX], gp[_GY] = geom.gravity_mps2
    gp[_SUB] = params.substep_s
    gp[_VBAND] = params.stiction_velocity_rad_s
    gp[_TSTICK] = params.stick_relax_s
    gp[_ENG_DELAY] = params.brake_engage_delay_s
    gp[_REL_DELAY] = params.brake_release_delay_s
    gp[_HUMAN_ON] = 1.0 if human is not None else 0.0
    hp = human.as_array() if human is not None else np.zeros(HUMAN_PARAM_COUNT, dtype=np.float64)
    return jp, gp, hp


class Plant:
    """The emulated arm, integrated in sub-steps by advance().

    Plant(params, q0_rad, human=None, braked=False) starts at rest in static equilibrium at q0:
    every drive is twisted to carry the gravity torque (plus the human's force at t = 0, zero
    when the human starts at the hand), i.e. torsion = compliance(tau_f), with the hysteresis
    state at 0. The motor torque that holds this pose is holding_torque_nm; with braked=True the
    brakes start engaged instead (and hold it with zero motor torque).
    """

    def __init__(self, params: PlantParams, q0_rad, human: HumanParams | None = None, braked: bool = False):
        n = params.n
        if len(q0_rad) != n:
            raise ValueError(f"q0_rad needs {n} entries")
        self.params = params
        self.human = human
        self.n = n
        self._jp, self._gp, self._hp = _pack(params, human)
        self._x = np.zeros(5 * n, dtype=np.float64)
        self._t = np.zeros(1, dtype=np.float64)
        self._aux = np.zeros((n, _NA), dtype=np.float64)
        self._out = np.zeros((n, _NO), dtype=np.float64)
        self._fh = np.zeros(2, dtype=np.float64)
        self._mm = np.zeros((n, n), dtype=np.float64)
        self._am = np.zeros((n, n), dtype=np.float64)
        self._bv = np.zeros(n, dtype=np.float64)
        self._wk = np.zeros((_NW, n), dtype=np.float64)
        self._stages = np.zeros((6, 5 * n), dtype=np.float64)
        self._htab = np.zeros((3, 4), dtype=np.float64)
        self._tau_m = np.zeros(n, dtype=np.float64)
        self._brake = np.zeros(n, dtype=np.float64)
        geom = params.geometry
        q0 = tuple(float(v) for v in q0_rad)
        self._z_hd_start = kinematics.forward_kinematics(geom, q0)
        tau_g = kinematics.gravity_torque(geom, q0)
        tau_h = (0.0,) * n
        if human is not None:
            z0 = self._z_hd_start
            f0 = human_force(0.0, (z0[0], z0[1]), (0.0, 0.0), self._hp)
            jac = kinematics.jacobian(geom, q0)
            tau_h = tuple(jac[0][j] * f0[0] + jac[1][j] * f0[1] for j in range(n))
        for i in range(n):
            d = params.drive[i]
            tau_f = tau_g[i] - tau_h[i]
            problem = static_torque_problem(params, i, tau_f)
            if problem:
                raise ValueError(f"joint {i}: {problem}")
            dth = compliance.torsion_from_torque(d, tau_f)
            # theta_m/gamma - q + e(theta_m) = dth: a contraction (|de/dtheta_m| * gamma << 1).
            th = d.gear_ratio * (q0[i] + dth)
            kea = params.kinematic_error_rad[i]
            for _ in range(50):
                th_new = d.gear_ratio * (q0[i] + dth - kea * math.sin(2.0 * th + params.kinematic_error_phase_rad[i]))
                if abs(th_new - th) < 1e-13 * max(1.0, abs(th)):
                    th = th_new
                    break
                th = th_new
            self._x[i] = q0[i]
            self._x[2 * n + i] = th
            self._aux[i, _A_SWARM] = math.atan(d.c_f_per_nm * abs(tau_f))
            if braked:
                self._aux[i, _A_BCMD] = 1.0
                self._aux[i, _A_BACT] = 1.0
        self._aux[:, _A_BTCHG] = -1e9
        self._brake[:] = self._aux[:, _A_BCMD]
        # Outputs and friction modes at t = 0 (a zero-length advance would integrate; evaluate instead).
        self._evaluate()

    # -------------------------------------------------------------- stepping
    def advance(self, duration_s: float, motor_torque_nm, brake_engage) -> None:
        """Integrate duration_s (> 0) with constant motor torques (motor side, N·m) and brake
        commands (True = engage); sub-steps of at most params.substep_s."""
        if not duration_s > 0.0:
            raise ValueError("duration_s must be positive")
        tau = self._tau_m
        brk = self._brake
        for i in range(self.n):
            tau[i] = motor_torque_nm[i]
            brk[i] = 1.0 if brake_engage[i] else 0.0
        self.advance_buffered(duration_s)

    def input_buffers(self) -> tuple[np.ndarray, np.ndarray]:
        """(motor torques N*m, brake commands 1.0/0.0): the arrays advance_buffered integrates
        with, for a caller that fills them in place (the compiled module step)."""
        return self._tau_m, self._brake

    def state_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The live state x (q, q_d, theta_m, theta_m_d, z_hyst: n each) and aux (per joint: the
        brake's actual state in column _A_BACT, ...), for the compiled module cycle; read-only by
        contract."""
        return self._x, self._aux

    def force_array(self) -> np.ndarray:
        """The live hand force (fx, fy) N that f_h_n reads, for the compiled force sensor;
        read-only by contract."""
        return self._fh

    def advance_buffered(self, duration_s: float) -> None:
        """advance() with the torques and brake commands already in input_buffers()."""
        _advance(float(duration_s), self._tau_m, self._brake, self._x, self._t, self._jp, self._gp, self._hp,
                 self._aux, self._out, self._fh, self._mm, self._am, self._bv, self._wk, self._stages, self._htab)
        self._snapshot()

    def warm_up(self) -> None:
        """Load (or compile) the integrator now, on copies of the state: its first call costs
        ~10 ms from numba's cache (seconds without one), which a real-time session must not
        spend inside its loop."""
        arrays = [a.copy() for a in (self._tau_m, self._brake, self._x, self._t, self._jp, self._gp, self._hp,
                                     self._aux, self._out, self._fh, self._mm, self._am, self._bv, self._wk,
                                     self._stages, self._htab)]
        _advance(1e-6, *arrays)

    def start_human(self, t_origin_s: float, z0=None) -> None:
        """Restart the human's trajectory at plant time t_origin_s, from hand position z0 = (x, y)
        (default: where it started): before that time the intention rests at z0."""
        if self.human is None:
            return
        changes = {"t_origin_s": float(t_origin_s)}
        if z0 is not None:
            changes.update(z0_x_m=float(z0[0]), z0_y_m=float(z0[1]))
        self.human = replace(self.human, **changes)
        self._hp = self.human.as_array()
        self._evaluate()
        self._snapshot()

    def _evaluate(self) -> None:
        """Re-evaluate outputs and friction modes at the current state (no time step)."""
        _fill_time_terms(self.t_s, self._gp, self._hp, self._htab[0])
        _rhs(self._x, self._stages[0], self._tau_m, self._jp, self._gp, self._htab[0], self._aux,
             self._out, self._fh, self._mm, self._am, self._bv, self._wk, True)
        self._snapshot()

    def _snapshot(self) -> None:
        # The emulated modules read the state several times a period; converting numpy slices
        # on every read cost ~15 us a lock-step cycle. The state only changes here.
        n = self.n
        x = self._x.tolist()
        out = self._out.tolist()
        self._q, self._qd = tuple(x[:n]), tuple(x[n : 2 * n])
        self._th, self._thd, self._hyst = tuple(x[2 * n : 3 * n]), tuple(x[3 * n : 4 * n]), tuple(x[4 * n :])
        self._tau_f = tuple(row[_O_TAUF] for row in out)
        self._brake_act = tuple(v > 0.5 for v in self._aux[:, _A_BACT].tolist())
        self._f_h = (float(self._fh[0]), float(self._fh[1]))

    # -------------------------------------------------------------- read-only state
    @property
    def t_s(self) -> float:
        return float(self._t[0])

    @property
    def q_rad(self) -> tuple:
        return self._q

    @property
    def qd_rad_s(self) -> tuple:
        return self._qd

    @property
    def theta_m_rad(self) -> tuple:
        return self._th

    @property
    def theta_m_d_rad_s(self) -> tuple:
        return self._thd

    @property
    def hysteresis_nm(self) -> tuple:
        """Dahl hysteresis torque state per joint, N·m (link side)."""
        return self._hyst

    @property
    def tau_f_nm(self) -> tuple:
        """True torque the drive delivers to the link: tau_el + d_t dtheta_dot + z_hyst, N·m."""
        return self._tau_f

    @property
    def tau_el_nm(self) -> tuple:
        """Elastic part of tau_f (the compliance law's torque at the current torsion), N·m."""
        return tuple(self._out[:, _O_TAUEL].tolist())

    @property
    def torsion_rad(self) -> tuple:
        """Elastic torsion theta_m/gamma - q + kinematic error, rad (link side)."""
        return tuple(self._out[:, _O_DTH].tolist())

    @property
    def friction_nm(self) -> tuple:
        """Motor-side friction + brake torque acting on each rotor at the last evaluation, N·m."""
        return tuple(self._out[:, _O_FREQ].tolist())

    @property
    def f_h_n(self) -> tuple:
        """Force (fx, fy) the human applies at the hand, N (zeros without a human)."""
        return self._f_h

    @property
    def z(self) -> tuple:
        """Hand pose in task space: (x, y) m, or (x, y, phi) for 3 joints."""
        return kinematics.forward_kinematics(self.params.geometry, self.q_rad)

    @property
    def z_d(self) -> tuple:
        """Hand velocity in task space (J q_d)."""
        jac = kinematics.jacobian(self.params.geometry, self.q_rad)
        qd = self.qd_rad_s
        return tuple(sum(row[k] * qd[k] for k in range(self.n)) for row in jac)

    @property
    def z_hd(self) -> tuple:
        """Hidden intention in task space; phi (3 joints) stays at its start. Without a human:
        the start pose."""
        if self.human is None:
            return self._z_hd_start
        xd, yd = intention(self.t_s, self._hp)
        if self.n == 3:
            return (xd, yd, self._z_hd_start[2])
        return (xd, yd)

    @property
    def brake_engaged(self) -> tuple:
        """Actual brake state per joint (after the engage/release delays)."""
        return self._brake_act

    @property
    def holding_torque_nm(self) -> tuple:
        """Motor torque (motor side) that balances the current drive torque at rest: r * tau_f."""
        out = []
        for i in range(self.n):
            ratio = 1.0 / self._jp[i, _GAMMA]
            if self._jp[i, _KEA] != 0.0:
                ratio += 2.0 * self._jp[i, _KEA] * math.cos(2.0 * self._x[2 * self.n + i] + self._jp[i, _KEP])
            out.append(float(ratio * self._out[i, _O_TAUF]))
        return tuple(out)

    def energy_parts_j(self) -> tuple:
        """(kinetic energy of links and rotors, gravity potential, drive spring potential), J.

        The spring potential is the integral of tau_el d dtheta (closed form via the law's
        complementary energy). The hysteresis state is not an energy store and is not included.
        """
        parts = np.zeros(3)
        _energy_parts(self._x, self._jp, self._gp, self._mm, self._wk, parts)
        return (float(parts[0]), float(parts[1]), float(parts[2]))

    def energy_j(self) -> float:
        """Total mechanical energy: kinetic (links and rotors) + gravity + drive spring, J."""
        kin, pot, spring = self.energy_parts_j()
        return kin + pot + spring

    def plant_state_vector(self) -> np.ndarray:
        """Copy of the integrated state [q, q_d, theta_m, theta_m_d, z_hyst] (5n floats)."""
        return self._x.copy()

    def dynamics_terms(self) -> tuple:
        """(M, C q_d, g) of the compiled model at the current state, numpy arrays (for tests)."""
        cqd = np.zeros(self.n)
        g = np.zeros(self.n)
        _dynamics_terms(self._x, self._jp, self._gp, self._mm, self._wk, cqd, g)
        return self._mm.copy(), cqd, g

    def set_state(self, q_rad=None, qd_rad_s=None, theta_m_rad=None, theta_m_d_rad_s=None) -> None:
        """Overwrite parts of the state (tests and fault injection); outputs are re-evaluated."""
        n = self.n
        for offset, values in ((0, q_rad), (n, qd_rad_s), (2 * n, theta_m_rad), (3 * n, theta_m_d_rad_s)):
            if values is not None:
                self._x[offset : offset + n] = np.asarray(values, dtype=np.float64)
        self._evaluate()


# ---------------------------------------------------------------------------------------------
# Validation: can the plant start, and do its sub-steps stay bounded (config.Profile asks)


def static_torque_problem(params: PlantParams, i: int, tau_f_nm: float) -> str | None:
    """Why joint i's drive cannot carry tau_f_nm at rest (beyond the torque cap the law is only a
    fault's linear continuation, see the module doc), or None."""
    cap = params.drive_torque_cap_nm[i]
    if abs(tau_f_nm) < cap:
        return None
    return f"static torque {tau_f_nm:.1f} N·m exceeds the drive's torque cap ({cap:g} N·m)"


def rk4_amplification(z):
    """|R(z)| of classical RK4, R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24: a linear mode lambda stays
    bounded over sub-steps of h exactly when |R(h lambda)| <= 1 (1 on the boundary: a rigid-body
    mode, lambda = 0)."""
    z = np.asarray(z)
    return np.abs(1.0 + z * (1.0 + z / 2.0 * (1.0 + z / 3.0 * (1.0 + z / 4.0))))


#: |R(h lambda)| up to which a mode counts as bounded: rigid-body modes sit on 1 exactly, their
#: computed eigenvalues ~1e-12 off zero
_RK4_BOUNDED = 1.0 + 1e-9


@dataclass(frozen=True)
class IntegrationCheck:
    """The least stable linear mode found (see integration_check)."""

    amplification: float  # |R(h lambda)| per sub-step; > 1: grows without bound
    joint: int  # the joint whose drive twists most in that mode
    frequency_hz: float  # |lambda| / 2 pi
    h_lambda: float  # |h lambda|
    q_rad: tuple  # the pose
    drive_torque_nm: tuple  # drive torque of each joint (its stiffness there)

    @property
    def bounded(self) -> bool:
        return self.amplification <= _RK4_BOUNDED


def integration_check(params: PlantParams, poses, drive_torques_nm, human_n_per_m: float = 0.0,
                      human_ns_per_m: float = 0.0) -> IntegrationCheck:
    """The plant linearized about rest at each pose, with each drive at its stiffness at each row of
    drive_torques_nm (one torque per joint), and the RK4 amplification of its modes at the
    sub-step params.substep_s; the worst case.

    Linear model in (q, theta_m): the kinetic energy of the links and rotors (rotor i turns at
    theta_m_d_i + (S q_d)_i, as _rhs), the drive springs k_i (torsion theta_m_i/gamma_i - q_i) with
    the structural damping, link viscous friction, the rotors' viscous friction b_i/gamma_i and the
    human's limb impedance at the hand (J^T G_H J, J^T C_H J). Left out as they cannot make a
    sub-step diverge: gravity (slow, and where it destabilizes the arm really falls), Coulomb and
    Stribeck friction (mode held per sub-step, stick relaxation checked by PlantParams), the
    hysteresis (moved exactly, not by RK4), the kinematic error (a forcing).
    """
    n = params.n
    geom = params.geometry
    h = params.substep_s
    im = np.asarray(params.motor_inertia_kgm2, dtype=float)
    s = np.tril(np.ones((n, n)), -1)
    gammas = np.array([d.gear_ratio for d in params.drive])
    torsion = np.zeros((n, 2 * n))  # d(torsion_i)/d(q, theta_m)
    torsion[np.arange(n), np.arange(n)] = -1.0
    torsion[np.arange(n), n + np.arange(n)] = 1.0 / gammas
    damping = np.diag(np.concatenate([np.asarray(params.link_viscous_nms_per_rad, float),
                                      np.asarray(params.friction_b_nms_per_rad, float) / gammas]))
    damping += torsion.T @ np.diag(np.asarray(params.structural_damping_nms_per_rad, float)) @ torsion
    rows = [np.asarray(r, dtype=float) for r in drive_torques_nm]
    stiffness_rows = [np.array([1.0 / compliance.torsion_torque_derivative(params.drive[i], min(abs(t[i]), cap))
                                for i, cap in enumerate(params.drive_torque_cap_nm)]) for t in rows]
    systems, cases = [], []
    with np.errstate(all="ignore"):
        for q in poses:
            q = tuple(float(v) for v in q)
            m = np.array(kinematics.mass_matrix(geom, q))
            jac = np.array(kinematics.jacobian(geom, q))[:2]
            mass = np.block([[m + s.T @ np.diag(im) @ s, s.T @ np.diag(im)], [np.diag(im) @ s, np.diag(im)]])
            human_k = np.zeros((2 * n, 2 * n))
            human_c = np.zeros((2 * n, 2 * n))
            human_k[:n, :n] = human_n_per_m * jac.T @ jac
            human_c[:n, :n] = human_ns_per_m * jac.T @ jac
            try:
                inverse = np.linalg.inv(mass)
            except np.linalg.LinAlgError:
                inverse = np.full_like(mass, np.inf)
            for t, k in zip(rows, stiffness_rows):
                stiff = torsion.T @ np.diag(k) @ torsion + human_k
                a = np.zeros((4 * n, 4 * n))
                a[: 2 * n, 2 * n:] = np.eye(2 * n)
                a[2 * n:, : 2 * n] = -inverse @ stiff
                a[2 * n:, 2 * n:] = -inverse @ (damping + human_c)
                systems.append(a)
                cases.append((q, tuple(float(v) for v in t), k))
        stack = np.array(systems)
        finite = np.isfinite(stack).all(axis=(1, 2))
        stack[~finite] = 0.0
        lam, vec = np.linalg.eig(stack)
        gain = rk4_amplification(h * lam)
        gain[~finite] = np.inf
    worst = np.unravel_index(int(np.argmax(np.where(np.isfinite(gain), gain, np.inf))), gain.shape)
    c, mode = int(worst[0]), int(worst[1])
    q, t, k = cases[c]
    v = vec[c][: 2 * n, mode]
    twist = np.abs(torsion @ v) * np.sqrt(k)  # the drive that stores most of the mode's energy
    joint = int(np.argmax(twist)) if finite[c] else 0
    return IntegrationCheck(float(gain[worst]), joint, float(abs(lam[worst]) / (2 * math.pi)),
                            float(abs(h * lam[worst])), q, t)
