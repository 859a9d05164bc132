"""Encoder wrap in a running session, and the supervisor's verdicts and counters under arbitrary frame
faults (a property test of mrm_hil/host/supervisor.py Supervisor against the fault table's rules)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings, strategies as st

from mrm_hil.config import load_profile
from mrm_hil.control.factory import JointPdController
from mrm_hil.host.supervisor import Supervisor, Verdict
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.tools.metrics import sample_times_ns
from mrm_hil.host.session import Session, SessionOptions

LINK_COUNT = 2 * math.pi / 2**19


def test_session_crossing_both_encoder_boundaries_in_both_directions_has_no_glitch(mrm2, tmp_path, channel):
    # Joint 1 swings through q = -0.02 rad, where its absolute link encoder wraps (zero count
    # chosen so), and through theta_m = 0 (q + torsion = 0 after homing), where the 32-bit motor
    # counter wraps: both boundaries, both directions, several times.
    q_wrap = -0.02
    zero = (-math.floor(q_wrap * 2**19 / (2 * math.pi))) % 2**19
    joints = [j.model_dump(mode="json") for j in mrm2.joints]
    joints[0].update(link_encoder_zero_count=zero, position_min_rad=-0.6, position_max_rad=0.6)
    profile = mrm2.with_overrides(bus={"channel": channel}, joints=joints, human={"present": False},
                                  arm={"start_pose_rad": [-0.02, 1.5707963]})
    q0 = tuple(profile.arm.start_pose_rad)

    def swing(t):
        w = 2 * math.pi * 0.8
        return (q0[0] + 0.06 * math.sin(w * t), q0[1]), (0.06 * w * math.cos(w * t), 0.0)

    result = Session(profile, SessionOptions(duration_s=2.5, lockstep=True, log_path=tmp_path / "w.mcap", seed=1),
                     controller=JointPdController(profile, 400.0, 10.0, trajectory=swing)).run()
    assert result.exit_code == 0, result.reason
    log = open_log(tmp_path / "w.mcap")
    cyc, truth = log.columns(topics.TOPIC_CYCLE), log.columns(topics.TOPIC_TRUTH)
    running = np.asarray(cyc["state"]) == "running"
    q_host = np.asarray(cyc["q_rad"])[running, 0]
    theta_host = np.asarray(cyc["theta_m_rad"])[running, 0]
    t_run = sample_times_ns(cyc)[running]
    j = np.searchsorted(np.asarray(truth["t_ns"]), t_run)
    q_true = np.asarray(truth["q_rad"])[j, 0]
    theta_true = np.asarray(truth["theta_m_rad"])[j, 0]
    # the swing really crosses both boundaries, both ways
    assert (q_true < q_wrap).any() and (q_true > q_wrap).any()
    assert (theta_true < 0).any() and (theta_true > 0).any()
    assert np.sum(np.diff(np.sign(theta_true)) != 0) >= 4
    # no glitch: the host's angles follow the truth within quantization everywhere
    assert np.max(np.abs(q_host - q_true)) <= 1.0 * LINK_COUNT
    assert np.max(np.abs(theta_host / 100.0 - theta_true / 100.0)) <= 5 * LINK_COUNT
    assert np.max(np.abs(np.diff(q_host))) < 0.01


# --------------------------------------------------------- the supervisor under arbitrary frame faults
FATES = ("answer", "lost", "duplicated", "stale", "corrupted")


@st.composite
def _scenarios(draw):
    """A profile's loss limits and a run of cycles: each joint's answer answered, lost,
    duplicated, stale (old counter) or corrupted (bad CRC, so not an answer either), its encoder
    step plausible or not; the periods the loop skipped; the interaction force (NaN and inf too)."""
    name = draw(st.sampled_from(["mrm2", "mrm3"]))
    n = 2 if name == "mrm2" else 3
    limits = {
        "feedback_loss_limit": draw(st.integers(0, 6)),
        "crc_error_limit": draw(st.integers(0, 8)),
        "encoder_jump_limit": draw(st.integers(0, 4)),
        "overrun_limit": draw(st.integers(1, 6)),
        "force_reaction": draw(st.sampled_from(["stop", "compliant_hold"])),
    }
    cycle = st.tuples(
        st.lists(st.sampled_from(FATES), min_size=n, max_size=n),
        st.lists(st.booleans(), min_size=n, max_size=n),  # an implausible encoder step
        st.sampled_from([0, 0, 0, 1, 3]),  # skipped periods before the cycle
        st.one_of(st.floats(0.0, 60.0), st.sampled_from([math.nan, math.inf, -math.inf])),
    )
    return name, limits, draw(st.lists(cycle, min_size=1, max_size=60))


class _Expected:
    """The fault table's counting rules (docs/SAFETY.md), written out again: what the supervisor must say."""

    def __init__(self, profile):
        self.s, self.n = profile.safety, profile.n_joints
        self.lost_run, self.lost, self.rejected, self.crc = [0] * self.n, [0] * self.n, [0] * self.n, [0] * self.n
        self.implausible_run, self.implausible = [0] * self.n, [0] * self.n
        self.overrun_run = self.overruns = self.nonfinite = self.over_safe = 0
        # one period's step at 4x the speed limit, plus two link-encoder counts, is the most motion can do
        self.allowed = [4 * j.speed_limit_rad_s * profile.period_ns * 1e-9 + 2 * 2 * math.pi / 2**j.link_encoder_bits
                        for j in profile.joints]

    def lost_frame(self, i):
        self.lost_run[i] += 1
        self.lost[i] += 1
        return "stop" if self.lost_run[i] > self.s.feedback_loss_limit else "ok"

    def corrupted(self, i):
        self.crc[i] += 1
        return "stop" if self.crc[i] > self.s.crc_error_limit else "ok"

    def step(self, i, implausible):
        if not implausible:
            self.implausible_run[i] = 0
            return "ok"
        self.implausible_run[i] += 1
        self.implausible[i] += 1
        return "stop" if self.implausible_run[i] > self.s.encoder_jump_limit else "hold"

    def timing(self, skipped):
        self.overrun_run = self.overrun_run + 1 if skipped else 0
        self.overruns += skipped
        if self.overrun_run >= 2 * self.s.overrun_limit:
            return "stop"
        return "hold" if self.overrun_run >= self.s.overrun_limit else "ok"

    def force(self, f):
        if not math.isfinite(f):
            self.nonfinite += 1
            return "stop"
        self.over_safe += f > self.s.force_safe_n
        if f > self.s.force_hard_limit_n:
            return "stop" if self.s.force_reaction.value == "stop" else "hold"
        return "ok"


