"""Discrete filters for the control cycle (pure, plain floats, explicit dt).

Every filter is a small class holding its state; ``update(x)`` advances it by one period and
returns the new output; ``reset(...)`` puts it back to a known state. Coefficients are computed
in the constructor, and again by ``set_dt`` when the period changes, so the hot path is a few
float multiplications. ``step(x, dt_s)`` (LowPassVector, CriticalFilter2 and its vector)
advances once over another time with x held (the exact discretization of that step; the period's
coefficients are kept): a caller catching up over a gap without samples steps the gap with the
last input it had, then the period with the new one (intention.IntentionReference.update).

* :class:`LowPass1` - first-order low-pass, the exact (step-invariant) discretization of
  ``1/(tau*s + 1)``: ``y_k = y_{k-1} + a*(x_k - y_{k-1})`` with ``a = 1 - exp(-2*pi*f_c*dt)``.
* :class:`CriticalFilter2` - critically damped second-order filter
  ``omega^2/(s + omega)^2`` discretized exactly with a zero-order hold on the input. Its states
  are the filtered value and its derivative; the second derivative is
  ``omega^2*(x - y) - 2*omega*y_d`` evaluated after the step. Used for the joint reference
  q_hat (METHOD.md 9.3): it gives q_hat, q_hat_d and q_hat_dd without differentiating noise.
* :class:`FilteredDifferentiator` - velocity from sampled angles: the backward difference
  ``(x_k - x_{k-1})/dt`` passed through the first-order low-pass above, i.e.
  ``v_k = b*v_{k-1} + (1 - b)*(x_k - x_{k-1})/dt`` with ``b = exp(-2*pi*f_c*dt)``.
  Its transfer function is ``(1 - b)(1 - z^-1) / (dt*(1 - b z^-1))``: a differentiator at low
  frequency, a first-order roll-off above f_c, half a period of delay from the difference.
  :mod:`mrm_hil.control.stability` models exactly this filter (cut-offs
  :data:`DEFAULT_MOTOR_VELOCITY_CUTOFF_HZ` for theta_m, :data:`DEFAULT_LINK_VELOCITY_CUTOFF_HZ`
  for q), so the runtime must compute the controller's velocity inputs (``theta_m_d_rad_s``,
  ``qd_rad_s``) with it and these cut-offs.

Vector variants (:class:`LowPassVector`, :class:`CriticalFilter2Vector`,
:class:`DifferentiatorVector`) hold one scalar filter per channel and take/return tuples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "DEFAULT_MOTOR_VELOCITY_CUTOFF_HZ",
    "DEFAULT_LINK_VELOCITY_CUTOFF_HZ",
    "DEFAULT_VELOCITY_CUTOFF_HZ",
    "DEFAULT_FORCE_CUTOFF_HZ",
    "DEFAULT_REFERENCE_OMEGA_RAD_S",
    "LowPass1",
    "LowPassVector",
    "CriticalFilter2",
    "CriticalFilter2Vector",
    "FilteredDifferentiator",
    "DifferentiatorVector",
    "lowpass_coefficient",
]

#: Cut-off of the motor-encoder velocity filter (theta_m_d) the runtime uses and the stability
#: analysis models: the collocated velocity of s (METHOD.md 9.1).
DEFAULT_MOTOR_VELOCITY_CUTOFF_HZ = 200.0
#: Cut-off of the link-encoder velocity filter (q_d): Coriolis terms, z_dot, and the paper's literal
#: link-side velocity feedback in the analysis.
DEFAULT_LINK_VELOCITY_CUTOFF_HZ = 50.0
DEFAULT_VELOCITY_CUTOFF_HZ = DEFAULT_MOTOR_VELOCITY_CUTOFF_HZ
#: First-order low-pass on the estimated interaction force (METHOD.md 9.3: "near 5 Hz"). 8 Hz:
#: the intention loop's phase margin at the default human is ~27 deg (5 Hz: ~21 deg,
#: stability.intention_loop_margins) and in the emulated handshake force and intention errors
#: were slightly lower; with the RBF weights' leak the faster filter kept the loop bounded.
DEFAULT_FORCE_CUTOFF_HZ = 8.0
#: Natural frequency of the critically damped joint-reference filter (METHOD.md 9.3).
DEFAULT_REFERENCE_OMEGA_RAD_S = 30.0


def _check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not (dt > 0.0 and math.isfinite(dt)):
        raise ValueError(f"dt_s must be a positive finite number of seconds, got {dt_s!r}")
    return dt


def lowpass_coefficient(cutoff_hz: float | None, dt_s: float) -> float:
    """Pole of the discrete first-order low-pass: b = exp(-2*pi*f_c*dt); 0.0 means no filtering.

    ``cutoff_hz=None`` or ``math.inf`` gives b = 0 (output = input).
    """
    dt = _check_dt(dt_s)
    if cutoff_hz is None or math.isinf(cutoff_hz):
        return 0.0
    if not (cutoff_hz > 0.0):
        raise ValueError(f"cutoff_hz must be positive, got {cutoff_hz!r}")
    return math.exp(-2.0 * math.pi * float(cutoff_hz) * dt)


class LowPass1:
    """First-order low-pass, exact discretization: y_k = y_{k-1} + a*(x_k - y_{k-1})."""

    __slots__ = ("dt_s", "cutoff_hz", "a", "y")

    def __init__(self, cutoff_hz: float | None, dt_s: float, initial: float = 0.0):
        self.cutoff_hz = cutoff_hz
        self.set_dt(dt_s)
        self.y = float(initial)

    def set_dt(self, dt_s: float) -> None:
        """The period of the following updates (the state is kept)."""
        self.dt_s = _check_dt(dt_s)
        self.a = 1.0 - lowpass_coefficient(self.cutoff_hz, dt_s)

    def reset(self, value: float = 0.0) -> None:
        self.y = float(value)

    def update(self, x: float) -> float:
        y = self.y + self.a * (x - self.y)
        self.y = y
        return y

    @property
    def value(self) -> float:
        return self.y


class LowPassVector:
    """n independent :class:`LowPass1` channels with the same cut-off; tuples in and out."""

    __slots__ = ("n", "cutoff_hz", "a", "y")

    def __init__(self, n: int, cutoff_hz: float | None, dt_s: float, initial: Sequence[float] | None = None):
        self.n = int(n)
        self.cutoff_hz = cutoff_hz
        self.set_dt(dt_s)
        self.y = [0.0] * self.n
        self.reset(initial)

    def set_dt(self, dt_s: float) -> None:
        """The period of the following updates (the state is kept)."""
        self.a = 1.0 - lowpass_coefficient(self.cutoff_hz, dt_s)

    def reset(self, values: Sequence[float] | None = None) -> None:
        if values is None:
            self.y = [0.0] * self.n
        else:
            if len(values) != self.n:
                raise ValueError(f"expected {self.n} values, got {len(values)}")
            self.y = [float(v) for v in values]

    def update(self, x: Sequence[float]) -> tuple[float, ...]:
        a = self.a
        y = self.y
        for i in range(self.n):
            y[i] += a * (x[i] - y[i])
        return tuple(y)

    def step(self, x: Sequence[float], dt_s: float) -> tuple[float, ...]:
        """One update over dt_s with x held (exact); the period's coefficient is kept."""
        a = 1.0 - lowpass_coefficient(self.cutoff_hz, dt_s)
        y = self.y
        for i in range(self.n):
            y[i] += a * (x[i] - y[i])
        return tuple(y)

    @property
    def value(self) -> tuple[float, ...]:
        return tuple(self.y)


