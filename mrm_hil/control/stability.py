"""Stability of the joint loop and of the intention loop (offline analysis, numpy).

Joint loop (METHOD.md 9.1)
--------------------------
Each joint is linearized around an operating point and analysed on its own (decentralized, the
coupling through M(q) is left out; the link inertia is the diagonal entry M_ii at the pose).
Link-referred coordinates, theta = theta_m/gamma::

    J_m theta_dd = gamma*u - B_m theta_d - K (theta - q) - D_t (theta_d - q_d)
    J_l q_dd     = K (theta - q) + D_t (theta_d - q_d) - K_g q - B_l q_d - K_e q - D_e q_d

with J_m = I_m gamma^2, B_m = gamma*b (motor viscous friction, f_m = b*v, v = theta_m_d/gamma),
K the true local drive stiffness (link side), D_t structural damping, K_g the gravity stiffness
dg_i/dq_i, and K_e, D_e an optional environment (the human's hand, J^T G_H J, J^T C_H J).
Coulomb/Stribeck friction and its compensation are left out: linearized at a moving operating
point their slopes are zero (the boundary layer of the compensation is saturated).

The controller's linear part (:class:`LinearJointLaw`, produced by each controller's
``linear_law`` method) computes the motor torque from the samples of theta and q::

    u = c_t (theta - q) + c_q q + c_vm v_m + c_vq v_q + c_i xi  (+ reference terms)

where v_m, v_q are the velocities of :class:`mrm_hil.control.filters.FilteredDifferentiator`
(backward difference + first-order low-pass at ``motor_velocity_cutoff_hz`` for theta,
``link_velocity_cutoff_hz`` for q) and xi = sum(dt*q) is an
integral state. The plant is discretized exactly with a zero-order hold over the period T, and
the command computed from the samples at t_k is applied at t_{k+1} (``delay_periods`` = 1, the
cycle of docs/ARCHITECTURE.md). The closed-loop matrix of plant + hold register + filter states
+ integral state gives the eigenvalues: the loop is stable when the spectral radius is < 1.

Margins: the loop is broken at the motor-torque input. The gain margins are the largest and the
smallest factors on the whole command for which the spectral radius stays < 1 (found on the
eigenvalues, so they hold whatever the open loop's poles). The phase margin is the smallest
extra phase lag at a gain crossover of the return ratio L(e^{jwT}) that reaches -1; the delay
margin is that phase over its crossover frequency.

Intention loop (METHOD.md 9.2)
------------------------------
``z_Hd_hat_dot = alpha_eff * f`` (alpha_eff = alpha*sum(H^2) in m/(N*s)), closing through the
human f = G_H (z_Hd - z) - C_H z_dot, the force low-pass, the joint-reference filter and the
position loop. :func:`intention_loop_margins` gives its rate, crossover and phase margin.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from mrm_hil.control.filters import (
    DEFAULT_FORCE_CUTOFF_HZ,
    DEFAULT_LINK_VELOCITY_CUTOFF_HZ,
    DEFAULT_MOTOR_VELOCITY_CUTOFF_HZ,
    DEFAULT_REFERENCE_OMEGA_RAD_S,
)

__all__ = [
    "JointPlant",
    "LinearJointLaw",
    "LoopAnalysis",
    "SweepRow",
    "SweepResult",
    "IntentionLoopResult",
    "expm",
    "discretize_zoh",
    "plant_matrices",
    "closed_loop_matrix",
    "spectral_radius",
    "return_ratio",
    "analyse_joint_loop",
    "sweep_joint_loop",
    "tracking_response",
    "intention_loop_margins",
    "joint_plants",
    "loop_cases",
    "StabilityReport",
    "stability_report",
]


# --------------------------------------------------------------------------- models


@dataclass(frozen=True)
class JointPlant:
    """Linearized joint, link-referred (see the module docstring)."""

    gear_ratio: float
    rotor_inertia_kgm2: float
    link_inertia_kgm2: float
    stiffness_nm_per_rad: float
    structural_damping_nms_per_rad: float = 1.0
    motor_viscous_nms_per_rad: float = 0.01  # b of f_m = b*v, motor-side N*m per link-referred rad/s
    link_viscous_nms_per_rad: float = 0.0
    gravity_stiffness_nm_per_rad: float = 0.0
    env_stiffness_nm_per_rad: float = 0.0
    env_damping_nms_per_rad: float = 0.0

    def with_stiffness_factor(self, factor: float) -> "JointPlant":
        return replace(self, stiffness_nm_per_rad=self.stiffness_nm_per_rad * factor)

    @property
    def resonance_hz(self) -> float:
        """Drive resonance with the motor free (no control): sqrt(K (1/J_m + 1/J_l))/(2 pi)."""
        jm = self.rotor_inertia_kgm2 * self.gear_ratio**2
        return math.sqrt(self.stiffness_nm_per_rad * (1.0 / jm + 1.0 / self.link_inertia_kgm2)) / (2 * math.pi)


@dataclass(frozen=True)
class LinearJointLaw:
    """Linear part of a joint controller, motor-side torque [N*m] from link-referred signals.

    u = torsion_gain*(theta - q) + position_gain*q + motor_velocity_gain*v_m
        + link_velocity_gain*v_q + integral_gain*xi
        + ref_position_gain*r + ref_velocity_gain*r_d + ref_accel_gain*r_dd
    Signs are those of the term in u (feedback gains are negative).
    """

    torsion_gain: float = 0.0
    position_gain: float = 0.0
    motor_velocity_gain: float = 0.0
    link_velocity_gain: float = 0.0
    integral_gain: float = 0.0
    ref_position_gain: float = 0.0
    ref_velocity_gain: float = 0.0
    ref_accel_gain: float = 0.0
    motor_velocity_cutoff_hz: float | None = DEFAULT_MOTOR_VELOCITY_CUTOFF_HZ
    link_velocity_cutoff_hz: float | None = DEFAULT_LINK_VELOCITY_CUTOFF_HZ
    label: str = ""

    def scaled(self, factor: float) -> "LinearJointLaw":
        """All feedback gains times factor (the reference gains too)."""
        return replace(
            self,
            torsion_gain=self.torsion_gain * factor,
            position_gain=self.position_gain * factor,
            motor_velocity_gain=self.motor_velocity_gain * factor,
            link_velocity_gain=self.link_velocity_gain * factor,
            integral_gain=self.integral_gain * factor,
            ref_position_gain=self.ref_position_gain * factor,
            ref_velocity_gain=self.ref_velocity_gain * factor,
            ref_accel_gain=self.ref_accel_gain * factor,
        )


@dataclass(frozen=True)
class LoopAnalysis:
    """Result of :func:`analyse_joint_loop`."""

    label: str
    eigenvalues: tuple[complex, ...]
    spectral_radius: float
    stable: bool
    min_damping_ratio: float  # of the discrete poles mapped to s = ln(z)/T (real poles count as 1)
    resonance_pole_hz: float  # frequency of the least damped oscillatory pole
    gain_margin_upper: float  # factor on the command that reaches |z| = 1 (inf if none up to 1e3)
    gain_margin_lower: float  # factor below 1 that reaches |z| = 1 (0 if none)
    phase_margin_deg: float  # nan if no gain crossover
    crossover_hz: float
    delay_margin_s: float

    @property
    def gain_margin_upper_db(self) -> float:
        return 20 * math.log10(self.gain_margin_upper) if math.isfinite(self.gain_margin_upper) else math.inf

    def summary(self) -> str:
        return (
            f"{self.label}: rho={self.spectral_radius:.5f} {'stable' if self.stable else 'UNSTABLE'}, "
            f"zeta_min={self.min_damping_ratio:.3f} at {self.resonance_pole_hz:.1f} Hz, "
            f"GM=x{self.gain_margin_upper:.2f} (lower x{self.gain_margin_lower:.2f}), "
            f"PM={self.phase_margin_deg:.1f} deg at {self.crossover_hz:.1f} Hz"
        )


# --------------------------------------------------------------------------- numerics


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential: scaling and squaring with a [6/6] Pade approximant."""
    a = np.asarray(a, dtype=float)
    norm = np.linalg.norm(a, 1)
    s = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0.5 else 0
    x = a / (2.0**s)
    c = [1.0, 0.5, 5.0 / 44.0, 1.0 / 66.0, 1.0 / 792.0, 1.0 / 15840.0, 1.0 / 665280.0]
    ident = np.eye(a.shape[0])
    xk = ident.copy()
    num = c[0] * ident
    den = c[0] * ident
    for k in range(1, 7):
        xk = xk @ x
        num = num + c[k] * xk
        den = den + ((-1.0) ** k) * c[k] * xk
    e = np.linalg.solve(den, num)
    for _ in range(s):
        e = e @ e
    return e


