"""The real-time loop: absolute deadlines, the overrun policy (skip, count, hold, stop) with a stepped
clock that injects late wake-ups, what every /cycle record carries, the opt-in real-time features
degrading to warnings, the live status, and a controlled stop on SIGINT/SIGTERM (subprocess).

Timing is never asserted (the VM stalls); function is. Deterministic parts use SteppedClock."""

from __future__ import annotations

import gc
import io
import json
import os
import signal
import subprocess
import sys
from collections import deque

import numpy as np
import pytest

from typer.testing import CliRunner

from _waits import EVENT_TIMEOUT_S, observed_cli, wait_running, kill_if_running

from mrm_hil.cli import app
from mrm_hil.io.clock import RealTimeClock, SteppedClock
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.host.session import Session, SessionOptions
from mrm_hil.io.transport import RawFrame

MS = 1_000_000


# ------------------------------------------------------------------------------- the clock
def test_real_time_clock_never_wakes_early():
    clock = RealTimeClock(200_000)
    start = clock.now_ns() // MS + 2
    for k in range(start, start + 50):
        assert clock.wait_until(k * MS) >= k * MS
    plain = RealTimeClock(0)  # no spin window: plain sleep, still never early
    t = plain.now_ns() + 2 * MS
    assert plain.wait_until(t) >= t
    with pytest.raises(ValueError):
        RealTimeClock(-1)


class _FakeTime:
    """time for mrm_hil.io.clock: every monotonic_ns() read takes 1 us; sleep(s) takes s plus the
    lateness the test sets (a late wake-up, or a stall)."""

    def __init__(self):
        self.t = 10**12
        self.late_ns = 0
        self.sleeps = []

    def monotonic_ns(self):
        self.t += 1_000
        return self.t

    def sleep(self, seconds):
        self.sleeps.append(seconds)
        self.t += int(seconds * 1e9) + self.late_ns


def test_real_time_clock_keeps_absolute_deadlines_through_late_wakes_and_a_stall(monkeypatch):
    """Deterministic (a fake time): sleep wakes 150 us late (inside the 200 us spin window) and
    once 5.5 ms late (a stall, at deadline 20). Every wake is at or after its deadline and within
    2 us of it (the spin absorbs the late sleeps), but for the stalled one and the deadlines it ran
    past, which return at once without sleeping; after the stall the deadlines are the same
    absolute ones (no drift)."""
    import mrm_hil.io.clock as clock_module

    fake = _FakeTime()
    monkeypatch.setattr(clock_module, "time", fake)
    clock = RealTimeClock(200_000)
    late = {}
    for k in range(1, 51):
        fake.late_ns = 5_500_000 if k == 20 else 150_000
        before = len(fake.sleeps)
        late[k] = clock.wait_until(k * MS) - k * MS
        slept = len(fake.sleeps) > before
        assert late[k] >= 0, k
        if k == 20:  # the stall: woke 5.3 ms late
            assert slept and late[k] > 5 * MS, (k, late[k])
        elif k in (21, 22, 23, 24, 25):  # already past when asked: no sleep, no spin
            assert not slept and late[k] > 0, (k, late[k])
        else:
            assert slept and late[k] <= 2_000, (k, late[k])
    assert late[50] <= 2_000  # the 50th wake is at its own deadline: 50 late wakes and a stall did not add up


def test_spin_window_of_a_period_never_sleeps_and_yields_the_gil_only_when_asked(monkeypatch):
    # A window >= the period keeps the CPU busy (no sleep with a positive time); sleep(0), a
    # scheduling point, only with yield_gil (an in-process emulator thread needs the GIL).
    # Deterministic: a fake time (a machine's stall between two statements would skip a sleep).
    import mrm_hil.io.clock as clock_module

    fake = _FakeTime()
    monkeypatch.setattr(clock_module, "time", fake)
    busy = RealTimeClock(5 * MS)
    for k in range(1, 6):
        assert busy.wait_until(k * MS) >= k * MS
    assert fake.sleeps == []
    busy.yield_gil = True
    for k in range(6, 11):
        assert busy.wait_until(k * MS) >= k * MS
    assert len(fake.sleeps) > 5 and set(fake.sleeps) == {0}
    fake.sleeps.clear()
    sleeper = RealTimeClock(200_000)
    t = sleeper.now_ns() + 3 * MS
    assert sleeper.wait_until(t) >= t
    assert len(fake.sleeps) == 1 and 2.7e-3 < fake.sleeps[0] < 2.8e-3  # up to the window, then the spin