def _critical_coefficients(w: float, h: float) -> tuple[float, float, float, float, float, float]:
    """(a11, a12, a21, a22, b1, b2) of CriticalFilter2's exact ZOH step of h seconds."""
    e = math.exp(-w * h)
    return (e * (1.0 + w * h), e * h, -e * w * w * h, e * (1.0 - w * h), 1.0 - e * (1.0 + w * h), w * w * h * e)


class CriticalFilter2:
    """Critically damped 2nd-order filter omega^2/(s+omega)^2, exact ZOH discretization.

    State (y, y_d). With h = dt, e = exp(-omega*h)::

        y'   = e*((1 + w h) y + h y_d)            + (1 - e*(1 + w h)) x
        y_d' = e*(-w^2 h y + (1 - w h) y_d)        + w^2 h e x
        y_dd = w^2 (x - y') - 2 w y_d'

    A constant input x is reached without overshoot; y_dd is the model's acceleration at the end
    of the step for the held input (consistent with the states, no numerical differentiation).
    """

    __slots__ = ("dt_s", "omega", "_a11", "_a12", "_a21", "_a22", "_b1", "_b2", "_w2", "_2w", "y", "yd", "ydd")

    def __init__(self, omega_rad_s: float, dt_s: float, initial: float = 0.0):
        self.dt_s = h = _check_dt(dt_s)
        w = float(omega_rad_s)
        if not (w > 0.0 and math.isfinite(w)):
            raise ValueError(f"omega_rad_s must be positive, got {omega_rad_s!r}")
        self.omega = w
        self._w2 = w * w
        self._2w = 2.0 * w
        self.set_dt(h)
        self.y = float(initial)
        self.yd = 0.0
        self.ydd = 0.0

    def set_dt(self, dt_s: float) -> None:
        """The period of the following updates (the state is kept): the exact discretization
        for that step, so a filter stepped over the time that really passed stays on time."""
        self.dt_s = h = _check_dt(dt_s)
        self._a11, self._a12, self._a21, self._a22, self._b1, self._b2 = _critical_coefficients(self.omega, h)

    def reset(self, value: float = 0.0, derivative: float = 0.0) -> None:
        self.y = float(value)
        self.yd = float(derivative)
        self.ydd = 0.0

    def update(self, x: float) -> tuple[float, float, float]:
        """Advance one period with input x; returns (value, derivative, second derivative)."""
        y, yd = self.y, self.yd
        y_new = self._a11 * y + self._a12 * yd + self._b1 * x
        yd_new = self._a21 * y + self._a22 * yd + self._b2 * x
        ydd = self._w2 * (x - y_new) - self._2w * yd_new
        self.y, self.yd, self.ydd = y_new, yd_new, ydd
        return y_new, yd_new, ydd

    def step(self, x: float, dt_s: float) -> tuple[float, float, float]:
        """One update over dt_s with x held (exact); the period's coefficients are kept."""
        a11, a12, a21, a22, b1, b2 = _critical_coefficients(self.omega, _check_dt(dt_s))
        y, yd = self.y, self.yd
        y_new = a11 * y + a12 * yd + b1 * x
        yd_new = a21 * y + a22 * yd + b2 * x
        ydd = self._w2 * (x - y_new) - self._2w * yd_new
        self.y, self.yd, self.ydd = y_new, yd_new, ydd
        return y_new, yd_new, ydd


