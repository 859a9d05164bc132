"""Every way out of a session leaves the arm braked and torque-free (issue: supervision holes).

Lock-step sessions against the in-process emulated modules, deterministic: each case asserts the
time to detection in cycles, the kind of stop (category 1: hold, then brake; category 0: brakes
and torque off at once), the final brake/enable/torque state of every emulated module, the exit
code and the log's end record. Hostile frames come from a second sender on the same virtual bus.
"""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
from _bus_doubles import FailingTransport

from mrm_hil.control.factory import HoldController
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.fault_specs import parse_fault
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.host.session import Session, SessionOptions
from mrm_hil.io.transport import Transport

AT_S = 0.4  # hostile acts start here (session time), inside the running phase (running from ~0.09 s)
AT_K = int(AT_S * 1000)
ModuleState = codec.ModuleState


def _run(profile, tmp_path, name="s", controller="pd", duration_s=0.8, faults=(), **kw):
    path = tmp_path / f"{name}.mcap"
    session = Session(profile, SessionOptions(controller=controller, duration_s=duration_s, lockstep=True,
                                              log_path=path, seed=3, faults=faults), **kw)
    return session, session.run(), path


def _assert_arm_safe(session):
    """Every emulated module braked, not enabled, applying no torque."""
    arm = session.emulator.node.arm
    for m in arm.modules:
        assert m.state is not ModuleState.ENABLED, f"node {m.node_id} still enabled"
        assert m.brake_engaged_cmd, f"node {m.node_id}: brake not commanded"
    assert all(arm.plant.brake_engaged), "a brake is not engaged"
    assert all(t == 0.0 for t in arm.truth()[5]), f"torque still applied: {arm.truth()[5]}"


def _assert_end_record(path, result):
    log = open_log(path)
    assert log.finished
    end = log.end
    assert end["exit_code"] == str(result.exit_code)
    assert end["final_state"] == result.state.value
    assert end["reason"] == result.reason
    return log


def _states(log):
    return np.asarray(log.columns(topics.TOPIC_CYCLE)["state"])


def _first_k(log, state):
    cyc = log.columns(topics.TOPIC_CYCLE)
    where = np.nonzero(np.asarray(cyc["state"]) == state)[0]
    return int(np.asarray(cyc["period_index"])[where[0]]) if len(where) else None


def _tx_controls(log):
    """(command, node) of every CONTROL frame the host sent."""
    out = []
    for m in log.messages(topics.TOPIC_CAN):
        if m["direction"] == "tx" and 0x200 < m["arbitration_id"] < 0x280:
            out.append((m["data"][0], m["arbitration_id"] - 0x200))
    return out


def _fault_events(log):
    return [e["message"] for e in log.messages(topics.TOPIC_EVENTS) if e["kind"] == "fault"]


class Intruder:
    """A second sender on the session's virtual bus: what a third party wired to the CAN bus can do."""

    def __init__(self, channel, now_ns=lambda: 0):
        # now_ns: the session's clock, so that its frames carry the session time they were sent
        # at (a spoofed answer that predates the host's command is rightly rejected as stale)
        self.bus = Transport("virtual", channel, 1_000_000, now_ns)

    def send(self, frame):
        self.bus.send(frame.arbitration_id, frame.data)

    def close(self):
        self.bus.close()


def _at(k0, action):
    """A core hook that runs `action(k)` once, in the running cycle k0, and changes nothing."""
    def hook(k, out):
        if k == k0:
            action(k)
        return out

    return hook


# ------------------------------------------------------------------ 1. torque slots by node id
@pytest.mark.parametrize("node_ids", [(2, 1), (1, 3), (3, 6)], ids=["permuted", "gapped", "two-groups"])
def test_each_joint_gets_its_own_torque_whatever_its_node_id(mrm2, tmp_path, channel, node_ids):
    joints = [{**j.model_dump(mode="json"), "node_id": n} for j, n in zip(mrm2.joints, node_ids)]
    profile = mrm2.with_overrides(bus={"channel": channel}, joints=joints)
    from mrm_hil.calibration import ensure_calibration

    ensure_calibration(profile, emulated=True)  # node ids are part of the plant hash: a table of its own
    session, result, path = _run(profile, tmp_path, controller="proposed", duration_s=1.5)
    assert result.exit_code == 0 and "duration" in result.reason, result.reason
    log = _assert_end_record(path, result)
    cyc, truth = log.columns(topics.TOPIC_CYCLE), log.columns(topics.TOPIC_TRUTH)
    k = np.asarray(cyc["period_index"])
    running = np.nonzero(np.asarray(cyc["state"]) == "running")[0]
    # the command of cycle k drives the plant from t_k to t_k+1: truth at t_{k+1} holds what each
    # module applied, in joint order; quantized to the wire's 0.0005 N*m
    t_truth = np.asarray(truth["t_ns"])
    rows = np.searchsorted(t_truth, (k[running] + 1) * 1_000_000)
    applied = np.asarray(truth["tau_m_nm"])[rows]
    commanded = np.asarray(cyc["tau_cmd_nm"])[running]
    assert np.max(np.abs(applied - commanded)) <= codec.TORQUE_STEP_NM / 2 + 1e-12
    assert np.max(np.abs(commanded)) > 0.01  # both joints carry torque (gravity), so a swap would show
    _assert_arm_safe(session)