# ------------------------------------------------------------------------ overrun policy
def _late(start_s: float, count: int, late_periods: int = 3):
    """Lateness callable: the wake-ups of `count` cycles from start_s come late_periods late."""
    state = {"left": count}

    def lateness(deadline_ns: int) -> int:
        if deadline_ns >= start_s * 1e9 and state["left"] > 0:
            state["left"] -= 1
            return late_periods * MS + 100_000
        return 0

    return lateness


def _lockstep(profile, tmp_path, channel, lateness, name: str, duration_s: float = 1.0):
    profile = profile.with_overrides(bus={"channel": channel})
    session = Session(
        profile,
        SessionOptions(controller="pd", duration_s=duration_s, lockstep=True, log_path=tmp_path / f"{name}.mcap", seed=3),
        clock=SteppedClock(lateness_ns=lateness),
    )
    result = session.run()
    return result, open_log(tmp_path / f"{name}.mcap")


def test_a_few_overruns_are_skipped_counted_and_logged(mrm2, tmp_path, channel):
    limit = mrm2.safety.overrun_limit
    result, log = _lockstep(mrm2, tmp_path, channel, _late(0.6, limit - 1), "few")
    assert result.exit_code == 0 and result.state.value == "stopped", result.reason
    cyc = log.columns(topics.TOPIC_CYCLE)
    k = np.asarray(cyc["period_index"])
    gaps = np.diff(k) - 1
    assert result.skipped_periods == gaps.sum() == (limit - 1) * 3  # each late wake skips 3 periods
    assert (gaps > 0).sum() == limit - 1
    assert "holding" not in set(cyc["state"])
    over = np.asarray(cyc["overruns"])
    assert np.all(np.diff(over) >= 0) and over[-1] == result.skipped_periods
    # the record after each skip carries the late wake-up's lateness
    lat = np.asarray(cyc["wake_lateness_ns"])
    assert (lat == 3 * MS + 100_000).sum() == limit - 1
    assert log.topic_counts[topics.TOPIC_CYCLE] == result.cycles


def test_n_consecutive_overruns_hold_the_arm_and_persisting_ones_stop_it(mrm2, tmp_path, channel):
    limit = mrm2.safety.overrun_limit
    # limit consecutive late cycles: safe hold (exit 0 at the end of the duration)
    result, log = _lockstep(mrm2, tmp_path, channel, _late(0.6, limit), "hold")
    states = list(log.columns(topics.TOPIC_CYCLE)["state"])
    assert "holding" in states and result.exit_code == 0, result.reason
    warnings = [e["message"] for e in log.messages(topics.TOPIC_EVENTS) if e["kind"] == "warning"]
    assert any("consecutive overruns" in w for w in warnings)
    # twice the limit: it persists after the hold -> safe stop, exit 4, controlled (stopping phase)
    result, log = _lockstep(mrm2, tmp_path, f"{channel}-b", _late(0.6, 2 * limit), "stop")
    assert result.exit_code == 4 and "consecutive overruns persist" in result.reason
    states = list(log.columns(topics.TOPIC_CYCLE)["state"])
    assert "stopping" in states and states[-1] == "faulted"


# ------------------------------------------------ a real-time session, deterministic answers
class LoopbackArm:
    """A transport double holding the emulated modules: every frame sent is answered at once
    (in the sending thread), so a real-time session runs without a second thread or process."""

    def __init__(self, profile, now_ns, seed: int = 0):
        from mrm_hil.emulator.arm import EmulatedArm

        self.arm = EmulatedArm(profile, seed)
        self.now_ns = now_ns
        self.queue: deque[RawFrame] = deque()

    def send(self, arbitration_id: int, data: bytes) -> RawFrame:
        now = self.now_ns()
        self.arm.advance_to(now)
        for aid, payload in self.arm.handle(arbitration_id, bytes(data), now) + self.arm.periodic(now):
            self.queue.append(RawFrame(now, aid, bytes(payload), True))
        return RawFrame(now, arbitration_id, bytes(data), False)

    def receive(self, timeout_s: float):
        return self.queue.popleft() if self.queue else None

    def drain(self) -> list:
        out = list(self.queue)
        self.queue.clear()
        return out

    def close(self) -> None:
        pass


