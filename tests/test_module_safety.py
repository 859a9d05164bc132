"""The emulated modules as safe drives, independent of any host (drivers/mrmcan/PROTOCOL.md):
ENABLE needs homing and a live HOST_HEARTBEAT, an ENABLED module faults when the heartbeat stops
(HOST_LOST), above its own speed limit (OVERSPEED) and on a torque command only a second sender
can have sent (FOREIGN_COMMAND). Each rule on both module paths (compiled and Python), and the two
paths frame for frame. No host session: frames go straight into an EmulatedArm at bench time.
"""

from __future__ import annotations

import pytest

from mrm_hil.config import load_profile
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.emulator.arm import EmulatedArm
from mrm_hil.fault_specs import parse_fault
from mrm_hil.emulator.modules import FLOAT_FIELDS, INT_FIELDS

Command = codec.ControlCommand
Result = codec.ControlResult
State = codec.ModuleState
Code = codec.FaultCode
MS = 1_000_000
HEARTBEAT_PERIOD_NS = 100 * MS  # the host's (PROTOCOL.md)
PATHS = ("no-faults", "idle-fault-layer")
# a fault that never becomes active: the fault layer is consulted on every frame (tests/test_module_cycle.py)
INACTIVE_FAULT = "corrupt:at=1000,joint=1"
FIELDS = tuple(f for f in INT_FIELDS | FLOAT_FIELDS if not f.startswith("status_key_")) + ("last_status_key",)


def _profile():
    return load_profile("mrm2").with_overrides(human={"present": False})


class Bench:
    """One EmulatedArm fed frames as a host (or a third party) sends them, at bench time t_ns, one
    period at a time; trace keeps every period's frames out, module state and truth."""

    def __init__(self, path: str):
        self.profile = _profile()
        faults = () if path == "no-faults" else (parse_fault(INACTIVE_FAULT),)
        self.arm = EmulatedArm(self.profile, 1, faults=faults)
        self.period_ns = self.profile.period_ns
        self.nodes = [j.node_id for j in self.profile.joints]
        self.t_ns = 0
        self.counter = 0  # the host's next TORQUE_CMD counter
        self.control_counter = 0
        self.heartbeats = 0
        self.out: list = []
        self.trace: list = []

    def send(self, frame) -> list:
        answer = self.arm.handle(frame.arbitration_id, frame.data, self.t_ns)
        self.out.extend(answer)
        return answer

    def control(self, command, argument: int = 0) -> list:
        results = []
        for node in self.nodes:
            [(aid, data)] = self.send(codec.encode_control(node, command, argument, self.control_counter))
            self.control_counter = (self.control_counter + 1) % 256
            results.append(codec.decode(aid, data).result)
        return results

    def heartbeat(self) -> None:
        self.send(codec.encode_host_heartbeat(1, self.heartbeats))
        self.heartbeats += 1

    def torque(self, torques, counter: int | None = None):
        """A TORQUE_CMD with every enable bit set: the host's next counter, or `counter`."""
        if counter is None:
            counter, self.counter = self.counter, (self.counter + 1) % 16
        frame, _ = codec.encode_torque_command(list(torques), [True] * len(torques), counter, 0)
        self.send(frame)
        return frame

    def period(self) -> None:
        self.out.extend(self.arm.periodic(self.t_ns))
        self.t_ns += self.period_ns
        self.arm.advance_to(self.t_ns)
        # truth(): immutable snapshots, kept as they are
        self.trace.append((self.out, [tuple(getattr(m, f) for f in FIELDS) for m in self.arm.modules],
                           self.arm.truth()))
        self.out = []

    def host_cycle(self, torques, heartbeat: bool = True) -> None:
        """What the host does in a period: its command, a heartbeat every 100 ms."""
        self.torque(torques)
        if heartbeat and self.t_ns % HEARTBEAT_PERIOD_NS == 0:
            self.heartbeat()
        self.period()

    def hold(self) -> list:
        """Motor torques that hold the arm where it is."""
        return list(self.arm.plant.holding_torque_nm)

    def applied(self) -> tuple:
        return self.arm.truth()[5]