def test_busload_counts_a_command_frame_per_group_the_node_ids_fall_in(mrm2):
    from mrm_hil.host.busload import busload_of

    joints = [{**j.model_dump(mode="json"), "node_id": n} for j, n in zip(mrm2.joints, (3, 6))]
    rows = busload_of(mrm2.with_overrides(joints=joints)).rows
    names = [r.frame.name for r in rows]
    assert names.count("TORQUE_CMD_G0") == 1 and names.count("TORQUE_CMD_G1") == 1
    assert "FEEDBACK_3" in names and "FEEDBACK_6" in names and "FEEDBACK_1" not in names


# --------------------------------------------------------------- 2. the controlled stop is supervised
class _RunawayHold(HoldController):
    """A hold law that drives joint 2 (a stop whose ramp accelerates the arm): a test double."""

    push_from_k = 10**9
    push_nm = 0.4

    def update(self, inp):
        out = super().update(inp)
        if inp.period_index >= self.push_from_k:
            torques = list(out.torque_nm)
            torques[1] = self.push_nm
            return out.__class__(tuple(torques))
        return out


@pytest.mark.parametrize("push_nm, caught_by", [
    (0.15, "speed +"),  # the arm speeds up until its speed limit
    (0.4, "encoders disagree with the motor torque"),  # the rotor's acceleration: torque mismatch first
])
def test_a_stop_that_accelerates_the_arm_escalates_to_brakes_and_torque_off(mrm2, tmp_path, channel, monkeypatch,
                                                                            push_nm, caught_by):
    import mrm_hil.host.phases as phases
    import mrm_hil.host.reactions as reactions

    duration_s = 0.5
    run_k0 = {}
    _RunawayHold.push_from_k = 10**9
    monkeypatch.setattr(_RunawayHold, "push_nm", push_nm)

    def start_pushing(k, out):
        run_k0.setdefault("k", k)
        _RunawayHold.push_from_k = run_k0["k"] + int(duration_s * 1000)  # the stop's first cycle
        return out

    monkeypatch.setattr(phases, "HoldController", _RunawayHold)  # the hold of the enable and of the stop
    monkeypatch.setattr(reactions, "HoldController", _RunawayHold)
    profile = mrm2.with_overrides(bus={"channel": channel})
    if caught_by.startswith("speed"):  # joint 2 a low speed limit (as the fault table's speed row)
        joints = [j.model_dump(mode="json") for j in profile.joints]
        joints[1]["speed_limit_rad_s"] = 0.3
        profile = profile.with_overrides(joints=joints)
    # a swinging arm: the stop holds it under the hold law (an arm at rest is braked at once)
    path = tmp_path / "runaway.mcap"
    session = Session(profile, SessionOptions(controller="pd", duration_s=duration_s, lockstep=True, log_path=path),
                      core_hook=start_pushing, controller=_moving_pd(profile))
    result = session.run()
    assert result.exit_code == 4, result.reason
    assert result.reason.startswith("duration 0.5 s reached; then joint 2 (elbow, node 2): " + caught_by), result.reason
    assert "category 0" in result.reason
    log = _assert_end_record(path, result)
    events = _fault_events(log)
    assert any("category 0" in e for e in events), events
    cyc = log.columns(topics.TOPIC_CYCLE)
    stop_k = _first_k(log, "stopping")
    fault_t = [e["log_time_ns"] for e in log.messages(topics.TOPIC_EVENTS) if "category 0" in e["message"]][0]
    k = np.asarray(cyc["period_index"])
    first_over = fault_t // 1_000_000
    if caught_by.startswith("speed"):
        # in the first cycle whose measured speed passed the limit
        qd = np.abs(np.asarray(cyc["qd_rad_s"])[:, 1])
        assert first_over == int(k[np.nonzero((k >= stop_k) & (qd > profile.joints[1].speed_limit_rad_s))[0][0]])
    # well inside the 0.2 s hold it ran for before
    assert 0 < first_over - stop_k < 100
    # from then on: torque off on the wire, and the arm comes to rest on its brakes
    after = k > first_over
    assert np.all(np.asarray(cyc["tau_cmd_nm"])[after] == 0.0)
    assert (0x04, 2) in _tx_controls(log) and (0x02, 2) in _tx_controls(log)  # BRAKE_ENGAGE, DISABLE
    _assert_arm_safe(session)
    # the brakes bring the arm to rest (it may still slide on them when the session ends)
    arm = session.emulator.node.arm
    arm.advance_to(arm.t_ns + 300_000_000)
    assert max(abs(v) for v in arm.plant.qd_rad_s) < 0.01


