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
from numba import njit

from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.emulator.human import HUMAN_PARAM_COUNT, HumanParams, human_force, intention, limb_force, time_terms

__all__ = ["PlantParams", "Plant", "default_plant_params", "DEFAULT_DRIVE"]

DEFAULT_DRIVE = DriveParams(
    gear_ratio=100.0, k_f0_nm_per_rad=1.9e4, c_f_per_nm=0.027, k_w0_nm_per_rad=20.0, c_w_per_nm=4.0
)

# Per-joint parameter columns of the packed array jp[i, :].
_GAMMA, _KF0, _CF, _KW0, _CW, _IM, _B, _FC, _FS, _FTAU, _BLINK, _DT, _HYST, _SIGMA = range(14)
_KEA, _KEP, _BRAKE, _L, _M, _MT, _TCAP, _SCAP, _DCAP, _KCAP, _UCAP = range(14, 25)
_NJ = 25
# Global parameters gp[:].
_GX, _GY, _SUB, _VBAND, _TSTICK, _ENG_DELAY, _REL_DELAY, _HUMAN_ON = range(8)
_NG = 8
# Columns of the per-joint auxiliary state aux[i, :].
_A_SWARM, _A_BCMD, _A_BTCHG, _A_BACT, _A_MODE, _A_SIGN = range(6)
_NA = 6
# Columns of the per-joint outputs out[i, :] (written by every right-hand-side evaluation).
_O_TAUF, _O_TAUEL, _O_DTH, _O_FREQ = range(4)
_NO = 4
# Rows of the per-joint workspace wk[:, i] used inside the right-hand side.
_W_CQD, _W_G, _W_B, _W_P, _W_R, _W_QDD, _W_JX, _W_JY, _W_PX, _W_PY, _W_JAX, _W_JAY, _W_WABS, _W_RATIO, _W_F = range(15)
_NW = 15

_MODE_SLIP = 0.0
_MODE_STUCK = 1.0
_HYST_SIGN_EPS_RAD_S = 1e-6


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
# Compiled core


@njit(cache=True)
def _tau_el(dth, jp, i, s_warm):
    """Elastic torque (N·m) for torsion dth of joint i: exact inverse of the compliance law.

    Newton on s = arctan(c_f tau) (the law is nearly linear in s), warm-started from s_warm,
    bracketed and falling back to bisection; linear continuation beyond the torque cap.
    Returns (tau, s) with s >= 0 the solved |s| for the next warm start.
    """
    gamma = jp[i, _GAMMA]
    cf = jp[i, _CF]
    ck = cf * jp[i, _KF0]
    w_max = 1.0 / (gamma * jp[i, _CW] * jp[i, _KW0])
    target = abs(dth)
    sgn = 1.0 if dth >= 0.0 else -1.0
    if target >= jp[i, _DCAP]:
        return sgn * (jp[i, _TCAP] + jp[i, _KCAP] * (target - jp[i, _DCAP])), jp[i, _SCAP]
    if target == 0.0:
        return 0.0, 0.0
    lo = ck * (target - w_max)
    if lo < 0.0:
        lo = 0.0
    hi = ck * target
    if hi > jp[i, _SCAP]:
        hi = jp[i, _SCAP]
    s = s_warm
    if not (lo <= s <= hi):
        s = 0.5 * (lo + hi)
    inv_cf_gamma = 1.0 / (cf * gamma)
    wave_gain = 1.0 / (gamma * gamma * jp[i, _KW0] * cf)
    cw = jp[i, _CW]
    tan_s = math.tan(s)
    for _ in range(60):
        e = math.exp(-cw * tan_s * inv_cf_gamma)
        g = s / ck + (1.0 - e) * w_max - target
        if g > 0.0:
            hi = s
        else:
            lo = s
        sec2 = 1.0 + tan_s * tan_s
        step = g / (1.0 / ck + e * sec2 * wave_gain)
        s_new = s - step
        if abs(step) < 1e-9 and lo <= s_new <= hi:
            # Converged: the next step would be O(step^2) ~ 1e-18. Update tan to first order
            # (exact to O(step^2)) instead of paying for another tan().
            return sgn * (tan_s - sec2 * step) / cf, s_new
        if not (lo < s_new < hi):
            s_new = 0.5 * (lo + hi)
        s = s_new
        tan_s = math.tan(s)
        if hi - lo <= 1e-15 * hi:
            break
    return sgn * tan_s / cf, s