def discretize_zoh(ac: np.ndarray, bc: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization (Ad, Bd) of x_dot = Ac x + Bc u."""
    ac = np.asarray(ac, dtype=float)
    bc = np.asarray(bc, dtype=float).reshape(ac.shape[0], -1)
    n, m = bc.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = ac * dt_s
    big[:n, n:] = bc * dt_s
    e = expm(big)
    return e[:n, :n], e[:n, n:]


def plant_matrices(p: JointPlant) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (Ac, Bc) of the joint, state (theta, theta_d, q, q_d), input u (motor side)."""
    g = p.gear_ratio
    jm = p.rotor_inertia_kgm2 * g * g
    jl = p.link_inertia_kgm2
    k = p.stiffness_nm_per_rad
    d = p.structural_damping_nms_per_rad
    bm = p.motor_viscous_nms_per_rad * g
    kq = p.gravity_stiffness_nm_per_rad + p.env_stiffness_nm_per_rad
    dq = p.link_viscous_nms_per_rad + p.env_damping_nms_per_rad
    ac = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k / jm, -(bm + d) / jm, k / jm, d / jm],
            [0.0, 0.0, 0.0, 1.0],
            [k / jl, d / jl, -(k + kq) / jl, -(d + dq) / jl],
        ]
    )
    bc = np.array([[0.0], [g / jm], [0.0], [0.0]])
    return ac, bc