def test_a_module_lost_during_the_stop_escalates_to_brakes_and_torque_off(mrm2, tmp_path, channel):
    profile = mrm2.with_overrides(bus={"channel": channel})
    # the stop begins 0.5 s after running starts (~0.09 s); joint 2 falls silent inside it
    probe_session, probe, probe_path = _run(profile, tmp_path, "probe", duration_s=0.5)
    stop_k = _first_k(open_log(probe_path), "stopping")
    silent_s = (stop_k + 5) / 1000
    session, result, path = _run(profile, tmp_path, duration_s=0.5, faults=(parse_fault(f"silence:at={silent_s},joint=2"),))
    assert result.exit_code == 4, result.reason
    assert "no feedback" in result.reason and "category 0" in result.reason
    log = _assert_end_record(path, result)
    detected = [e["log_time_ns"] for e in log.messages(topics.TOPIC_EVENTS) if "category 0" in e["message"]][0] // 1_000_000
    limit = profile.safety.feedback_loss_limit
    assert detected - (stop_k + 5) <= limit + 2
    _assert_arm_safe(session)


# ------------------------------------------------------------------- 3. a stop request in set-up
@pytest.mark.parametrize("phase", ["discovering", "homing", "enabling"])
def test_sigint_during_set_up_ends_the_session_there_with_the_brakes_never_released(mrm2, tmp_path, channel, phase):
    profile = mrm2.with_overrides(bus={"channel": channel})

    path = tmp_path / "sig.mcap"
    session = Session(profile, SessionOptions(controller="pd", duration_s=0.8, lockstep=True, log_path=path))
    phases, step, sent = session.phases, session.phases.step, []

    def signalled_step():
        # a real SIGINT, through the handler the session installs, in the phase under test;
        # in enabling: while the torque holds the arm and the brake is still engaged
        if not sent and phases.state.value == phase and (phase != "enabling" or phases.phase_step == 2):
            sent.append(True)
            signal.raise_signal(signal.SIGINT)
        step()

    phases.step = signalled_step
    result = session.run()
    assert result.exit_code == 0, result.reason
    assert f"stop requested (SIGINT) during {phase}" in result.reason
    log = _assert_end_record(path, result)
    states = set(_states(log))
    assert "running" not in states and result.state.value == "stopped"
    assert all(command != codec.ControlCommand.BRAKE_RELEASE for command, _ in _tx_controls(log))
    _assert_arm_safe(session)
    # the stop request was acted on in the cycle it arrived
    assert len(log.columns(topics.TOPIC_CYCLE)["period_index"]) < 400


# ------------------------------------------------------------ 4. a lost log, exceptions, bus-off
def test_a_dead_log_writer_ends_in_a_controlled_stop_with_exit_5(mrm2, tmp_path, channel):
    profile = mrm2.with_overrides(bus={"channel": channel})
    holder = {}

    def kill_writer(k):
        log = holder["s"].log
        os.kill(log.writer_pid, signal.SIGKILL)
        log._proc.wait(30)  # dead before the next hand-over: that one fails, deterministically

    session = Session(profile, SessionOptions(controller="pd", duration_s=2.0, lockstep=True, log_path=tmp_path / "l.mcap"),
                      core_hook=_at(AT_K, kill_writer))
    holder["s"] = session
    result = session.run()
    assert result.exit_code == 5, result.reason
    assert "writer process" in result.reason and "controlled stop" in result.reason
    assert result.state.value == "faulted"
    # the stop came within the first log hand-over after the kill (lock-step hands over every 50 ms)
    assert result.cycles < AT_K + 50 + 300
    _assert_arm_safe(session)


