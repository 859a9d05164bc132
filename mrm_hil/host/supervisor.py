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
from mrm_hil.model import compliance
from mrm_hil.host import sample_rules
from mrm_hil.host.joint_state import JointState
from mrm_hil.protocol.types import DriveFlag


class Verdict(Enum):
    ok = "ok"
    hold = "hold"  # safe hold: keep the arm where it is, do not follow the human
    stop = "stop"  # controlled stop (category 1), exit 4
    bus_stop = "bus_stop"  # the bus failed: stop, exit 3


@dataclass(frozen=True)
class Decision:
    verdict: Verdict
    reason: str = ""
    # what failed, as (kind, joint index or -1): a controlled stop compares the causes of later
    # decisions with the one that began it (a new cause during a stop escalates it)
    cause: tuple = ()


OK = Decision(Verdict.ok)
# the drive flags a running session requires or forbids, by name (the reasons name them)
_FLAG_NAMES = tuple((int(f), f.name.lower()) for f in (DriveFlag.ENABLED, DriveFlag.BRAKE_ENGAGED, DriveFlag.FAULT,
                                                       DriveFlag.HOMED, DriveFlag.COMMAND_TIMEOUT))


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
    """Per-cycle checks of the fault table (docs/SAFETY.md); the runtime acts on the returned Decision."""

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
        self._rotor_inertia_link = tuple(j.motor_inertia_kg_m2 * j.gear_ratio**2 for j in profile.joints)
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
                ("feedback", i),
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
                    Verdict.stop, f"{self.names[k]}: {c.crc_errors} corrupted frames (limit {self.s.crc_error_limit})",
                    ("feedback", k),
                )
        return OK

    def encoder_step(self, i: int, dq_rad: float, dtheta_link_rad: float, elapsed_s: float) -> Decision:
        """Plausibility of one step of the link angle and the link-referred motor angle over
        elapsed_s (host/sample_rules.py sample_elapsed_s).

        Returns ok (and the runtime uses the sample) or a Decision; while implausible but under
        the limit the verdict is `hold`, meaning: reject the sample, keep the last value.
        """
        rate, quantization = self.step_bounds[i]
        which = sample_rules.implausible_step(dq_rad, dtheta_link_rad, rate, quantization, elapsed_s)
        c = self.counters.joints[i]
        if which != sample_rules.STEP_PLAUSIBLE:
            c.consecutive_implausible += 1
            c.implausible_total += 1
            if c.consecutive_implausible > self.s.encoder_jump_limit:
                encoder, step = ("link", dq_rad) if which == sample_rules.LINK_STEP else ("motor", dtheta_link_rad)
                return Decision(
                    Verdict.stop,
                    f"{self.names[i]}: {encoder} encoder jumped {step:+.4f} rad in one cycle "
                    f"({c.consecutive_implausible} implausible samples, limit {self.s.encoder_jump_limit})",
                    ("encoder", i),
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
                ("encoder", i),
            )
        return OK

    def torque_consistency(self, i: int, torsion_rad: float, motor_torque_nm: float) -> Decision:
        """The drive's torsion must carry roughly the torque the motor applies (gamma * u, within
        friction and the rotor's inertial torque). An encoder that freezes or slips while the arm
        moves breaks this at once; a gravity hold (torsion matching the holding torque) does not."""
        # low-passed (20 ms): the command also accelerates the rotor (I_m gamma^2 q_dd, tens of N*m
        # in a fast reversal), which never shows as torsion; a frozen encoder's mismatch grows and stays
        c = self.counters.joints[i]
        c.filtered_mismatch = sample_rules.filtered_mismatch(c.filtered_mismatch, self.low_stiffness[i], torsion_rad,
                                                             self._gear[i], motor_torque_nm)
        mismatch = abs(c.filtered_mismatch)
        if mismatch > self.s.torque_mismatch_limit_nm:
            c.consecutive_mismatch += 1
            if c.consecutive_mismatch >= self.s.torque_mismatch_cycles:
                return Decision(
                    Verdict.stop,
                    f"{self.names[i]}: encoders disagree with the motor torque by {mismatch:.1f} N*m for "
                    f"{c.consecutive_mismatch} cycles (torsion {torsion_rad:+.2e} rad): stuck or slipped encoder",
                    ("encoder", i),
                )
        else:
            c.consecutive_mismatch = 0
        return OK

    def encoder_suspect(self, torsion_rad, motor_torque_nm, motor_accel_rad_s2) -> Decision:
        """Checked before a force verdict, whose estimate is built on the torsion: the motor side's
        balance this cycle, gamma * u = drive torque + rotor inertia * acceleration (+ friction),
        with the drive torque from the torsion. The rotor's inertial torque included, it stays
        within a few N*m in normal running (measured: 4.5 N*m over a 3 s handshake), so unlike
        torque_consistency it needs no filter; a frozen or slipped encoder breaks it by tens of
        N*m (28-35 measured when its phantom force passed the hard limit)."""
        limit = self.s.torque_mismatch_limit_nm
        for i in range(self.n):
            drive_nm = self.low_stiffness[i] * torsion_rad[i]
            motor_nm = self._gear[i] * motor_torque_nm[i]
            balance = drive_nm - motor_nm + self._rotor_inertia_link[i] * motor_accel_rad_s2[i]
            if not abs(balance) <= limit:
                return Decision(
                    Verdict.stop,
                    f"{self.names[i]}: the drive's torsion carries {drive_nm:+.1f} N*m where the motor applies "
                    f"{motor_nm:+.1f} N*m ({abs(balance):.1f} N*m unexplained by the rotor's inertia, limit {limit:g}): "
                    "stuck or slipped encoder",
                    ("encoder", i),
                )
        return OK

    def module_fault(self, i: int, fault_code: int, fault_name: str) -> Decision:
        return Decision(Verdict.stop, f"{self.names[i]}: module reports fault {fault_code} ({fault_name})", ("module", i))

    def drive_lost(self, i: int, text: str) -> Decision:
        """The protocol lost drive i (its heartbeat stopped, it left NMT operational)."""
        return Decision(Verdict.stop, f"{self.names[i]}: {text}", ("module", i))

    def module_state(self, i: int, flags: int, required: int, mask: int, what: str) -> Decision:
        """The status flags of joint i must read `required` in the bits of `mask` (e.g. enabled,
        homed and not braked while running): anything else is a module that left its state
        without the host asking (a reset, a foreign DISABLE or BRAKE_ENGAGE)."""
        if flags & mask == required:
            return OK
        wrong = [name for bit, name in _FLAG_NAMES if mask & bit and (flags & bit) != (required & bit)]
        said = ", ".join(f"{name} {'set' if flags & bit else 'clear'}" for bit, name in _FLAG_NAMES if name in wrong)
        return Decision(Verdict.stop, f"{self.names[i]}: module status {said} while {what}, not asked by this host "
                                      "(module reset, or another sender on the bus)", ("module", i))

    def foreign_frame(self, what: str) -> Decision:
        """A frame only this host may send (a command, a request, a heartbeat) that it did not send,
        or a second answer of one node in one cycle with other data: two senders on the bus."""
        return Decision(Verdict.stop, f"bus: {what}: another sender on the bus", ("bus", -1))

    def limits(self, q_rad, qd_rad_s, speed_limits_rad_s=None, position_bounds_rad=None) -> Decision:
        """Position and speed limits of every joint; a controlled stop passes the bounds it began
        with (the limits, or the state at its start where that was already beyond them), so that
        a stop which makes anything worse is caught."""
        for i, j in enumerate(self.profile.joints):
            low, high = (j.position_min_rad, j.position_max_rad) if position_bounds_rad is None else position_bounds_rad[i]
            speed_limit = j.speed_limit_rad_s if speed_limits_rad_s is None else speed_limits_rad_s[i]
            beyond = sample_rules.limit_violation(q_rad[i], qd_rad_s[i], low, high, speed_limit)
            if beyond == sample_rules.POSITION_OUTSIDE:
                return Decision(
                    Verdict.stop,
                    f"{self.names[i]}: position {q_rad[i]:+.4f} rad outside [{low:g}, {high:g}]", ("position", i),
                )
            if beyond == sample_rules.SPEED_ABOVE:
                return Decision(
                    Verdict.stop, f"{self.names[i]}: speed {qd_rad_s[i]:+.3f} rad/s above the limit {speed_limit:g}",
                    ("speed", i),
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
        # A NaN compares False with every limit and would pass silently; a non-finite estimate
        # means the estimator is broken, so nothing about the human's force is known: a fault
        # (a controlled stop whatever force_reaction says, since a compliant hold follows a force).
        if not math.isfinite(force_n):
            self.counters.nonfinite_total += 1
            return Decision(Verdict.stop, f"controller: non-finite interaction force estimate ({force_n})")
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
            return Decision(Verdict.stop, f"loop: {c.consecutive_overruns} consecutive overruns persist after safe hold",
                            ("overrun", -1))
        if c.consecutive_overruns >= self.s.overrun_limit:
            return Decision(
                Verdict.hold, f"loop: {c.consecutive_overruns} consecutive overruns (limit {self.s.overrun_limit}): safe hold"
            )
        return OK


class StopBounds:
    """The speed and position bounds a controlled stop must stay inside (pure; the runtime feeds
    it the measured state every stop cycle).

    A joint within its limits at the stop's start keeps its limits. A joint already beyond one
    (the stop's own cause, often) may not exceed the furthest value measured within the stop's
    reaction time: its first command acts one period later, and the velocity filter shows it a
    few time constants after that, so the measured speed still rises for a few cycles under a
    correct hold (measured: 0.32 -> 0.49 rad/s over 5 cycles after a 0.3 rad/s stop). After
    that, anything further means the stop itself drives the arm."""

    def __init__(self, profile: Profile, q_rad, qd_rad_s, reaction_cycles: int):
        joints = profile.joints
        self.reaction_cycles = reaction_cycles
        self.speed_limit = [j.speed_limit_rad_s for j in joints]
        self.low = [min(j.position_min_rad, q) for j, q in zip(joints, q_rad)]
        self.high = [max(j.position_max_rad, q) for j, q in zip(joints, q_rad)]
        self._speed_over = [not abs(v) <= lim for v, lim in zip(qd_rad_s, self.speed_limit)]
        self._low_over = [q < j.position_min_rad for j, q in zip(joints, q_rad)]
        self._high_over = [q > j.position_max_rad for j, q in zip(joints, q_rad)]
        for i, v in enumerate(qd_rad_s):
            if self._speed_over[i] and math.isfinite(v):
                self.speed_limit[i] = abs(v)

    def update(self, cycles_since_start: int, q_rad, qd_rad_s) -> tuple[list[float], list[tuple[float, float]]]:
        """(speed bounds, position bounds) for this stop cycle."""
        if cycles_since_start <= self.reaction_cycles:
            for i, (q, v) in enumerate(zip(q_rad, qd_rad_s)):
                if self._speed_over[i] and abs(v) > self.speed_limit[i]:
                    self.speed_limit[i] = abs(v)
                if self._low_over[i] and q < self.low[i]:
                    self.low[i] = q
                if self._high_over[i] and q > self.high[i]:
                    self.high[i] = q
        return self.speed_limit, list(zip(self.low, self.high))


_SEVERITY = {Verdict.ok: 0, Verdict.hold: 1, Verdict.stop: 2, Verdict.bus_stop: 3}


def worse(a: Decision, b: Decision) -> Decision:
    """The more severe of two decisions; of two equally severe, the first (it names the stop)."""
    if b.verdict is Verdict.ok:  # the common case, first
        return a
    return b if _SEVERITY[b.verdict] > _SEVERITY[a.verdict] else a