def test_real_time_cycle_records_and_gc_off_in_the_loop(tmp_path):
    from mrm_hil.config import load_profile

    profile = load_profile("mrm2-vm")
    clock = RealTimeClock(int(profile.control.spin_window_s * 1e9))
    gc_seen = []

    def hook(k, out):
        gc_seen.append(gc.isenabled())
        return out

    statuses = []
    was_enabled = gc.isenabled()
    session = Session(profile, SessionOptions(controller="pd", duration_s=0.5, log_path=tmp_path / "rt.mcap"),
                      clock=clock, transport=LoopbackArm(profile, clock.now_ns), core_hook=hook,
                      status_sink=statuses.append, status_every=50)
    result = session.run()
    assert result.exit_code == 0, result.reason
    assert gc_seen and not any(gc_seen) and gc.isenabled() == was_enabled  # frozen in the loop, restored
    log = open_log(tmp_path / "rt.mcap")
    cyc = log.columns(topics.TOPIC_CYCLE)
    k = np.asarray(cyc["period_index"])
    assert log.topic_counts[topics.TOPIC_CYCLE] == result.cycles  # every executed cycle
    assert np.all(np.diff(k) >= 1) and int(np.sum(np.diff(k) - 1)) == result.skipped_periods
    assert np.all(np.asarray(cyc["wake_lateness_ns"]) >= 0)
    assert np.all(np.asarray(cyc["compute_ns"]) > 0)
    over = np.asarray(cyc["overruns"])
    assert np.all(np.diff(over) >= 0) and over[-1] == result.skipped_periods
    assert {"running", "stopped"} <= set(cyc["state"])
    # the live status feed: the fields the display shows
    assert statuses
    for key in ("period_index", "cycles", "state", "rate_hz", "wake_lateness_us", "compute_us", "overruns", "force_n",
                "feedback_lost"):
        assert key in statuses[-1]


# ------------------------------------------------------------------ real-time options
def test_refused_real_time_features_degrade_to_warnings(monkeypatch):
    from mrm_hil.io import realtime
    from mrm_hil.io.realtime import RealtimeOptions, apply_realtime_options

    class RefusingLibc:
        def prctl(self, *a):
            return -1

        def mlockall(self, *a):
            return -1

    monkeypatch.setattr(realtime, "_libc", lambda: RefusingLibc())

    def refuse(*a, **k):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime.os, "sched_setaffinity", refuse)
    warnings = apply_realtime_options(RealtimeOptions(fifo_priority=80, lock_memory=True, cpu=0, timer_slack_1ns=True))
    assert len(warnings) == 4
    text = " ".join(warnings)
    for what in ("timer slack", "mlockall", "CPU affinity", "SCHED_FIFO"):
        assert what in text
    assert apply_realtime_options(RealtimeOptions()) == []  # nothing asked, nothing done


def test_timer_slack_can_be_read_and_restored():
    from mrm_hil.io.realtime import describe_realtime, get_timer_slack_ns, set_timer_slack_ns

    before = get_timer_slack_ns()
    if before is None:
        pytest.skip("no prctl here")
    try:
        if set_timer_slack_ns(1):
            assert get_timer_slack_ns() in (0, 1)  # 0 under a real-time policy
    finally:
        set_timer_slack_ns(before)
    assert get_timer_slack_ns() == before
    info = describe_realtime()
    assert "policy" in info and "timer_slack_ns" in info