def start(bench: Bench) -> None:
    """The host's start-up: a heartbeat (its first cycle), home, enable."""
    bench.heartbeat()
    assert bench.control(Command.SET_HOME, 0) == [Result.OK] * 2
    assert bench.control(Command.ENABLE) == [Result.OK] * 2
    assert all(m.state is State.ENABLED for m in bench.arm.modules)


def assert_stopped(bench: Bench, i: int, code: Code) -> None:
    """Module i in FAULT with `code`: brake commanded and (after its delay) engaged, torque off."""
    m = bench.arm.modules[i]
    assert m.state is State.FAULT and m.fault_code == code
    assert m.brake_engaged_cmd and not m.enable_bit and m.torque_nm == 0.0
    bench.period()
    assert bench.applied()[i] == 0.0
    for _ in range(round(bench.profile.emulator.brake_engage_s * 1e9 / bench.period_ns) + 1):
        bench.period()
    assert bench.arm.plant.brake_engaged[i]
    assert bench.applied()[i] == 0.0 and m.state is State.FAULT and m.fault_code == code


# ----------------------------------------------------------------------------- scenarios
# Each drives a bench and returns what it saw; the tests below assert on it, and
# test_both_paths_agree_on_every_rule runs each on both paths and compares them period by period.


def enable_unhomed(bench: Bench) -> dict:
    bench.heartbeat()
    refused = bench.control(Command.ENABLE)
    for _ in range(20):  # big torques meanwhile: nothing may act
        bench.host_cycle([0.4, 0.4])
    states = [m.state for m in bench.arm.modules]
    applied = {v for _, _, truth in bench.trace for v in truth[5]}
    homed = bench.control(Command.SET_HOME, 0)
    accepted = bench.control(Command.ENABLE)
    return dict(refused=refused, states=states, applied=applied, homed=homed, accepted=accepted)


def enable_without_heartbeat(bench: Bench) -> dict:
    assert bench.control(Command.SET_HOME, 0) == [Result.OK] * 2
    never = bench.control(Command.ENABLE)  # no heartbeat ever
    bench.heartbeat()
    timeout_ns = int(bench.profile.joints[0].heartbeat_timeout_s * 1e9)
    while bench.t_ns <= timeout_ns:  # the heartbeat goes stale (commands go on)
        bench.host_cycle([0.0, 0.0], heartbeat=False)
    stale = bench.control(Command.ENABLE)
    states = [m.state for m in bench.arm.modules]
    bench.heartbeat()
    fresh = bench.control(Command.ENABLE)
    return dict(never=never, stale=stale, states=states, fresh=fresh)


def heartbeat_lost(bench: Bench) -> dict:
    start(bench)
    hold = bench.hold()
    last_heartbeat_ns = None
    detected_ns = None
    while detected_ns is None and bench.t_ns < 2_000 * MS:
        beating = bench.t_ns <= 200 * MS  # the host's heartbeat stops after 200 ms; commands go on
        if beating and bench.t_ns % HEARTBEAT_PERIOD_NS == 0:
            last_heartbeat_ns = bench.t_ns
        t_period = bench.t_ns
        bench.host_cycle(hold, heartbeat=beating)
        if any(m.state is not State.ENABLED for m in bench.arm.modules):
            detected_ns = t_period  # the module step at the start of this period faulted it
    return dict(last_heartbeat_ns=last_heartbeat_ns, detected_ns=detected_ns)


def third_party(bench: Bench) -> dict:
    """Nobody sends HOST_HEARTBEAT; someone homes, enables, releases and commands the limit."""
    q0 = bench.arm.plant.q_rad
    acks = []
    for _ in range(300):
        acks += bench.control(Command.SET_HOME, 0) + bench.control(Command.ENABLE)
        acks += bench.control(Command.BRAKE_RELEASE)
        bench.torque([1.0, -1.0])
        bench.period()
    moved = max(abs(a - b) for a, b in zip(bench.arm.plant.q_rad, q0))
    truths = [truth for _, _, truth in bench.trace]
    return dict(acks=acks, moved=moved, fastest=max(abs(v) for t in truths for v in t[2]),
                applied=set(v for t in truths for v in t[5]), braked=all(all(t[9]) for t in truths))