def _controller_matrices(law: LinearJointLaw, dt_s: float):
    """Discrete controller: xc' = Ac xc + Bc y, u = Cc xc + Dc y with y = (theta, q).

    Controller state xc = (theta_prev, v_m, q_prev, v_q, xi).
    """
    def pole(fc):
        return 0.0 if fc is None else math.exp(-2 * math.pi * fc * dt_s)

    bm = pole(law.motor_velocity_cutoff_hz)
    bq = pole(law.link_velocity_cutoff_hz)
    gm = (1.0 - bm) / dt_s
    gq = (1.0 - bq) / dt_s
    # velocity outputs as rows over [xc (5), y (2)]
    v_m = np.array([-gm, bm, 0, 0, 0, gm, 0.0])
    v_q = np.array([0, 0, -gq, bq, 0, 0, gq])
    th = np.array([0, 0, 0, 0, 0, 1.0, 0])
    q = np.array([0, 0, 0, 0, 0, 0, 1.0])
    xi = np.array([0, 0, 0, 0, 1.0, 0, 0])
    nxt = np.vstack([th, v_m, q, v_q, xi + dt_s * q])
    u = (
        law.torsion_gain * (th - q)
        + law.position_gain * q
        + law.motor_velocity_gain * v_m
        + law.link_velocity_gain * v_q
        + law.integral_gain * xi
    )
    return nxt[:, :5], nxt[:, 5:], u[:5], u[5:]


_Y_OF_X = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])  # measured (theta, q) from the plant state