def test_an_exception_in_the_controller_ends_in_a_controlled_stop_and_says_so(mrm2, tmp_path, channel):
    def boom(k):
        raise RuntimeError("estimator diverged (test double)")

    profile = mrm2.with_overrides(bus={"channel": channel})
    session, result, path = _run(profile, tmp_path, core_hook=_at(AT_K, boom))
    assert result.exit_code == 4
    assert "internal error in the running cycle: RuntimeError: estimator diverged" in result.reason
    log = _assert_end_record(path, result)
    assert _first_k(log, "stopping") == AT_K
    assert "category 0" not in result.reason  # the measurements were good: held, then braked
    assert any("Traceback" in e for e in _fault_events(log))
    _assert_arm_safe(session)


def test_an_exception_while_measuring_cuts_torque_at_once(mrm2, tmp_path, channel, monkeypatch):
    profile = mrm2.with_overrides(bus={"channel": channel})
    from mrm_hil.host.measuring import Measurement

    original = Measurement.process

    def broken(self, frames):
        if self.s.k == AT_K:
            raise ValueError("codec bug (test double)")
        return original(self, frames)

    monkeypatch.setattr(Measurement, "process", broken)
    session, result, path = _run(profile, tmp_path)
    assert result.exit_code == 4 and "ValueError: codec bug" in result.reason
    log = _assert_end_record(path, result)
    cyc = log.columns(topics.TOPIC_CYCLE)
    k = np.asarray(cyc["period_index"])
    assert np.all(np.asarray(cyc["tau_cmd_nm"])[k >= AT_K] == 0.0)  # nothing to control with: no torque
    _assert_arm_safe(session)


def test_an_exception_in_the_emulator_ends_the_session_with_exit_3(mrm2, tmp_path, channel):
    profile = mrm2.with_overrides(bus={"channel": channel})
    holder = {}

    def break_emulator(k):
        arm = holder["s"].emulator.node.arm

        def advance_to(t_ns):
            raise FloatingPointError("plant diverged (test double)")

        arm.advance_to = advance_to

    session = Session(profile, SessionOptions(controller="pd", duration_s=0.8, lockstep=True, log_path=tmp_path / "e.mcap"),
                      core_hook=_at(AT_K, break_emulator))
    holder["s"] = session
    result = session.run()
    assert result.exit_code == 3 and "emulator: FloatingPointError: plant diverged" in result.reason
    log = _assert_end_record(tmp_path / "e.mcap", result)
    assert result.state.value == "faulted" and result.cycles < AT_K + 300
    assert "running" in set(_states(log))


def test_bus_off_says_nothing_can_be_sent_and_the_end_record_has_exit_3(mrm2, tmp_path, channel):
    profile = mrm2.with_overrides(bus={"channel": channel})
    real = Transport("virtual", channel, 1_000_000, lambda: 0)
    path = tmp_path / "b.mcap"
    session = Session(profile, SessionOptions(controller="pd", duration_s=1.0, lockstep=True, log_path=path),
                      transport=FailingTransport(real, 500))
    result = session.run()
    assert result.exit_code == 3 and result.state.value == "faulted"
    assert "bus-off" in result.reason and "the modules brake on their own command timeout" in result.reason
    log = _assert_end_record(path, result)
    assert log.topic_counts[topics.TOPIC_CYCLE] == result.cycles
    # the modules' own timeout, the last line, has done its work by the time the emulator stopped
    arm = session.emulator.node.arm
    arm.advance_to(arm.t_ns + 50_000_000)
    _assert_arm_safe(session)