# -------------------------------------------------------------------------- live status
def test_live_status_cells_and_a_sink_that_never_blocks():
    from mrm_hil.cli.live import LiveStatus, format_status, print_run_summary

    status = {"period_index": 1200, "cycles": 1190, "state": "running", "rate_hz": 1000.0, "wake_lateness_us": 3.25,
              "compute_us": 141.0, "overruns": 10, "force_n": 2.5, "feedback_lost": [0, 1]}
    cells = format_status(status, 998.7, 250.0)
    assert cells["state"] == "running" and cells["Hz"] == "999" and cells["late us"] == "3.2"
    assert cells["max late"] == "250" and cells["force N"] == "2.50" and cells["fb lost"] == "0,1"
    assert format_status({**status, "wake_lateness_max_us": 812.0}, 998.7, 250.0)["max late"] == "812"
    assert format_status({**status, "force_n": None}, None, None)["force N"] == "-"
    # a renderer that never reads: the pipe fills, updates are dropped and counted, never block
    live = LiveStatus("t", python=sys.executable)
    r, w = os.pipe()
    os.set_blocking(w, False)
    live._fd = w
    for _ in range(20000):
        live.sink(status)
    assert live.dropped_updates > 0 and live.updates > 0  # the pipe filled: some went through, the rest were dropped
    assert live.updates + live.dropped_updates == 20000  # every update counted one way or the other
    os.close(r)
    live.sink(status)  # reader gone: the display turns off, the session goes on
    assert live.error and live._fd is None
    os.close(w)
    buf = io.StringIO()
    print_run_summary({"state": "stopped", "exit_code": 0, "reason": "duration 1 s reached", "cycles": 10,
                       "skipped_periods": 0, "dropped_records": 0, "log": "x.mcap",
                       "wake_lateness_us": {"median": 0.1, "p90": 1.0}, "stats": {"feedback_lost": [0, 0]},
                       "metrics": {"force_rms_n": 1.5}}, file=buf)
    assert "wake lateness us" in buf.getvalue() and "force_rms_n" in buf.getvalue()