def closed_loop_matrix(
    plant: JointPlant, law: LinearJointLaw, dt_s: float = 1e-3, delay_periods: int = 1, loop_gain: float = 1.0
) -> np.ndarray:
    """Closed-loop transition matrix of plant + hold/delay registers + controller states.

    The integral state is dropped when the law has no integral gain (it would be an
    uncontrollable, unobservable eigenvalue at z = 1 that says nothing about the loop).
    """
    if delay_periods < 0:
        raise ValueError("delay_periods must be >= 0")
    ac, bc = plant_matrices(plant)
    ad, bd = discretize_zoh(ac, bc, dt_s)
    cA, cB, cC, cD = _controller_matrices(law, dt_s)
    keep = [0, 1, 2, 3, 4] if law.integral_gain != 0.0 else [0, 1, 2, 3]
    if law.integral_gain == 0.0:
        cA = cA[np.ix_(keep, keep)]
        cB = cB[keep]
        cC = cC[keep]
    nc = len(keep)
    yx = _Y_OF_X
    cCg = loop_gain * cC
    cDg = loop_gain * (cD @ yx)
    d = delay_periods
    if d == 0:
        # u_k computed from y_k acts at once (ideal, no transport delay)
        n = 4 + nc
        a = np.zeros((n, n))
        a[:4, :4] = ad + bd @ cDg.reshape(1, 4)
        a[:4, 4:] = bd @ cCg.reshape(1, nc)
        a[4:, :4] = cB @ yx
        a[4:, 4:] = cA
        return a
    # registers r_1..r_d: r_1 is applied now, r_d holds the newest command
    n = 4 + d + nc
    a = np.zeros((n, n))
    a[:4, :4] = ad
    a[:4, 4] = bd[:, 0]
    for j in range(d - 1):
        a[4 + j, 4 + j + 1] = 1.0
    a[4 + d - 1, :4] = cDg
    a[4 + d - 1, 4 + d :] = cCg
    a[4 + d :, :4] = cB @ yx
    a[4 + d :, 4 + d :] = cA
    return a


