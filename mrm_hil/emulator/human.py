"""The emulated human: a limb impedance at the end effector and a hidden handshake intention.

METHOD.md section 3, eq. 26, per task axis (x, y) in the base frame:

    f_h = G_H(t) * (z_Hd(t) - z) - C_H(t) * z_dot

f_h is the force the human applies to the robot's hand (no moment). The intention z_Hd(t) starts
at the initial hand position z0, ramps in over ramp_in_s with a C2 smoothstep (so neither the
force nor its rate jumps at t = 0), then pumps up and down (a handshake) along a seeded, slightly
tilted direction with a slowly drifting amplitude and phase. G_H and C_H vary slowly around their
base values.

Everything is closed form in t: the seed is spent once, in make_human, on the drift frequencies,
phases and the tilt; nothing random is stepped in time. The same seed therefore gives the same
trajectory bit for bit, whatever the integrator's sub-steps or the order of evaluation. The
time functions are numba-compiled so the plant can call them inside its sub-steps, and are
equally callable from Python.
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass, fields

import numpy as np
from numba import njit

__all__ = [
    "HumanParams", "make_human", "intention", "impedance", "time_terms", "limb_force", "human_force",
    "HUMAN_PARAM_COUNT",
]


@dataclass(frozen=True)
class HumanParams:
    """Every number the human's closed-form trajectory needs (fields in as_array() order)."""

    G_H_n_per_m: float = 300.0
    C_H_ns_per_m: float = 12.0
    # Slow variation of the limb impedance: value(t) = base * (1 + rel * sin(2 pi f t + phase)).
    G_H_variation_rel: float = 0.0
    G_H_variation_hz: float = 0.1
    G_H_variation_phase_rad: float = 0.0
    C_H_variation_rel: float = 0.0
    C_H_variation_hz: float = 0.1
    C_H_variation_phase_rad: float = 0.0
    # Intention: z0 + ramp(t) * A(t) * sin(phase(t)) * (cos direction, sin direction).
    amplitude_m: float = 0.05
    frequency_hz: float = 1.0
    direction_rad: float = 0.5 * math.pi
    ramp_in_s: float = 1.0
    amplitude_drift_rel: float = 0.0
    amplitude_drift_hz: float = 0.1
    amplitude_drift_phase_rad: float = 0.0
    phase_drift_rad: float = 0.0
    phase_drift_hz: float = 0.1
    phase_drift_phase_rad: float = 0.0
    z0_x_m: float = 0.0
    z0_y_m: float = 0.0
    # The human's time 0 on the plant's clock: before it the intention rests at z0. An emulator
    # process that runs before a host appears starts its human with each host session, so that
    # nobody shakes a braked arm while it is homed.
    t_origin_s: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = float(getattr(self, f.name))
            if not math.isfinite(value):
                raise ValueError(f"HumanParams.{f.name} must be finite, got {value!r}")
            object.__setattr__(self, f.name, value)
        if self.G_H_n_per_m < 0.0 or self.C_H_ns_per_m < 0.0:
            raise ValueError("the limb's stiffness and damping must be non-negative")
        if not 0.0 <= self.G_H_variation_rel < 1.0 or not 0.0 <= self.C_H_variation_rel < 1.0:
            raise ValueError("relative impedance variations must lie in [0, 1)")
        if self.ramp_in_s < 0.0 or self.amplitude_m < 0.0 or self.frequency_hz < 0.0:
            raise ValueError("ramp_in_s, amplitude_m and frequency_hz must be non-negative")

    def as_array(self) -> np.ndarray:
        """float64 array, the layout intention() and human_force() read: the fields in order, then
        cos and sin of direction_rad and sin(phase_drift_phase_rad), constants computed once
        instead of at every sub-step."""
        derived = (math.cos(self.direction_rad), math.sin(self.direction_rad), math.sin(self.phase_drift_phase_rad))
        return np.array(astuple(self) + derived, dtype=np.float64)


HUMAN_PARAM_COUNT = len(fields(HumanParams)) + 3

# Indices into the parameter array (field order of HumanParams).
_G, _C, _GV, _GF, _GP, _CV, _CF, _CP, _A, _F, _DIR, _RAMP, _AD, _ADF, _ADP, _PD, _PDF, _PDP, _X0, _Y0, _T0 = range(21)
_COS_DIR, _SIN_DIR, _SIN_PDP = range(21, 24)
assert HUMAN_PARAM_COUNT == 24


