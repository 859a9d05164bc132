"""Human motion intention (METHOD.md 4.5-4.6 and 9.2-9.3), pure, plain floats.

Per task-space axis k an RBF network estimates where the human wants the hand to go:

    l_k          = (f_k / force_scale, (z_k - z0_k) / position_scale, z_dot_k / velocity_scale)
    H_n(l_k)     = exp(-|l_k - c_n|^2 / (2 b^2)),  c_n in {-1, 0, 1}^3 (27 nodes), b = 1.5
    W_k_dot      = + alpha * f_k * H(l_k) - leak * W_k      (sign corrected, METHOD.md 4.5; leak below)
    z_Hd_hat_k   = offset_k + W_k . H(l_k),  offset_k = z_k(t0)   (offset form)

f_k is the estimated interaction force (N) after a first-order low-pass (8 Hz, filters.DEFAULT_FORCE_CUTOFF_HZ),
so alpha is an admittance gain in m/(N*s) per unit of H; the loop's effective admittance is
alpha_eff = alpha * sum(H^2) (~0.12 m/(N*s) at l = 0 with the defaults), see
:meth:`IntentionEstimator.effective_admittance` and :func:`mrm_hil.control.stability.intention_loop_margins`.
The offset form starts the estimate at the hand (W = 0 at t0), not at the base.

Leakage (sigma-modification, a deviation from the paper's pure integral, default 0.5 1/s):
``W_dot = alpha f H - leak W``. Because f is also an input of H, E[f H_n(f)] is not zero for an
oscillating force (nodes on the +f side see mostly positive f), so the pure law grows W without
bound and with it the network's direct feed-through dz_Hd_hat/df = W.dH/df; in the reference
simulation (emulated plant, hysteresis, 10 % stiffness error) the intention error then grew from
~5 mm to ~25 mm and the force left the safe band after ~8 s. With the leak W stays bounded; its
cost is a sustained force of leak*d/alpha_eff (~0.2 N for a 5 cm displaced intention).
``input_force_cutoff_hz`` optionally low-passes the force the nodes see separately (off).

Holding and freezing (the intention is an integral, so it gets anti-windup too):
``update(..., learn=False)`` (e.g. while a joint torque saturates) and ``alpha = 0`` hold the
output at its last value and leave W alone. When learning resumes, the offset is re-based so that
the output continues from the held value (no jump from H having moved meanwhile).
Each axis's output is also bounded to ``max_offset_m`` around z0 (W stops integrating outward there).

For three joints the task space is (x, y, phi); phi's intention stays at its start unless
``IntentionParams.rotational`` is set (the emulated human applies no moment unless the profile
gives a rotational stiffness).

:class:`IntentionReference` chains force low-pass -> RBF -> inverse kinematics -> critically
damped second-order filter (omega_n ~30 rad/s) and returns q_hat, q_hat_d, q_hat_dd.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from mrm_hil.model import kinematics
from mrm_hil.control.filters import (
    DEFAULT_FORCE_CUTOFF_HZ,
    DEFAULT_REFERENCE_OMEGA_RAD_S,
    CriticalFilter2Vector,
    LowPassVector,
)
from mrm_hil.model.kinematics import ArmGeometry

__all__ = ["IntentionParams", "RBFAxis", "IntentionEstimator", "IntentionOutput", "IntentionReference"]


@dataclass(frozen=True)
class IntentionParams:
    """Intention estimator settings (defaults: METHOD.md 9.2-9.3, what made the loop stable)."""

    alpha_m_per_n_s: float = 0.01
    rbf_width: float = 1.5
    rbf_centres: tuple[float, ...] = (-1.0, 0.0, 1.0)
    force_scale_n: float = 20.0
    position_scale_m: float = 0.3
    velocity_scale_m_per_s: float = 1.0
    max_offset_m: float = 0.5
    force_cutoff_hz: float = DEFAULT_FORCE_CUTOFF_HZ
    # force in the RBF's input l (its direct feed-through to z_Hd_hat, METHOD.md 9.3); None: the
    # same low-passed force as the update law
    input_force_cutoff_hz: float | None = None
    # sigma-modification W_dot = alpha f H - leak W: bounds W (see the module docstring)
    leak_per_s: float = 0.5
    reference_omega_rad_s: float = DEFAULT_REFERENCE_OMEGA_RAD_S
    # orientation axis (3 joints only)
    rotational: bool = False
    alpha_rot_rad_per_nm_s: float = 0.01
    moment_scale_nm: float = 2.0
    angle_scale_rad: float = 1.0
    angular_velocity_scale_rad_per_s: float = 3.0
    max_offset_rad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("rbf_width", "force_scale_n", "position_scale_m", "velocity_scale_m_per_s", "max_offset_m",
                     "force_cutoff_hz", "reference_omega_rad_s", "moment_scale_nm", "angle_scale_rad",
                     "angular_velocity_scale_rad_per_s", "max_offset_rad"):
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise ValueError(f"IntentionParams.{name} must be positive, got {v!r}")
        if self.leak_per_s < 0.0:
            raise ValueError("IntentionParams.leak_per_s must be >= 0")
        if self.alpha_m_per_n_s < 0.0 or self.alpha_rot_rad_per_nm_s < 0.0:
            raise ValueError("alpha must be >= 0")
        if self.input_force_cutoff_hz is not None and not self.input_force_cutoff_hz > 0.0:
            raise ValueError("IntentionParams.input_force_cutoff_hz must be positive or None")
        if len(self.rbf_centres) < 1:
            raise ValueError("rbf_centres needs at least one centre")


@njit(cache=True)
def _rbf_step(w, centres, neg_inv_2b2, l_f, l_z, l_zd, k, decay, offset, last, rebase, lo, hi):
    """One RBFAxis.update step (see there) on the weights w (updated in place).

    Compiled because it is the controller's largest per-cycle cost in Python: with 27 nodes the
    list comprehensions took ~6 us per axis on the 2-core VM, this ~0.8 us including numba's
    dispatch. Same operations in the same order as the Python form it replaced, so the same
    bits (math.exp is libm's exp in both). Returns (z_Hd_hat, offset).
    """
    m = centres.shape[0]
    g = np.empty((3, m))  # the per-input Gaussians
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for i in range(m):
        d = l_f - centres[i]
        g[0, i] = math.exp(neg_inv_2b2 * d * d)
        d = l_z - centres[i]
        g[1, i] = math.exp(neg_inv_2b2 * d * d)
        d = l_zd - centres[i]
        g[2, i] = math.exp(neg_inv_2b2 * d * d)
        s0 += g[0, i] * g[0, i]
        s1 += g[1, i] * g[1, i]
        s2 += g[2, i] * g[2, i]
    # sum(H^2) of a separable basis is the product of the per-input sums
    h2 = s0 * s1 * s2
    # H in node order (force slowest, velocity fastest), W.H
    n_nodes = m * m * m
    h = np.empty(n_nodes)
    wh = 0.0
    j = 0
    for a in range(m):
        for b in range(m):
            ab = g[0, a] * g[1, b]
            for c in range(m):
                h[j] = ab * g[2, c]
                wh += w[j] * h[j]
                j += 1
    if rebase:
        offset = last - wh
    dk = k * h2 - (1.0 - decay) * wh
    out = offset + wh + dk
    if lo <= out <= hi or (out > hi and dk < 0.0) or (out < lo and dk > 0.0):
        if decay != 1.0:
            for j in range(n_nodes):
                w[j] = decay * w[j] + k * h[j]
        elif k != 0.0:
            for j in range(n_nodes):
                w[j] = w[j] + k * h[j]
    else:
        # reaching the bound while pushing outward: integrate only up to it (anti-windup)
        room = (hi if out > hi else lo) - (offset + wh)
        frac = room / dk if (dk != 0.0 and room * dk > 0.0) else 0.0
        if frac > 0.0:
            kk = frac * k
            dec = 1.0 - frac * (1.0 - decay)
            for j in range(n_nodes):
                w[j] = dec * w[j] + kk * h[j]
            out = offset + wh + frac * dk
        else:
            out = offset + wh
    out = hi if out > hi else (lo if out < lo else out)
    return out, offset


class RBFAxis:
    """One task axis: 3 inputs, len(centres)^3 separable Gaussian nodes, weights W.

    ``w`` reads as a list of the node weights (a copy; assigning a sequence sets them): they are
    kept in a float64 array for the compiled per-cycle step (:func:`_rbf_step`).
    """

    __slots__ = ("centres", "inv_2b2", "scales", "max_offset", "n_nodes", "_w", "_centres_arr", "offset", "z0", "last",
                 "_rebase")

    def __init__(self, centres: Sequence[float], width: float, scales: tuple[float, float, float], max_offset: float):
        self.centres = tuple(float(c) for c in centres)
        self.inv_2b2 = 1.0 / (2.0 * width * width)
        self.scales = (1.0 / scales[0], 1.0 / scales[1], 1.0 / scales[2])
        self.max_offset = float(max_offset)
        self.n_nodes = len(self.centres) ** 3
        self._w = np.zeros(self.n_nodes)
        self._centres_arr = np.array(self.centres)
        self.offset = 0.0
        self.z0 = 0.0
        self.last = 0.0
        self._rebase = False
        # compile (or load from numba's cache, ~0.5 s) the kernel now, not in the first control cycle
        _rbf_step(np.zeros(self.n_nodes), self._centres_arr, -self.inv_2b2, 0.0, 0.0, 0.0, 0.0, 1.0,
                  0.0, 0.0, False, -1.0, 1.0)

    @property
    def w(self) -> list[float]:
        return self._w.tolist()

    @w.setter
    def w(self, values: Sequence[float]) -> None:
        w = np.array(values, dtype=float)
        if w.shape != (self.n_nodes,):
            raise ValueError(f"w needs {self.n_nodes} values")
        self._w = w

    def reset(self, z0: float) -> None:
        self._w = np.zeros(self.n_nodes)
        self.offset = self.z0 = self.last = float(z0)
        self._rebase = False

    def _gauss(self, x: float) -> list[float]:
        k = self.inv_2b2
        exp = math.exp
        return [exp(-k * (x - c) * (x - c)) for c in self.centres]

    def nodes(self, f: float, z: float, zd: float) -> list[float]:
        """H(l) for the raw inputs (force, position, velocity)."""
        sc = self.scales
        g0 = self._gauss(f * sc[0])
        g1 = self._gauss((z - self.z0) * sc[1])
        g2 = self._gauss(zd * sc[2])
        ab = [a * b for a in g0 for b in g1]
        return [x * c for x in ab for c in g2]

    def sum_h2(self, f: float, z: float, zd: float) -> float:
        sc = self.scales
        s = 1.0
        for g in (self._gauss(f * sc[0]), self._gauss((z - self.z0) * sc[1]), self._gauss(zd * sc[2])):
            s *= sum(v * v for v in g)
        return s

    def hold(self) -> float:
        self._rebase = True
        return self.last

    def update(
        self, f: float, z: float, zd: float, gain: float, f_input: float | None = None, decay: float = 1.0
    ) -> float:
        """One step: gain = alpha*dt; f drives the update, f_input (default f) is the node input;
        decay = 1 - leak*dt multiplies W (sigma-modification). Returns z_Hd_hat for this axis.

        W_new = decay W + gain f H; output offset + W.H + (that step's change), bounded to
        z0 +- max_offset (W stops integrating outward at the bound). After a hold the offset is
        re-based so that the output continues from the held value."""
        sc = self.scales
        z0 = self.z0
        mo = self.max_offset
        out, self.offset = _rbf_step(
            self._w, self._centres_arr, -self.inv_2b2,
            (f if f_input is None else f_input) * sc[0], (z - z0) * sc[1], zd * sc[2],
            float(gain * f), float(decay), self.offset, self.last, self._rebase, z0 - mo, z0 + mo,
        )  # float(): an int argument would make numba compile another version, in the cycle
        self._rebase = False
        self.last = out
        return out


class IntentionEstimator:
    """RBF intention per task axis (see the module docstring). task_dim 2: (x, y); 3: (x, y, phi)."""

    def __init__(self, params: IntentionParams = IntentionParams(), task_dim: int = 2):
        if task_dim not in (2, 3):
            raise ValueError("task_dim must be 2 or 3")
        self.params = params
        self.task_dim = task_dim
        p = params
        lin = (p.force_scale_n, p.position_scale_m, p.velocity_scale_m_per_s)
        self.axes = [RBFAxis(p.rbf_centres, p.rbf_width, lin, p.max_offset_m) for _ in range(2)]
        self.rot_axis: RBFAxis | None = None
        if task_dim == 3:
            rot = (p.moment_scale_nm, p.angle_scale_rad, p.angular_velocity_scale_rad_per_s)
            self.rot_axis = RBFAxis(p.rbf_centres, p.rbf_width, rot, p.max_offset_rad)
        self.alpha = p.alpha_m_per_n_s
        self.alpha_rot = p.alpha_rot_rad_per_nm_s if p.rotational else 0.0
        self.z_hd_hat: tuple[float, ...] = (0.0,) * task_dim

    def reset(self, z0: Sequence[float]) -> None:
        for k, ax in enumerate(self.axes):
            ax.reset(z0[k])
        if self.rot_axis is not None:
            self.rot_axis.reset(z0[2])
        self.z_hd_hat = tuple(float(v) for v in z0[: self.task_dim])

    def set_alpha(self, alpha_m_per_n_s: float, alpha_rot_rad_per_nm_s: float | None = None) -> None:
        """Adaptation gain; 0 freezes the intention at its current value."""
        if alpha_m_per_n_s < 0.0 or (alpha_rot_rad_per_nm_s is not None and alpha_rot_rad_per_nm_s < 0.0):
            raise ValueError("alpha must be >= 0")
        self.alpha = float(alpha_m_per_n_s)
        if alpha_rot_rad_per_nm_s is not None:
            self.alpha_rot = float(alpha_rot_rad_per_nm_s)

    @property
    def z0(self) -> tuple[float, ...]:
        out = [ax.z0 for ax in self.axes]
        if self.rot_axis is not None:
            out.append(self.rot_axis.z0)
        return tuple(out)

    def update(
        self,
        f: Sequence[float],
        z: Sequence[float],
        z_dot: Sequence[float],
        dt_s: float,
        learn: bool = True,
        f_input: Sequence[float] | None = None,
    ) -> tuple[float, ...]:
        """One period with the filtered force f (task space), hand pose z and velocity z_dot;
        f_input (default f) is the force the nodes see."""
        a = self.alpha
        fi = f if f_input is None else f_input
        decay = 1.0 - self.params.leak_per_s * dt_s
        ax_x, ax_y = self.axes
        if learn and a > 0.0:
            gain = a * dt_s
            out = [ax_x.update(f[0], z[0], z_dot[0], gain, fi[0], decay),
                   ax_y.update(f[1], z[1], z_dot[1], gain, fi[1], decay)]
        else:
            out = [ax_x.hold(), ax_y.hold()]
        if self.rot_axis is not None:
            ar = self.alpha_rot
            if learn and ar > 0.0:
                out.append(self.rot_axis.update(f[2], z[2], z_dot[2], ar * dt_s, fi[2], decay))
            else:
                out.append(self.rot_axis.hold())
        self.z_hd_hat = tuple(out)
        return self.z_hd_hat

    def effective_admittance(self, l_normalized: Sequence[float] = (0.0, 0.0, 0.0)) -> float:
        """alpha_eff = alpha * sum(H^2) at a normalized input l (m/(N*s)), METHOD.md 9.2."""
        ax = self.axes[0]
        sc = ax.scales
        return self.alpha * ax.sum_h2(l_normalized[0] / sc[0], ax.z0 + l_normalized[1] / sc[1], l_normalized[2] / sc[2])


class IntentionOutput(NamedTuple):
    f_filtered: tuple[float, ...]
    z_hd_hat: tuple[float, ...]
    q_target: tuple[float, ...]
    q_hat: tuple[float, ...]
    q_hat_d: tuple[float, ...]
    q_hat_dd: tuple[float, ...]


class IntentionReference:
    """f_ext -> low-pass -> RBF intention -> IK -> critically damped filter -> q_hat, q_hat_d, q_hat_dd."""

    def __init__(self, geometry: ArmGeometry, params: IntentionParams = IntentionParams(), dt_s: float = 1e-3):
        self.geometry = geometry
        self.params = params
        self.dt_s = float(dt_s)
        self.task_dim = geometry.task_dim
        self.n = geometry.n
        if self.n < 2:
            raise ValueError("the intention reference needs 2 or 3 joints (J square)")
        self.estimator = IntentionEstimator(params, self.task_dim)
        self.force_filter = LowPassVector(self.task_dim, params.force_cutoff_hz, self.dt_s)
        self.input_filter = (
            None if params.input_force_cutoff_hz is None
            else LowPassVector(self.task_dim, params.input_force_cutoff_hz, self.dt_s)
        )
        self.ref_filter = CriticalFilter2Vector(self.n, params.reference_omega_rad_s, self.dt_s)
        self.q_target: tuple[float, ...] = (0.0,) * self.n
        self.last: IntentionOutput | None = None
        # the inputs of the last update (f_ext, z, z_dot, learn): what the chain is stepped with over
        # the unseen part of a longer step (see update); None: nothing seen since the reset
        self._held: tuple | None = None

    def reset(self, q0: Sequence[float]) -> None:
        q0 = tuple(float(v) for v in q0)
        z0 = kinematics.forward_kinematics(self.geometry, q0)
        self.estimator.reset(z0)
        self.force_filter.reset()
        if self.input_filter is not None:
            self.input_filter.reset()
        self.ref_filter.reset(q0)
        self.q_target = q0
        zero = (0.0,) * self.n
        self.last = IntentionOutput((0.0,) * self.task_dim, tuple(z0), q0, q0, zero, zero)
        self._held = None

    def resync(self, q: Sequence[float], qd: Sequence[float] | None = None) -> None:
        """Re-anchor at the measured joint state after a loop blackout (the arm moved while the
        loop could not see it): the intention restarts at the hand's pose, the reference at q,
        moving with qd; the force filters keep their state (the force did not stop)."""
        q = tuple(float(v) for v in q)
        z0 = kinematics.forward_kinematics(self.geometry, q)
        self.estimator.reset(z0)
        self.ref_filter.reset(q, None if qd is None else tuple(float(v) for v in qd))
        self.q_target = q

    def set_alpha(self, alpha_m_per_n_s: float, alpha_rot_rad_per_nm_s: float | None = None) -> None:
        self.estimator.set_alpha(alpha_m_per_n_s, alpha_rot_rad_per_nm_s)

    def set_dt(self, dt_s: float) -> None:
        """The period: the time an ordinary update covers (the states are kept)."""
        self.dt_s = float(dt_s)
        self.force_filter.set_dt(self.dt_s)
        if self.input_filter is not None:
            self.input_filter.set_dt(self.dt_s)
        self.ref_filter.set_dt(self.dt_s)

    def update(self, f_ext: Sequence[float], z: Sequence[float], z_dot: Sequence[float], learn: bool = True,
               dt_s: float | None = None) -> IntentionOutput:
        """One step; dt_s, when given, is the time since the last update (more than the period
        after skipped periods or lost samples): the chain steps over the time that really passed,
        so that the reference keeps time with the human. A reference stepped by one period for two
        that passed lagged the hand, and its q_hat_dd fed back into f_ext through the model
        inertia (METHOD.md 9.4): 20 % skipped periods drove the arm to the speed limit.

        The new inputs stand for one period only: the time before it, which no sample covered,
        is stepped with the last inputs held (what the loop held too: its command and estimate),
        then the period with the new ones; `update(x, dt_s=n T)` equals `update(x_last, dt_s=(n-1) T)`
        followed by `update(x)`. Stepping the whole gap with the new sample gave that one sample the
        weight of the gap: after 5-8 periods without samples the first force estimate (off by the
        link acceleration of the resumed loop, which the model inertia's q_hat_dd does not see)
        moved the 8 Hz filter 5-7x as far as one period does (26-36 % of its error at once instead
        of 5 %). Lock-step host stalls of 6 periods: force error up to 2.9 N above the no-stall
        error, 0.6 N with the held step (tests/test_blackout.py)."""
        held = self._held
        self._held = (f_ext, z, z_dot, learn)
        if dt_s is None or dt_s == self.dt_s:
            return self._step(f_ext, z, z_dot, learn, None)
        if dt_s < self.dt_s:
            return self._step(f_ext, z, z_dot, learn, dt_s)  # a shorter step (the period is set_dt's)
        # nothing seen since the reset: nothing to hold but the new inputs
        self._step(*(held or self._held), dt_s - self.dt_s)
        return self._step(f_ext, z, z_dot, learn, None)

    def _step(self, f_ext, z, z_dot, learn: bool, over_s: float | None) -> IntentionOutput:
        """The chain once: over one period (over_s None: the hot path) or over over_s seconds."""
        if over_s is None:
            ff = self.force_filter.update(f_ext)
            fin = None if self.input_filter is None else self.input_filter.update(f_ext)
            h = self.dt_s
        else:
            ff = self.force_filter.step(f_ext, over_s)
            fin = None if self.input_filter is None else self.input_filter.step(f_ext, over_s)
            h = over_s
        zh = self.estimator.update(ff, z, z_dot, h, learn, fin)
        qt = kinematics.inverse_kinematics(self.geometry, zh, self.q_target)
        self.q_target = qt
        qh, qhd, qhdd = self.ref_filter.update(qt) if over_s is None else self.ref_filter.step(qt, over_s)
        out = IntentionOutput(ff, zh, qt, qh, qhd, qhdd)
        self.last = out
        return out
