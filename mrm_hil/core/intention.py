"""Human motion intention (METHOD.md 4.5-4.6 and 9.2-9.3), pure, plain floats.

Per task-space axis k an RBF network estimates where the human wants the hand to go:

    l_k          = (f_k / force_scale, (z_k - z0_k) / position_scale, z_dot_k / velocity_scale)
    H_n(l_k)     = exp(-|l_k - c_n|^2 / (2 b^2)),  c_n in {-1, 0, 1}^3 (27 nodes), b = 1.5
    W_k_dot      = + alpha * f_k * H(l_k) - leak * W_k      (sign corrected, METHOD.md 4.5; leak below)
    z_Hd_hat_k   = offset_k + W_k . H(l_k),  offset_k = z_k(t0)   (offset form)

f_k is the estimated interaction force (N) after a first-order low-pass (8 Hz, filters.DEFAULT_FORCE_CUTOFF_HZ),
so alpha is an admittance gain in m/(N*s) per unit of H; the loop's effective admittance is
alpha_eff = alpha * sum(H^2) (~0.12 m/(N*s) at l = 0 with the defaults), see
:meth:`IntentionEstimator.effective_admittance` and :func:`mrm_hil.core.stability.intention_loop_margins`.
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
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from mrm_hil.core import kinematics
from mrm_hil.core.filters import (
    DEFAULT_FORCE_CUTOFF_HZ,
    DEFAULT_REFERENCE_OMEGA_RAD_S,
    CriticalFilter2Vector,
    LowPassVector,
)
from mrm_hil.core.kinematics import ArmGeometry

_mul = operator.mul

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


class RBFAxis:
    """One task axis: 3 inputs, len(centres)^3 separable Gaussian nodes, weights W."""

    __slots__ = ("centres", "inv_2b2", "scales", "max_offset", "n_nodes", "w", "offset", "z0", "last", "_rebase")

    def __init__(self, centres: Sequence[float], width: float, scales: tuple[float, float, float], max_offset: float):
        self.centres = tuple(float(c) for c in centres)
        self.inv_2b2 = 1.0 / (2.0 * width * width)
        self.scales = (1.0 / scales[0], 1.0 / scales[1], 1.0 / scales[2])
        self.max_offset = float(max_offset)
        self.n_nodes = len(self.centres) ** 3
        self.w = [0.0] * self.n_nodes
        self.offset = 0.0
        self.z0 = 0.0
        self.last = 0.0
        self._rebase = False

    def reset(self, z0: float) -> None:
        self.w = [0.0] * self.n_nodes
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
        decay = 1 - leak*dt multiplies W (sigma-modification). Returns z_Hd_hat for this axis."""
        sc = self.scales
        g0 = self._gauss((f if f_input is None else f_input) * sc[0])
        g1 = self._gauss((z - self.z0) * sc[1])
        g2 = self._gauss(zd * sc[2])
        ab = [a * b for a in g0 for b in g1]
        h = [x * c for x in ab for c in g2]
        # sum(H^2) of a separable basis is the product of the per-input sums
        h2 = sum([v * v for v in g0]) * sum([v * v for v in g1]) * sum([v * v for v in g2])
        w = self.w
        wh = sum(map(_mul, w, h))
        if self._rebase:
            self.offset = self.last - wh
            self._rebase = False
        k = gain * f
        dk = k * h2 - (1.0 - decay) * wh
        out = self.offset + wh + dk
        lo = self.z0 - self.max_offset
        hi = self.z0 + self.max_offset
        if lo <= out <= hi or (out > hi and dk < 0.0) or (out < lo and dk > 0.0):
            if decay != 1.0:
                self.w = [decay * wi + k * hi_ for wi, hi_ in zip(w, h)]
            elif k != 0.0:
                self.w = [wi + k * hi_ for wi, hi_ in zip(w, h)]
        else:
            # reaching the bound while pushing outward: integrate only up to it (anti-windup)
            room = (hi if out > hi else lo) - (self.offset + wh)
            frac = room / dk if (dk != 0.0 and room * dk > 0.0) else 0.0
            if frac > 0.0:
                kk = frac * k
                dec = 1.0 - frac * (1.0 - decay)
                self.w = [dec * wi + kk * hi_ for wi, hi_ in zip(w, h)]
                out = self.offset + wh + frac * dk
            else:
                out = self.offset + wh
        out = hi if out > hi else (lo if out < lo else out)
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
        out = []
        a = self.alpha
        fi = f if f_input is None else f_input
        decay = 1.0 - self.params.leak_per_s * dt_s
        for k in range(2):
            ax = self.axes[k]
            if learn and a > 0.0:
                out.append(ax.update(f[k], z[k], z_dot[k], a * dt_s, fi[k], decay))
            else:
                out.append(ax.hold())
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

    def set_alpha(self, alpha_m_per_n_s: float, alpha_rot_rad_per_nm_s: float | None = None) -> None:
        self.estimator.set_alpha(alpha_m_per_n_s, alpha_rot_rad_per_nm_s)

    def update(self, f_ext: Sequence[float], z: Sequence[float], z_dot: Sequence[float], learn: bool = True) -> IntentionOutput:
        ff = self.force_filter.update(f_ext)
        fin = None if self.input_filter is None else self.input_filter.update(f_ext)
        zh = self.estimator.update(ff, z, z_dot, self.dt_s, learn, fin)
        qt = kinematics.inverse_kinematics(self.geometry, zh, self.q_target)
        self.q_target = qt
        qh, qhd, qhdd = self.ref_filter.update(qt)
        out = IntentionOutput(ff, zh, qt, qh, qhd, qhdd)
        self.last = out
        return out