def overspeed(bench: Bench) -> dict:
    start(bench)
    hold = bench.hold()
    for _ in range(20):  # hold on torque, then let the brakes go (the host's start-up)
        bench.host_cycle(hold)
    assert bench.control(Command.BRAKE_RELEASE) == [Result.OK] * 2
    speeds = []  # link speeds at each period's start, where the module checks them
    states = []
    for _ in range(300):
        speeds.append(bench.arm.plant.qd_rad_s)
        bench.host_cycle([hold[0], 0.4])  # the elbow driven at the module's torque limit
        states.append([(m.state, m.fault_code) for m in bench.arm.modules])
        if states[-1][1][0] is State.FAULT:
            break
    return dict(speeds=speeds, states=states)


def same_counter_other_data(bench: Bench) -> dict:
    start(bench)
    hold = bench.hold()
    for _ in range(20):
        bench.host_cycle(hold)
    last = bench.arm.modules[0].last_cmd_counter
    before = [(m.rejected_commands, m.torque_nm) for m in bench.arm.modules]
    frame, _ = codec.encode_torque_command(hold, [True, True], last, 0)
    answers = bench.send(frame)  # the host's last command again, bit for bit (a CAN retransmission)
    duplicate = [(m.state, m.fault_code, m.rejected_commands, m.torque_nm) for m in bench.arm.modules]
    bench.period()
    duplicate_applied = bench.applied()
    foreign = bench.torque([0.3, -0.3], counter=last)  # the same counter, other torques
    return dict(before=before, duplicate=duplicate, duplicate_answers=answers, duplicate_applied=duplicate_applied,
                hold=hold, foreign=foreign)


def stale_counter(bench: Bench) -> dict:
    start(bench)
    hold = bench.hold()
    for _ in range(20):
        bench.host_cycle(hold)
    # the host skips 10 periods (a stall): its next command counts on by one, and is taken
    for _ in range(10):
        bench.period()
    bench.host_cycle(hold)
    skipped = [(m.state, m.rejected_commands, m.last_cmd_counter) for m in bench.arm.modules]
    for _ in range(5):
        bench.host_cycle(hold)
    behind = (bench.arm.modules[0].last_cmd_counter - 3) % 16
    bench.torque([0.3, -0.3], counter=behind)  # three behind the host's: a second sender
    return dict(skipped=skipped, host_counter=(bench.counter - 6) % 16)


def ahead_of_the_host(bench: Bench) -> dict:
    """A second sender a few counts ahead of the host: it is taken (nothing tells it apart yet),
    and the host's next command then reads as stale, within a period of it: a fault."""
    start(bench)
    hold = bench.hold()
    for _ in range(20):
        bench.host_cycle(hold)
    bench.torque([1.0, -1.0], counter=(bench.counter + 2) % 16)
    taken = [m.torque_nm for m in bench.arm.modules]
    bench.host_cycle(hold)
    return dict(taken=taken)


def silence_then_any_counter(bench: Bench) -> dict:
    """DISABLED, commands with counters 0..5; a stale counter after a short silence is counted,
    after a command timeout's silence (a host restart) it is taken."""
    for _ in range(6):
        bench.torque([0.0, 0.0])
        bench.period()
    for _ in range(10):
        bench.period()
    bench.torque([0.0, 0.0], counter=3)
    short = [(m.last_cmd_counter, m.rejected_commands) for m in bench.arm.modules]
    timeout_ns = int(bench.profile.joints[0].command_timeout_s * 1e9)
    while bench.t_ns - bench.arm.modules[0].accepted_cmd_ns <= timeout_ns:
        bench.period()
    bench.torque([0.0, 0.0], counter=3)
    after_timeout = [(m.last_cmd_counter, m.rejected_commands) for m in bench.arm.modules]
    return dict(short=short, after_timeout=after_timeout)