@njit(cache=True)
def _spring_energy(dth, jp, i):
    """Potential energy of joint i's drive at torsion dth (J): integral of tau_el d dtheta."""
    tau, _s = _tau_el(dth, jp, i, 0.0)
    t = abs(tau)
    x = abs(dth)
    extra = 0.0
    if x >= jp[i, _DCAP]:
        # linear continuation: energy at the cap plus the trapezoid beyond it
        extra = jp[i, _TCAP] * (x - jp[i, _DCAP]) + 0.5 * jp[i, _KCAP] * (x - jp[i, _DCAP]) ** 2
        return jp[i, _UCAP] + extra
    return t * x - _complementary(t, jp, i)


@njit(cache=True)
def _complementary(t, jp, i):
    """Integral of dtheta(tau) d tau from 0 to t >= 0 (closed form, as compliance.complementary_energy_j)."""
    c = jp[i, _CF]
    gamma = jp[i, _GAMMA]
    flex = (t * math.atan(c * t) - math.log1p((c * t) ** 2) / (2.0 * c)) / (c * jp[i, _KF0])
    a = jp[i, _CW] / gamma
    wave = (t + math.expm1(-a * t) / a) / (gamma * jp[i, _CW] * jp[i, _KW0])
    return flex + wave


@njit(cache=True)
def _link_terms(n, x, jp, gp, mm, wk):
    """Rigid-body terms at state x: mm <- M(q); wk rows <- C q_d, g(q), tip Jacobian, joint positions.

    Same model as model/kinematics.py (rods at l/2 with m l^2/12, tip point masses), written
    allocation-free for the compiled sub-step. Returns the tip position and velocity.
    """
    gx = gp[_GX]
    gy = gp[_GY]
    a = 0.0
    w = 0.0
    px = 0.0
    py = 0.0
    jax = 0.0
    jay = 0.0
    for i in range(n):
        wk[_W_CQD, i] = 0.0
        wk[_W_G, i] = 0.0
        for k in range(n):
            mm[i, k] = 0.0
    for i in range(n):
        a += x[i]
        w += x[n + i]
        c = math.cos(a)
        s = math.sin(a)
        li = jp[i, _L]
        wk[_W_PX, i] = px
        wk[_W_PY, i] = py
        wk[_W_JAX, i] = jax
        wk[_W_JAY, i] = jay
        wk[_W_WABS, i] = w
        w2 = w * w
        for body in range(2):
            if body == 0:
                mass = jp[i, _M]
                inertia = mass * li * li / 12.0
                frac = 0.5
            else:
                mass = jp[i, _MT]
                inertia = 0.0
                frac = 1.0
            if mass == 0.0:
                continue
            bx = px + frac * li * c
            by = py + frac * li * s
            # centripetal acceleration of the mass point at q_dd = 0
            ax = jax - w2 * frac * li * c
            ay = jay - w2 * frac * li * s
            for j in range(i + 1):
                rxj = bx - wk[_W_PX, j]
                ryj = by - wk[_W_PY, j]
                wk[_W_CQD, j] += mass * (-ryj * ax + rxj * ay)
                wk[_W_G, j] -= mass * (-ryj * gx + rxj * gy)
                for k in range(j, i + 1):
                    mm[j, k] += mass * (rxj * (bx - wk[_W_PX, k]) + ryj * (by - wk[_W_PY, k])) + inertia
        px += li * c
        py += li * s
        jax -= w2 * li * c
        jay -= w2 * li * s
    for j in range(n):
        for k in range(j):
            mm[j, k] = mm[k, j]
    zdx = 0.0
    zdy = 0.0
    for j in range(n):
        wk[_W_JX, j] = -(py - wk[_W_PY, j])
        wk[_W_JY, j] = px - wk[_W_PX, j]
        zdx += wk[_W_JX, j] * x[n + j]
        zdy += wk[_W_JY, j] * x[n + j]
    return px, py, zdx, zdy, a, w


@njit(cache=True)
def _solve_spd(n, a, b, out):
    """out <- A^-1 b for small symmetric positive definite A (Gaussian elimination, no pivoting:
    SPD matrices need none). A and b are overwritten."""
    for col in range(n):
        inv = 1.0 / a[col, col]
        for r in range(col + 1, n):
            f = a[r, col] * inv
            for c in range(col, n):
                a[r, c] -= f * a[col, c]
            b[r] -= f * b[col]
    for r in range(n - 1, -1, -1):
        s = b[r]
        for c in range(r + 1, n):
            s -= a[r, c] * out[c]
        out[r] = s / a[r, r]


