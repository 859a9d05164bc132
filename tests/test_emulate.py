"""`mrm-hil emulate`: the emulated modules as their own process, and the host-time alignment of
its truth. udp_multicast on loopback only, group 239.74.163.41, a free port per test (the
udp_port fixture). Function is asserted, not timing: the VM stalls (see profiles/mrm2-vm.toml);
waits are for the emulator's own lines and frames, never for a time (tests/_waits.py)."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from _waits import EVENT_TIMEOUT_S, LineReader, wait_until

from mrm_hil.emulator.process import (
    HEARTBEAT_EVERY_PERIODS,
    EmulateOptions,
    Emulator,
    HostTracker,
    LoopStats,
    shift_faults,
    truth_path_for,
)
from mrm_hil.config import load_profile
from mrm_hil.drivers.mit.options import options_of
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.fault_specs import parse_fault
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.io.transport import Transport

GROUP = "239.74.163.41"
MS = 1_000_000
RUNTIME_HINT = "(a host that never gets past discovery/homing: late answers counted as the next cycle's, or the first cycle's answers lost)"


# ------------------------------------------------------------------------ host time (pure)
def test_host_origin_from_heartbeats_smallest_delay_wins():
    tr = HostTracker(MS)
    origin = 5_000 * MS  # host time 0 at emulator time 5 s
    ev = tr.frame(origin + 30_000)  # the first TORQUE_CMD, 30 us in flight
    assert [k for k, _ in ev] == ["start"] and tr.session.offset_ns is None
    ev = tr.heartbeat(0, origin + 90_000)  # k = 0, sent after the command: 90 us
    assert [k for k, _ in ev] == ["aligned"] and tr.session.offset_ns == origin + 90_000
    tr.heartbeat(1, origin + 100 * MS + 40_000)  # k = 100, faster: the estimate improves
    assert tr.session.offset_ns == origin + 40_000
    tr.heartbeat(2, origin + 200 * MS + 3 * MS)  # a late heartbeat (host stall) changes nothing
    assert tr.session.offset_ns == origin + 40_000
    assert tr.session.last_k == 200 and tr.session.host_time(origin + 40_000 + 7 * MS) == 7 * MS


def test_heartbeat_counter_wraps_and_a_restarted_host_is_a_new_session():
    tr = HostTracker(MS)
    wrap = 256 * HEARTBEAT_EVERY_PERIODS  # 25.6 s at 1 kHz
    tr.heartbeat(0, 0)
    for c in range(1, 300):  # 30 s: the 8-bit counter wraps once
        t = c * HEARTBEAT_EVERY_PERIODS * MS
        ev = tr.heartbeat(c % 256, t)
        assert not [k for k, _ in ev if k in ("start", "end")]
    assert tr.session.last_k == 299 * HEARTBEAT_EVERY_PERIODS and tr.session.last_k > wrap
    # another host starts right away: counter 0 where 44 (k = 30000) was due
    ev = tr.heartbeat(0, 300 * HEARTBEAT_EVERY_PERIODS * MS + 50 * MS)
    assert [k for k, _ in ev] == ["end", "start", "aligned"] and tr.sessions == 2
    # silence ends a session
    ev = tr.poll(400 * HEARTBEAT_EVERY_PERIODS * MS)
    assert [k for k, _ in ev] == ["end"] and tr.session is None


def test_a_heartbeat_without_a_counter_aligns_to_the_first_frame_and_keeps_one_session():
    # a CANopen host's heartbeat carries its NMT state (always 0x05), no counter: host time 0 is
    # its session's first frame, and the constant "counter" is never read as a restarted host
    tr = HostTracker(MS)
    origin = 5_000 * MS
    assert [k for k, _ in tr.frame(origin + 30_000)] == ["start"]
    assert [k for k, _ in tr.heartbeat(None, origin + 90_000)] == ["aligned"] and tr.session.offset_ns == origin + 30_000
    for c in range(1, 400):  # 40 s of heartbeats, some late
        ev = tr.heartbeat(None, origin + c * 100 * MS + (c % 7) * MS)
        assert not ev and tr.sessions == 1
    assert tr.session.host_time(origin + 30_000 + 7 * MS) == 7 * MS
    assert [k for k, _ in tr.poll(origin + 400 * 100 * MS + 2_000 * MS)] == ["end"]  # silence ends it


def test_truth_file_names_and_fault_origin(tmp_path):
    p = tmp_path / "truth.mcap"
    assert truth_path_for(p, 1) == p and truth_path_for(p, 3).name == "truth.3.mcap"
    faults = (parse_fault("drop-feedback:at=1.5,count=4"), parse_fault("silence:joint=2"))
    shifted = shift_faults(faults, 10.0)
    assert [f.at_s for f in shifted] == [11.5, 10.5] and shifted[0].count == 4 and shifted[0].text == faults[0].text


def test_loop_stats_count_stalls():
    s = LoopStats(3 * MS)
    for gap in (200_000, 2 * MS, 5 * MS, 40 * MS, 250 * MS):
        s.gap(0, gap)
    out = s.summary(60.0)
    assert out["stalls"] == 3 and out["max_gap_ms"] == 250.0
    assert out["gap_histogram"] == {"1-3ms": 1, "3-10ms": 1, "10-30ms": 0, "30-100ms": 1, ">=100ms": 1}


# ---------------------------------------------------------- in-process (virtual bus, a thread)
def _emulator_thread(profile, bus: str, **options):
    emulator = Emulator(profile, EmulateOptions(bus=bus, **options), log=lambda line: None)
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("r", emulator.run()), daemon=True)
    thread.start()
    assert emulator.ready.wait(EVENT_TIMEOUT_S)
    return emulator, thread, result


@pytest.mark.slow
def test_a_module_that_never_appears_makes_the_host_refuse(tmp_path, channel):
    """Faults given to the emulator count from the host session's start. The host waits out its
    whole discovery timeout for the missing module: 5 s, so that on a loaded machine the emulator
    thread (sharing this process and its GIL with the host's busy loop) surely answers for the
    other one in time (at 0.5 s it did not, under load: every module was reported missing)."""
    from mrm_hil.config import load_profile
    from mrm_hil.host.session import Session, SessionOptions

    profile = load_profile("mrm2-vm").with_overrides(safety={"discovery_timeout_s": 5.0})
    bus = f"virtual:{channel}"
    emulator, thread, result = _emulator_thread(profile, bus, faults=(parse_fault("never-appear:joint=2"),))
    try:
        r = Session(profile, SessionOptions(controller="pd", duration_s=1.0, bus=bus, emulate=False, log_path=tmp_path / "s.mcap")).run()
    finally:
        emulator.request_stop("test over")
        thread.join(EVENT_TIMEOUT_S)
    assert r.exit_code == 3 and "elbow" in r.reason and "refusing to enable" in r.reason
    assert "shoulder" not in r.reason  # joint 1 answered
    assert result["r"].exit_code == 0 and result["r"].host_sessions == 1


@pytest.mark.slow
def test_each_host_session_gets_its_own_truth_file(tmp_path, channel):
    from mrm_hil.config import load_profile
    from mrm_hil.host.session import Session, SessionOptions

    profile = load_profile("mrm2-vm")
    bus = f"virtual:{channel}"
    said = queue.Queue()
    emulator = Emulator(profile, EmulateOptions(bus=bus, truth_path=tmp_path / "truth.mcap"), log=said.put)
    emulator.tracker = HostTracker(profile.period_ns, lost_after_ns=300 * MS)
    out = {}
    thread = threading.Thread(target=lambda: out.setdefault("r", emulator.run()), daemon=True)
    thread.start()
    assert emulator.ready.wait(EVENT_TIMEOUT_S)
    results = []
    try:
        for i in range(2):
            results.append(Session(profile, SessionOptions(controller="pd", duration_s=0.3, bus=bus, emulate=False,
                                                           log_path=tmp_path / f"s{i}.mcap")).run())
            # the emulator calls the host gone after 0.3 s without its frames: wait until it says so
            _wait_said(said, f"host session {i + 1} ended")
    finally:
        emulator.request_stop("test over")
        thread.join(EVENT_TIMEOUT_S)
    # real time on a shared machine: each ran and ended with a stated reason (its end, or a supervised stop)
    assert all(x.exit_code in (0, 4) and x.reason and x.cycles > 0 for x in results), [x.reason for x in results]
    r = out["r"]
    assert r.host_sessions == 2 and r.exit_code == 0
    assert [Path(p).name for p in r.truth_files] == ["truth.mcap", "truth.2.mcap"]
    said_written, dropped = 0, 0
    for p in r.truth_files:
        t = open_log(p)
        assert t.finished and t.end["end_reason"] == "host silent"
        # what the emulator says it wrote is in the file, but for what a full channel dropped
        # (a loaded machine: counted, never silent)
        n, written = t.topic_counts.get(topics.TOPIC_TRUTH, 0), int(t.end["truth_records"])
        assert 0 < n <= written <= n + t.dropped_records, (n, written, t.dropped_records)
        said_written += written
        dropped += t.dropped_records
    assert said_written == r.truth_records and dropped == r.dropped_records
    assert not (tmp_path / "truth.3.mcap").exists()  # the pre-opened third file was never used


def _wait_said(said: queue.Queue, text: str) -> str:
    """The first line the emulator says (its log callback) holding text; fails after EVENT_TIMEOUT_S."""
    end = time.monotonic() + EVENT_TIMEOUT_S
    seen = []
    while True:
        try:
            line = said.get(timeout=max(0.0, end - time.monotonic()))
        except queue.Empty:
            raise AssertionError(f"the emulator never said {text!r}; it said: {seen}") from None
        seen.append(line)
        if text in line:
            return line


# --------------------------------------------------------------- separate processes (udp)
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mrm_hil.cli", *args]


def _status_uptime_ms(frame) -> int | None:
    if frame is None or frame.is_error_frame or frame.arbitration_id & 0x780 != codec.STATUS_BASE_ID:
        return None
    return codec.decode(frame.arbitration_id, frame.data).uptime_ms


class _Heartbeats:
    """Counts a CANopen node's heartbeats (every 100 ms while the emulator runs)."""

    def __init__(self, node: int):
        self.node, self.seen = node, 0

    def __call__(self, frame) -> int:
        if frame is not None and not frame.is_error_frame and frame.arbitration_id == 0x700 + self.node:
            self.seen += 1
        return self.seen * 100


def _vm_profile(protocol: str, tmp_path) -> str:
    """mrm2-vm (limits sized to this VM's stalls) behind the protocol's drives."""
    if protocol == "mrmcan":
        return "mrm2-vm"
    path = tmp_path / f"mrm2-{protocol}-vm.toml"
    text = f'extends = "mrm2-vm"\nname = "mrm2-{protocol}-vm"\n\n[bus]\nprotocol = "{protocol}"\n'
    options = load_profile(f"mrm2-{protocol}").bus.options  # (the MIT actuators' ranges, encoders, reply id)
    if options:
        text += "\n[bus.options]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in options.items())
    path.write_text(text)
    return str(path)


@pytest.mark.slow
@pytest.mark.xdist_group("udp-realtime-emulator")  # one at a time: two pairs of real-time processes on 2 cores stall
@pytest.mark.parametrize("protocol", ["mrmcan", "cia402", "mit"])
def test_runtime_drives_the_emulator_process_over_udp_multicast(tmp_path, udp_port, protocol):
    bus = f"udp_multicast:{GROUP}:{udp_port}"
    truth, log = tmp_path / "truth.mcap", tmp_path / "session.mcap"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    profile = _vm_profile(protocol, tmp_path)
    emu = subprocess.Popen(_cli("emulate", profile, "--bus", bus, "--truth", str(truth), "--duration", "600", "--json"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    said = LineReader(emu.stderr)
    run = None
    try:
        said.wait_for("ready:")
        # the emulator runs a while before a host comes, as a user's would (its human waits): until
        # its modules' state reports say 1.5 s of uptime (mrmcan's STATUS carries it; a CANopen
        # drive's heartbeat comes every 100 ms: 15 of them)
        # (an MIT joint's heartbeat is its link encoder's)
        uptime_ms = _status_uptime_ms if protocol == "mrmcan" else _Heartbeats(1 if protocol == "cia402" else 0x11)
        with Transport("udp_multicast", f"{GROUP}:{udp_port}", 1_000_000, time.monotonic_ns) as watcher:
            wait_until(lambda: (uptime_ms(watcher.receive(0.2)) or 0) >= 1500, "the emulator's modules at 1.5 s",
                       alive=lambda: emu.poll() is None)
        run = subprocess.run(
            _cli("run", profile, "--bus", bus, "--controller", "pd", "--duration", "2", "--log", str(log), "--json",
                 "--no-live"),
            capture_output=True, text=True, timeout=EVENT_TIMEOUT_S, env=env,
        )
        said.wait_for("host session 1 ended")  # the emulator saw the host go (1 s without its frames)
    finally:
        emu.send_signal(signal.SIGTERM)
        emu_out, _ = emu.communicate(timeout=EVENT_TIMEOUT_S)
        said.join()
    emu_err = said.text()
    assert run is not None
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["exit_code"] == 0 and summary["state"] == "stopped", f"{summary['reason']} {RUNTIME_HINT}\n{run.stderr}"
    # the emulator: a clean stop on SIGTERM, one host session, its truth file finished
    assert emu.returncode == 0, emu_err
    emu_summary = json.loads(emu_out.strip().splitlines()[-1])
    assert emu_summary["exit_code"] == 0 and emu_summary["host_sessions"] == 1
    assert emu_summary["reason"] == "SIGTERM" and emu_summary["truth_files"] == [str(truth)]
    # the session log: every executed cycle, the phases, the controlled stop
    s = open_log(log)
    # the two sides' counts agree with the log (no rate: a busy machine sends fewer frames in 2 s):
    # the emulator heard only what the host sent, the host read only what the emulator answered
    sent = sum(1 for m in s.messages(topics.TOPIC_CAN) if m["direction"] == "tx")
    read = sum(1 for m in s.messages(topics.TOPIC_CAN) if m["direction"] == "rx" and not m["is_error_frame"])
    assert 0 < emu_summary["frames_in"] <= sent, (emu_summary["frames_in"], sent)
    assert 0 < read <= emu_summary["frames_out"], (read, emu_summary["frames_out"])
    assert s.finished and s.topic_counts[topics.TOPIC_CYCLE] == summary["cycles"]
    cyc = s.columns(topics.TOPIC_CYCLE)
    states = list(cyc["state"])
    assert {"discovering", "homing", "enabling", "running", "stopping"} <= set(states) and states[-1] == "stopped"
    assert np.all(np.asarray(cyc["tau_cmd_nm"])[-3:] == 0.0)
    # the truth: host session time, overlapping the session's cycles; joined by inspect
    t = open_log(truth)
    assert t.finished and t.metadata["mrm_hil"]["kind"] == "emulator-truth"
    tt = np.asarray(t.columns(topics.TOPIC_TRUTH)["t_ns"])
    ct = np.asarray(cyc["t_ns"])
    # (to the session's end but for one emulator stall there: stalls of up to 0.37 s are measured on
    # this kind of VM, profiles/mrm2-vm.toml, and a stalled emulator records no truth)
    assert np.all(np.diff(tt) > 0) and tt[0] <= ct[states.index("running")] and tt[-1] >= ct[-1] - 500 * MS
    from mrm_hil.tools.metrics import inspect_log, sample_times_ns

    report = inspect_log(log, truth)
    # computed from /truth, joined by time: the session's own log has none, so without it there is no force
    assert inspect_log(log)["metrics"].get("force_rms_n") is None
    m = report["metrics"]
    assert 0.0 < m["force_rms_n"] <= m["force_peak_n"] < 100.0, m
    # the joined truth is the plant the runtime measured: link angles agree within a few mrad
    running = np.asarray([st == "running" for st in states])
    j = np.clip(np.searchsorted(tt, sample_times_ns(cyc)[running], side="right") - 1, 0, len(tt) - 1)
    q_true = np.asarray(t.columns(topics.TOPIC_TRUTH)["q_rad"])[j]
    assert np.median(np.abs(np.asarray(cyc["q_rad"])[running] - q_true)) < 0.005, (
        f"truth records the emulator dropped: {t.dropped_records}; truth gaps over 20 ms at "
        f"{[(round(tt[i] * 1e-9, 3), round((tt[i + 1] - tt[i]) * 1e-6)) for i in np.nonzero(np.diff(tt) > 20 * MS)[0]]}")
    # homing found the true motor-to-link offset: the human started with the host's session, not
    # with the emulator process (one already shaking the braked arm loaded the drives while they
    # were homed: measured torsion off by 2.2e-4 rad, ~4 N·m of torque estimate, for the session)
    tr = t.columns(topics.TOPIC_TRUTH)
    early = tt < 100 * MS
    if early.any():
        assert np.max(np.abs(np.asarray(tr["f_h_n"])[early])) < 1.0
    else:  # (an emulator stalled through the session's first 100 ms wrote no truth there: it says so)
        assert tt[0] < 500 * MS and any(e["kind"] == "stall" for e in t.messages(topics.TOPIC_EVENTS)), tt[0]
    torsion_true = (np.asarray(tr["theta_m_rad"]) / 100.0 - np.asarray(tr["q_rad"]))[j]
    # (behind MIT actuators the motor angle is the reply's 16-bit output position: half its step more)
    coarser_rad = 0.0 if protocol != "mit" else options_of(load_profile("mrm2-mit")).ranges.step("position") / 2
    assert np.median(np.abs(np.asarray(cyc["torsion_rad"])[running] - torsion_true), axis=0).max() < 3e-5 + coarser_rad


def test_emulate_cli_rejects_bad_input():
    from typer.testing import CliRunner

    from mrm_hil.cli import app

    r = CliRunner().invoke(app, ["emulate", "mrm2", "--fault", "no-such-fault"])
    assert r.exit_code == 2 and "unknown kind" in r.output
    r = CliRunner().invoke(app, ["emulate", "mrm2", "--bus", "udp_multicast:239.74.163.41:notaport"])
    assert r.exit_code == 3 and "port" in r.output
    r = CliRunner().invoke(app, ["emulate", "mrm2", "--duration", "-1"])
    assert r.exit_code == 2