def spectral_radius(a: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def return_ratio(
    plant: JointPlant, law: LinearJointLaw, freqs_hz: np.ndarray, dt_s: float = 1e-3, delay_periods: int = 1
) -> np.ndarray:
    """L(e^{jwT}) with the loop broken at the motor torque; closed loop is 1 + L = 0."""
    ac, bc = plant_matrices(plant)
    ad, bd = discretize_zoh(ac, bc, dt_s)
    cA, cB, cC, cD = _controller_matrices(law, dt_s)
    yx = _Y_OF_X
    n = 4 + cA.shape[0]
    a = np.zeros((n, n))
    a[:4, :4] = ad
    a[4:, :4] = cB @ yx
    a[4:, 4:] = cA
    b = np.zeros((n, 1))
    b[:4, 0] = bd[:, 0]
    c = np.concatenate([cD @ yx, cC]).reshape(1, n)
    out = np.empty(len(freqs_hz), dtype=complex)
    ident = np.eye(n)
    for i, f in enumerate(freqs_hz):
        z = np.exp(1j * 2 * math.pi * f * dt_s)
        l0 = (c @ np.linalg.solve(z * ident - a, b))[0, 0]
        out[i] = -l0 * z ** (-delay_periods)
    return out


def _min_damping(eigs: np.ndarray, dt_s: float) -> tuple[float, float]:
    zeta_min = math.inf
    f_at = 0.0
    for z in eigs:
        if abs(z) < 1e-12:
            continue
        s = np.log(complex(z)) / dt_s
        wn = abs(s)
        if abs(s.imag) < 1e-9 * max(1.0, wn):
            continue
        zeta = -s.real / wn
        if zeta < zeta_min:
            zeta_min = zeta
            f_at = abs(s.imag) / (2 * math.pi)
    return (1.0 if zeta_min == math.inf else zeta_min), f_at


def _gain_margin(plant, law, dt_s, delay_periods, upward: bool) -> float:
    def rho(k: float) -> float:
        return spectral_radius(closed_loop_matrix(plant, law, dt_s, delay_periods, loop_gain=k))

    if rho(1.0) >= 1.0:
        return 1.0
    grid = np.geomspace(1.0, 1e3, 241)[1:] if upward else np.geomspace(1.0, 1e-3, 241)[1:]
    prev = 1.0
    for k in grid:
        if rho(float(k)) >= 1.0:
            lo, hi = prev, float(k)
            for _ in range(40):
                mid = math.sqrt(lo * hi)
                if rho(mid) >= 1.0:
                    hi = mid
                else:
                    lo = mid
            return lo if upward else hi
        prev = float(k)
    return math.inf if upward else 0.0


def analyse_joint_loop(
    plant: JointPlant,
    law: LinearJointLaw,
    dt_s: float = 1e-3,
    delay_periods: int = 1,
    margins: bool = True,
    label: str | None = None,
) -> LoopAnalysis:
    """Eigenvalues, spectral radius and margins of one joint loop (see the module docstring)."""
    a = closed_loop_matrix(plant, law, dt_s, delay_periods)
    eigs = np.linalg.eigvals(a)
    rho = float(np.max(np.abs(eigs)))
    zeta, f_res = _min_damping(eigs, dt_s)
    gm_up = gm_lo = math.nan
    pm = fc = dm = math.nan
    if margins:
        gm_up = _gain_margin(plant, law, dt_s, delay_periods, upward=True)
        gm_lo = _gain_margin(plant, law, dt_s, delay_periods, upward=False)
        pm, fc, dm = _phase_margin(plant, law, dt_s, delay_periods)
    return LoopAnalysis(
        label=label if label is not None else law.label,
        eigenvalues=tuple(complex(e) for e in eigs),
        spectral_radius=rho,
        stable=rho < 1.0,
        min_damping_ratio=zeta,
        resonance_pole_hz=f_res,
        gain_margin_upper=gm_up,
        gain_margin_lower=gm_lo,
        phase_margin_deg=pm,
        crossover_hz=fc,
        delay_margin_s=dm,
    )


def _phase_margin(plant, law, dt_s, delay_periods) -> tuple[float, float, float]:
    """(phase margin deg, its crossover Hz, delay margin s) over all gain crossovers.

    At each crossover pm_i = 180 deg + arg L; the phase margin is the smallest |pm_i| (the
    smallest rotation, lag or lead, that puts L on -1); the delay margin is the smallest
    (pm_i mod 360)/w_i (a delay only adds lag).
    """
    nyq = 0.5 / dt_s
    f = np.geomspace(0.01, nyq * 0.9999, 3000)
    lv = return_ratio(plant, law, f, dt_s, delay_periods)
    mag = np.abs(lv) - 1.0
    pm_best, fc_best, dm_best = math.nan, math.nan, math.inf
    for i in np.nonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))[0]:
        lo, hi = f[i], f[i + 1]
        mlo = mag[i]
        for _ in range(50):
            mid = math.sqrt(lo * hi)
            mm = abs(return_ratio(plant, law, np.array([mid]), dt_s, delay_periods)[0]) - 1.0
            if np.sign(mm) == np.sign(mlo):
                lo, mlo = mid, mm
            else:
                hi = mid
        fc = math.sqrt(lo * hi)
        lc = return_ratio(plant, law, np.array([fc]), dt_s, delay_periods)[0]
        pm = math.degrees(math.pi + math.atan2(lc.imag, lc.real))
        pm = (pm + 180.0) % 360.0 - 180.0
        if math.isnan(pm_best) or abs(pm) < abs(pm_best):
            pm_best, fc_best = pm, fc
        dm = math.radians(pm % 360.0) / (2 * math.pi * fc)
        dm_best = min(dm_best, dm)
    if math.isnan(pm_best):
        dm_best = math.nan
    return pm_best, fc_best, dm_best


# --------------------------------------------------------------------------- sweeps


@dataclass(frozen=True)
class SweepRow:
    label: str
    stiffness_factor: float
    gain_scale: float
    delay_periods: int
    spectral_radius: float
    stable: bool
    min_damping_ratio: float


@dataclass(frozen=True)
class SweepResult:
    rows: tuple[SweepRow, ...]

    @property
    def max_spectral_radius(self) -> float:
        return max(r.spectral_radius for r in self.rows)

    @property
    def all_stable(self) -> bool:
        return all(r.stable for r in self.rows)

    def worst(self) -> SweepRow:
        return max(self.rows, key=lambda r: r.spectral_radius)

    def table(self) -> str:
        lines = ["| case | stiffness | gain scale | delay | spectral radius | zeta_min | stable |", "|---|---|---|---|---|---|---|"]
        for r in self.rows:
            lines.append(
                f"| {r.label} | {r.stiffness_factor:.2f} | {r.gain_scale:.2f} | {r.delay_periods} | "
                f"{r.spectral_radius:.5f} | {r.min_damping_ratio:.3f} | {'yes' if r.stable else 'NO'} |"
            )
        return "\n".join(lines)