@njit(cache=True)
def _rhs(x, dx, tau_m, jp, gp, ht, aux, out, fh, mm, am, bv, wk, decide):
    """State derivative dx at state x; ht = the human's time terms (x_Hd, y_Hd, G_H, C_H) at the
    stage time. With decide, first chooses each rotor's stick/slip mode (aux[:, _A_MODE],
    aux[:, _A_SIGN]); otherwise uses the modes held for the sub-step."""
    n = x.shape[0] // 5
    zx, zy, zdx, zdy, _phi, _phid = _link_terms(n, x, jp, gp, mm, wk)
    fx = 0.0
    fy = 0.0
    if gp[_HUMAN_ON] > 0.0:
        fx, fy = limb_force(ht[0], ht[1], ht[2], ht[3], zx, zy, zdx, zdy)
    fh[0] = fx
    fh[1] = fy
    for i in range(n):
        q = x[i]
        qd = x[n + i]
        th = x[2 * n + i]
        thd = x[3 * n + i]
        zh = x[4 * n + i]
        gamma = jp[i, _GAMMA]
        ratio = 1.0 / gamma
        dth = th / gamma - q
        kea = jp[i, _KEA]
        if kea != 0.0:
            ang = 2.0 * th + jp[i, _KEP]
            dth += kea * math.sin(ang)
            ratio += 2.0 * kea * math.cos(ang)
        dthd = thd * ratio - qd
        tau_el, s = _tau_el(dth, jp, i, aux[i, _A_SWARM])
        aux[i, _A_SWARM] = s
        dx[4 * n + i] = 0.0  # z moves in _advance's exact step (see the module docstring)
        tau_f = tau_el + jp[i, _DT] * dthd + zh
        out[i, _O_TAUF] = tau_f
        out[i, _O_TAUEL] = tau_el
        out[i, _O_DTH] = dth
        wk[_W_RATIO, i] = ratio
        # motor-side net torque without friction and brake
        wk[_W_P, i] = tau_m[i] - ratio * tau_f
        # link-side right-hand side without the rotor reactions
        wk[_W_B, i] = (tau_f + wk[_W_JX, i] * fx + wk[_W_JY, i] * fy - wk[_W_CQD, i] - wk[_W_G, i]
                       - jp[i, _BLINK] * qd)
        dx[i] = qd
        dx[2 * n + i] = thd
    vband = gp[_VBAND]
    if decide:
        for i in range(n):
            cap = jp[i, _FC] + jp[i, _FS] + aux[i, _A_BACT] * jp[i, _BRAKE]
            v = x[3 * n + i] / jp[i, _GAMMA]
            if abs(v) > vband:
                aux[i, _A_MODE] = _MODE_SLIP
                aux[i, _A_SIGN] = 1.0 if v > 0.0 else -1.0
            elif cap > 0.0:
                aux[i, _A_MODE] = _MODE_STUCK
                aux[i, _A_SIGN] = 0.0
            else:
                aux[i, _A_MODE] = _MODE_SLIP
                aux[i, _A_SIGN] = 0.0
    # Friction of slipping rotors (sign held for the sub-step).
    for i in range(n):
        if aux[i, _A_MODE] == _MODE_SLIP:
            v = x[3 * n + i] / jp[i, _GAMMA]
            sg = aux[i, _A_SIGN]
            coul = jp[i, _FC] + jp[i, _FS] * math.exp(-jp[i, _FTAU] * v * v) + aux[i, _A_BACT] * jp[i, _BRAKE]
            wk[_W_F, i] = jp[i, _B] * v + coul * sg
    tstick = gp[_TSTICK]
    for _attempt in range(n + 1):
        # Assemble (M + sum_stuck I_m S_i^T S_i) q_dd = b - sum_free S_i^T R_i - sum_stuck S_i^T I_m a_i
        for j in range(n):
            bv[j] = wk[_W_B, j]
            for k in range(n):
                am[j, k] = mm[j, k]
        for i in range(n):
            im = jp[i, _IM]
            if aux[i, _A_MODE] == _MODE_STUCK:
                rel = -x[3 * n + i] / tstick
                for j in range(i):
                    bv[j] -= im * rel
                    for k in range(i):
                        am[j, k] += im
            else:
                r = wk[_W_P, i] - wk[_W_F, i]
                wk[_W_R, i] = r
                for j in range(i):
                    bv[j] -= r
        qdd = wk[_W_QDD]
        _solve_spd(n, am, bv, qdd)
        changed = False
        sq = 0.0
        for i in range(n):
            im = jp[i, _IM]
            if aux[i, _A_MODE] == _MODE_STUCK:
                rel = -x[3 * n + i] / tstick
                f_req = wk[_W_P, i] - im * (rel + sq)
                out[i, _O_FREQ] = f_req
                dx[3 * n + i] = rel
                if decide:
                    cap = jp[i, _FC] + jp[i, _FS] + aux[i, _A_BACT] * jp[i, _BRAKE]
                    if abs(f_req) > cap:
                        # The friction (and brake) cannot hold: slip in the direction of the net torque.
                        aux[i, _A_MODE] = _MODE_SLIP
                        sg = 1.0 if f_req > 0.0 else -1.0
                        aux[i, _A_SIGN] = sg
                        v = x[3 * n + i] / jp[i, _GAMMA]
                        wk[_W_F, i] = jp[i, _B] * v + cap * sg
                        changed = True
            else:
                out[i, _O_FREQ] = wk[_W_F, i]
                dx[3 * n + i] = wk[_W_R, i] / im - sq
            sq += qdd[i]
        for i in range(n):
            dx[n + i] = qdd[i]
        if not changed:
            break


