"""Benchmarks of the real-time path: measured, never asserted. Medians and ratios to a baseline
measured in the same run, so that a disturbed machine disturbs both sides alike.

`mrm-hil bench` (run_benchmark) runs, once each, and prints one JSON line plus a table:

- wake: lateness of RealTimeClock.wait_until (sleep then spin) against a plain time.sleep to the
  same absolute deadlines, both with the default timer slack and with 1 ns, interleaved in blocks
  of 250 periods so that the machine's load falls on all four alike. Median, p90, p99, max.
- per bus (virtual: in-process emulator thread; udp_multicast: `mrm-hil emulate` in another
  process): a real-time session (profile mrm2-vm: the loop is the shipped one, only the loss
  limits are sized to this VM's stalls) and, in the same run, the bus I/O floor: the same frames
  (one TORQUE_CMD out, FEEDBACK x n + FT_FEEDBACK back from a responder of the same kind, thread
  or process) with no computation, paced at the same rate. Compute per cycle is the runtime's own
  /cycle compute_ns (wake-up to command sent: reading the answers that arrived while the loop
  slept, or waiting for late ones, the work, sending); host work is that less the time in bus
  I/O (Session._receive and Session._send, timed), the cycle's own computation; both are put
  against the floor. Logging cost is the time
  spent handing the cycle's records to the log writer (Session._write_cycle, timed), per cycle,
  as a share of the period and of the cycle's work. The session's log is checked for lost
  records: /cycle count = executed cycles, period-index gaps = the counted skips, 0 dropped.
- lock-step speed for 2 and 3 joints (virtual bus; lock-step over udp would not be lock-step).
- --soak S: a long udp_multicast session against an emulator process with --truth: records lost,
  the stalls both processes saw, and whether the arm followed the human (truth joined by time).

lockstep_speed() and bus_floor() are also used by benchmarks/bench_lockstep.py.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

from mrm_hil.config import load_profile

MS = 1_000_000
BENCH_GROUP = "239.74.163.30"  # multicast group of the benchmark's udp sessions (loopback)


# =============================================================================== helpers
def _pct(values, q: float) -> float:
    if not len(values):
        return float("nan")
    s = sorted(values)
    i = min(len(s) - 1, max(0, int(round(q / 100 * (len(s) - 1)))))
    return float(s[i])


def _stats_us(samples_ns) -> dict:
    if not len(samples_ns):
        return {"n": 0}
    return {
        "n": len(samples_ns),
        "median_us": _pct(samples_ns, 50) / 1e3,
        "p90_us": _pct(samples_ns, 90) / 1e3,
        "p99_us": _pct(samples_ns, 99) / 1e3,
        "max_us": max(samples_ns) / 1e3,
        "mean_us": statistics.fmean(samples_ns) / 1e3,
    }


def stall_histogram(lateness_ns) -> dict:
    """How many wake-ups were later than 1, 3, 10, 30, 100 ms (the VM's stalls)."""
    out = {}
    for ms in (1, 3, 10, 30, 100):
        out[f">{ms}ms"] = int(sum(1 for x in lateness_ns if x > ms * MS))
    return out


# ========================================================================= wake lateness
def wake_lateness(cycles: int = 3000, period_ns: int = MS, spin_window_ns: int = 200_000, block: int = 250) -> dict:
    """Lateness of four ways to wait for absolute deadlines, interleaved in the same run."""
    from mrm_hil.io.clock import RealTimeClock
    from mrm_hil.io.realtime import get_timer_slack_ns, set_timer_slack_ns

    clock = RealTimeClock(spin_window_ns)
    original_slack = get_timer_slack_ns()

    def plain_sleep(deadline_ns: int) -> int:
        now = clock.now_ns()
        if now < deadline_ns:
            time.sleep((deadline_ns - now) * 1e-9)
        return clock.now_ns()

    methods: dict[str, tuple[Callable[[int], int], bool]] = {
        "sleep": (plain_sleep, False),
        "sleep_slack1ns": (plain_sleep, True),
        "sleep_then_spin": (clock.wait_until, False),
        "sleep_then_spin_slack1ns": (clock.wait_until, True),
    }
    slack_ok = original_slack is not None and set_timer_slack_ns(1)
    set_timer_slack_ns(original_slack)
    if not slack_ok:
        methods = {name: m for name, m in methods.items() if not m[1]}
    samples: dict[str, list[int]] = {name: [] for name in methods}
    skipped = {name: 0 for name in methods}
    k = clock.now_ns() // period_ns + 2
    try:
        while min(len(v) for v in samples.values()) < cycles:
            for name, (wait, slack1) in methods.items():
                set_timer_slack_ns(1 if slack1 else original_slack)
                for _ in range(block):
                    deadline = k * period_ns
                    woke = wait(deadline)
                    samples[name].append(woke - deadline)
                    now = clock.now_ns()
                    nk = k + 1
                    if now > nk * period_ns:  # a missed period is skipped, as the runtime does
                        skipped[name] += now // period_ns + 1 - nk
                        nk = now // period_ns + 1
                    k = nk
    finally:
        set_timer_slack_ns(original_slack)
    out = {"period_us": period_ns / 1e3, "spin_window_us": spin_window_ns / 1e3, "timer_slack_default_ns": original_slack,
           "timer_slack_1ns_allowed": slack_ok}
    for name, v in samples.items():
        if v:
            out[name] = {**_stats_us(v), "skipped_periods": skipped[name], "stalls": stall_histogram(v)}
    base = out.get("sleep", {}).get("median_us")
    spin = out.get("sleep_then_spin", {}).get("median_us")
    if base and spin is not None:
        out["sleep_over_spin_median_ratio"] = base / spin if spin > 0 else float("inf")
    return out


# ============================================================================ bus floor
def _answers(n_joints: int, sensor: bool) -> list[int]:
    return [0x100 + i + 1 for i in range(n_joints)] + ([0x1A0] if sensor else [])


def bus_floor(n_frames_back: int, interface: str = "virtual", zero_copy: bool = True, cycles: int = 5000) -> dict:
    """Per-cycle cost of 1 frame host->module plus n answers module->host, nothing else, in one
    thread (the cost of the calls alone; see io_floor for a round trip to another thread/process)."""
    from mrm_hil.io.transport import Transport

    clock = time.perf_counter_ns
    host = Transport(interface, "bench-floor", 1_000_000, clock, zero_copy=zero_copy)
    node = Transport(interface, "bench-floor", 1_000_000, clock, zero_copy=zero_copy)
    data = bytes(8)
    samples = []
    try:
        for _ in range(cycles):
            t0 = time.perf_counter_ns()
            host.send(0x080, data)
            for _frame in node.drain():
                for k in range(n_frames_back):
                    node.send(0x101 + k, data)
            host.drain()
            samples.append(time.perf_counter_ns() - t0)
    finally:
        host.close()
        node.close()
    samples.sort()
    return {
        "interface": interface,
        "zero_copy": zero_copy,
        "frames_per_cycle": 1 + n_frames_back,
        "median_us": samples[len(samples) // 2] / 1e3,
        "p99_us": samples[int(len(samples) * 0.99)] / 1e3,
    }


def _responder(interface: str, channel: str, answer_ids: list[int], stop: threading.Event, idle_s: float = 0.0005) -> None:
    """Answer every TORQUE_CMD with the given frames (echoing its payload): a module without physics."""
    from mrm_hil.io.transport import Transport

    node = Transport(interface, channel, 1_000_000, time.monotonic_ns, receive_ids=[0x080])
    try:
        while not stop.is_set():
            frame = node.receive(idle_s)
            while frame is not None:
                for aid in answer_ids:
                    node.send(aid, frame.data)
                frame = node.receive(0.0)
    finally:
        node.close()


def _responder_main() -> None:  # python -c entry of the responder process (udp_multicast floor)
    interface, channel, ids, seconds = sys.argv[1], sys.argv[2], [int(x) for x in sys.argv[3].split(",")], float(sys.argv[4])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    timer = threading.Timer(seconds, stop.set)
    timer.daemon = True
    timer.start()
    print("ready", flush=True)
    _responder(interface, channel, ids, stop)


def io_floor(interface: str, channel: str, n_joints: int = 2, sensor: bool = True, cycles: int = 3000,
             period_ns: int = MS, window_ns: int = 700_000) -> dict:
    """The bus I/O floor of a control cycle: one command out, the answers back from a responder of
    the same kind as the session's emulator (a thread on virtual, a process on udp_multicast),
    no computation; paced by the same RealTimeClock at the same rate, with the same receive window."""
    from mrm_hil.io.clock import RealTimeClock
    from mrm_hil.io.transport import Transport

    ids = _answers(n_joints, sensor)
    stop = threading.Event()
    proc = thread = None
    if interface == "virtual":
        thread = threading.Thread(target=_responder, args=(interface, channel, ids, stop), daemon=True)
        thread.start()
    else:
        proc = subprocess.Popen(
            [sys.executable, "-c", "from mrm_hil.tools.bench import _responder_main; _responder_main()",
             interface, channel, ",".join(map(str, ids)), "60"],
            stdout=subprocess.PIPE, text=True,
        )
        proc.stdout.readline()
    clock = RealTimeClock(200_000)
    host = Transport(interface, channel, 1_000_000, clock.now_ns, receive_ids=ids)
    samples, missed = [], 0
    try:
        time.sleep(0.2)
        k = clock.now_ns() // period_ns + 2
        for c in range(cycles):
            deadline = k * period_ns
            clock.wait_until(deadline)
            t0 = time.perf_counter_ns()
            payload = (c & 0xFFFFFFFF).to_bytes(8, "little")
            host.send(0x080, payload)
            got = 0
            end = deadline + window_ns
            while got < len(ids):
                frame = host.receive(max(0.0, (end - clock.now_ns()) * 1e-9))
                if frame is None:
                    break
                if frame.data == payload:
                    got += 1
            if got == len(ids):
                samples.append(time.perf_counter_ns() - t0)
            else:
                missed += 1
            host.drain()
            now = clock.now_ns()
            k = max(k + 1, now // period_ns + 1)
    finally:
        host.close()
        stop.set()
        if thread is not None:
            thread.join(2)
        if proc is not None:
            proc.terminate()
            proc.wait(5)
    return {"interface": interface, "frames_per_cycle": 1 + len(ids), "cycles": cycles, "missed_window": missed,
            **_stats_us(samples)}


# ============================================================================ sessions
def _timed(session) -> bool:
    """Time a session's per-cycle hand-over to the log writer (session.log_cost_ns), and its wait
    for (and reading of) the answers and each frame handed to the bus (session.receive_ns, by
    period index): wrappers on this one session's parts (benchmark only). False if the session has
    no such parts to time."""
    hardware = session.hardware
    if not all(callable(getattr(o, name, None)) for o, name in ((session, "_write_cycle"), (hardware, "read"),
                                                               (hardware, "_send"))):
        return False
    session.log_cost_ns, session.receive_ns = [], []

    def timed(fn, into, keyed):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter_ns() - t0
                into.append((session.k, dt) if keyed else dt)
        return wrapper

    session._write_cycle = timed(session._write_cycle, session.log_cost_ns, False)
    hardware.read = timed(hardware.read, session.receive_ns, True)  # the wait for the answers and their reading
    hardware._send = timed(hardware._send, session.receive_ns, True)  # a frame handed to the bus (udp: ~90 us a datagram here)
    return True


def check_log_records(log_path: Path, result) -> dict:
    """0 records lost: /cycle count = executed cycles, index gaps = counted skips, none dropped."""
    import numpy as np

    from mrm_hil.log import topics
    from mrm_hil.log.reader import open_log

    log = open_log(log_path)
    counts = dict(log.topic_counts)
    cyc = log.columns(topics.TOPIC_CYCLE)
    k = np.asarray(cyc["period_index"], dtype=np.int64)
    gaps = int(np.sum(np.diff(k) - 1)) if len(k) > 1 else 0
    lat = np.asarray(cyc["wake_lateness_ns"], dtype=np.int64)
    comp = np.asarray(cyc["compute_ns"], dtype=np.int64)
    states = np.asarray(cyc["state"])
    running = np.isin(states, ["running", "holding"])
    out = {
        "finished": bool(log.finished),
        "cycle_records": int(counts.get(topics.TOPIC_CYCLE, 0)),
        "executed_cycles": int(result.cycles),
        "index_gaps": gaps,
        "counted_skips": int(result.skipped_periods),
        "dropped_records": int(result.dropped_records),
        "monotonic": bool(np.all(np.diff(k) > 0)) if len(k) > 1 else True,
    }
    out["records_lost"] = (out["executed_cycles"] - out["cycle_records"]) + out["dropped_records"]
    out["ok"] = (out["records_lost"] == 0 and out["index_gaps"] == out["counted_skips"] and out["monotonic"]
                 and out["finished"])
    # what a VM profile's limits must absorb (profiles/mrm2-vm.toml)
    fb = np.asarray(cyc["feedback_ok"], dtype=bool)
    out["sizing"] = {
        "max_consecutive_overrun_cycles": _longest_run(np.diff(k) > 1) if len(k) > 1 else 0,
        "max_period_gap": int(np.max(np.diff(k))) if len(k) > 1 else 0,
        "max_consecutive_lost_feedback_cycles": max((_longest_run(~fb[:, i]) for i in range(fb.shape[1])), default=0),
    }
    out["_lateness"] = lat
    out["_compute_running"] = comp[running] if running.any() else comp

    def host_work(bus_io: list) -> list:
        """compute_ns minus the time in bus I/O (reading and waiting for the answers, sending the
        frames): the cycle's own work."""
        io_by_k: dict = {}
        for kk, ns in bus_io:
            io_by_k[kk] = io_by_k.get(kk, 0) + ns
        sel = running if running.any() else np.ones(len(k), bool)
        return [int(c - io_by_k.get(int(kk), 0)) for kk, c in zip(k[sel], comp[sel])]

    out["_host_work_running"] = host_work
    return out


def _longest_run(flags) -> int:
    best = cur = 0
    for x in flags:
        cur = cur + 1 if x else 0
        best = max(best, cur)
    return int(best)


def _start_emulator(profile: str, bus: str, seconds: float, truth: Path | None = None, extra: tuple = ()):
    cmd = [sys.executable, "-m", "mrm_hil.cli", "emulate", profile, "--bus", bus, "--duration", f"{seconds:g}", "--json"]
    if truth is not None:
        cmd += ["--truth", str(truth)]
    cmd += list(extra)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if "ready:" in line:
            return proc, lines
    proc.kill()
    out, err = proc.communicate()
    raise RuntimeError("emulator did not start: " + "".join(lines) + err)


def _finish_emulator(proc) -> dict:
    try:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    summary = {}
    for line in out.splitlines():
        if line.startswith("{"):
            try:
                summary = json.loads(line)
            except ValueError:
                pass
    return {"returncode": proc.returncode, "summary": summary, "stderr_tail": err.strip().splitlines()[-6:]}


def session_benchmark(interface: str, controller: str = "proposed", duration_s: float = 4.0, profile_name: str = "mrm2-vm",
                      port: int = 47610, tmp: Path | None = None, truth: bool = False, seed: int = 1,
                      rate_hz: float | None = None, spin_window_s: float | None = None) -> dict:
    """A real-time session on the bus, its compute and logging cost, its records, its floor;
    rate_hz overrides the profile's control rate (host and emulator process), spin_window_s the
    loop's spin window (>= the period: it never sleeps)."""
    from mrm_hil.io.realtime import RealtimeOptions
    from mrm_hil.host.session import Session, SessionOptions

    tmpdir = tmp or Path(tempfile.mkdtemp(prefix="mrm-bench-"))
    profile = load_profile(profile_name)
    if rate_hz is not None:
        profile = profile.with_overrides(control={"rate_hz": rate_hz})
    if spin_window_s is not None:
        profile = profile.with_overrides(control={"spin_window_s": spin_window_s})
    n, sensor = profile.n_joints, profile.force_sensor.present
    if interface == "virtual":
        channel = f"bench-session-{os.getpid()}"
        bus = f"virtual:{channel}"
    else:
        channel = f"{BENCH_GROUP}:{port}"
        bus = f"udp_multicast:{channel}"
    floor = io_floor(interface, channel if interface == "virtual" else f"{BENCH_GROUP}:{port + 1}", n, sensor,
                     window_ns=int(profile.bus.receive_window_s * 1e9))
    emu = None
    truth_path = tmpdir / f"truth-{interface}.mcap" if truth else None
    if interface != "virtual":
        rate = () if rate_hz is None else ("--rate", f"{rate_hz:g}")
        emu, _ = _start_emulator(profile_name, bus, duration_s + 30, truth_path, rate)
    if _needs_table(controller):
        from mrm_hil.calibration import ensure_calibration

        ensure_calibration(profile, emulated=True)  # the table first (a session never calibrates)
    log_path = tmpdir / f"session-{interface}.mcap"
    options = SessionOptions(controller=controller, duration_s=duration_s, bus=bus, log_path=log_path, seed=seed,
                             realtime=RealtimeOptions(timer_slack_1ns=True))
    session = Session(profile, options)
    has_hook = _timed(session)
    t0 = time.perf_counter()
    try:
        result = session.run()
    finally:
        emulator = _finish_emulator(emu) if emu is not None else None
    wall = time.perf_counter() - t0
    records = check_log_records(log_path, result)
    lat = records.pop("_lateness")
    comp = records.pop("_compute_running")
    host_work = records.pop("_host_work_running")(session.receive_ns) if has_hook else []
    log_cost = session.log_cost_ns if has_hook else []
    out = {
        "interface": interface,
        "profile": profile_name,
        "rate_hz": profile.control.rate_hz,
        "spin_window_s": profile.control.spin_window_s,
        "controller": controller,
        "joints": n,
        "result": {"state": result.state.value, "exit_code": result.exit_code, "reason": result.reason,
                   "cycles": result.cycles, "skipped_periods": result.skipped_periods, "wall_s": wall},
        "stats": result.stats,
        "wake_lateness": {**_stats_us(lat.tolist()), "stalls": stall_histogram(lat.tolist())},
        "compute": _stats_us(comp.tolist()),
        "host_work": _stats_us(host_work) if host_work else {"error": "Session has no _receive to time"},
        "floor": floor,
        "records": records,
    }
    if floor.get("median_us") and out["compute"].get("median_us") is not None:
        out["compute_over_floor_median"] = out["compute"]["median_us"] / floor["median_us"]
        if out["host_work"].get("median_us") is not None:
            out["host_work_over_floor_median"] = out["host_work"]["median_us"] / floor["median_us"]
    if log_cost:
        lc = _stats_us(log_cost)
        work = out["compute"].get("median_us", 0) + lc["median_us"]
        out["log_cost"] = {**lc, "share_of_period_median": lc["median_us"] * 1e3 / profile.period_ns,
                           "share_of_period_mean": lc["mean_us"] * 1e3 / profile.period_ns,
                           "share_of_cycle_work_median": lc["median_us"] / work if work else None}
    else:
        out["log_cost"] = {"error": "Session has no _write_cycle to time"}
    if emulator is not None:
        out["emulator"] = {"returncode": emulator["returncode"], "loop": emulator["summary"].get("loop"),
                           "frames_in": emulator["summary"].get("frames_in"),
                           "frames_out": emulator["summary"].get("frames_out")}
    if truth_path is not None and truth_path.exists():
        out["following"] = following_metrics(log_path, truth_path)
    out["log_path"] = str(log_path)
    return out


def following_metrics(log_path: Path, truth_path: Path) -> dict:
    """Did the arm follow the human? From the emulator's truth joined by time with the log."""
    import numpy as np

    from mrm_hil.log.reader import open_log
    from mrm_hil.tools.metrics import inspect_log

    report = inspect_log(log_path, truth_path)
    truth = open_log(truth_path).columns("/truth")
    z = np.asarray(truth["z_m"])[:, :2]
    zhd = np.asarray(truth["z_hd_m"])[:, :2]
    skip = min(len(z) - 1, 2000)  # past the ramp-in
    err = np.linalg.norm(z[skip:] - zhd[skip:], axis=1) * 1e3 if len(z) > skip + 1 else np.zeros(0)
    span_hd = float(np.ptp(zhd[skip:], axis=0).max() * 1e3) if len(zhd) > skip + 1 else 0.0
    span_z = float(np.ptp(z[skip:], axis=0).max() * 1e3) if len(z) > skip + 1 else 0.0
    m = report.get("metrics", {})
    return {
        "truth_records": int(len(z)),
        "hand_to_intention_rms_mm": float(np.sqrt(np.mean(err ** 2))) if len(err) else None,
        "hand_to_intention_max_mm": float(err.max()) if len(err) else None,
        "intention_span_mm": span_hd,
        "hand_span_mm": span_z,
        "force_rms_n": m.get("force_rms_n"),
        "force_peak_n": m.get("force_peak_n"),
        "truth_q_span_rad": m.get("truth_q_span_rad"),
    }


# ============================================================================ lock-step
def _needs_table(controller: str) -> bool:
    from mrm_hil.control.registry import spec

    return spec(controller).needs_table


def lockstep_speed(profile_name: str, controller: str, duration_s: float = 3.0, repeats: int = 3, log: bool = True,
                   zero_copy: bool = True) -> dict:
    """A full lock-step session (emulator physics, bus, estimator/controller, MCAP log) against
    the simulated time it covers; repeated, the median reported."""
    from mrm_hil.host.session import Session, SessionOptions

    profile = load_profile(profile_name).with_overrides(bus={"channel": f"bench-{profile_name}-{controller}"})
    if _needs_table(controller):
        from mrm_hil.calibration import ensure_calibration

        ensure_calibration(profile, emulated=True)  # the table first (a session never calibrates)
    speedups, per_cycle_us, loop_speedups = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        # one short warm-up run: numba's cache, imports, the writer process's first start
        Session(profile, SessionOptions(controller=controller, duration_s=0.2, lockstep=True, seed=1)).run()
        for r in range(repeats):
            path = Path(tmp) / f"run{r}.mcap" if log else None
            session = Session(profile, SessionOptions(controller=controller, duration_s=duration_s, lockstep=True,
                                                      log_path=path, seed=1, zero_copy_bus=zero_copy))
            t0 = time.perf_counter()
            result = session.run()
            wall = time.perf_counter() - t0
            if result.exit_code != 0:
                raise RuntimeError(f"benchmark session failed: {result.reason}")
            simulated = result.cycles * profile.period_ns * 1e-9
            speedups.append(simulated / wall)
            per_cycle_us.append(wall / result.cycles * 1e6)
            # the loop alone: without the set-up (writer process start, emulator and controller
            # build, ~0.1 s) and the log's close, which a 3 s run does not amortize
            loop_speedups.append(simulated / session.loop_wall_s)
    return {
        "profile": profile_name,
        "controller": controller,
        "log": log,
        "zero_copy_bus": zero_copy,
        "speedup_median": statistics.median(speedups),
        "speedup_runs": speedups,
        "loop_speedup_median": statistics.median(loop_speedups),
        "wall_per_cycle_us_median": statistics.median(per_cycle_us),
        "python_reference_us": python_reference_us(),
    }


# ============================================================================== driver
def _reference_step(x: float, v: float) -> tuple[float, float]:
    return x + 1e-3 * v, v - 1e-3 * (x + 0.1 * v)


def python_reference_us(repeats: int = 31) -> float:
    """Median time of a fixed pure-Python workload (1,000 small function calls on floats and
    tuples, the kind of code the cycle is made of). The VMs this runs on differ from day to day
    by 2-3x in this figure; figures of different runs compare after dividing by it."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        x, v = 1.0, 0.0
        for _ in range(1000):
            x, v = _reference_step(x, v)
        samples.append(time.perf_counter_ns() - t0)
    return statistics.median(samples) / 1e3


def machine_info() -> dict:
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    from mrm_hil.io.realtime import describe_realtime

    return {"cpus": os.cpu_count(), "loadavg": load, "python": sys.version.split()[0],
            "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "realtime": describe_realtime(),
            "python_reference_us": python_reference_us()}


#: Ports a benchmark uses above --port: the sessions' port + 10 i (+ 1 for the floor), the soak's + 50, 51
PORTS_ABOVE = 51


def check_options(duration_s, buses, controller, lockstep_s, wake_cycles, soak_s, soak_profile, port, soak_controller,
                  soak_rate_hz, spin_window_s, lockstep_profiles=("mrm2", "mrm3"), session_profile="mrm2-vm") -> None:
    """ConfigError naming the first bad option, before any part runs (each part reports its own
    failure in the report and the others go on: a bad option would otherwise end as an error
    entry after minutes of the rest)."""
    from mrm_hil.config import MAX_DURATION_S, check_duration
    from mrm_hil.control.registry import spec
    from mrm_hil.errors import ConfigError

    bad = [b for b in buses if b not in ("virtual", "udp_multicast")]
    if bad or not buses:
        raise ConfigError(f"--buses {','.join(buses)!r}: give virtual, udp_multicast or both, comma-separated")
    for option, name in (("--controller", controller), ("--soak-controller", soak_controller or controller)):
        spec(name, f"{option} {name!r}")  # a name the registry knows (a plugin's: it loads)
    check_duration(duration_s, "--duration")
    for option, value in (("--lockstep-s", lockstep_s), ("--soak", soak_s)):  # 0: that part is skipped
        if value != 0:
            check_duration(value, option)
    if isinstance(wake_cycles, bool) or not isinstance(wake_cycles, int) or not 1 <= wake_cycles <= MAX_DURATION_S * 1000:
        raise ConfigError(f"--wake-cycles {wake_cycles}: must be a whole number from 1 to {MAX_DURATION_S * 1000:.0f} (1 ms each)")
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535 - PORTS_ABOVE:
        raise ConfigError(f"--port {port}: must be 1 to {65535 - PORTS_ABOVE} (the benchmark uses up to {PORTS_ABOVE} ports above it)")
    if not lockstep_profiles:
        raise ConfigError("--lockstep-profiles: give at least one profile")
    for option, name in [("--lockstep-profiles", p) for p in lockstep_profiles] + [("--session-profile", session_profile)]:
        try:
            load_profile(name)
        except ConfigError as e:
            raise ConfigError(f"{option}: {e}") from None
    # the profiles as the parts will override them: the profile's own checks, now
    spin = {} if spin_window_s is None else {"spin_window_s": spin_window_s}
    if spin:
        load_profile(session_profile).with_overrides(control=spin)
    soak = load_profile(soak_profile)
    if soak_rate_hz is not None or spin:
        soak.with_overrides(control={**spin, **({} if soak_rate_hz is None else {"rate_hz": soak_rate_hz})})


def run_benchmark(duration_s: float = 4.0, buses=("virtual", "udp_multicast"), controller: str = "proposed",
                  lockstep_s: float = 3.0, wake_cycles: int = 3000, soak_s: float = 0.0, soak_profile: str = "mrm2-vm",
                  port: int = 47610, soak_controller: str | None = None, soak_rate_hz: float | None = None,
                  spin_window_s: float | None = None, progress: Callable[[str], None] = lambda line: None,
                  lockstep_profiles=("mrm2", "mrm3"), session_profile: str = "mrm2-vm") -> dict:
    from mrm_hil import __version__

    check_options(duration_s, buses, controller, lockstep_s, wake_cycles, soak_s, soak_profile, port, soak_controller,
                  soak_rate_hz, spin_window_s, lockstep_profiles, session_profile)
    report: dict = {"benchmark": "mrm-hil bench", "version": __version__, "machine_before": machine_info()}

    def part(name: str, fn):
        progress(f"{name} ...")
        t0 = time.perf_counter()
        try:
            value = fn()
        except Exception as e:  # one part failing must not hide the others' numbers
            value = {"error": f"{type(e).__name__}: {e}"}
        progress(f"{name} done in {time.perf_counter() - t0:.1f} s")
        return value

    report["wake"] = part("wake lateness", lambda: wake_lateness(wake_cycles))
    with tempfile.TemporaryDirectory(prefix="mrm-bench-") as tmp:
        report["sessions"] = {}
        for i, bus in enumerate(buses):
            report["sessions"][bus] = part(
                f"{bus} session {duration_s:g} s",
                lambda bus=bus, i=i: session_benchmark(bus, controller, duration_s, session_profile, port=port + 10 * i,
                                                         tmp=Path(tmp), spin_window_s=spin_window_s),
            )
            report["sessions"][bus].pop("log_path", None)
        if lockstep_s > 0:
            report["lockstep"] = {
                f"{name}": part(f"lock-step {name}", lambda name=name: lockstep_speed(name, controller, lockstep_s))
                for name in lockstep_profiles
            }
        if soak_s > 0:
            report["soak"] = part(
                f"soak {soak_s:g} s udp_multicast",
                lambda: session_benchmark("udp_multicast", soak_controller or controller, soak_s, soak_profile, port=port + 50, tmp=Path(tmp),
                                          truth=True, rate_hz=soak_rate_hz, spin_window_s=spin_window_s),
            )
            report["soak"].pop("log_path", None)
    report["machine_after"] = machine_info()
    return report


# ============================================================================== table
def render_report(report: dict) -> str:
    lines = [f"mrm-hil bench {report.get('version', '')}  (load before {report['machine_before'].get('loadavg')}, "
             f"after {report.get('machine_after', {}).get('loadavg')}; {report['machine_before'].get('cpus')} CPUs)"]
    ref = [report.get(m, {}).get("python_reference_us") for m in ("machine_before", "machine_after")]
    if ref[0] is not None:
        lines.append(f"pure-Python reference workload (bench.python_reference_us): {ref[0]:.0f} us before, "
                     f"{ref[1] or float('nan'):.0f} us after (compare runs of different days by it)")

    def row(label: str, d: dict | None, keys=("median_us", "p90_us", "p99_us", "max_us")) -> str:
        if not d or "error" in d:
            return f"  {label:<34} {d.get('error') if d else '-'}"
        return f"  {label:<34} " + "  ".join(f"{k.replace('_us', '')} {d[k]:9.1f}" for k in keys if k in d)

    w = report.get("wake", {})
    lines.append("wake lateness, 1 kHz, us (same run, interleaved):")
    for name in ("sleep", "sleep_slack1ns", "sleep_then_spin", "sleep_then_spin_slack1ns"):
        if name in w:
            lines.append(row(name, w[name]) + f"   >1ms {w[name]['stalls']['>1ms']}, >10ms {w[name]['stalls']['>10ms']}")
    if "error" in w:
        lines.append(f"  error: {w['error']}")
    def session_lines(title: str, s: dict) -> None:
        lines.append(title)
        if "error" in s:
            lines.append(f"  error: {s['error']}")
            return
        r = s["result"]
        spin = s.get("spin_window_s")
        spin_text = "" if spin is None else f", spin window {spin * 1e6:g} us"
        lines.append(f"  {s['profile']} / {s['controller']} at {s.get('rate_hz', 0):g} Hz{spin_text}: {r['state']} (exit {r['exit_code']}), {r['cycles']} cycles, "
                     f"{r['skipped_periods']} skipped; {r['reason']}")
        lines.append(row("wake lateness", s["wake_lateness"]))
        lines.append(row("compute per cycle (running)", s["compute"]))
        lines.append(row("  of which host work (no bus I/O)", s.get("host_work")))
        lines.append(row("bus I/O floor (same frames)", s["floor"]) + f"   missed {s['floor'].get('missed_window')}")
        if "compute_over_floor_median" in s:
            ratio = f"  {'compute / floor (median)':<34} {s['compute_over_floor_median']:.2f}"
            if "host_work_over_floor_median" in s:
                ratio += f"; host work / floor {s['host_work_over_floor_median']:.2f}"
            lines.append(ratio)
        lc = s.get("log_cost", {})
        if "median_us" in lc:
            lines.append(row("logging cost per cycle", lc, ("median_us", "mean_us", "p99_us")) +
                         f"   {100 * lc['share_of_period_median']:.1f} % of the period (mean {100 * lc['share_of_period_mean']:.1f} %), "
                         f"{100 * (lc['share_of_cycle_work_median'] or 0):.1f} % of the cycle's work")
        rec = s["records"]
        lines.append(f"  {'records':<34} /cycle {rec['cycle_records']} of {rec['executed_cycles']} executed, "
                     f"gaps {rec['index_gaps']} = skips {rec['counted_skips']}, dropped {rec['dropped_records']}: "
                     f"{'0 lost' if rec['ok'] else 'LOST OR INCONSISTENT'}")
        lines.append(f"  {'host stalls (wake late by)':<34} " + ", ".join(f"{k} {v}" for k, v in s["wake_lateness"]["stalls"].items()))
        sz = rec.get("sizing", {})
        if sz:
            lines.append(f"  {'limits must absorb':<34} {sz['max_consecutive_overrun_cycles']} consecutive overrun cycles, "
                         f"a {sz['max_period_gap']}-period gap, {sz['max_consecutive_lost_feedback_cycles']} lost feedbacks in a row")
        loop = (s.get("emulator") or {}).get("loop")
        if loop:
            lines.append(f"  {'emulator stalls (loop gaps)':<34} {loop['stalls']} > {loop['stall_threshold_ms']:g} ms "
                         f"({loop['stalls_per_min']:.0f}/min), longest {loop['max_gap_ms']:.1f} ms; "
                         + ", ".join(f"{k} {v}" for k, v in loop["gap_histogram"].items()))
        f = s.get("following")
        if f:
            lines.append(f"  {'following the human (truth)':<34} hand-to-intention rms {f['hand_to_intention_rms_mm']:.1f} mm, "
                         f"intention span {f['intention_span_mm']:.0f} mm, hand span {f['hand_span_mm']:.0f} mm, "
                         f"force rms {f['force_rms_n']:.1f} N")

    for bus, s in report.get("sessions", {}).items():
        session_lines(f"session on {bus}:", s)
    for name, ls in report.get("lockstep", {}).items():
        if "error" in ls:
            lines.append(f"lock-step {name}: error: {ls['error']}")
        else:
            lines.append(f"lock-step {name}: {ls['speedup_median']:.1f}x real time (runs "
                         + ", ".join(f"{x:.1f}" for x in ls["speedup_runs"]) + f"), {ls['wall_per_cycle_us_median']:.0f} us a cycle; "
                         f"the loop alone (no set-up or close) {ls.get('loop_speedup_median', float('nan')):.1f}x")
    if report.get("soak"):
        session_lines("soak over udp_multicast (against an emulator process):", report["soak"])
    return "\n".join(lines)
