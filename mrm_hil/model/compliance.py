"""Harmonic-drive compliance law of METHOD.md section 2 (eqs. 9, 11, 12, 13 as corrected there).

    flexspline:      dtheta_f = arctan(c_f * tau_f) / (c_f * k_f0)                          (eq. 9)
    wave generator:  dtheta_w = sgn(tau_w) * (1 - exp(-c_w*|tau_w|)) / (c_w * k_w0)         (eq. 11)
    total torsion:   dtheta   = dtheta_w / gamma + dtheta_f                                 (eq. 12)

dtheta = theta_m/gamma - q is link side (rad), tau_f is the link-side flexspline torque and
tau_w the motor-side wave-generator torque (N·m). In the static relation (eq. 2) tau_w = tau_f/gamma,
which makes dtheta(tau_f) a function of tau_f alone: odd, strictly increasing and bounded, with
|dtheta| < pi/(2 c_f k_f0) + 1/(gamma c_w k_w0). Its exact inverse is found by Newton's method on
s = arctan(c_f*tau_f), in which the law is nearly linear (the wave-generator term is small and
saturating), so 2-3 steps from a warm start reach machine precision.

Pure Python floats: the estimator calls estimate_torque_eq13 per joint every 1 ms cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "DriveParams",
    "torsion_from_torque",
    "torque_from_torsion",
    "torsion_torque_derivative",
    "low_torque_stiffness",
    "max_torsion_rad",
    "complementary_energy_j",
    "estimate_torque_eq13",
]

_HALF_PI = 0.5 * math.pi


@dataclass(frozen=True)
class DriveParams:
    """Compliance-law parameters of one harmonic drive (METHOD.md 2; values in section 8).

    gear_ratio: gamma (>= 1); k_f0_nm_per_rad, c_f_per_nm: flexspline low-torque stiffness
    (link side) and arctan shape; k_w0_nm_per_rad, c_w_per_nm: wave-generator low-torque
    stiffness and shape (motor side).
    """

    gear_ratio: float
    k_f0_nm_per_rad: float
    c_f_per_nm: float
    k_w0_nm_per_rad: float
    c_w_per_nm: float

    def __post_init__(self) -> None:
        for name in ("gear_ratio", "k_f0_nm_per_rad", "c_f_per_nm", "k_w0_nm_per_rad", "c_w_per_nm"):
            value = float(getattr(self, name))
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"DriveParams.{name} must be positive and finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.gear_ratio < 1.0:
            raise ValueError(f"DriveParams.gear_ratio must be >= 1, got {self.gear_ratio!r}")


def _wave_torsion_link(p: DriveParams, tau_w_nm: float) -> float:
    """Wave-generator torsion referred to the link side: dtheta_w / gamma (corrected eq. 11)."""
    mag = (1.0 - math.exp(-p.c_w_per_nm * abs(tau_w_nm))) / (p.gear_ratio * p.c_w_per_nm * p.k_w0_nm_per_rad)
    return mag if tau_w_nm >= 0.0 else -mag


def torsion_from_torque(p: DriveParams, tau_f_nm: float) -> float:
    """Torsion dtheta (rad, link side) that carries flexspline torque tau_f (eq. 12, tau_w = tau_f/gamma)."""
    return math.atan(p.c_f_per_nm * tau_f_nm) / (p.c_f_per_nm * p.k_f0_nm_per_rad) + _wave_torsion_link(
        p, tau_f_nm / p.gear_ratio
    )


def torsion_torque_derivative(p: DriveParams, tau_f_nm: float) -> float:
    """Compliance d(dtheta)/d(tau_f) in rad/(N·m) at tau_f (static relation)."""
    cf_tau = p.c_f_per_nm * tau_f_nm
    return 1.0 / (p.k_f0_nm_per_rad * (1.0 + cf_tau * cf_tau)) + math.exp(
        -p.c_w_per_nm * abs(tau_f_nm) / p.gear_ratio
    ) / (p.gear_ratio * p.gear_ratio * p.k_w0_nm_per_rad)


def low_torque_stiffness(p: DriveParams) -> float:
    """d tau_f / d dtheta at zero torque, N·m/rad: 1 / (1/k_f0 + 1/(gamma^2 k_w0))."""
    return 1.0 / (1.0 / p.k_f0_nm_per_rad + 1.0 / (p.gear_ratio * p.gear_ratio * p.k_w0_nm_per_rad))


def max_torsion_rad(p: DriveParams) -> float:
    """Supremum of |dtheta| over all torques: the law's torsion range (open interval)."""
    return _HALF_PI / (p.c_f_per_nm * p.k_f0_nm_per_rad) + 1.0 / (
        p.gear_ratio * p.c_w_per_nm * p.k_w0_nm_per_rad
    )