# -------------------------------------------------------- 5. a module leaving its state mid-run
@pytest.mark.parametrize("change, words", [
    (lambda m: setattr(m, "state", ModuleState.DISABLED), "enabled clear"),
    (lambda m: setattr(m, "brake_engaged_cmd", True), "brake_engaged set"),
    (lambda m: setattr(m, "homed", False), "homed clear"),
], ids=["disabled", "brake", "homing-lost"])
def test_a_module_that_leaves_its_running_state_is_a_fault(mrm2, tmp_path, channel, change, words):
    profile = mrm2.with_overrides(bus={"channel": channel})
    holder = {}
    session = Session(profile, SessionOptions(controller="pd", duration_s=0.8, lockstep=True, log_path=tmp_path / "m.mcap"),
                      core_hook=_at(AT_K, lambda k: change(holder["s"].emulator.node.arm.modules[1])))
    holder["s"] = session
    result = session.run()
    assert result.exit_code == 4, result.reason
    assert "joint 2 (elbow, node 2): module status" in result.reason and words in result.reason
    log = _assert_end_record(tmp_path / "m.mcap", result)
    # the change is read with the next answers: the stop begins at most two cycles later
    # (a brake shows when it has engaged, brake_engage_s later)
    slack = 2 + (int(profile.emulator.brake_engage_s * 1000) if "brake" in words else 0)
    assert 0 < _first_k(log, "stopping") - AT_K <= slack
    _assert_arm_safe(session)


# ------------------------------------------------------------- 6. recovery from a module in FAULT
def _left_in_fault(monkeypatch, code):
    """Emulated arms whose joint 1 is in FAULT before any host speaks: as the module's own command
    timeout leaves it when the host before this one crashed."""
    import mrm_hil.emulator.arm as arm_module

    class LeftInFault(arm_module.EmulatedArm):
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            m = self.modules[0]
            m.fail(code)
            m.command_timeout = code == codec.FaultCode.COMMAND_TIMEOUT

    monkeypatch.setattr(arm_module, "EmulatedArm", LeftInFault)


def test_a_module_left_in_fault_is_reset_and_the_session_runs(mrm2, tmp_path, channel, monkeypatch):
    _left_in_fault(monkeypatch, codec.FaultCode.COMMAND_TIMEOUT)
    profile = mrm2.with_overrides(bus={"channel": channel})
    session, result, path = _run(profile, tmp_path)
    assert result.exit_code == 0 and "duration" in result.reason, result.reason
    log = open_log(path)
    assert (codec.ControlCommand.FAULT_RESET, 1) in _tx_controls(log)
    assert "running" in set(_states(log))


def test_a_module_whose_fault_persists_is_refused_with_its_code(mrm2, tmp_path, channel, monkeypatch):
    _left_in_fault(monkeypatch, codec.FaultCode.OVER_CURRENT)
    profile = mrm2.with_overrides(bus={"channel": channel})
    session, result, path = _run(profile, tmp_path, faults=(parse_fault("module-fault:joint=1,at=0,code=4"),))
    assert result.exit_code == 3
    assert "joint 1 (shoulder, node 1) (fault code 4): FAULT_RESET refused" in result.reason
    log = _assert_end_record(path, result)
    assert "running" not in set(_states(log))
    _assert_arm_safe(session)


# ------------------------------------------------------------------ 7. bus integrity, host side
def _feedback_like(session, i, link_offset_counts=0, counter=None):
    """A FEEDBACK of joint i with a valid CRC and the counter the host expects next."""
    js = session.measurement.joint_state
    spec = session.measurement.specs[i]
    motor = int(js.motor_full[i]) & 0xFFFFFF
    modulus = spec.link_counts_per_rev
    link = (int(np.floor(float(js.q_rad[i]) / (2 * np.pi) * modulus)) + spec.link_zero_count + link_offset_counts) % modulus
    counter = session.k % 16 if counter is None else counter
    return codec.encode_feedback(session.profile.joints[i].node_id, motor, link, counter, int(session.measurement.status_flags[i]))


@pytest.mark.parametrize("attack", ["spoofed-feedback", "replayed-feedback", "torque-command", "disable",
                                    "brake-engage", "set-home", "heartbeat"])