@settings(max_examples=400, deadline=None)
@given(_scenarios())
def test_supervisor_verdicts_and_counters_under_arbitrary_frame_faults(scenario):
    """Arbitrary mixes of lost, duplicated, stale and corrupted answers, implausible encoder steps,
    skipped periods and forces, fed as the runtime feeds them: every verdict is the one the fault
    table's rules give (no stop without its cause, none missed), a stop names the joint and the
    count, and the counters are exact after every cycle."""
    name, limits, cycles = scenario
    profile = load_profile(name).with_overrides(safety=limits)
    sup, want = Supervisor(profile), _Expected(profile)
    period_s = profile.period_ns * 1e-9

    def check(decision, expected, *words):
        assert decision.verdict.value == expected, (decision, expected)
        if expected == "stop":
            for w in words:
                assert w in decision.reason, (decision.reason, w)

    for k, (fates, implausible, skipped, force) in enumerate(cycles):
        check(sup.cycle_timing(skipped), want.timing(skipped), "consecutive overruns")
        for i, fate in enumerate(fates):
            if fate == "corrupted":
                check(sup.crc_error(i), want.corrupted(i), sup.names[i], f"{want.crc[i]} corrupted frames")
            if fate in ("duplicated", "stale"):
                sup.frame_rejected(i)
                want.rejected[i] += 1
            if fate in ("lost", "corrupted", "stale"):
                check(sup.feedback_missing(i), want.lost_frame(i), sup.names[i], f"no feedback for {want.lost_run[i]} cycles")
                continue
            sup.feedback_ok(i)
            want.lost_run[i] = 0
            dq = 1.5 * want.allowed[i] if implausible[i] else 0.5 * want.allowed[i]
            check(sup.encoder_step(i, dq, -dq, period_s), want.step(i, implausible[i]), sup.names[i], "encoder jumped",
                  f"{want.implausible_run[i]} implausible samples")
        check(sup.interaction_force(force), want.force(force), "force")
        c = sup.counters
        got = [(j.consecutive_lost, j.lost_total, j.rejected_total, j.crc_errors, j.consecutive_implausible,
                j.implausible_total) for j in c.joints]
        assert got == list(zip(want.lost_run, want.lost, want.rejected, want.crc, want.implausible_run,
                               want.implausible)), k
        assert (c.consecutive_overruns, c.overruns_total, c.nonfinite_total, c.force_over_safe_cycles) == \
            (want.overrun_run, want.overruns, want.nonfinite, want.over_safe), k


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 6), st.lists(st.booleans(), min_size=1, max_size=40))
def test_a_lost_joint_stays_stopped_until_an_answer_comes(limit, answers):
    """Once feedback loss has stopped the session, more loss never turns the verdict back to ok (a
    stop's cause persists while it lasts); only an answer resets the run."""
    profile = load_profile("mrm2").with_overrides(safety={"feedback_loss_limit": limit})
    sup = Supervisor(profile)
    stopped = False
    for answered in answers:
        if answered:
            sup.feedback_ok(0)
            stopped = False
            continue
        verdict = sup.feedback_missing(0).verdict
        assert verdict is (Verdict.stop if stopped or sup.counters.joints[0].consecutive_lost > limit else Verdict.ok)
        stopped = verdict is Verdict.stop
    assert sup.counters.joints[1].lost_total == 0  # the other joint's counters are its own
