"""Host-side reconstruction of joint angles from the two encoders (pure, no I/O).

A drive reports the low bits of its 32-bit motor counter (as many as its protocol carries:
HostLink.motor_count_bits) and the raw single-turn link count. Here they become continuous
angles (the rule: host/sample_rules.py unwrap_sample): the motor count is unwrapped to the
nearest full count, the link angle across the single-turn boundary, both are centred in their
quantization step (an encoder floors; adding half a count removes the -1/2 count bias from the
torsion), and homing fixes the motor counter so that theta_m/gamma - q is the true torsion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mrm_hil.host import sample_rules
from mrm_hil.host.joint_state import JointState

TWO_PI = 2.0 * math.pi
MOTOR_COUNTER_BITS = 32


@dataclass(frozen=True)
class EncoderSpec:
    motor_counts_per_rev: int
    link_bits: int
    link_zero_count: int
    gear_ratio: float

    @property
    def link_counts_per_rev(self) -> int:
        return 1 << self.link_bits

    @property
    def link_rad_per_count(self) -> float:
        return TWO_PI / self.link_counts_per_rev

    @property
    def motor_rad_per_count(self) -> float:
        return TWO_PI / self.motor_counts_per_rev


def home_count(spec: EncoderSpec, q_rad: float, torsion_rad: float) -> int:
    """SET_HOME argument: the 32-bit counter value meaning theta_m = gamma*(q + torsion)."""
    # The counter floors; the host adds half a count when reading, so aim half a count lower.
    counts = math.floor(spec.gear_ratio * (q_rad + torsion_rad) / spec.motor_rad_per_count)
    return counts % (1 << MOTOR_COUNTER_BITS)


def signed32(value: int) -> int:
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >= 1 << 31 else value


class JointTracker:
    """Continuous q and theta_m of one joint from successive feedback frames.

    Its state is column `index` of a JointState (the runtime's, shared with the compiled
    feedback step), or of one of its own."""

    def __init__(self, spec: EncoderSpec, state: JointState | None = None, index: int = 0,
                 motor_field_bits: int = MOTOR_COUNTER_BITS):
        self.spec = spec
        self.motor_field_bits = motor_field_bits
        self._state = state if state is not None else JointState(1)
        self._i = index
        self._pending: tuple[int, float, int] = (0, 0.0, 0)

    @property
    def homed(self) -> bool:
        return bool(self._state.tracker_homed[self._i])

    def set_home(self, home_counter_value: int) -> None:
        """After SET_HOME: the counter's full value at this instant is home_counter_value."""
        self._state.motor_full[self._i] = signed32(home_counter_value)
        self._state.tracker_homed[self._i] = True

    def peek(self, raw_motor: int, raw_link_count: int) -> tuple[float, float]:
        """(theta_m_rad, q_rad) of a new frame, without accepting it yet (plausibility checks):
        commit() accepts it, a later peek() forgets it."""
        st, i, spec = self._state, self._i, self.spec
        full, single, turns, theta_m, q = sample_rules.unwrap_sample(
            raw_motor, raw_link_count, int(st.motor_full[i]), float(st.link_last_rad[i]), int(st.link_turns[i]),
            1 << self.motor_field_bits, spec.link_zero_count, spec.link_counts_per_rev, spec.motor_rad_per_count,
            spec.link_rad_per_count)
        self._pending = (full, single, turns)
        return theta_m, q

    def commit(self) -> None:
        """Accept the frame of the last peek()."""
        st, i = self._state, self._i
        st.motor_full[i], st.link_last_rad[i], st.link_turns[i] = self._pending

    def update(self, raw_motor: int, raw_link_count: int) -> tuple[float, float]:
        """(theta_m_rad, q_rad) for a new frame, accepted; both continuous across wraps."""
        angles = self.peek(raw_motor, raw_link_count)
        self.commit()
        return angles