def sweep_joint_loop(
    cases: Iterable[tuple[str, JointPlant, LinearJointLaw]],
    stiffness_factors: Sequence[float] = (0.9, 1.0, 1.1),
    gain_scales: Sequence[float] = (1.0,),
    delay_periods: Sequence[int] = (1,),
    dt_s: float = 1e-3,
) -> SweepResult:
    """Spectral radius over drive deviations (true stiffness = factor x the estimator's nominal
    one, which stays in the law), gain scales and delays, for each (label, plant, law) case."""
    rows = []
    for label, plant, law in cases:
        for kf in stiffness_factors:
            p = plant.with_stiffness_factor(kf)
            for gs in gain_scales:
                lw = law.scaled(gs) if gs != 1.0 else law
                for d in delay_periods:
                    a = closed_loop_matrix(p, lw, dt_s, d)
                    eigs = np.linalg.eigvals(a)
                    rho = float(np.max(np.abs(eigs)))
                    zeta, _ = _min_damping(eigs, dt_s)
                    rows.append(SweepRow(label, kf, gs, d, rho, rho < 1.0, zeta))
    return SweepResult(tuple(rows))


# --------------------------------------------------------------------------- tracking / intention loop


def tracking_response(
    plant: JointPlant,
    law: LinearJointLaw,
    freqs_hz: np.ndarray,
    dt_s: float = 1e-3,
    delay_periods: int = 1,
    reference_omega_rad_s: float = DEFAULT_REFERENCE_OMEGA_RAD_S,
) -> np.ndarray:
    """Frequency response from the joint target (the IK output, before the critically damped
    reference filter) to the link angle q, with the filter, the law's reference gains, the loop and
    the delay. Evaluated as a discrete system at z = e^{jwT}."""
    a_cl = closed_loop_matrix(plant, law, dt_s, delay_periods)
    n = a_cl.shape[0]
    # reference filter (exact ZOH) state (r, r_d); r_dd = w^2 (x - r) - 2 w r_d after the step.
    w = reference_omega_rad_s
    h = dt_s
    e = math.exp(-w * h)
    fa = np.array([[e * (1 + w * h), e * h], [-e * w * w * h, e * (1 - w * h)]])
    fb = np.array([1 - e * (1 + w * h), w * w * h * e])
    # output of the filter after this step's update: r' = fa r + fb x, rdd' = w^2(x - r') - 2w rd'
    # command (stored into the newest register) gets ref_gains . (r', rd', rdd')
    big = np.zeros((n + 2, n + 2))
    big[:n, :n] = a_cl
    big[n:, n:] = fa
    bx = np.zeros(n + 2)
    bx[n:] = fb
    g = np.array([law.ref_position_gain, law.ref_velocity_gain, law.ref_accel_gain])
    # (r', rd', rdd') = M r_state + N x
    m_state = np.vstack([fa, np.zeros((1, 2))])
    m_state[2] = -w * w * fa[0] - 2 * w * fa[1]
    n_x = np.array([fb[0], fb[1], w * w * (1 - fb[0]) - 2 * w * fb[1]])
    row = 4 + delay_periods - 1 if delay_periods > 0 else None
    if row is None:
        raise ValueError("tracking_response needs delay_periods >= 1")
    big[row, n:] += g @ m_state
    bx[row] += g @ n_x
    cq = np.zeros(n + 2)
    cq[2] = 1.0
    out = np.empty(len(freqs_hz), dtype=complex)
    ident = np.eye(n + 2)
    for i, f in enumerate(freqs_hz):
        z = np.exp(1j * 2 * math.pi * f * dt_s)
        out[i] = cq @ np.linalg.solve(z * ident - big, bx)
    return out