# ----------------------------------------------------------------------------- rule by rule


@pytest.mark.parametrize("path", PATHS)
def test_enable_is_refused_until_the_module_is_homed(path):
    bench = Bench(path)
    seen = enable_unhomed(bench)
    assert seen["refused"] == [Result.REJECTED_STATE] * 2
    assert seen["states"] == [State.DISABLED] * 2
    assert seen["applied"] == {0.0}
    assert all(bench.arm.plant.brake_engaged)
    assert seen["homed"] == [Result.OK] * 2 and seen["accepted"] == [Result.OK] * 2


@pytest.mark.parametrize("path", PATHS)
def test_enable_is_refused_without_a_live_heartbeat_and_accepted_with_one(path):
    bench = Bench(path)
    seen = enable_without_heartbeat(bench)
    assert seen["never"] == [Result.REJECTED_STATE] * 2
    assert seen["stale"] == [Result.REJECTED_STATE] * 2  # homed, but the last heartbeat is too old
    assert seen["states"] == [State.DISABLED] * 2
    assert {v for _, _, truth in bench.trace for v in truth[5]} == {0.0}
    assert seen["fresh"] == [Result.OK] * 2
    assert all(m.state is State.ENABLED and m.fault_code == Code.NONE for m in bench.arm.modules)


@pytest.mark.parametrize("path", PATHS)
def test_a_lost_heartbeat_faults_an_enabled_module_within_its_timeout(path):
    bench = Bench(path)
    seen = heartbeat_lost(bench)
    timeout_ns = int(bench.profile.joints[0].heartbeat_timeout_s * 1e9)
    age_ns = seen["detected_ns"] - seen["last_heartbeat_ns"]
    # not before the timeout (a healthy host's heartbeats are 100 ms apart), at most a period after
    assert timeout_ns < age_ns <= timeout_ns + bench.period_ns, age_ns
    for i in range(2):
        assert_stopped(bench, i, Code.HOST_LOST)
    assert not any(m.command_timeout for m in bench.arm.modules)  # commands never stopped


@pytest.mark.parametrize("path", PATHS)
def test_a_third_party_without_a_host_never_moves_the_arm(path):
    bench = Bench(path)
    seen = third_party(bench)
    assert set(seen["acks"]) == {Result.OK, Result.REJECTED_STATE}  # SET_HOME only
    assert seen["acks"].count(Result.OK) == 300 * 2
    assert seen["applied"] == {0.0} and seen["braked"]
    assert seen["moved"] < 1e-4 and seen["fastest"] < 1e-3, seen
    assert all(m.state is State.DISABLED and m.fault_code == Code.NONE for m in bench.arm.modules)


@pytest.mark.parametrize("path", PATHS)
def test_overspeed_faults_the_module_brakes_and_turns_the_torque_off(path):
    bench = Bench(path)
    seen = overspeed(bench)
    limit = bench.profile.joints[1].module_speed_limit_rad_s
    assert limit > bench.profile.joints[1].speed_limit_rad_s  # the host's supervision comes first
    over = [k for k, qd in enumerate(seen["speeds"]) if abs(qd[1]) > limit]
    assert over, "the elbow never got above the module's speed limit"
    k = over[0]
    # ENABLED while at or below the limit, FAULT in the first period that starts above it
    assert all(s[1] == (State.ENABLED, Code.NONE) for s in seen["states"][:k])
    assert seen["states"][k][1] == (State.FAULT, Code.OVERSPEED)
    assert_stopped(bench, 1, Code.OVERSPEED)
    for _ in range(200):
        bench.period()
    assert abs(bench.arm.plant.qd_rad_s[1]) < 0.1  # the brake stopped it


