"""Host-side safety supervision (pure: it is told what happened each cycle and says what to do).

The supervisor keeps counters per module and decides, each cycle, whether the session goes on,
holds, or stops, and why. It never reads time or touches the bus; the runtime feeds it. A
decision carries a one-line reason that names the module and the cause, and the exit code class
(a bus fault exits 3, a supervised fault 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from mrm_hil.config import ForceReaction, Profile
from mrm_hil.core import compliance
from mrm_hil.core.joint_state import JointState


class Verdict(Enum):
    ok = "ok"
    hold = "hold"  # safe hold: keep the arm where it is, do not follow the human
    stop = "stop"  # controlled stop (category 1), exit 4
    bus_stop = "bus_stop"  # the bus failed: stop, exit 3


@dataclass(frozen=True)
class Decision:
    verdict: Verdict
    reason: str = ""


OK = Decision(Verdict.ok)
MISMATCH_FILTER_GAIN = 0.05  # first-order low-pass per back-to-back sample: ~20 ms at 1 kHz


class JointCounters:
    """One joint's counters: column `index` of a JointState's rows (the compiled feedback step
    keeps the consecutive ones and the filtered mismatch in the steady state)."""

    __slots__ = ("_state", "_i")

    def __init__(self, state: JointState, index: int):
        self._state = state
        self._i = index


def _counter(row: str, kind: type) -> property:
    def get(self):
        return kind(getattr(self._state, row)[self._i])

    def put(self, value) -> None:
        getattr(self._state, row)[self._i] = value

    return property(get, put)


for _name in (
    "consecutive_lost",
    "lost_total",
    "rejected_total",  # duplicated, stale, reordered answers
    "crc_errors",
    "consecutive_implausible",
    "implausible_total",
    "saturated_total",
    "consecutive_mismatch",
):
    setattr(JointCounters, _name, _counter(_name, int))
JointCounters.filtered_mismatch = _counter("filtered_mismatch_nm", float)


@dataclass
class SupervisorCounters:
    joints: list[JointCounters]
    consecutive_overruns: int = 0
    overruns_total: int = 0
    nonfinite_total: int = 0
    force_over_safe_cycles: int = 0
    events: list[str] = field(default_factory=list)


class Supervisor:
    """Per-cycle checks of TARGETS.md's fault table; the runtime acts on the returned Decision."""

    def __init__(self, profile: Profile, state: JointState | None = None):
        """state: where the per-joint counters live (the runtime's JointState; default: its own)."""
        self.profile = profile
        self.s = profile.safety
        self.n = profile.n_joints
        self.names = [f"joint {i + 1} ({j.name}, node {j.node_id})" for i, j in enumerate(profile.joints)]
        self.joint_state = state if state is not None else JointState(self.n)
        self.counters = SupervisorCounters(joints=[JointCounters(self.joint_state, i) for i in range(self.n)])
        # The most the drive can twist: the torsion at the torque the motor can deliver, with a
        # margin; a larger disagreement between the encoders is a stuck or slipped encoder.
        self.max_torsion_rad = []
        self.low_stiffness = []
        # per joint, for the per-cycle checks (and the compiled step): (4x the speed limit, two link-encoder counts)
        self.step_bounds = tuple(
            (4.0 * j.speed_limit_rad_s, 2 * (2 * math.pi / (1 << j.link_encoder_bits))) for j in profile.joints
        )
        self._gear = tuple(j.gear_ratio for j in profile.joints)
        for j in profile.joints:
            p = compliance.DriveParams(
                j.gear_ratio, j.drive.k_f0_nm_per_rad, j.drive.c_f_per_nm, j.drive.k_w0_nm_per_rad, j.drive.c_w_per_nm
            )
            self.low_stiffness.append(compliance.low_torque_stiffness(p))
            self.max_torsion_rad.append(
                self.s.stuck_torsion_margin * compliance.torsion_from_torque(p, j.gear_ratio * j.torque_limit_nm)
            )

    # ------------------------------------------------------------------ inputs
    def feedback_missing(self, i: int) -> Decision:
        c = self.counters.joints[i]
        c.consecutive_lost += 1
        c.lost_total += 1
        if c.consecutive_lost > self.s.feedback_loss_limit:
            return Decision(
                Verdict.stop,
                f"{self.names[i]}: no feedback for {c.consecutive_lost} cycles in a row (limit {self.s.feedback_loss_limit}): "
                "module silent or its commands lost",
            )
        return OK

    def feedback_ok(self, i: int) -> None:
        self.counters.joints[i].consecutive_lost = 0

    def frame_rejected(self, i: int) -> None:
        self.counters.joints[i].rejected_total += 1

    def crc_error(self, i: int | None) -> Decision:
        indices = range(self.n) if i is None else [i]
        for k in indices:
            c = self.counters.joints[k]
            c.crc_errors += 1
            if c.crc_errors > self.s.crc_error_limit:
                return Decision(
                    Verdict.stop, f"{self.names[k]}: {c.crc_errors} corrupted frames (limit {self.s.crc_error_limit})"
                )
        return OK

    def encoder_step(self, i: int, dq_rad: float, dtheta_link_rad: float, period_s: float) -> Decision:
        """Plausibility of one step of the link angle and the link-referred motor angle.

        Returns ok (and the runtime uses the sample) or a Decision; while implausible but under
        the limit the verdict is `hold`, meaning: reject the sample, keep the last value.
        """
        # A step larger than 4x the speed limit allows over one period (plus two counts of
        # quantization) cannot be motion.
        rate, quantization = self.step_bounds[i]
        allowed = rate * period_s + quantization
        c = self.counters.joints[i]
        if abs(dq_rad) > allowed or abs(dtheta_link_rad) > allowed:
            c.consecutive_implausible += 1
            c.implausible_total += 1
            if c.consecutive_implausible > self.s.encoder_jump_limit:
                which = "link" if abs(dq_rad) > allowed else "motor"
                step = dq_rad if which == "link" else dtheta_link_rad
                return Decision(
                    Verdict.stop,
                    f"{self.names[i]}: {which} encoder jumped {step:+.4f} rad in one cycle "
                    f"({c.consecutive_implausible} implausible samples, limit {self.s.encoder_jump_limit})",
                )
            return Decision(Verdict.hold, "implausible encoder step")
        c.consecutive_implausible = 0
        return OK

    def torsion(self, i: int, torsion_rad: float) -> Decision:
        if abs(torsion_rad) > self.max_torsion_rad[i]:
            return Decision(
                Verdict.stop,
                f"{self.names[i]}: motor and link encoders disagree by {torsion_rad:+.5f} rad, more than the drive "
                f"can twist ({self.max_torsion_rad[i]:.5f} rad): stuck or slipped encoder",
            )
        return OK

    def torque_consistency(self, i: int, torsion_rad: float, motor_torque_nm: float) -> Decision:
        """The drive's torsion must carry roughly the torque the motor applies (gamma * u, within
        friction and the rotor's inertial torque). An encoder that freezes or slips while the arm
        moves breaks this at once; a gravity hold (torsion matching the holding torque) does not."""
        tau_drive = self.low_stiffness[i] * torsion_rad
        # low-passed (20 ms): the command also accelerates the rotor (I_m gamma^2 q_dd, tens of N*m
        # in a fast reversal), which never shows as torsion; a frozen encoder's mismatch grows and stays
        c = self.counters.joints[i]
        c.filtered_mismatch += MISMATCH_FILTER_GAIN * ((tau_drive - self._gear[i] * motor_torque_nm) - c.filtered_mismatch)
        mismatch = abs(c.filtered_mismatch)
        if mismatch > self.s.torque_mismatch_limit_nm:
            c.consecutive_mismatch += 1
            if c.consecutive_mismatch >= self.s.torque_mismatch_cycles:
                return Decision(
                    Verdict.stop,
                    f"{self.names[i]}: encoders disagree with the motor torque by {mismatch:.1f} N*m for "
                    f"{c.consecutive_mismatch} cycles (torsion {torsion_rad:+.2e} rad): stuck or slipped encoder",
                )
        else:
            c.consecutive_mismatch = 0
        return OK

    def module_fault(self, i: int, fault_code: int, fault_name: str) -> Decision:
        return Decision(Verdict.stop, f"{self.names[i]}: module reports fault {fault_code} ({fault_name})")

    def limits(self, q_rad, qd_rad_s) -> Decision:
        for i, j in enumerate(self.profile.joints):
            if not j.position_min_rad <= q_rad[i] <= j.position_max_rad:
                return Decision(
                    Verdict.stop,
                    f"{self.names[i]}: position {q_rad[i]:+.4f} rad outside [{j.position_min_rad}, {j.position_max_rad}]",
                )
            if abs(qd_rad_s[i]) > j.speed_limit_rad_s:
                return Decision(
                    Verdict.stop, f"{self.names[i]}: speed {qd_rad_s[i]:+.3f} rad/s above the limit {j.speed_limit_rad_s}"
                )
        return OK

    def finite(self, values, what: str) -> Decision:
        for v in values:
            if not math.isfinite(v):
                self.counters.nonfinite_total += 1
                return Decision(Verdict.stop, f"controller: non-finite {what} ({v}); torque replaced by the safe command")
        return OK

    def saturated(self, i: int) -> None:
        self.counters.joints[i].saturated_total += 1

    def interaction_force(self, force_n: float) -> Decision:
        if force_n > self.s.force_safe_n:
            self.counters.force_over_safe_cycles += 1
        if force_n > self.s.force_hard_limit_n:
            reason = f"interaction force {force_n:.1f} N above the hard limit {self.s.force_hard_limit_n} N"
            if self.s.force_reaction is ForceReaction.stop:
                return Decision(Verdict.stop, reason)
            return Decision(Verdict.hold, reason + ": compliant hold")
        return OK

    def cycle_timing(self, skipped_periods: int) -> Decision:
        c = self.counters
        if skipped_periods > 0:
            c.consecutive_overruns += 1
            c.overruns_total += skipped_periods
        else:
            c.consecutive_overruns = 0
        if c.consecutive_overruns >= 2 * self.s.overrun_limit:
            return Decision(Verdict.stop, f"loop: {c.consecutive_overruns} consecutive overruns persist after safe hold")
        if c.consecutive_overruns >= self.s.overrun_limit:
            return Decision(
                Verdict.hold, f"loop: {c.consecutive_overruns} consecutive overruns (limit {self.s.overrun_limit}): safe hold"
            )
        return OK