def test_frames_of_a_second_sender_stop_the_session_at_once(mrm2, tmp_path, channel, attack):
    profile = mrm2.with_overrides(bus={"channel": channel})
    holder = {}

    def act(k):
        s = holder["s"]
        if attack == "spoofed-feedback":
            intruder.send(_feedback_like(s, 0, link_offset_counts=4000))  # 0.05 rad off, valid CRC and counter
        elif attack == "replayed-feedback":
            intruder.send(holder["old"])
        elif attack == "torque-command":
            frame, _ = codec.encode_torque_command([0.4, 0.4], [True, True], k % 16, 0)
            intruder.send(frame)
        elif attack == "disable":
            intruder.send(codec.encode_control(2, codec.ControlCommand.DISABLE, 0, 77))
        elif attack == "brake-engage":
            intruder.send(codec.encode_control(2, codec.ControlCommand.BRAKE_ENGAGE, 0, 77))
        elif attack == "set-home":
            intruder.send(codec.encode_control(1, codec.ControlCommand.SET_HOME, 12345, 77))
        elif attack == "heartbeat":
            intruder.send(codec.encode_host_heartbeat(1, 9))

    def hook(k, out):
        s = holder["s"]
        if k == AT_K - 16:
            # an answer the host accepted 16 cycles before the attack: same counter, older data
            holder["old"] = _feedback_like(s, 0, counter=AT_K % 16)
        if k == AT_K:
            act(k)
        return out

    session = Session(profile, SessionOptions(controller="pd", duration_s=0.8, lockstep=True, log_path=tmp_path / "a.mcap"),
                      core_hook=hook, controller=_moving_pd(profile))
    holder["s"] = session
    intruder = Intruder(channel, session.clock.now_ns)
    try:
        result = session.run()
    finally:
        intruder.close()
    assert result.exit_code == 4, result.reason
    assert "another sender on the bus" in result.reason, result.reason
    log = _assert_end_record(tmp_path / "a.mcap", result)
    # the host reads the intruder's frame with the next cycle's answers and stops there
    assert _first_k(log, "stopping") == AT_K + 1
    _assert_arm_safe(session)


def _moving_pd(profile):
    import math

    from mrm_hil.control.factory import JointPdController

    q0 = tuple(profile.arm.start_pose_rad)

    def trajectory(t):
        w = 2 * math.pi
        return (q0[0] + 0.1 * math.sin(w * t), *q0[1:]), (0.1 * w * math.cos(w * t), *([0.0] * (len(q0) - 1)))

    return JointPdController(profile, 400.0, 10.0, trajectory=trajectory)


def test_an_exact_duplicate_answer_is_only_counted(mrm2, tmp_path, channel):
    profile = mrm2.with_overrides(bus={"channel": channel})
    session, result, path = _run(profile, tmp_path, faults=(parse_fault(f"duplicate:at={AT_S},joint=2,count=5"),))
    assert result.exit_code == 0 and result.stats["frames_rejected"][1] == 5


# ------------------------------------------------------------ 11. a stop request during calibrate
def test_sigint_during_calibrate_exits_0_and_writes_no_table(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import mrm_hil.calibration as calibration
    from mrm_hil.cli import app

    original = calibration._Recorder.update
    calls = {"n": 0}

    def update(self, inp):
        calls["n"] += 1
        if calls["n"] == 200:  # a user's Ctrl-C, 0.2 s into the sweep
            signal.raise_signal(signal.SIGINT)
        return original(self, inp)

    monkeypatch.setattr(calibration._Recorder, "update", update)
    table = tmp_path / "table.npz"
    result = CliRunner().invoke(app, ["calibrate", "mrm2", "--out", str(table)])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == 0, result.output
    assert "stop requested (SIGINT)" in result.output and "no table written" in result.output
    assert not table.exists()


def test_a_backlog_whose_counter_comes_round_is_not_a_second_sender(mrm2, tmp_path, channel):
    """A module (or an emulator) that stalled for 16 periods answers every command it missed, in
    order: the answers to commands k and k + 16 both echo counter c, with the 15 other counters'
    answers between them. That is one sender: the later same-counter answer is only counted."""
    profile = mrm2.with_overrides(bus={"channel": channel})
    holder = {}

    def backlog(k):
        s = holder["s"]
        base = (s.hardware.link.command_counter + 1) % 16  # the counter of the command this cycle sends
        frames = [_feedback_like(s, 0, counter=(base + j) % 16) for j in range(16)]
        # the answer to the command 16 back (counter base, other data), then the 15 after it,
        # then (from the real module) the answer to this cycle's command, also counter base
        frames[0] = _feedback_like(s, 0, link_offset_counts=3, counter=base)
        for f in frames:
            holder["intruder"].send(f)

    session = Session(profile, SessionOptions(controller="pd", duration_s=0.8, lockstep=True, log_path=tmp_path / "b.mcap"),
                      core_hook=_at(AT_K, backlog))
    holder["s"] = session
    holder["intruder"] = Intruder(channel, session.clock.now_ns)
    try:
        result = session.run()
    finally:
        holder["intruder"].close()
    assert result.exit_code == 0 and "duration" in result.reason, result.reason
    assert result.stats["frames_rejected"][0] >= 16  # the backlog, counted