def complementary_energy_j(p: DriveParams, tau_f_nm: float) -> float:
    """Integral of dtheta(tau) dtau from 0 to tau_f, in J (closed form).

    The spring's potential energy at torque tau_f is tau_f*dtheta(tau_f) - this value; the plant's
    energy check uses the same identity.
    """
    c = p.c_f_per_nm
    t = abs(tau_f_nm)
    flex = (t * math.atan(c * t) - math.log1p((c * t) ** 2) / (2.0 * c)) / (c * p.k_f0_nm_per_rad)
    a = p.c_w_per_nm / p.gear_ratio
    wave = (t + math.expm1(-a * t) / a) / (p.gear_ratio * p.c_w_per_nm * p.k_w0_nm_per_rad)
    return flex + wave


def torque_from_torsion(p: DriveParams, dtheta_rad: float, tau_guess_nm: float = 0.0) -> float:
    """Exact inverse of torsion_from_torque: the torque tau_f (N·m) that produces torsion dtheta.

    Safeguarded Newton on s = arctan(c_f*tau_f) in (-pi/2, pi/2): every step keeps a bracket that
    holds the root and falls back to bisection if Newton leaves it, so it always converges.
    tau_guess_nm warm-starts it (the previous cycle's torque). Raises ValueError when |dtheta| is
    outside the law's range (max_torsion_rad): no finite torque twists the drive that far.
    """
    dtheta = float(dtheta_rad)
    if dtheta == 0.0:
        return 0.0
    if abs(dtheta) >= max_torsion_rad(p):
        raise ValueError(
            f"torsion {dtheta!r} rad is outside the compliance law's range +-{max_torsion_rad(p)!r} rad"
        )
    # Solve for |dtheta| and restore the sign (the law is odd): one bracket side is then 0.
    sign = 1.0 if dtheta > 0.0 else -1.0
    target = abs(dtheta)
    ck = p.c_f_per_nm * p.k_f0_nm_per_rad
    w_max = 1.0 / (p.gear_ratio * p.c_w_per_nm * p.k_w0_nm_per_rad)
    # G(s) = s/ck + W(tan(s)/(c_f gamma)) - target, increasing in s; W in [0, w_max) for s >= 0.
    lo = max(0.0, ck * (target - w_max))
    hi = min(_HALF_PI, ck * target)
    s = math.atan(p.c_f_per_nm * abs(tau_guess_nm))
    if not lo <= s <= hi:
        s = ck * (target - 0.5 * w_max)
        s = min(max(s, lo), hi)
    inv_cf_gamma = 1.0 / (p.c_f_per_nm * p.gear_ratio)
    wave_gain = 1.0 / (p.gear_ratio * p.gear_ratio * p.k_w0_nm_per_rad * p.c_f_per_nm)
    for _ in range(100):
        tan_s = math.tan(s)
        tau_w = tan_s * inv_cf_gamma
        e = math.exp(-p.c_w_per_nm * tau_w)
        g = s / ck + (1.0 - e) * w_max - target
        if g > 0.0:
            hi = s
        else:
            lo = s
        dg = 1.0 / ck + e * (1.0 + tan_s * tan_s) * wave_gain
        s_new = s - g / dg
        if not lo < s_new < hi:
            s_new = 0.5 * (lo + hi)
        if abs(s_new - s) <= 1e-15 * abs(s_new) or hi - lo <= 1e-15 * hi:
            s = s_new
            break
        s = s_new
    return sign * math.tan(s) / p.c_f_per_nm


def estimate_torque_eq13(
    p: DriveParams, dtheta_rad: float, tau_w_nm: float, max_tan_argument_rad: float = 1.5
) -> tuple:
    """Eq. 13 (corrected): tau_f_hat from the measured torsion and a given wave-generator torque.

        tau_f_hat = tan(c_f k_f0 (dtheta - sgn(tau_w)(1 - exp(-c_w|tau_w|))/(gamma c_w k_w0))) / c_f

    tau_w_nm is the caller's choice (last commanded motor torque minus the friction estimate, eq. 3,
    or the previous estimate / gamma); with the true tau_w = tau_f/gamma this is the exact inverse
    of torsion_from_torque. The tan argument is clamped to +-max_tan_argument_rad (default 1.5 rad,
    i.e. |tau| <= tan(1.5)/c_f ~ 520 N·m with the default c_f, far beyond the rated torque) so a
    bad sample cannot produce an unbounded torque. Returns (tau_f_hat_nm, clamped).
    """
    if not 0.0 < max_tan_argument_rad < _HALF_PI:
        raise ValueError("max_tan_argument_rad must lie in (0, pi/2)")
    arg = p.c_f_per_nm * p.k_f0_nm_per_rad * (dtheta_rad - _wave_torsion_link(p, tau_w_nm))
    clamped = False
    if arg > max_tan_argument_rad:
        arg = max_tan_argument_rad
        clamped = True
    elif arg < -max_tan_argument_rad:
        arg = -max_tan_argument_rad
        clamped = True
    return math.tan(arg) / p.c_f_per_nm, clamped