def make_human(
    seed: int,
    z0,
    G_H_n_per_m: float = 300.0,
    C_H_ns_per_m: float = 12.0,
    amplitude_m: float = 0.05,
    frequency_hz: float = 1.0,
    ramp_in_s: float = 1.0,
    impedance_variation_rel: float = 0.15,
    tilt_sd_rad: float = 0.15,
    amplitude_drift_rel: float = 0.1,
    phase_drift_rad: float = 0.3,
) -> HumanParams:
    """A seeded handshake human starting at hand position z0 = (x, y) in m.

    The seed draws: the tilt of the pumping direction from vertical (normal, sd tilt_sd_rad,
    clipped at 2.5 sd), the frequencies (0.05-0.2 Hz, i.e. slow against the 0.5-1.5 Hz handshake)
    and phases of the impedance variations and of the amplitude and phase drifts. The relative
    variations use the given magnitudes. METHOD.md 8 defaults: G_H 300 N/m, C_H 12 N·s/m, 1 Hz, 5 cm.
    """
    rng = np.random.default_rng(int(seed))
    tilt = float(np.clip(rng.normal(0.0, 1.0), -2.5, 2.5)) * tilt_sd_rad

    def slow_hz() -> float:
        return float(rng.uniform(0.05, 0.2))

    def phase() -> float:
        return float(rng.uniform(0.0, 2.0 * math.pi))

    return HumanParams(
        G_H_n_per_m=G_H_n_per_m,
        C_H_ns_per_m=C_H_ns_per_m,
        G_H_variation_rel=impedance_variation_rel,
        G_H_variation_hz=slow_hz(),
        G_H_variation_phase_rad=phase(),
        C_H_variation_rel=impedance_variation_rel,
        C_H_variation_hz=slow_hz(),
        C_H_variation_phase_rad=phase(),
        amplitude_m=amplitude_m,
        frequency_hz=frequency_hz,
        direction_rad=0.5 * math.pi + tilt,
        ramp_in_s=ramp_in_s,
        amplitude_drift_rel=amplitude_drift_rel,
        amplitude_drift_hz=slow_hz(),
        amplitude_drift_phase_rad=phase(),
        phase_drift_rad=phase_drift_rad,
        phase_drift_hz=slow_hz(),
        phase_drift_phase_rad=phase(),
        z0_x_m=float(z0[0]),
        z0_y_m=float(z0[1]),
    )


@njit(cache=True)
def _ramp(t: float, ramp_s: float) -> float:
    """C2 smoothstep 10u^3 - 15u^4 + 6u^5 from 0 at t <= 0 to 1 at t >= ramp_s."""
    if t <= 0.0:
        return 0.0
    if t >= ramp_s:
        return 1.0
    u = t / ramp_s
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


@njit(cache=True)
def intention(t: float, pa) -> tuple:
    """Hidden intention z_Hd(t) = (x, y) in m; pa is HumanParams.as_array()."""
    two_pi = 2.0 * math.pi
    t = t - pa[_T0]
    amp = pa[_A] * (1.0 + pa[_AD] * math.sin(two_pi * pa[_ADF] * t + pa[_ADP]))
    # The phase drift is zero at t = 0, so every seed starts the oscillation in the same phase.
    ph = two_pi * pa[_F] * t + pa[_PD] * (math.sin(two_pi * pa[_PDF] * t + pa[_PDP]) - pa[_SIN_PDP])
    s = _ramp(t, pa[_RAMP]) * amp * math.sin(ph)
    return (pa[_X0] + s * pa[_COS_DIR], pa[_Y0] + s * pa[_SIN_DIR])


@njit(cache=True)
def impedance(t: float, pa) -> tuple:
    """(G_H in N/m, C_H in N·s/m) at time t."""
    two_pi = 2.0 * math.pi
    t = t - pa[_T0]
    g = pa[_G] * (1.0 + pa[_GV] * math.sin(two_pi * pa[_GF] * t + pa[_GP]))
    c = pa[_C] * (1.0 + pa[_CV] * math.sin(two_pi * pa[_CF] * t + pa[_CP]))
    return (g, c)


@njit(cache=True)
def time_terms(t: float, pa) -> tuple:
    """(x_Hd, y_Hd, G_H, C_H) at time t: the part of eq. 26 that depends on t only.

    The plant evaluates it once per distinct RK4 stage time (3 per sub-step, not 4) and applies
    limb_force to each stage's hand state.
    """
    xd, yd = intention(t, pa)
    g, c = impedance(t, pa)
    return (xd, yd, g, c)


@njit(cache=True)
def limb_force(xd: float, yd: float, g: float, c: float, zx: float, zy: float, zdx: float, zdy: float) -> tuple:
    """Eq. 26 given the time terms: (G (x_Hd - x) - C x_dot, G (y_Hd - y) - C y_dot)."""
    return (g * (xd - zx) - c * zdx, g * (yd - zy) - c * zdy)


@njit(cache=True)
def human_force(t: float, z, z_d, pa) -> tuple:
    """Force (fx, fy) in N the human applies at the hand (eq. 26); z, z_d: hand (x, y) and velocity."""
    xd, yd, g, c = time_terms(t, pa)
    return limb_force(xd, yd, g, c, z[0], z[1], z_d[0], z_d[1])