@njit(cache=True)
def _torsion(x, i, n, jp):
    th = x[2 * n + i]
    dth = th / jp[i, _GAMMA] - x[i]
    kea = jp[i, _KEA]
    if kea != 0.0:
        dth += kea * math.sin(2.0 * th + jp[i, _KEP])
    return dth


@njit(cache=True)
def _hysteresis_step(x0, x, i, n, jp, h):
    """Dahl state over one sub-step, exact for the sub-step's constant twist rate."""
    hyst = jp[i, _HYST]
    z0 = x0[4 * n + i]
    if hyst <= 0.0:
        x[4 * n + i] = z0
        return
    twist = _torsion(x, i, n, jp) - _torsion(x0, i, n, jp)
    a = jp[i, _SIGMA] * twist
    b = a * math.tanh(twist / (h * _HYST_SIGN_EPS_RAD_S)) / hyst  # >= 0
    if b > 1e-9:
        e = math.exp(-b)
        x[4 * n + i] = z0 * e + a * (1.0 - e) / b
    else:
        x[4 * n + i] = z0 * (1.0 - b) + a * (1.0 - 0.5 * b)


@njit(cache=True)
def _update_brakes(t, aux, gp, n):
    for i in range(n):
        cmd = aux[i, _A_BCMD]
        if cmd != aux[i, _A_BACT]:
            delay = gp[_ENG_DELAY] if cmd > 0.5 else gp[_REL_DELAY]
            if t >= aux[i, _A_BTCHG] + delay - 1e-12:
                aux[i, _A_BACT] = cmd


@njit(cache=True)
def _fill_time_terms(t, gp, hp, row):
    if gp[_HUMAN_ON] > 0.0:
        xd, yd, g, c = time_terms(t, hp)
        row[0] = xd
        row[1] = yd
        row[2] = g
        row[3] = c


