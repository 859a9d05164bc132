"""Feedback blackouts (issue 13, item 10): after several periods without new samples the estimator
and the filters resume from consistent states, so the estimated interaction force stays near the
true one; a non-finite force estimate is a fault.

The host stall is modelled in lock-step as it happens in real time when the host stalls in its
sleep: no command and no sample for L periods (a period plan that skips them; the modules damp
the arm after 3 ms without a command), and the answers to the command before the stall are not
used (dropped), so that the first samples after it are fresh ones, stamped when they were taken.
(A SteppedClock lateness does not model this: its modules sample the plant at the deadline but
stamp the answers at the late wake-up, and the velocity filters then see no motion over the stall
and all of it in the next period.) Lost answers with the commands still going out are the
drop-feedback fault of both joints.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from mrm_hil.config import load_profile
from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.control.baselines import DISMC
from mrm_hil.control.controllers import ControlInput, MotorParams, ProposedController
from mrm_hil.control.intention import IntentionReference
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.host.supervisor import Supervisor, Verdict
from mrm_hil.fault_specs import parse_fault
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.tools.metrics import sample_times_ns
from mrm_hil.host.session import Session, SessionOptions

DT = 1e-3
GEOM = ArmGeometry((0.30, 0.30), (2.0, 1.5), (0.0, 0.0))
DRIVE = DriveParams(100.0, 1.9e4, 0.027, 20.0, 4.0)
START = (-math.pi / 2, math.pi / 2)
_channels = itertools.count()


# ----------------------------------------------------------------------------- the filters


def test_after_a_gap_the_first_force_sample_counts_for_one_period():
    """A step over 7 periods with a new force sample equals what a loop that had kept running would
    have computed: 6 periods on the last sample it had (held), then one on the new one. An outlier
    (the first estimate after a blackout) moves the 8 Hz force filter by one period's share (5 %),
    not by the gap's (30 %), which is what stepping the whole gap with it did."""
    ref_gap, ref_held = IntentionReference(GEOM, dt_s=DT), IntentionReference(GEOM, dt_s=DT)
    z = kinematics.forward_kinematics(GEOM, START)
    for r in (ref_gap, ref_held):
        r.reset(START)
        r.set_alpha(0.0)  # the RBF's step is forward Euler; the filters are exact, so equality is exact
        for _ in range(100):
            r.update((2.0, -1.0), z, (0.0, 0.0))
    before = ref_gap.last.f_filtered[0]
    outlier = (100.0, -1.0)
    gap = ref_gap.update(outlier, z, (0.0, 0.0), dt_s=7 * DT)
    for _ in range(6):
        ref_held.update((2.0, -1.0), z, (0.0, 0.0))
    held = ref_held.update(outlier, z, (0.0, 0.0))
    assert gap.f_filtered == pytest.approx(held.f_filtered, rel=1e-12)
    assert gap.q_hat == pytest.approx(held.q_hat, abs=1e-12)
    one_period = 1.0 - math.exp(-2 * math.pi * 8.0 * DT)
    assert gap.f_filtered[0] - before < 1.01 * one_period * (outlier[0] - before)
    assert ref_gap.dt_s == DT  # the period is unchanged


def _rest_input(q, dt_s, k):
    tau = kinematics.gravity_torque(GEOM, START)
    tors = tuple(compliance.torsion_from_torque(DRIVE, t) for t in tau)
    return ControlInput(
        period_index=k, dt_s=dt_s, q_rad=tuple(q), qd_rad_s=(0.0, 0.0),
        theta_m_rad=tuple(100.0 * (START[i] + tors[i]) for i in range(2)), theta_m_d_rad_s=(0.0, 0.0),
        torsion_rad=tors, f_sensor_n=(0.0, 0.0), last_torque_cmd_nm=tuple(t / 100.0 for t in tau),
    )


@pytest.mark.parametrize("cls", [ProposedController, DISMC])
def test_the_integrals_take_the_first_sample_after_a_gap_for_one_period(cls):
    """At rest (the integrands zero), then a sample with a 5 mrad tracking error: the integrals it
    drives (proposed: all its adaptive states, of which the coupling bound moves; DISMC: int(e_q))
    move as far after a 7-period gap as after one period, because the gap is integrated with the
    integrands of the last sample (zero here) and the new sample over one period. (DISMC's
    super-twisting state is left out: sgn(s) of a rest's s of 1e-17 is +-1, not zero.)"""
    moved = {}
    for gap_periods in (1, 7):
        c = cls(GEOM, [DRIVE] * 2, [MotorParams()] * 2, dt_s=DT)
        c.reset(_rest_input(START, DT, 0))
        for k in range(1, 50):
            c.update(_rest_input(START, DT, k))
        state0 = _integrals(c)
        c.update(_rest_input((START[0] + 5e-3, START[1]), gap_periods * DT, 50 + gap_periods))
        moved[gap_periods] = _integrals(c) - state0
    assert np.max(np.abs(moved[1])) > 1e-7  # the sample does drive them
    assert moved[7] == pytest.approx(moved[1], rel=1e-6, abs=1e-15)


def _integrals(c) -> np.ndarray:
    if isinstance(c, ProposedController):
        return np.concatenate([np.asarray(v) for v in c.adaptive_state.values()])
    return np.asarray(c._int_e)


# ----------------------------------------------------------------------------- the safety check