# ----------------------------------------------------------- SIGINT / SIGTERM (subprocess)
def _cycle_torques(frame_data: bytes):
    cmd = codec.decode(0x080, frame_data)
    return list(cmd.torques_nm), list(cmd.enables)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_ramps_to_rest_brakes_disables_and_finishes_the_log(tmp_path, sig):
    log, progress = tmp_path / "sig.mcap", tmp_path / "progress"
    proc = subprocess.Popen(
        observed_cli(progress, "run", "mrm2-vm", "--controller", "pd", "--duration", "600", "--log", str(log), "--json",
                     "--no-live"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        try:
            wait_running(progress, proc, 300)  # past discovery, homing and enabling, and running a while
        except AssertionError as e:
            proc.kill()
            raise AssertionError(f"{e}\n{proc.communicate()[1]}") from None
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=EVENT_TIMEOUT_S)
    finally:
        kill_if_running(proc)
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["exit_code"] == 0 and summary["state"] == "stopped", err
    assert sig.name in summary["reason"]
    f = open_log(log)
    assert f.finished
    end = f.metadata["mrm_hil.end"]
    assert end["final_state"] == "stopped" and end["exit_code"] == "0" and sig.name in end["reason"]
    cyc = f.columns(topics.TOPIC_CYCLE)
    assert f.topic_counts[topics.TOPIC_CYCLE] == int(end["cycles"]) == summary["cycles"]
    states = list(cyc["state"])
    assert "running" in states and "stopping" in states and states[-1] == "stopped"
    tau = np.asarray(cyc["tau_cmd_nm"])
    stop0 = states.index("stopping")
    assert np.any(tau[stop0:] != 0.0) and np.all(tau[-3:] == 0.0)  # held, ramped, then zero
    # on the bus: the last torque commands are zero with the enable bits off, and DISABLE was sent
    commands = [m for m in f.messages(topics.TOPIC_CAN) if m["direction"] == "tx" and m["arbitration_id"] == 0x080]
    torques, enables = _cycle_torques(commands[-1]["data"])
    assert torques == [0.0, 0.0, 0.0, 0.0][: len(torques)] and not any(enables)
    disables = [m for m in f.messages(topics.TOPIC_CAN) if m["direction"] == "tx" and m["arbitration_id"] in (0x201, 0x202)
                and m["data"][0] == codec.ControlCommand.DISABLE]
    assert len(disables) == 2
    # the in-process emulator's truth: the brakes hold the arm at the end
    truth = f.columns(topics.TOPIC_TRUTH)
    assert all(truth["brake_engaged"][-1])


# ------------------------------------------------------------------------------- benchmark
@pytest.mark.slow
def test_bench_command_prints_one_json_line_and_a_table(tmp_path):
    """Function, not timing: every part runs and reports its figures (the numbers are the bench's
    job). The real-time session runs the shipped mrm2-vm limits: on a loaded machine its
    supervisor may stop it (exit 4, a stated reason), which the bench reports as it does a clean
    end; either way no record is lost."""
    out = tmp_path / "bench.jsonl"
    result = CliRunner().invoke(
        app,
        ["bench", "--duration", "0.5", "--buses", "virtual", "--lockstep-s", "0.3", "--wake-cycles", "60",
         "--spin-window", "0.005", "--out", str(out)],
    )
    assert result.exit_code == 0, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    lines = [line for line in result.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1
    report = json.loads(lines[0])
    assert json.loads(out.read_text()) == report
    session = report["sessions"]["virtual"]
    assert session["spin_window_s"] == 0.005 and session["profile"] == "mrm2-vm"
    r = session["result"]
    if r["exit_code"] == 0:
        assert r["state"] == "stopped" and r["reason"] == "duration 0.5 s reached", r
    else:  # a supervised stop under load: controlled, and it says why
        assert r["exit_code"] == 4 and r["state"] == "faulted" and r["reason"], r
    records = session["records"]
    assert records["records_lost"] == 0 and records["ok"], records
    assert records["cycle_records"] == records["executed_cycles"] == r["cycles"] > 0
    assert records["index_gaps"] == records["counted_skips"] == r["skipped_periods"]
    # host work and compute are taken over the same cycles (the running ones)
    assert session["host_work"]["n"] == session["compute"]["n"] > 0
    assert 0 < session["host_work"]["median_us"] <= session["host_work"]["max_us"]
    floor = session["floor"]
    assert floor["n"] + floor["missed_window"] == floor["cycles"] == 3000
    for name in ("mrm2", "mrm3"):
        ls = report["lockstep"][name]
        assert len(ls["speedup_runs"]) == 3 and ls["speedup_median"] == sorted(ls["speedup_runs"])[1] > 0
        assert ls["loop_speedup_median"] >= ls["speedup_median"]  # the loop alone, without set-up and close
    # every wake method measured its own periods (whole blocks of 250); the runtime's clock never wakes early
    wake = report["wake"]
    for name in ("sleep", "sleep_then_spin"):
        w = wake[name]
        assert w["n"] >= 60 and w["n"] % 250 == 0, w
        assert w["median_us"] <= w["p90_us"] <= w["p99_us"] <= w["max_us"], w
    assert wake["sleep_then_spin"]["median_us"] >= 0
    assert "lock-step mrm3:" in result.stderr and "host work" in result.stderr


def test_frames_from_before_the_sessions_time_0_are_dropped_and_a_later_one_kept(mrm2):
    # other nodes' periodic frames queued while a real-time session set up are stamped before its
    # time 0 (no log time holds them): dropped at the start and counted; one after 0 is the first read's
    from mrm_hil.host.hardware import BusHardware
    from mrm_hil.io.clock import RealTimeClock
    from mrm_hil.io.transport import RawFrame
    from mrm_hil.protocol.registry import load_protocol

    class Queue:
        def __init__(self, frames):
            self.frames = list(frames)

        def drain(self):
            frames, self.frames = self.frames, []
            return frames

        def receive(self, timeout_s):
            return None

    early = [RawFrame(-300_000_000, 0x701, b"\x05", True), RawFrame(-1, 0x702, b"\x05", True)]
    later = RawFrame(5, 0x181, bytes(8), True)
    link = load_protocol("mrmcan").host_link(mrm2)
    hw = BusHardware(mrm2, link, RealTimeClock(0), "virtual", "x", transport=Queue(early + [later]))
    hw.open()
    assert hw.discard_before_start() == 2
    assert hw.read(1_000_000) == [later] and hw.read(2_000_000) == []
