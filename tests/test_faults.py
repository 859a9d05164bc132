"""The fault matrix of docs/SAFETY.md in lock-step: one case per row, each asserting the detection time
(cycles), the outcome (continue, or a controlled stop with brakes engaged and torque off), the exit
code, the reason text, and that the log holds every cycle up to the end."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from _bus_doubles import FailingTransport

from mrm_hil.config import load_profile
from mrm_hil.io.clock import SteppedClock
from mrm_hil.control.factory import JointPdController
from mrm_hil.fault_specs import parse_fault
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.host.session import Session, SessionOptions

AT_S = 0.4  # faults start here (session time), inside the running phase
AT_K = int(AT_S * 1000)


def moving_pd(profile, joint=0, speed_rad_s=0.4):
    """A PD that turns one joint at a constant speed from the running phase on: its encoder,
    frozen, shows at once, and as fast whatever time the bring-up took (a swing's speed at the
    fault would depend on when running began: a CANopen bring-up takes ~35 cycles longer)."""
    q0 = tuple(profile.arm.start_pose_rad)
    direction = [0.0] * len(q0)
    direction[joint] = 1.0

    def trajectory(t):
        return (tuple(q + a * speed_rad_s * t for q, a in zip(q0, direction)),
                tuple(a * speed_rad_s for a in direction))

    return JointPdController(profile, 400.0, 10.0, trajectory=trajectory)


@dataclass
class Case:
    name: str
    faults: tuple = ()
    exit_code: int = 0
    reason: str = "duration"
    detect_max_cycles: int | None = None  # cycles from AT_K to the stop
    # controllers whose motion of the faulty joint is too slow for detect_max_cycles to apply
    # (a frozen encoder shows only as fast as its joint moves): the reason is still asserted
    slow_for: tuple = ()
    profile: dict = field(default_factory=dict)
    hook: object = None
    moving: bool = False
    clock: object = None
    check: object = None
    by_protocol: dict = field(default_factory=dict)  # protocol -> the fields of its outcome that differ


def _replaced(out, **fields):
    """A controller output with some fields replaced, whatever the controller (PD's slotted
    output or the paper controllers' NamedTuple)."""
    if hasattr(out, "_replace"):
        return out._replace(**fields)
    copy = out.__class__(out.torque_nm, out.q_ref)
    for name in out.__slots__:
        setattr(copy, name, fields.get(name, getattr(out, name)))
    return copy


def _nan_after(k0):
    def hook(k, out):
        if k == k0:
            return _replaced(out, torque_nm=tuple(float("nan") for _ in out.torque_nm))
        return out

    return hook


def _push_joint(k0, k1, joint, torque_nm):
    """Replace the command of one joint with a constant torque: the arm accelerates."""
    def hook(k, out):
        if k0 <= k < k1:
            t = list(out.torque_nm)
            t[joint] = torque_nm
            return _replaced(out, torque_nm=tuple(t))
        return out

    return hook


def _force(k0, force_n):
    def hook(k, out):
        if k >= k0:
            return _replaced(out, interaction_force_n=force_n)
        return out

    return hook


def _late(k0, k1, late_ns):
    """A factory of stepped clocks late in [k0, k1): a clock keeps time, so each session gets its own."""
    return lambda: SteppedClock(lateness_ns=lambda deadline: late_ns if k0 * 1_000_000 <= deadline < k1 * 1_000_000 else 0)


def _over_limit(k0, k1, torque_nm):
    """Commands +-torque_nm (signed as the controller's command), above the limit, for k0 <= k < k1."""
    def hook(k, out):
        if k0 <= k < k1:
            return _replaced(out, torque_nm=tuple(torque_nm if t >= 0 else -torque_nm for t in out.torque_nm))
        return out

    return hook


LIMIT = 3  # the shipped profile's feedback_loss_limit
CASES = [
    Case("one-feedback-lost", (parse_fault(f"drop-feedback:at={AT_S},joint=1,count=1"),),
         check=lambda r, log: r.stats["feedback_lost"][0] == 1),
    Case("feedback-lost-beyond-limit", (parse_fault(f"drop-feedback:at={AT_S},joint=1,count=10"),), 4,
         "joint 1 (shoulder, node 1): no feedback for 4 cycles", LIMIT + 1),
    # an MIT actuator answers each command: a lost one is a lost answer at once (and the module's
    # timeout fault, which MIT cannot report, keeps it quiet)
    Case("torque-command-lost", (parse_fault(f"drop-command:at={AT_S},joint=2,count=40"),), 4,
         "joint 2 (elbow, node 2): module reports fault 1 (COMMAND_TIMEOUT)", 20 + 3,
         profile={"safety": {"feedback_loss_limit": 100}},
         by_protocol={"mit": dict(reason="joint 2 (elbow, node 2): no feedback for 101 cycles", detect_max_cycles=101 + 1)}),
    # a CiA 402 TPDO carries no counter: a late one is taken as the next cycle's (a sample one
    # period old), the first cycle without one is a lost feedback, and of two in one cycle the
    # later is taken, the earlier rejected
    # (an MIT joint answers with two frames, its actuator's reply and its encoder's TPDO: each
    # late or repeated one is counted)
    Case("delayed-frames", (parse_fault(f"delay:at={AT_S},joint=1,count=3"),),
         check=lambda r, log: r.stats["frames_rejected"][0] == 3,
         by_protocol={"cia402": dict(check=lambda r, log: (r.stats["feedback_lost"][0], r.stats["frames_rejected"][0]) == (1, 1)),
                      "mit": dict(check=lambda r, log: (r.stats["feedback_lost"][0], r.stats["frames_rejected"][0]) == (1, 2))}),
    Case("duplicated-frames", (parse_fault(f"duplicate:at={AT_S},joint=2,count=5"),),
         check=lambda r, log: r.stats["frames_rejected"][1] == 5,
         by_protocol={"mit": dict(check=lambda r, log: r.stats["frames_rejected"][1] == 10)}),
    Case("reordered-frames", (parse_fault(f"reorder:at={AT_S},joint=1,count=2"),),
         check=lambda r, log: r.stats["frames_rejected"][0] == 2,
         by_protocol={"cia402": dict(check=lambda r, log: (r.stats["feedback_lost"][0], r.stats["frames_rejected"][0]) == (1, 1)),
                      "mit": dict(check=lambda r, log: (r.stats["feedback_lost"][0], r.stats["frames_rejected"][0]) == (1, 2))}),
    Case("corrupted-once", (parse_fault(f"corrupt:at={AT_S},joint=1,count=1"),),
         check=lambda r, log: r.stats["crc_errors"][0] == 1),
    Case("corrupted-beyond-limit", (parse_fault(f"corrupt:at={AT_S},joint=1,count=20"),), 4,
         "joint 1 (shoulder, node 1): 6 corrupted frames (limit 5)", 6),
    Case("module-never-appears", (parse_fault("never-appear:joint=2"),), 3, "joint 2 (elbow, node 2): no answer"),
    Case("module-silent", (parse_fault(f"silence:at={AT_S},joint=2"),), 4, "joint 2 (elbow, node 2): no feedback", LIMIT + 1),
    # mrmcan's state reports repeat what every feedback's flags say; a CANopen host consumes each
    # drive's heartbeat and loses the drive when none is younger than its heartbeat timeout (0.3 s;
    # the last came up to one period, 0.1 s, before the fault)
    Case("status-lost", (parse_fault(f"drop-status:at={AT_S},joint=2"),),
         by_protocol={"cia402": dict(exit_code=4, reason="joint 2 (elbow, node 2): no heartbeat for",
                                     detect_max_cycles=300 + 2),
                      "mit": dict(exit_code=4, reason="joint 2 (elbow, node 2): link encoder (node 18): no heartbeat for",
                                  detect_max_cycles=300 + 2)}),
    # MIT has no fault report: a faulted actuator goes quiet, a lost answer
    Case("module-fault", (parse_fault(f"module-fault:at={AT_S},joint=2,code=4"),), 4,
         "joint 2 (elbow, node 2): module reports fault 4 (OVER_CURRENT)", 2,
         by_protocol={"mit": dict(reason="joint 2 (elbow, node 2): no feedback for 4 cycles", detect_max_cycles=LIMIT + 2)}),
    # the human of the paper's controllers swings mostly the elbow: the shoulder moves at a few
    # mrad/s, so DRC and DISMC (F/T sensor) see its frozen encoder 140-160 cycles on; the
    # sensorless proposed controller's phantom force trips first, and the stop names the encoder
    Case("stuck-encoder-shoulder", (parse_fault(f"stuck-encoder:at={AT_S},joint=1"),), 4,
         "joint 1 (shoulder, node 1)", 50, moving=True, slow_for=("drc", "dismc")),
    Case("stuck-encoder-elbow", (parse_fault(f"stuck-encoder:at={AT_S},joint=2"),), 4,
         "joint 2 (elbow, node 2)", 50, moving=True),
    Case("encoder-jump", (parse_fault(f"encoder-jump:at={AT_S},joint=2"),), 4, "joint 2 (elbow, node 2): link encoder jumped", 3),
    # (its frames on id 0x001 are commands to MIT actuator 1: a second sender's, as they are)
    Case("babbling-node", (parse_fault(f"babble:at={AT_S},duration=0.3"),), 4, "no feedback for 4 cycles", LIMIT + 1,
         by_protocol={"mit": dict(reason="a host's frame (id 0x001) that this host did not send", detect_max_cycles=2)}),
    Case("nan-in-controller", exit_code=4, reason="non-finite torque command", detect_max_cycles=1, hook=_nan_after(AT_K),
         check=lambda r, log: np.all(np.isfinite(np.asarray(log.columns(topics.TOPIC_CYCLE)["tau_cmd_nm"])))),
    Case("torque-limit", hook=_over_limit(AT_K, AT_K + 5, 1.0),  # mrm2's limit: 0.4 N*m
         check=lambda r, log: min(r.stats["torque_saturated_cycles"]) >= 5),
    Case("speed-limit", exit_code=4, reason="joint 2 (elbow, node 2): speed", detect_max_cycles=60,
         hook=_push_joint(AT_K, AT_K + 400, 1, 0.2), profile={"joints": None}),
    Case("force-hard-limit-stop", exit_code=4, reason="interaction force 55.0 N above the hard limit", detect_max_cycles=1,
         hook=_force(AT_K, 55.0)),
    Case("force-hard-limit-compliant-hold", hook=_force(AT_K, 55.0), profile={"safety": {"force_reaction": "compliant_hold"}},
         check=lambda r, log: "holding" in set(log.columns(topics.TOPIC_CYCLE)["state"])),
    Case("overruns-short-burst", clock=_late(AT_K, AT_K + 10, 1_500_000), check=lambda r, log: r.skipped_periods == 5),
    Case("overruns-persist", exit_code=4, reason="consecutive overruns persist", clock=_late(AT_K, AT_K + 100, 1_500_000),
         detect_max_cycles=60),
]


CONTROLLERS = ("pd", "proposed", "drc", "dismc")


#: the profile of each protocol's drives (the mrm2 arm behind them)
PROFILE_OF_PROTOCOL = {"mrmcan": "mrm2", "cia402": "mrm2-cia402", "mit": "mrm2-mit"}
#: rows that cannot apply to a protocol, and why
NOT_APPLICABLE = {
    # a CANopen PDO carries no checksum of its own (the CAN frame's CRC is the controller's):
    # a corrupted TPDO is a wrong value, which the encoder-jump and consistency rows catch
    "cia402": {"corrupted-once", "corrupted-beyond-limit"},
    "mit": {"corrupted-once", "corrupted-beyond-limit"},  # no checksum either
}


def _matrix():
    """Every row with the PD on every protocol in the fast loop (-m "not slow"), with the paper's
    controllers on the reference protocol in the full suite."""
    for case in CASES:
        for protocol in PROFILE_OF_PROTOCOL:
            if case.name in NOT_APPLICABLE.get(protocol, ()):
                continue
            row = replace(case, **case.by_protocol.get(protocol, {}))
            for controller in CONTROLLERS if protocol == "mrmcan" else ("pd",):
                marks = () if controller == "pd" else (pytest.mark.slow,)
                yield pytest.param(row, controller, protocol, marks=marks, id=f"{case.name}-{controller}-{protocol}")


@pytest.mark.parametrize("case,controller,protocol", list(_matrix()))
def test_fault_matrix(tmp_path, channel, case, controller, protocol):
    """Every row for every controller and protocol: the reason names the root cause, whatever the
    law (an encoder fault is reported as such, not as the phantom force a sensorless estimate
    makes of it) and whatever carries the frames."""
    base = load_profile(PROFILE_OF_PROTOCOL[protocol])
    profile = base.with_overrides(bus={"channel": channel}, **{k: v for k, v in case.profile.items() if v is not None})
    if "joints" in case.profile:  # speed-limit row: a low speed limit on every joint
        profile = profile.with_overrides(joints=[{**j.model_dump(mode="json"), "speed_limit_rad_s": 0.3} for j in profile.joints])
    log_path = tmp_path / "fault.mcap"
    options = SessionOptions(controller=controller, duration_s=0.8, lockstep=True, log_path=log_path, seed=5, faults=case.faults)
    # the PD holds the arm still: it swings joint 1 where the row needs motion; the paper's
    # controllers follow the human, who moves the arm
    session = Session(profile, options, core_hook=case.hook, clock=case.clock() if case.clock else None,
                      controller=moving_pd(profile, case.faults[0].joint - 1) if case.moving and controller == "pd" else None)
    result = session.run()
    assert result.exit_code == case.exit_code, result.reason
    assert case.reason in result.reason, result.reason
    if case.name.startswith("stuck-encoder"):  # the root cause, never the force it corrupts
        assert "stuck or slipped encoder" in result.reason.split(";")[0], result.reason
    log = open_log(log_path)
    assert log.finished
    cyc = log.columns(topics.TOPIC_CYCLE)
    k = np.asarray(cyc["period_index"])
    states = np.asarray(cyc["state"])
    # every executed cycle is in the log; gaps only where periods were skipped and counted
    assert len(k) == result.cycles
    assert int(np.sum(np.diff(k) - 1)) == result.skipped_periods
    truth = log.columns(topics.TOPIC_TRUTH)
    assert np.all(np.asarray(truth["brake_engaged"])[-1]), "the session must end braked"
    assert np.all(np.asarray(truth["tau_m_nm"])[-1] == 0.0), "the session must end with torque off"
    assert np.all(np.asarray(cyc["tau_cmd_nm"])[-1] == 0.0)
    if case.exit_code in (3, 4) and case.detect_max_cycles is not None and controller not in case.slow_for:
        stop_k = int(k[np.nonzero(states == "stopping")[0][0]])
        assert 0 <= stop_k - AT_K <= case.detect_max_cycles, f"detected after {stop_k - AT_K} cycles"
        # the arm does not fall during the controlled stop: it comes to rest near where it was
        tt = np.asarray(truth["t_ns"])
        j_stop = int(np.searchsorted(tt, stop_k * 1_000_000))
        q_true = np.asarray(truth["q_rad"])
        assert np.max(np.abs(q_true[j_stop:] - q_true[j_stop])) < 0.05
        assert np.max(np.abs(np.asarray(truth["qd_rad_s"])[-3:])) < 0.1
    if case.exit_code == 3:
        assert "running" not in set(states)
    if case.exit_code == 0:
        assert "running" in set(states) and states[-1] == "stopped"
    if case.check is not None:
        assert case.check(result, log)


def test_bus_failure_stops_without_resume(mrm2, tmp_path, channel):
    from mrm_hil.io.transport import Transport

    profile = mrm2.with_overrides(bus={"channel": channel})
    real = Transport("virtual", channel, 1_000_000, lambda: 0)
    # a real emulator on the channel, and a host transport that fails after 500 sends
    session = Session(profile, SessionOptions(controller="pd", duration_s=1.0, lockstep=True, log_path=tmp_path / "b.mcap"),
                      transport=FailingTransport(real, 500))
    result = session.run()
    assert result.exit_code == 3
    assert "bus-off" in result.reason
    log = open_log(tmp_path / "b.mcap")
    assert log.finished and log.topic_counts[topics.TOPIC_CYCLE] == result.cycles


def test_faults_from_the_profile_act_like_cli_faults(mrm2, tmp_path, channel):
    profile = mrm2.with_overrides(bus={"channel": channel}, emulator={"faults": [f"silence:at={AT_S},joint=2"]})
    result = Session(profile, SessionOptions(controller="pd", duration_s=0.8, lockstep=True, log_path=tmp_path / "p.mcap")).run()
    assert result.exit_code == 4 and "joint 2 (elbow, node 2): no feedback" in result.reason


def test_a_bad_fault_in_the_profile_names_the_field(mrm2):
    from mrm_hil.errors import ConfigError

    with pytest.raises(ConfigError, match="emulator.faults"):
        mrm2.with_overrides(emulator={"faults": ["meteor:at=1"]})


def test_an_idle_fault_layer_changes_nothing_on_the_bus_or_in_the_physics(tmp_path, mrm2):
    # a fault that never becomes active has the fault layer consulted on every frame, report and
    # physics step (emulator/faults.py): the bus and the physics must not tell it from no faults
    logs = []
    for name, faults in (("plain", ()), ("inactive", (parse_fault("corrupt:at=1000,joint=1"),))):
        path = tmp_path / f"{name}.mcap"
        result = Session(mrm2, SessionOptions(controller="proposed", duration_s=0.5, lockstep=True, log_path=path,
                                              seed=2, faults=faults)).run()
        assert result.exit_code == 0, result.reason
        logs.append(open_log(path))
    for topic in (topics.TOPIC_CAN, topics.TOPIC_TRUTH):
        a = [repr(m) for m in logs[0].messages(topic)]
        b = [repr(m) for m in logs[1].messages(topic)]
        assert len(a) > 500 and a == b, topic