@pytest.mark.parametrize("reaction", ["stop", "compliant_hold"])
@pytest.mark.parametrize("force", [math.nan, math.inf, -math.inf])
def test_a_non_finite_force_estimate_is_a_stop(mrm2, reaction, force):
    """NaN > limit is False: a NaN estimate used to pass the hard limit silently. Whatever the
    force reaction, a broken estimate is a controlled stop (a compliant hold follows a force)."""
    sup = Supervisor(mrm2.with_overrides(safety={"force_reaction": reaction}))
    d = sup.interaction_force(force)
    assert d.verdict is Verdict.stop
    assert "non-finite interaction force estimate" in d.reason
    assert sup.interaction_force(5.0).verdict is Verdict.ok  # a finite force below the limits still passes


# ----------------------------------------------------------------------------- sessions

#: Blackout starts (session time, s): the handshake's first swing after the 1 s ramp-in, and
#: phases where the elbow moves fastest (2.0 s, 2.7 s), where the open loop moves the arm most.
MOMENTS_S = (1.5, 2.0, 2.7)
WINDOW = 20  # cycles after the blackout that are checked
DURATION_S = 3.0


def _run(tmp_path, tag, seed, plan=None, faults=()):
    profile = load_profile("mrm2").with_overrides(bus={"channel": f"test-blackout-{next(_channels)}"},
                                                  safety={"feedback_loss_limit": 50})
    path = tmp_path / f"{tag}.mcap"
    result = Session(profile, SessionOptions(controller="proposed", duration_s=DURATION_S, lockstep=True, seed=seed,
                                             log_path=path, faults=tuple(faults)), period_plan=plan).run()
    log = open_log(path)
    cyc, truth = log.columns(topics.TOPIC_CYCLE), log.columns(topics.TOPIC_TRUTH)
    tt = np.asarray(truth["t_ns"], dtype=np.int64)
    j = np.clip(np.searchsorted(tt, sample_times_ns(cyc), side="right") - 1, 0, len(tt) - 1)
    err = np.linalg.norm(np.asarray(cyc["f_ext_hat_n"], float) - np.asarray(truth["f_h_n"], float)[j], axis=1)
    running = np.asarray(cyc["state"]) == "running"
    return result, np.asarray(cyc["period_index"]), err, running


def _window_max(k, err, running, k0, periods):
    sel = (k >= k0) & (k <= k0 + periods + 2 + WINDOW) & running
    assert np.any(sel)
    return float(np.max(err[sel]))


@pytest.fixture(scope="module")
def no_blackout(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("blackout"), "none", seed=0)


def _host_stall_plan(starts_k, periods):
    """Period plan: every period, except `periods` after each start (a host stalled in its sleep)."""
    skip = set()
    for k0 in starts_k:
        skip.update(range(k0 + 1, k0 + 1 + periods))
    return (k for k in itertools.count(1) if k not in skip)


#: Margins over the no-blackout error in the same window. What the fixed code still shows after a
#: short blackout is the open loop's own transient: the arm moved on under the held command, the
#: resumed loop brings it back to its reference, and that acceleration is not the reference's,
#: which the estimator's model inertia assumes (METHOD.md 4.3). A host stall is the larger case:
#: no command reaches the modules either, so after their 3 ms silence delay they damp the moving
#: arm (10 N*m*s/rad) and the loop has more to recover; with lost answers the commands go on.
#: Measured, one blackout per session at 1.5, 2.0, 2.7 and 3.3 s, seeds 0 and 1, with the fix:
#: host stalls of 2-6 periods at most +0.58 N over the no-blackout error (+0.65 N with the three
#: stalls of one session here), 2-8 lost answers at most +0.46 N. Before it: up to +2.9 N (stalls
#: of 6 periods) and +1.25 N (8 lost answers). Longer stalls leave more (+0.7 to +2.6 N at 8-12
#: periods: more of the silence damping), which these bounds do not cover.
MARGIN_HOST_STALL_N = 1.0
MARGIN_LOST_FEEDBACK_N = 0.6


def _check_windows(no_blackout, k, err, running, starts, periods, margin_n, what):
    _, k_ref, err_ref, running_ref = no_blackout
    for k0 in starts:
        bound = _window_max(k_ref, err_ref, running_ref, k0, periods) + margin_n
        worst = _window_max(k, err, running, k0, periods)
        assert worst <= bound, f"{what} at {k0} ms: force error {worst:.2f} N > {bound:.2f} N"


def test_the_force_estimate_stays_near_the_truth_after_host_stalls(tmp_path, no_blackout):
    starts = [round(t * 1000) for t in MOMENTS_S]
    for periods in (4, 6):
        faults = [parse_fault(f"drop-feedback:at={k0 / 1000},joint={j},count=1") for k0 in starts for j in (1, 2)]
        result, k, err, running = _run(tmp_path, f"stall-{periods}", seed=0, plan=_host_stall_plan(starts, periods),
                                       faults=faults)
        assert result.exit_code == 0, result.reason
        assert "duration" in result.reason
        assert result.skipped_periods == periods * len(starts)
        _check_windows(no_blackout, k, err, running, starts, periods, MARGIN_HOST_STALL_N, f"{periods}-period host stall")


def test_the_force_estimate_stays_near_the_truth_after_lost_feedback(tmp_path, no_blackout):
    starts = [round(t * 1000) for t in MOMENTS_S]
    for periods in (6, 8):
        faults = [parse_fault(f"drop-feedback:at={k0 / 1000},joint={j},count={periods}") for k0 in starts for j in (1, 2)]
        result, k, err, running = _run(tmp_path, f"lost-{periods}", seed=0, faults=faults)
        assert result.exit_code == 0, result.reason
        assert "duration" in result.reason
        assert result.stats["feedback_lost"] == [periods * len(starts)] * 2
        _check_windows(no_blackout, k, err, running, starts, periods, MARGIN_LOST_FEEDBACK_N, f"{periods} lost answers")