@pytest.mark.parametrize("path", PATHS)
def test_the_same_counter_is_counted_when_exact_and_a_second_sender_with_other_data(path):
    bench = Bench(path)
    seen = same_counter_other_data(bench)
    # an exact duplicate: rejected and counted, nothing else changes, and still answered
    assert seen["duplicate"] == [(State.ENABLED, Code.NONE, r + 1, tau) for r, tau in seen["before"]]
    assert len(seen["duplicate_answers"]) == 3  # FEEDBACK of both modules, FT_FEEDBACK
    assert seen["duplicate_applied"] == tuple(seen["before"][i][1] for i in range(2))
    # the same counter with other data: a second sender
    for i in range(2):
        m = bench.arm.modules[i]
        assert m.rejected_commands == seen["before"][i][0] + 1  # a fault, not a counted rejection
        assert_stopped(bench, i, Code.FOREIGN_COMMAND)


@pytest.mark.parametrize("path", PATHS)
def test_a_stale_counter_from_a_second_sender_faults_but_a_host_skip_does_not(path):
    bench = Bench(path)
    seen = stale_counter(bench)
    # the host's own skip: its counter went on by one, taken, nothing counted
    assert seen["skipped"] == [(State.ENABLED, 0, seen["host_counter"])] * 2
    for i in range(2):
        assert_stopped(bench, i, Code.FOREIGN_COMMAND)


@pytest.mark.parametrize("path", PATHS)
def test_a_second_sender_ahead_of_the_host_faults_at_the_hosts_next_command(path):
    bench = Bench(path)
    seen = ahead_of_the_host(bench)
    limit = bench.profile.joints[0].torque_limit_nm
    assert seen["taken"] == [limit, -limit]  # accepted: a gap is not an error
    for i in range(2):
        assert_stopped(bench, i, Code.FOREIGN_COMMAND)
    # the fault came before the physics step: the second sender's torque never acted
    assert max(abs(v) for _, _, truth in bench.trace for v in truth[5]) < 0.1


@pytest.mark.parametrize("path", PATHS)
def test_after_a_command_timeouts_silence_any_counter_is_taken(path):
    bench = Bench(path)
    seen = silence_then_any_counter(bench)
    assert seen["short"] == [(5, 1)] * 2  # 10 ms of silence: stale, counted
    assert seen["after_timeout"] == [(3, 1)] * 2  # a host restart: taken


# ----------------------------------------------------------------------------- the two paths

def _faulted(code):
    return lambda seen, arm: any(m.fault_code == code for m in arm.modules)


# scenario -> what it must have gone through (on both paths)
SCENARIOS = {
    enable_unhomed: lambda seen, arm: seen["refused"] == [Result.REJECTED_STATE] * 2,
    enable_without_heartbeat: lambda seen, arm: seen["never"] == seen["stale"] == [Result.REJECTED_STATE] * 2,
    heartbeat_lost: _faulted(Code.HOST_LOST),
    third_party: lambda seen, arm: seen["applied"] == {0.0},
    overspeed: _faulted(Code.OVERSPEED),
    same_counter_other_data: _faulted(Code.FOREIGN_COMMAND),
    stale_counter: _faulted(Code.FOREIGN_COMMAND),
    ahead_of_the_host: _faulted(Code.FOREIGN_COMMAND),
    silence_then_any_counter: lambda seen, arm: seen["after_timeout"] == [(3, 1)] * 2,
}


@pytest.mark.parametrize("scenario", list(SCENARIOS), ids=[s.__name__ for s in SCENARIOS])
def test_both_paths_agree_on_every_rule(scenario):
    benches = [Bench(path) for path in PATHS]
    seen = [scenario(bench) for bench in benches]
    for bench in benches:
        bench.period()  # the last frames' effect on state and physics
    assert repr(seen[0]) == repr(seen[1])
    a, b = (bench.trace for bench in benches)
    assert len(a) == len(b) > 10
    for k, (x, y) in enumerate(zip(a, b)):
        assert repr(x) == repr(y), k  # frames out, every module field, truth (repr: NaN equals NaN)
    assert SCENARIOS[scenario](seen[0], benches[0].arm)  # the run went through what it is about