@njit(cache=True)
def _advance(duration, tau_m, brake_cmd, x, tstate, jp, gp, hp, aux, out, fh, mm, am, bv, wk, stages, htab):
    """Integrate duration seconds with constant motor torques and brake commands (RK4 sub-steps)."""
    n = x.shape[0] // 5
    nx = x.shape[0]
    t0 = tstate[0]
    for i in range(n):
        if brake_cmd[i] != aux[i, _A_BCMD]:
            aux[i, _A_BCMD] = brake_cmd[i]
            aux[i, _A_BTCHG] = t0
    h_nom = gp[_SUB]
    steps = int(math.ceil(duration / h_nom - 1e-9))
    if steps < 1:
        steps = 1
    h = duration / steps
    k1 = stages[0]
    k2 = stages[1]
    k3 = stages[2]
    k4 = stages[3]
    xs = stages[4]
    x0 = stages[5]
    # The human's time terms at the sub-step's start, middle and end (the end is the next start).
    ht0 = htab[0]
    htm = htab[1]
    ht1 = htab[2]
    _fill_time_terms(t0, gp, hp, ht0)
    for step in range(steps):
        t = t0 + step * h
        _fill_time_terms(t + 0.5 * h, gp, hp, htm)
        _fill_time_terms(t0 + (step + 1) * h, gp, hp, ht1)
        _update_brakes(t, aux, gp, n)
        for j in range(nx):
            x0[j] = x[j]
        _rhs(x, k1, tau_m, jp, gp, ht0, aux, out, fh, mm, am, bv, wk, True)
        for j in range(nx):
            xs[j] = x0[j] + 0.5 * h * k1[j]
        _rhs(xs, k2, tau_m, jp, gp, htm, aux, out, fh, mm, am, bv, wk, False)
        for j in range(nx):
            xs[j] = x0[j] + 0.5 * h * k2[j]
        _rhs(xs, k3, tau_m, jp, gp, htm, aux, out, fh, mm, am, bv, wk, False)
        for j in range(nx):
            xs[j] = x0[j] + h * k3[j]
        _rhs(xs, k4, tau_m, jp, gp, ht1, aux, out, fh, mm, am, bv, wk, False)
        for j in range(nx):
            x[j] = x0[j] + (h / 6.0) * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])
        for i in range(n):
            _hysteresis_step(x0, x, i, n, jp, h)
        for i in range(n):
            sg = aux[i, _A_SIGN]
            cap = jp[i, _FC] + jp[i, _FS] + aux[i, _A_BACT] * jp[i, _BRAKE]
            if aux[i, _A_MODE] == _MODE_SLIP and sg != 0.0 and cap > 0.0:
                # A rotor that slipped against Coulomb friction and reversed within the sub-step
                # has stopped: put it at rest so the next sub-step decides stick or slip.
                if x[3 * n + i] * sg < 0.0 and x0[3 * n + i] * sg >= 0.0:
                    x[3 * n + i] = 0.0
        for j in range(4):
            ht0[j] = ht1[j]
    tstate[0] = t0 + duration
    _update_brakes(tstate[0], aux, gp, n)
    # Outputs (tau_f, f_h, ...) at the final state, and the modes the next sub-step starts from.
    _rhs(x, k1, tau_m, jp, gp, ht0, aux, out, fh, mm, am, bv, wk, True)


@njit(cache=True)
def _energy_parts(x, jp, gp, mm, wk, parts):
    """parts <- (kinetic energy of links and rotors, gravity potential, drive spring potential), J."""
    n = x.shape[0] // 5
    _link_terms(n, x, jp, gp, mm, wk)
    kin = 0.0
    for j in range(n):
        for k in range(n):
            kin += 0.5 * x[n + j] * mm[j, k] * x[n + k]
    sq = 0.0
    for i in range(n):
        # rotor i turns at theta_m_d_i relative to its housing on link i-1
        wr = x[3 * n + i] + sq
        kin += 0.5 * jp[i, _IM] * wr * wr
        sq += x[n + i]
    # gravity potential -sum m g.P, mass points as in _link_terms
    gx = gp[_GX]
    gy = gp[_GY]
    pot = 0.0
    a = 0.0
    px = 0.0
    py = 0.0
    for i in range(n):
        a += x[i]
        c = math.cos(a)
        s = math.sin(a)
        li = jp[i, _L]
        pot -= jp[i, _M] * (gx * (px + 0.5 * li * c) + gy * (py + 0.5 * li * s))
        px += li * c
        py += li * s
        pot -= jp[i, _MT] * (gx * px + gy * py)
    spring = 0.0
    for i in range(n):
        th = x[2 * n + i]
        dth = th / jp[i, _GAMMA] - x[i]
        if jp[i, _KEA] != 0.0:
            dth += jp[i, _KEA] * math.sin(2.0 * th + jp[i, _KEP])
        spring += _spring_energy(dth, jp, i)
    parts[0] = kin
    parts[1] = pot
    parts[2] = spring


@njit(cache=True)
def _dynamics_terms(x, jp, gp, mm, wk, cqd, g):
    """M(q), C(q, q_d) q_d and g(q) as the compiled plant sees them (for tests)."""
    n = x.shape[0] // 5
    _link_terms(n, x, jp, gp, mm, wk)
    for i in range(n):
        cqd[i] = wk[_W_CQD, i]
        g[i] = wk[_W_G, i]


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