@dataclass(frozen=True)
class IntentionLoopResult:
    alpha_eff_m_per_ns: float
    rate_rad_s: float  # alpha_eff*G_H/(1 + alpha_eff*C_H), METHOD.md 9.2
    cap_rad_s: float  # G_H/C_H
    crossover_rad_s: float
    phase_margin_deg: float
    gain_margin: float  # factor on alpha_eff to the -180 deg crossing (inf if none)


def intention_loop_margins(
    alpha_eff_m_per_ns: float,
    human_stiffness_n_per_m: float = 300.0,
    human_damping_ns_per_m: float = 12.0,
    force_cutoff_hz: float = DEFAULT_FORCE_CUTOFF_HZ,
    reference_omega_rad_s: float = DEFAULT_REFERENCE_OMEGA_RAD_S,
    position_loop: Callable[[np.ndarray], np.ndarray] | None = None,
    position_bandwidth_rad_s: float = 60.0,
    delay_s: float = 2e-3,
    include_reference_filter: bool = True,
    leak_per_s: float = 0.0,
) -> IntentionLoopResult:
    """Return ratio of the intention loop, one task axis, continuous-time estimate:

        L(jw) = alpha_eff (G_H + C_H jw)/(jw + leak) * F(jw) * R(jw) * P(jw) * exp(-jw delay)

    F the first-order force low-pass, R the critically damped reference filter, P the position
    loop: ``position_loop(freqs_hz)`` if given (e.g. :func:`tracking_response`, which contains the
    reference filter: then pass include_reference_filter=False), else a first-order lag at
    position_bandwidth_rad_s; ``leak_per_s`` the sigma-modification of the weights. Left out: the
    RBF's direct feed-through of f, z, z_dot (METHOD.md 9.3), whose gain grows with W (bounded by
    the leakage), and the compliance of the position loop to the human's force.
    """
    a = alpha_eff_m_per_ns
    gh = human_stiffness_n_per_m
    ch = human_damping_ns_per_m

    def lfun(w: np.ndarray) -> np.ndarray:
        s = 1j * w
        val = a * (gh + ch * s) / (s + leak_per_s) / (1 + s / (2 * math.pi * force_cutoff_hz))
        if include_reference_filter:
            val = val * (reference_omega_rad_s / (s + reference_omega_rad_s)) ** 2
        if position_loop is None:
            val = val / (1 + s / position_bandwidth_rad_s)
        else:
            val = val * position_loop(w / (2 * math.pi))
        return val * np.exp(-s * delay_s)

    w = np.geomspace(1e-2, 3e3, 20000)
    lv = lfun(w)
    mag = np.abs(lv)
    idx = np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if len(idx) == 0:
        wc, pm = math.nan, math.nan
    else:
        i = idx[0]
        wc = float(w[i])
        ph = math.degrees(np.angle(lv[i]))
        pm = (180.0 + ph + 180.0) % 360.0 - 180.0
    phase = np.unwrap(np.angle(lv))
    j = np.nonzero(phase <= -math.pi)[0]
    gm = math.inf if len(j) == 0 else float(1.0 / mag[j[0]])
    return IntentionLoopResult(
        alpha_eff_m_per_ns=a,
        rate_rad_s=a * gh / (1 + a * ch),
        cap_rad_s=gh / ch,
        crossover_rad_s=wc,
        phase_margin_deg=pm,
        gain_margin=gm,
    )



# --------------------------------------------------------------------------- arm-level report