class CriticalFilter2Vector:
    """n channels of :class:`CriticalFilter2` with one omega; returns three tuples."""

    __slots__ = ("n", "_f")

    def __init__(self, n: int, omega_rad_s: float, dt_s: float, initial: Sequence[float] | None = None):
        self.n = int(n)
        self._f = [CriticalFilter2(omega_rad_s, dt_s) for _ in range(self.n)]
        self.reset(initial)

    def set_dt(self, dt_s: float) -> None:
        for f in self._f:
            f.set_dt(dt_s)

    def reset(self, values: Sequence[float] | None = None, derivatives: Sequence[float] | None = None) -> None:
        for i, f in enumerate(self._f):
            f.reset(0.0 if values is None else values[i], 0.0 if derivatives is None else derivatives[i])

    def update(self, x: Sequence[float]) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        ys = []
        yds = []
        ydds = []
        for i, f in enumerate(self._f):
            y, yd, ydd = f.update(x[i])
            ys.append(y)
            yds.append(yd)
            ydds.append(ydd)
        return tuple(ys), tuple(yds), tuple(ydds)

    def step(self, x: Sequence[float], dt_s: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """One update over dt_s with x held (exact); the period's coefficients are kept."""
        out = [f.step(x[i], dt_s) for i, f in enumerate(self._f)]
        return tuple(o[0] for o in out), tuple(o[1] for o in out), tuple(o[2] for o in out)

    @property
    def value(self) -> tuple[float, ...]:
        return tuple(f.y for f in self._f)


class FilteredDifferentiator:
    """Velocity of a sampled angle: backward difference, then a first-order low-pass.

    ``v_k = b*v_{k-1} + (1 - b)*(x_k - x_{k-1})/dt``, ``b = exp(-2*pi*cutoff_hz*dt)``
    (``cutoff_hz=None``: the plain backward difference). The first sample after ``reset`` only
    stores x and returns the initial velocity. ``wrap_rad`` (e.g. 2*pi) makes the difference
    modular, for an angle that wraps; leave it None for unwrapped angles.
    """

    __slots__ = ("dt_s", "cutoff_hz", "b", "_gain", "wrap_rad", "_x_prev", "v")

    def __init__(self, cutoff_hz: float | None, dt_s: float, wrap_rad: float | None = None):
        self.dt_s = _check_dt(dt_s)
        self.cutoff_hz = cutoff_hz
        self.b = lowpass_coefficient(cutoff_hz, dt_s)
        self._gain = (1.0 - self.b) / self.dt_s
        self.wrap_rad = None if wrap_rad is None else float(wrap_rad)
        self._x_prev: float | None = None
        self.v = 0.0

    def reset(self, x: float | None = None, velocity: float = 0.0) -> None:
        self._x_prev = None if x is None else float(x)
        self.v = float(velocity)

    def update(self, x: float) -> float:
        xp = self._x_prev
        self._x_prev = x
        if xp is None:
            return self.v
        dx = x - xp
        w = self.wrap_rad
        if w is not None:
            dx = (dx + 0.5 * w) % w - 0.5 * w
        v = self.b * self.v + self._gain * dx
        self.v = v
        return v

    @property
    def value(self) -> float:
        return self.v


class DifferentiatorVector:
    """n channels of :class:`FilteredDifferentiator` (the same arithmetic); tuples in and out.

    The state is two rows, the previous samples (NaN: none yet) and the velocities: its own, or
    rows given by the caller (the runtime's JointState, shared with the compiled feedback step).
    """

    __slots__ = ("n", "dt_s", "cutoff_hz", "b", "gain", "wrap_rad", "_x_prev", "_v")

    def __init__(self, n: int, cutoff_hz: float | None, dt_s: float, wrap_rad: float | None = None,
                 rows: tuple[np.ndarray, np.ndarray] | None = None):
        self.n = int(n)
        self.dt_s = _check_dt(dt_s)
        self.cutoff_hz = cutoff_hz
        self.b = lowpass_coefficient(cutoff_hz, dt_s)
        self.gain = (1.0 - self.b) / self.dt_s
        self.wrap_rad = None if wrap_rad is None else float(wrap_rad)
        if rows is None:
            rows = (np.full(self.n, np.nan), np.zeros(self.n))
        self._x_prev, self._v = rows
        self.reset()

    def reset(self, x: Sequence[float] | None = None, velocity: Sequence[float] | None = None) -> None:
        self._x_prev[:] = np.nan if x is None else [float(v) for v in x]
        self._v[:] = 0.0 if velocity is None else [float(v) for v in velocity]

    def update(self, x: Sequence[float]) -> tuple[float, ...]:
        return tuple(self.update_channel(i, x[i]) for i in range(self.n))

    def update_channel(self, i: int, x: float) -> float:
        """One channel only (a joint whose sample arrived while another's did not)."""
        xp = float(self._x_prev[i])
        self._x_prev[i] = x
        if xp != xp:  # no previous sample
            return float(self._v[i])
        dx = x - xp
        w = self.wrap_rad
        if w is not None:
            dx = (dx + 0.5 * w) % w - 0.5 * w
        v = self.b * float(self._v[i]) + self.gain * dx
        self._v[i] = v
        return v

    @property
    def value(self) -> tuple[float, ...]:
        return tuple(self._v.tolist())
