"""End-to-end lock-step sessions on the virtual bus: the runtime against the emulated modules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mrm_hil.fault_specs import parse_fault
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.host.session import Session, SessionOptions, SessionState


def run_lockstep(profile, tmp_path, channel, **kw):
    profile = profile.with_overrides(bus={"channel": channel})
    opts = dict(controller="pd", duration_s=0.5, lockstep=True, log_path=tmp_path / "s.mcap", seed=1)
    opts.update(kw)
    return Session(profile, SessionOptions(**opts)).run()


def test_pd_session_runs_every_phase_and_logs_every_cycle(mrm2, tmp_path, channel):
    result = run_lockstep(mrm2, tmp_path, channel)
    assert result.exit_code == 0, result.reason
    assert result.state is SessionState.stopped
    log = open_log(result.log_path)
    assert log.finished
    cyc = log.columns(topics.TOPIC_CYCLE)
    assert len(cyc["period_index"]) == result.cycles
    assert np.array_equal(np.asarray(cyc["period_index"]), np.arange(result.cycles))
    states = list(dict.fromkeys(cyc["state"]))
    assert states == ["discovering", "homing", "enabling", "running", "stopping", "stopped"][: len(states)]
    assert "running" in states and "stopping" in states
    running = np.asarray(cyc["state"]) == "running"
    assert running.sum() == round(0.5 * mrm2.control.rate_hz)
    # the arm is held: no fall when the brakes let go, torque off at the end
    truth = log.columns(topics.TOPIC_TRUTH)
    q = np.asarray(truth["q_rad"])
    assert np.max(np.abs(q - np.asarray(mrm2.arm.start_pose_rad))) < 0.05
    assert np.all(np.asarray(truth["brake_engaged"])[-1])
    assert np.all(np.asarray(cyc["tau_cmd_nm"])[-1] == 0.0)


def test_homing_torsion_matches_truth_within_two_link_counts(mrm2, tmp_path, channel):
    result = run_lockstep(mrm2, tmp_path, channel, duration_s=0.1, human=False)
    assert result.exit_code == 0, result.reason
    log = open_log(result.log_path)
    cyc, truth = log.columns(topics.TOPIC_CYCLE), log.columns(topics.TOPIC_TRUTH)
    states = np.asarray(cyc["state"])
    k = int(np.nonzero(states == "enabling")[0][0]) + 1  # first cycle after homing
    tt = np.asarray(truth["t_ns"])
    j = int(np.searchsorted(tt, np.asarray(cyc["sample_t_ns"])[k]))
    measured = np.asarray(cyc["torsion_rad"])[k]
    true = np.asarray(truth["theta_m_rad"])[j] / 100.0 - np.asarray(truth["q_rad"])[j]
    count = 2 * math.pi / 2**19
    assert np.all(np.abs(measured - true) <= 2 * count), (measured, true)


def test_missing_module_refuses_to_enable(mrm2, tmp_path, channel):
    result = run_lockstep(mrm2, tmp_path, channel, faults=(parse_fault("never-appear:joint=2"),))
    assert result.exit_code == 3
    assert "joint 2 (elbow, node 2)" in result.reason and "refusing to enable" in result.reason
    log = open_log(result.log_path)
    assert "running" not in set(log.columns(topics.TOPIC_CYCLE)["state"])


def test_runtime_refuses_a_profile_above_full_bus_load_and_warns_above_70_percent(mrm3, tmp_path, channel):
    from mrm_hil.errors import ConfigError
    from mrm_hil.log.reader import open_log

    too_fast = mrm3.with_overrides(control={"rate_hz": 2000.0}, bus={"channel": channel})
    with pytest.raises(ConfigError, match="bus load 136% exceeds 100 %"):
        Session(too_fast, SessionOptions(controller="pd", lockstep=True, duration_s=0.1)).run()
    busy = mrm3.with_overrides(control={"rate_hz": 1100.0}, bus={"channel": channel})
    result = Session(busy, SessionOptions(controller="pd", lockstep=True, duration_s=0.1, log_path=tmp_path / "b.mcap")).run()
    assert result.exit_code == 0
    warnings = [e["message"] for e in open_log(tmp_path / "b.mcap").messages("/events") if e["kind"] == "warning"]
    assert any("above 70 %" in w for w in warnings)


@pytest.mark.slow
def test_a_loop_blackout_re_anchors_the_controller_instead_of_yanking_the_arm_back(tmp_path, channel):
    """Skipped periods (a stalled host) while the human moves the arm: afterwards the proposed
    controller continues from where the arm is (Controller.resync), instead of pulling it back to
    where its reference stopped. Measured: tracking error after 60-120 ms gaps ~2 mrad with the
    resync, ~0.1 rad (and saturated torques) without."""
    from mrm_hil.config import load_profile

    gaps = {2500: 80, 4000: 120, 5500: 60}  # period index -> periods skipped

    def plan():
        k = 0
        while True:
            k += 1
            k += gaps.get(k, 0)
            yield k

    worst = {}
    for resync_gap_s in (0.02, 0.0):
        profile = load_profile("mrm2-vm").with_overrides(control={"resync_gap_s": resync_gap_s}, bus={"channel": channel})
        path = tmp_path / f"gap-{resync_gap_s}.mcap"
        result = Session(profile, SessionOptions(controller="proposed", duration_s=7, lockstep=True, seed=3, log_path=path),
                         period_plan=plan()).run()
        assert result.exit_code == 0, result.reason
        log = open_log(path)
        cyc = log.columns(topics.TOPIC_CYCLE)
        k = np.asarray(cyc["period_index"])
        err = np.abs(np.asarray(cyc["q_rad"]) - np.asarray(cyc["q_hat_rad"]))
        worst[resync_gap_s] = max(float(np.max(err[(k > at) & (k < at + n + 150)])) for at, n in gaps.items())
        anchored = [e for e in log.messages(topics.TOPIC_EVENTS) if "re-anchored" in e["message"]]
        assert len(anchored) == (3 if resync_gap_s else 0)
    assert worst[0.02] < 0.005, worst
    assert worst[0.0] > 0.05, worst  # the case the resync exists for


@pytest.mark.slow
def test_the_proposed_controller_stays_stable_when_a_third_of_the_periods_are_skipped(mrm2, tmp_path, channel):
    """A loaded host skips single periods at random (ros2_control's policy). The controller is
    told the time that passed (ControlInput.dt_s) and its filters step over it. Measured before
    the reference filters honoured dt_s: 20 % random skips drove the elbow to the 3 rad/s speed
    limit within 1.2 s; now 30 % skips track as well as none (RMS ~0.3 mrad)."""
    import random

    rng = random.Random(5)

    def plan():
        k = 0
        while True:
            k += 2 if rng.random() < 0.3 else 1
            yield k

    profile = mrm2.with_overrides(bus={"channel": channel})
    path = tmp_path / "skips.mcap"
    result = Session(profile, SessionOptions(controller="proposed", duration_s=4, lockstep=True, seed=1, log_path=path),
                     period_plan=plan()).run()
    assert result.exit_code == 0, result.reason
    cyc = open_log(path).columns(topics.TOPIC_CYCLE)
    running = np.asarray(cyc["state"]) == SessionState.running.value
    k = np.asarray(cyc["period_index"])[running]
    assert 0.25 < np.mean(np.diff(k) == 2) < 0.35  # the plan really skipped
    err = np.asarray(cyc["q_rad"])[running] - np.asarray(cyc["q_hat_rad"])[running]
    assert float(np.sqrt(np.mean(err[1000:] ** 2))) < 2e-3


@pytest.mark.slow
def test_a_feedback_blackout_holds_the_command_instead_of_winding_the_controller_up(tmp_path, channel):
    """No new sample of any joint for 40 ms, three times (lost answers: a bus or module stall).
    The controller does not step on the samples it has seen; the last command goes out again and it
    re-anchors when samples return. Measured when it stepped on stale samples: its reference moved
    on while the measured arm stood still, and a 30 ms blackout ended at the 3 rad/s speed limit."""
    from mrm_hil.config import load_profile

    faults = tuple(parse_fault(f"drop-feedback:at={at},joint={j},count=40") for at in (2.0, 3.5, 5.0) for j in (1, 2))
    profile = load_profile("mrm2-vm").with_overrides(bus={"channel": channel})
    path = tmp_path / "blackout.mcap"
    session = Session(profile, SessionOptions(controller="proposed", duration_s=6, lockstep=True, seed=1, faults=faults,
                                              log_path=path))
    result = session.run()
    assert result.exit_code == 0, result.reason
    assert 3 * 39 <= session.commander.command_held_cycles <= 3 * 41
    cyc = open_log(path).columns(topics.TOPIC_CYCLE)
    running = np.asarray(cyc["state"]) == SessionState.running.value
    err = np.asarray(cyc["q_rad"])[running] - np.asarray(cyc["q_hat_rad"])[running]
    assert float(np.nanmax(np.abs(err))) < 0.01


@pytest.mark.slow
def test_lockstep_freezes_the_collector_only_for_its_loop(mrm2, channel):
    import gc

    profile = mrm2.with_overrides(bus={"channel": channel})
    frozen = []
    session = Session(profile, SessionOptions(controller="pd", duration_s=0.05, lockstep=True))
    cycle = session._cycle

    def watched_cycle():
        frozen.append(gc.get_freeze_count())
        cycle()

    session._cycle = watched_cycle
    gc.unfreeze()  # a real-time session earlier in this process (gc_freeze) leaves its objects frozen
    assert gc.get_freeze_count() == 0
    assert session.run().exit_code == 0
    assert min(frozen) > 10_000  # the objects alive at the start were out of the collector's reach
    assert gc.get_freeze_count() == 0  # and were given back
    # a process that froze objects of its own keeps them frozen
    gc.freeze()
    try:
        mine = gc.get_freeze_count()
        assert Session(profile, SessionOptions(controller="pd", duration_s=0.05, lockstep=True)).run().exit_code == 0
        assert gc.get_freeze_count() > mine // 2  # not unfrozen (frozen objects may still die)
    finally:
        gc.unfreeze()