def joint_plants(
    geometry,
    drives,
    motors,
    q: Sequence[float],
    structural_damping_nms_per_rad: float = 1.0,
    link_viscous_nms_per_rad: float = 0.0,
    torque_nm: Sequence[float] | None = None,
) -> list[JointPlant]:
    """Linearized joint plants of an arm at pose q (decentralized: M_ii, dg_i/dq_i).

    The drive stiffness is the nominal law's local stiffness at the operating torque (default:
    the gravity torque at q); the motor parameters come from ``motors`` (MotorParams).
    """
    from mrm_hil.model import compliance, kinematics

    n = geometry.n
    q = tuple(float(v) for v in q)
    mm = kinematics.mass_matrix(geometry, q)
    tau = kinematics.gravity_torque(geometry, q) if torque_nm is None else tuple(torque_nm)
    out = []
    h = 1e-6
    for i in range(n):
        qp = list(q)
        qm = list(q)
        qp[i] += h
        qm[i] -= h
        kg = (kinematics.gravity_torque(geometry, qp)[i] - kinematics.gravity_torque(geometry, qm)[i]) / (2 * h)
        k = 1.0 / compliance.torsion_torque_derivative(drives[i], tau[i])
        out.append(
            JointPlant(
                gear_ratio=drives[i].gear_ratio,
                rotor_inertia_kgm2=motors[i].motor_inertia_kg_m2,
                link_inertia_kgm2=mm[i][i],
                stiffness_nm_per_rad=k,
                structural_damping_nms_per_rad=structural_damping_nms_per_rad,
                motor_viscous_nms_per_rad=motors[i].viscous_nm_s_per_rad,
                link_viscous_nms_per_rad=link_viscous_nms_per_rad,
                gravity_stiffness_nm_per_rad=kg,
            )
        )
    return out


def loop_cases(controller, poses: Sequence[Sequence[float]], adaptive_at_bound: bool = True, **plant_kw):
    """(label, plant, law) for every joint of ``controller`` at every pose."""
    cases = []
    for q in poses:
        plants = joint_plants(controller.geometry, controller.drives, controller.motors, q, **plant_kw)
        for i, p in enumerate(plants):
            law = controller.linear_law(
                i, p.stiffness_nm_per_rad, p.gravity_stiffness_nm_per_rad, p.link_inertia_kgm2, adaptive_at_bound
            )
            qtxt = ", ".join(f"{v:+.2f}" for v in q)
            cases.append((f"{controller.name} j{i} q=({qtxt})", p, law))
    return cases


@dataclass(frozen=True)
class StabilityReport:
    controller: str
    nominal: tuple[LoopAnalysis, ...]  # per case, nominal drive, with margins
    sweep: SweepResult  # drive deviations (and gain scales / delays if asked)

    @property
    def spectral_radius_nominal(self) -> float:
        return max(a.spectral_radius for a in self.nominal)

    def spectral_radius_at(self, stiffness_factor: float) -> float:
        rows = [r for r in self.sweep.rows if r.stiffness_factor == stiffness_factor and r.gain_scale == 1.0 and r.delay_periods == 1]
        return max(r.spectral_radius for r in rows)

    @property
    def stable(self) -> bool:
        return all(a.stable for a in self.nominal) and self.sweep.all_stable

    def markdown(self) -> str:
        lines = [f"### {self.controller}", "", "| case | rho | zeta_min | GM | PM deg | crossover Hz | delay margin ms |",
                 "|---|---|---|---|---|---|---|"]
        for a in self.nominal:
            lines.append(
                f"| {a.label} | {a.spectral_radius:.5f} | {a.min_damping_ratio:.3f} | x{a.gain_margin_upper:.2f} | "
                f"{a.phase_margin_deg:.1f} | {a.crossover_hz:.1f} | {1e3 * a.delay_margin_s:.2f} |"
            )
        return "\n".join(lines) + "\n\n" + self.sweep.table()


def stability_report(
    controller,
    poses: Sequence[Sequence[float]],
    stiffness_factors: Sequence[float] = (0.9, 1.0, 1.1),
    gain_scales: Sequence[float] = (1.0,),
    delay_periods: Sequence[int] = (1,),
    dt_s: float = 1e-3,
    margins: bool = True,
    **plant_kw,
) -> StabilityReport:
    """Nominal analysis (with margins) and the drive-deviation sweep of a controller's joints."""
    cases = loop_cases(controller, poses, **plant_kw)
    nominal = tuple(analyse_joint_loop(p, law, dt_s, 1, margins=margins, label=lbl) for lbl, p, law in cases)
    sw = sweep_joint_loop(cases, stiffness_factors, gain_scales, delay_periods, dt_s)
    return StabilityReport(controller.name, nominal, sw)