# ------------------------------------------------------------ the modules' own supervision tick
@pytest.mark.parametrize("path", PATHS)
def test_a_modules_timeout_does_not_depend_on_how_often_the_host_advances_it(path):
    """At a 10 Hz control rate (the lowest a profile allows) a 0.2 s command timeout must trip
    0.2 s after the last command, within the module's 1 ms supervision tick, whether the plant is
    advanced once per 100 ms period or every millisecond: the modules' firmware keeps its own time."""
    timeout_s = 0.2
    benches = []
    for step_ns in (100 * MS, 1 * MS):
        bench = Bench(path)
        joints = [{**j.model_dump(mode="json"), "command_timeout_s": timeout_s, "heartbeat_timeout_s": 1.0}
                  for j in bench.profile.joints]
        bench.profile = bench.profile.with_overrides(control={"rate_hz": 10.0}, joints=joints)
        faults = () if path == "no-faults" else (parse_fault(INACTIVE_FAULT),)
        bench.arm = EmulatedArm(bench.profile, 1, faults=faults)
        start(bench)
        assert bench.control(Command.BRAKE_RELEASE) == [Result.OK] * 2
        # the last command (t = 0) moves the elbow (6 N*m link side beyond the hold), so how long
        # it acted shows in where the arm ends up
        torques = bench.hold()
        torques[1] += 0.06  # friction: 0.02 N*m Coulomb + Stribeck
        bench.torque(torques)
        fault_at_ns = None
        while bench.t_ns < 400 * MS:
            bench.t_ns += step_ns
            bench.arm.advance_to(bench.t_ns)
            if fault_at_ns is None and bench.arm.modules[0].state is State.FAULT:
                fault_at_ns = bench.t_ns
        m = bench.arm.modules[0]
        assert m.state is State.FAULT and m.fault_code == Code.COMMAND_TIMEOUT
        benches.append((fault_at_ns, bench.arm.plant.q_rad, bench.arm.truth()[5]))
    (coarse_fault, coarse_q, coarse_tau), (fine_fault, fine_q, fine_tau) = benches
    assert timeout_s * 1e9 < fine_fault <= timeout_s * 1e9 + 2 * MS
    # the same physics either way: the torque went off at the same moment
    assert coarse_q == fine_q and coarse_tau == fine_tau == (0.0, 0.0)
    assert abs(fine_q[1] - bench.profile.arm.start_pose_rad[1]) > 0.01  # the command did move the arm


class _Backlog:
    """A transport with a frame always waiting (a backlog that never ends: a host faster than the
    loop, or the frames of a stall) on a clock that moves 0.1 ms a call; it ends the loop once the
    modules have sent `reports` state reports, or after `limit` frames read (the loop starved them)."""

    def __init__(self, stop, reports: int, limit: int = 50_000):
        self.stop, self.reports, self.limit = stop, reports, limit
        self.t_ns, self.read, self.status = 0, 0, 0

    def now_ns(self) -> int:
        self.t_ns += 100_000
        return self.t_ns

    def receive(self, timeout_s):
        from mrm_hil.io.transport import RawFrame

        self.read += 1
        if self.read >= self.limit:  # the backlog ends here
            self.stop.set()
            return None
        return RawFrame(self.t_ns, 0x7FF, bytes(8), True)  # no module's, no host's: read and ignored

    def send_all(self, frames) -> None:
        self.status += sum(1 for can_id, _ in frames if can_id & 0x780 == codec.STATUS_BASE_ID)
        if self.status >= self.reports:
            self.stop.set()


def test_the_real_time_loop_sends_the_modules_state_reports_behind_a_backlog_that_never_ends(mrm2):
    # the loop answers frames for at most a period a turn, then the periodic frames (STATUS every
    # 100 ms): behind a backlog they must still go out, as a module's fault report must
    import threading

    from mrm_hil.emulator.node import EmulatorNode

    stop = threading.Event()
    reports = 3 * len(mrm2.joints)  # three of each module
    bus = _Backlog(stop, reports)
    EmulatorNode(EmulatedArm(mrm2, 1), bus).run(bus.now_ns, stop, idle_timeout_s=0.0)
    assert bus.status >= reports, f"{bus.status} state reports in {bus.read} frames ({bus.t_ns * 1e-6:.0f} ms)"
