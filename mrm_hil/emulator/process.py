"""`mrm-hil emulate`: the emulated modules as their own process on a CAN bus, in real time.

The emulated arm (emulator/arm.py: modules, plant, human, force sensor, faults) is put on any
python-can interface (udp_multicast on a machine without kernel CAN; vcan/can0 through SocketCAN;
whatever else python-can opens) and runs until stopped: SIGINT/SIGTERM (Ctrl-C) end it cleanly,
--duration ends it after S seconds. Its time is a RealTimeClock of its own.

One loop, no threads: wait for a frame (at most `idle_timeout_s`), integrate the plant up to now,
answer what arrived at once (FEEDBACK/FT_FEEDBACK to a TORQUE_CMD, CONTROL_ACK to a CONTROL), send
what is due (STATUS heartbeats, a babbler's flood), write the ground truth once a period. The
wait sleeps in the kernel, except from `poll_lead_s` before the host's next TORQUE_CMD is due
(one period after the last) until it arrives, where it polls the bus: a module answers at once,
and a process woken from sleep answers ~60 us late per frame on this VM (the host polls for the
answers the same way, see transport.Transport.busy_poll).

Host sessions and time. The runtime is the clock master and its log is stamped with its own
session time. The emulator works that time out from HOST_HEARTBEAT, which the host sends at every
period k with k % 100 == 0, counter (k // 100) % 256: the emulator time of a heartbeat minus
k * period is the host's time origin seen from here, late by the delivery delay; the smallest
such difference over the session is kept (HostTracker). A host session starts with the first host
frame after silence and ends after `HOST_LOST_S` without one (or when the heartbeat says a new
host has started: counter 0 where a later one was due). Per session:

- --truth PATH: /truth (and /events) in the host's session time, so that `inspect LOG --truth
  PATH` joins the two by time like an in-process emulator's log. The first session writes PATH,
  later sessions PATH with .2, .3, ... before the suffix. Truth of a session's first moments
  (before its first heartbeat fixes the origin) is held back and written once the origin is known.
- --fault SPEC: `at=` counts from the host session's start (as `run --fault` does in-process);
  each session gets the faults afresh.
- the human starts its handshake at the host's time 0 (as in-process), from where the hand is, and
  holds the hand still between sessions: the host homes an arm nobody is pulling.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import sys
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from mrm_hil import __version__
from mrm_hil.io.clock import RealTimeClock, wall_time_ns
from mrm_hil.config import Profile
from mrm_hil.fault_specs import FaultKind, FaultSpec, check_faults
from mrm_hil.errors import LogError, ProtocolError
from mrm_hil.log import topics
from mrm_hil.io.realtime import RealtimeOptions, apply_realtime_options
from mrm_hil.io.transport import Transport, parse_bus_spec
from mrm_hil.emulator.node import EmulatorNode, LoopHooks
from mrm_hil.protocol.module import HostAlive

HOST_LOST_S = 1.0  # 10 missed HOST_HEARTBEATs (100 ms each): the host session is over
HEARTBEAT_EVERY_PERIODS = 100  # host/session.py sends HOST_HEARTBEAT at k % 100 == 0
HEARTBEAT_COUNTER_MODULUS = 256
TRUTH_BACKLOG_MAX = 60_000  # records the delay line may hold (60 s at 1 kHz) before one is known
# Truth is written this long after the fact, with the host origin known by then: the origin is the
# smallest (arrival - k * period) over the heartbeats so far, and a heartbeat the host sent late
# (a late wake-up, a stall) would otherwise shift everything written before a faster one came.
TRUTH_DELAY_NS = 2_000_000_000
STALL_BUCKETS_MS = (1, 3, 10, 30, 100)


@dataclass(frozen=True)
class EmulateOptions:
    bus: str | None = None  # INTERFACE[:CHANNEL]; None: the profile's bus
    faults: tuple[FaultSpec, ...] = ()
    truth_path: Path | None = None
    seed: int = 0
    duration_s: float | None = None  # None: until stopped
    human: bool | None = None  # None: the profile says
    idle_timeout_s: float = 0.0005  # longest wait for a frame before the plant is advanced anyway
    poll_lead_s: float = 0.0003  # poll the bus from this long before the next command is due (0: never)
    stall_threshold_s: float = 0.003  # a loop gap longer than this is a stall (counted, reported)
    realtime: RealtimeOptions = RealtimeOptions()
    zero_copy_bus: bool = True


@dataclass
class HostSession:
    index: int
    first_frame_emu_ns: int
    offset_ns: int | None = None  # emulator time of host time 0 (None until the first heartbeat)
    last_frame_emu_ns: int = 0
    heartbeats: int = 0
    last_k: int | None = None
    truth_records: int = 0
    truth_path: Path | None = None

    def host_time(self, emu_ns: int) -> int:
        return emu_ns - (self.offset_ns if self.offset_ns is not None else self.first_frame_emu_ns)


class HostTracker:
    """Host sessions and the host's time origin, from the frames the host sends (pure: no clock).

    frame(emu_ns) for every host frame, heartbeat(counter, emu_ns) for the host's heartbeat, poll(emu_ns)
    now and then. Each returns the list of ("start"|"end"|"aligned", HostSession) transitions.
    """

    def __init__(self, period_ns: int, lost_after_ns: int = int(HOST_LOST_S * 1e9)):
        self.period_ns = period_ns
        self.lost_after_ns = lost_after_ns
        self.session: HostSession | None = None
        self.sessions = 0
        self._tolerance_ns = max(lost_after_ns, 1)  # a heartbeat this far off the estimate: new host

    def frame(self, emu_ns: int) -> list:
        events = self.poll(emu_ns)
        if self.session is None:
            self.sessions += 1
            self.session = HostSession(self.sessions, emu_ns, last_frame_emu_ns=emu_ns)
            events.append(("start", self.session))
        self.session.last_frame_emu_ns = emu_ns
        return events

    def heartbeat(self, counter: int | None, emu_ns: int) -> list:
        events = self.frame(emu_ns)
        s = self.session
        if counter is None:
            # a heartbeat with no counter (CANopen's) says only "alive": host time 0 is the
            # session's first frame (a host sends from its time 0 on), and a restarted host is a
            # new session only after its silence
            s.heartbeats += 1
            if s.offset_ns is None:
                s.offset_ns = s.first_frame_emu_ns
                events.append(("aligned", s))
            return events
        wrap = HEARTBEAT_COUNTER_MODULUS * HEARTBEAT_EVERY_PERIODS  # periods per counter wrap
        if s.offset_ns is None:
            k = counter * HEARTBEAT_EVERY_PERIODS  # assumes the host has run < 25.6 s at 1 kHz
        else:
            predicted = (emu_ns - s.offset_ns) / self.period_ns
            w = round((predicted - counter * HEARTBEAT_EVERY_PERIODS) / wrap)
            k = counter * HEARTBEAT_EVERY_PERIODS + w * wrap
        candidate = emu_ns - k * self.period_ns
        if s.offset_ns is not None and abs(candidate - s.offset_ns) > self._tolerance_ns:
            # a host restarted right away (counter back to 0 where a later one was due)
            events.append(("end", s))
            self.sessions += 1
            s = self.session = HostSession(self.sessions, emu_ns, last_frame_emu_ns=emu_ns)
            events.append(("start", s))
            k = counter * HEARTBEAT_EVERY_PERIODS
            candidate = emu_ns - k * self.period_ns
        s.heartbeats += 1
        s.last_k = k
        if s.offset_ns is None:
            s.offset_ns = candidate
            events.append(("aligned", s))
        elif candidate < s.offset_ns:
            s.offset_ns = candidate  # a heartbeat delivered faster than every earlier one
        return events

    def poll(self, emu_ns: int) -> list:
        s = self.session
        if s is not None and emu_ns - s.last_frame_emu_ns > self.lost_after_ns:
            self.session = None
            return [("end", s)]
        return []


@dataclass
class EmulateResult:
    exit_code: int
    reason: str
    duration_s: float
    bus: str
    frames_in: int
    frames_out: int
    host_sessions: int
    truth_files: list[str] = field(default_factory=list)
    truth_records: int = 0
    dropped_records: int = 0
    loop: dict = field(default_factory=dict)
    transport: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class LoopStats:
    """Gaps between emulator loop iterations: the stalls this process suffered (reported)."""

    def __init__(self, threshold_ns: int):
        self.threshold_ns = threshold_ns
        self.iterations = 0
        self.max_gap_ns = 0
        self.stalls: list[tuple[int, int]] = []  # (emulator time, gap) of gaps above the threshold
        self.buckets = [0] * (len(STALL_BUCKETS_MS) + 1)

    def gap(self, now_ns: int, gap_ns: int) -> bool:
        self.iterations += 1
        if gap_ns > self.max_gap_ns:
            self.max_gap_ns = gap_ns
        if gap_ns < 1_000_000:
            return False
        ms = gap_ns / 1e6
        i = 0
        while i < len(STALL_BUCKETS_MS) and ms >= STALL_BUCKETS_MS[i]:
            i += 1
        self.buckets[i] += 1
        if gap_ns > self.threshold_ns:
            if len(self.stalls) < 10_000:
                self.stalls.append((now_ns, gap_ns))
            return True
        return False

    def summary(self, duration_s: float) -> dict:
        labels = ["<1ms"] + [f"{a}-{b}ms" for a, b in zip(STALL_BUCKETS_MS, STALL_BUCKETS_MS[1:])] + [f">={STALL_BUCKETS_MS[-1]}ms"]
        gaps = sorted(g for _, g in self.stalls)
        return {
            "iterations": self.iterations,
            "max_gap_ms": self.max_gap_ns / 1e6,
            "stall_threshold_ms": self.threshold_ns / 1e6,
            "stalls": len(self.stalls),
            "stalls_per_min": len(self.stalls) / duration_s * 60 if duration_s > 0 else 0.0,
            "stall_median_ms": gaps[len(gaps) // 2] / 1e6 if gaps else 0.0,
            # gaps >= 1 ms by size (below 1 ms: not counted here)
            "gap_histogram": dict(zip(labels[1:], self.buckets[1:])),
        }


def truth_path_for(path: Path, index: int) -> Path:
    """PATH for the first host session, PATH.2.mcap, PATH.3.mcap ... for later ones."""
    if index <= 1:
        return path
    return path.with_name(f"{path.stem}.{index}{path.suffix}")


def shift_faults(faults: tuple[FaultSpec, ...], origin_s: float) -> tuple[FaultSpec, ...]:
    """The faults with their start times moved from host session time to emulator time."""
    return tuple(dataclasses.replace(f, at_s=f.at_s + origin_s) for f in faults)


class Emulator:
    """The emulator process's logic (also usable on a thread in tests: call request_stop)."""

    def __init__(
        self,
        profile: Profile,
        options: EmulateOptions = EmulateOptions(),
        *,
        clock=None,
        transport: Transport | None = None,
        log: Callable[[str], None] | None = None,
    ):
        self.profile = profile
        self.options = options
        self.n = profile.n_joints
        self.period_ns = profile.period_ns
        if options.bus:
            interface, channel = parse_bus_spec(options.bus)
            self.interface, self.channel = interface, channel or profile.bus.channel
        else:
            self.interface, self.channel = profile.bus.interface, profile.bus.channel
        check_faults(options.faults, self.n)
        from mrm_hil.config import check_duration, check_seed

        if options.duration_s is not None:
            check_duration(options.duration_s, "--duration")
        check_seed(options.seed, "--seed")
        self.clock = clock or RealTimeClock(0)
        self._injected_transport = transport
        self._say = log or (lambda line: print(f"mrm-hil emulate: {line}", file=sys.stderr, flush=True))
        self._stop = threading.Event()
        self._stop_reason = ""
        self.tracker = HostTracker(self.period_ns)
        self.loop_stats = LoopStats(int(options.stall_threshold_s * 1e9))
        self.arm = None
        self.transport: Transport | None = None
        self._writer = None  # the truth writer for the current / next host session
        self._writer_path: Path | None = None
        self._writer_used = False
        self._truth_files: list[str] = []
        self._truth_records = 0
        self._dropped = 0
        self._delay: deque = deque()  # (emulator time, topic, payload): truth and events, written late
        self._next_truth_ns = 0
        self._last_truth_t = -1
        self._warnings: list[str] = []
        self.ready = threading.Event()

    # ------------------------------------------------------------------ public
    def request_stop(self, why: str) -> None:
        if not self._stop.is_set():
            self._stop_reason = why
            self._stop.set()

    def run(self) -> EmulateResult:
        restore = self._install_signal_handlers()
        t0 = 0
        exit_code, reason = 0, ""
        try:
            self._setup()
            t0 = self.clock.now_ns()
            self.ready.set()
            if self.options.realtime.gc_freeze:
                # what the imports and the set-up allocated (numpy, numba, python-can) is moved out
                # of the collector's reach: a collection then scans only the loop's own objects
                gc.freeze()
            self._loop()
            reason = self._stop_reason or "stopped"
        finally:
            self.ready.set()
            duration_s = max(0.0, (self.clock.now_ns() - t0) * 1e-9)
            try:
                self._teardown()
            except LogError as e:
                exit_code, reason = 5, str(e)
            restore()
        return EmulateResult(
            exit_code=exit_code,
            reason=reason,
            duration_s=duration_s,
            bus=f"{self.interface}:{self.transport.channel if self.transport else self.channel}",
            frames_in=self.arm.frames_in if self.arm else 0,
            frames_out=self.arm.frames_out if self.arm else 0,
            host_sessions=self.tracker.sessions,
            truth_files=self._truth_files,
            truth_records=self._truth_records,
            dropped_records=self._dropped,
            loop=self.loop_stats.summary(duration_s),
            transport=self.transport.stats() if self.transport else {},
            warnings=self._warnings,
        )

    # ------------------------------------------------------------------- setup
    def _install_signal_handlers(self):
        from mrm_hil.io.signals import install_stop_signals

        return install_stop_signals(self.request_stop)

    def _setup(self) -> None:
        from mrm_hil.emulator.arm import EmulatedArm
        from mrm_hil.emulator.integrity import check_plant

        opts = self.options
        check_plant(self.profile)  # a plant whose sub-steps diverge is the profile's error (exit 2), not a bus fault
        self.arm = EmulatedArm(self.profile, opts.seed, opts.faults, human=opts.human)
        # faults count from the host session's start: none is live before a host appears
        self.arm.faults = ()
        self.arm.hold_human()  # until a host session starts it (_start_session)
        self.arm.advance_to(0)
        if opts.truth_path is not None:
            self._open_writer(1)
        if self._injected_transport is not None:
            self.transport = self._injected_transport
        else:
            self.transport = Transport(
                self.interface, self.channel, self.profile.bus.bitrate_bps, self.clock.now_ns,
                receive_ids=self.arm.link.receive_ids, zero_copy=opts.zero_copy_bus,
                busy_poll=self.profile.bus.busy_poll and self.interface != "virtual",
            )
        self.node = EmulatorNode(self.arm, self.transport)  # the one real-time loop (emulator/node.py)
        # the bus's own warnings (udp_multicast open to the LAN); an injected test double may have none
        for warning in getattr(self.transport, "warnings", ()):
            self._warnings.append(warning)
            self._say(f"warning: {warning}")
        for warning in apply_realtime_options(opts.realtime):
            self._warnings.append(warning)
            self._say(f"warning: {warning}")
        sensor = " + force sensor" if self.profile.force_sensor.present else ""
        faults = f", faults: {', '.join(f.text or f.kind.value for f in opts.faults)}" if opts.faults else ""
        until = f"for {opts.duration_s:g} s" if opts.duration_s is not None else "until stopped (Ctrl-C)"
        self._say(
            f"ready: {self.profile.name}, {self.n} modules{sensor} on {self.interface}:{self.transport.channel}, "
            f"seed {opts.seed}{faults}; running {until}"
        )

    def _teardown(self) -> None:
        try:
            if self.tracker.session is not None:
                self._end_session(self.tracker.session, "emulator stopped")
        finally:
            if self.transport is not None and self._injected_transport is None:
                self.transport.close()
            self._close_writer(keep=not self._truth_files and self._writer_path is not None)

    # ----------------------------------------------------------------- truth log
    def _open_writer(self, index: int) -> None:
        from dataclasses import asdict

        from mrm_hil.emulator.build import true_drives
        from mrm_hil.log.writer import LogWriter

        from mrm_hil.outputs import output_folder

        path = truth_path_for(Path(self.options.truth_path), index)
        output_folder(path.parent, f"truth log {path}")
        record_types = {
            topics.TOPIC_TRUTH: topics.truth_record_type(self.n, 3 if self.n == 3 else 2),
            topics.TOPIC_EVENTS: topics.EVENT,
        }
        metadata = {
            "kind": "emulator-truth",
            "profile": self.profile.canonical_json(),
            "profile_name": self.profile.name,
            "profile_hash": self.profile.hash,
            "plant_hash": self.profile.plant_hash,
            "software_version": __version__,
            "seed": str(self.options.seed),
            "bus": f"{self.interface}:{self.channel}",
            "faults": json.dumps([f.text for f in self.options.faults]),
            "host_session": str(index),
            "time_base": "host session time (runtime's /cycle t_ns), aligned from HOST_HEARTBEAT",
            "start_wall_ns": str(wall_time_ns()),
            "emulator_true_drives": json.dumps([asdict(d) for d in true_drives(self.profile)]),
        }
        self._writer = LogWriter(path, record_types, metadata)
        self._writer_path = path
        self._writer_used = False

    def _close_writer(self, keep: bool, final: dict | None = None) -> None:
        writer, path = self._writer, self._writer_path
        self._writer = None
        if writer is None:
            return
        try:
            writer.close(final or {})
        finally:
            self._dropped += writer.dropped_records
        if not keep and not self._writer_used and path is not None and path.exists():
            path.unlink()  # a pre-opened file for a session that never came

    def _event(self, session: HostSession | None, kind: str, message: str, emu_ns: int) -> None:
        if self._writer is not None and session is not None:
            self._delay.append((emu_ns, topics.TOPIC_EVENTS, (kind, message)))

    def _write_truth(self, session: HostSession, emu_ns: int) -> None:
        delay = self._delay
        if len(delay) < TRUTH_BACKLOG_MAX:
            delay.append((emu_ns, topics.TOPIC_TRUTH, self.arm.truth()))
        if session.offset_ns is not None and delay[0][0] < emu_ns - TRUTH_DELAY_NS:
            self._flush_delayed(session, emu_ns - TRUTH_DELAY_NS)

    def _flush_delayed(self, session: HostSession, before_emu_ns: int | None = None) -> None:
        """Write what the delay line holds (up to before_emu_ns) with the best origin known now.
        All of it (before_emu_ns None, at a session's end): seconds of records at once, handed
        over waiting for room (no host is there to keep time for), since a burst that size
        through the non-blocking write found the channel full on a busy machine and dropped
        the last second of the session's truth."""
        delay, writer = self._delay, self._writer
        if session.offset_ns is None or writer is None:
            return
        records = []
        while delay and (before_emu_ns is None or delay[0][0] < before_emu_ns):
            emu_ns, topic, payload = delay.popleft()
            if topic == topics.TOPIC_TRUTH:
                t = session.host_time(payload[0])
                if t < 0:
                    continue  # plant state from before the host's time 0
                records.append((topic, t, (t,) + tuple(payload[1:])))
                session.truth_records += 1
                self._truth_records += 1
            else:
                t = max(0, session.host_time(emu_ns))
                records.append((topic, t, (t, payload[0], "emulator", payload[1], "")))
        if any(topic == topics.TOPIC_TRUTH for topic, _, _ in records):
            self._writer_used = True
        if before_emu_ns is None:
            writer.write_all(records)
        else:
            for topic, t, values in records:
                writer.write(topic, t, values)

    # --------------------------------------------------------------- sessions
    def _on_host(self, events: list, now: int) -> None:
        for kind, s in events:
            if kind == "start":
                self._start_session(s, now)
            elif kind == "aligned":
                self._aligned(s, now)
            elif kind == "end":
                self._end_session(s, "host silent" if self.tracker.session is None else "a new host started")

    def _start_session(self, s: HostSession, now: int) -> None:
        shifted = shift_faults(self.options.faults, s.first_frame_emu_ns * 1e-9)
        if hasattr(self.arm, "set_faults"):
            self.arm.set_faults(shifted)  # and forget what the last session's faults did
        else:
            self.arm.faults = shifted
            if s.index > 1:
                _reset_fault_state(self.arm)
        self._delay.clear()
        self._next_truth_ns = now
        # the human starts its handshake with the host's session (in-process it starts at time 0
        # too) and waits between sessions: one already shaking the braked arm loaded and rang the
        # drives while the host homed them, and the torque estimate kept that offset for the
        # session (measured: torsion off by 2.2e-4 rad, estimated force 2 N for a true 16 N)
        self.arm.start_human(s.first_frame_emu_ns)
        if self._writer is None and self.options.truth_path is not None:
            self._open_writer(s.index)
        s.truth_path = self._writer_path
        self._say(f"host session {s.index} started")

    def _aligned(self, s: HostSession, now: int) -> None:
        self.arm.start_human(s.offset_ns, from_here=False)  # the host's time 0, now known
        if self.options.faults:
            # faults count from the host's time 0 (it may have run before its first heartbeat came)
            self.arm.faults = shift_faults(self.options.faults, s.offset_ns * 1e-9)
        self._event(s, "info", f"host session {s.index}: host time 0 found at emulator time {s.offset_ns} ns", now)

    def _end_session(self, s: HostSession, why: str) -> None:
        self.arm.hold_human()
        self._event(s, "info", f"host session {s.index} ended: {why}", s.last_frame_emu_ns)
        if s.offset_ns is None and self._delay:
            self._warnings.append(f"host session {s.index}: no HOST_HEARTBEAT seen, its truth is not written")
        self._flush_delayed(s)
        self._delay.clear()
        self._say(f"host session {s.index} ended ({why}); {s.truth_records} truth records")
        if self._writer is not None and self._writer_used:
            final = {
                "host_session": str(s.index),
                "host_origin_emulator_ns": str(s.offset_ns),
                "heartbeats": str(s.heartbeats),
                "truth_records": str(s.truth_records),
                "end_reason": why,
                "loop": json.dumps(self.loop_stats.summary(max(1e-9, self.clock.now_ns() * 1e-9))),
            }
            path = self._writer_path
            self._close_writer(keep=True, final=final)
            self._truth_files.append(str(path))
            if not self._stop.is_set():
                self._open_writer(s.index + 1)  # ready before the next host comes (opening takes ~0.1 s)

    # -------------------------------------------------------------------- loop
    def _loop(self) -> None:
        self.node.run(self.clock.now_ns, self._stop, self.options.idle_timeout_s, hooks=_ProcessHooks(self))


class _ProcessHooks(LoopHooks):
    """The emulator process's part of the real-time loop: host sessions followed by their frames
    and heartbeat, busy polling ahead of the next command, its own truth files, stall events, the
    duration."""

    def __init__(self, emulator: "Emulator"):
        self.e = emulator
        opts = emulator.options
        transport = emulator.transport
        self._receive = transport.receive
        self._link = link = emulator.arm.link
        self._heartbeat_ids, self._command_ids = link.heartbeat_ids, link.command_ids
        self._poll_lead_ns = int(opts.poll_lead_s * 1e9) if transport.busy_poll else 0
        self._idle_ns = int(opts.idle_timeout_s * 1e9)
        self._next_cmd_ns: int | None = None  # when the host's next command is due (its last + a period)
        self._next_poll_ns = 0
        self._end_ns = None if opts.duration_s is None else int(opts.duration_s * 1e9) + emulator.clock.now_ns()

    def receive(self, idle_timeout_s: float):
        poll = bool(self._poll_lead_ns and self._next_cmd_ns is not None and now_in_window(
            self.e.clock.now_ns(), self._next_cmd_ns, self._poll_lead_ns, self._idle_ns))
        return self._receive(idle_timeout_s, poll=poll)

    def woke(self, now_ns: int, since_last_ns: int) -> None:
        e = self.e
        if e.loop_stats.gap(now_ns, since_last_ns):
            e._event(e.tracker.session, "stall", f"emulator loop stalled {since_last_ns / 1e6:.1f} ms", now_ns)

    def frame(self, frame, arrived_ns: int, now_ns: int) -> None:
        e, aid, tracker = self.e, frame.arbitration_id, self.e.tracker
        if aid in self._heartbeat_ids:
            try:
                hb = self._link.decode(aid, frame.data)
                events = tracker.heartbeat(hb.counter, arrived_ns) if isinstance(hb, HostAlive) else tracker.frame(arrived_ns)
            except ProtocolError:
                events = tracker.frame(arrived_ns)
        else:
            events = tracker.frame(arrived_ns)
            if aid in self._command_ids:
                self._next_cmd_ns = arrived_ns + e.period_ns
        if events:
            e._on_host(events, now_ns)

    def tick(self, now_ns: int) -> None:
        e = self.e
        s = e.tracker.session
        if e.options.truth_path is not None and s is not None and now_ns >= e._next_truth_ns and e._writer is not None:
            if e.arm.t_ns > e._last_truth_t:  # the plant moved on since the last sample
                e._last_truth_t = e.arm.t_ns
                e._write_truth(s, now_ns)
            e._next_truth_ns = (now_ns // e.period_ns + 1) * e.period_ns  # once a period; after a stall, no catch-up
        if now_ns >= self._next_poll_ns:
            self._next_poll_ns = now_ns + 50_000_000
            events = e.tracker.poll(now_ns)
            if events:
                e._on_host(events, now_ns)
            if self._end_ns is not None and now_ns >= self._end_ns:
                e.request_stop(f"duration {e.options.duration_s:g} s reached")


def now_in_window(now_ns: int, due_ns: int, lead_ns: int, late_ns: int) -> bool:
    """Whether to poll: from lead_ns before the next command is due until late_ns after."""
    return due_ns - lead_ns <= now_ns <= due_ns + late_ns


def _reset_fault_state(arm) -> None:
    """A new host session gets its faults afresh (counts, stuck values, jumps)."""
    arm.reset_faults()


def describe_result(result: EmulateResult) -> str:
    loop = result.loop
    lines = [
        f"emulator stopped: {result.reason}",
        f"  {result.duration_s:.1f} s on {result.bus}; {result.host_sessions} host session(s); "
        f"{result.frames_in} frames in, {result.frames_out} out",
        f"  loop stalls > {loop.get('stall_threshold_ms', 0):g} ms: {loop.get('stalls', 0)} "
        f"({loop.get('stalls_per_min', 0):.1f}/min), longest {loop.get('max_gap_ms', 0):.1f} ms; "
        + ", ".join(f"{k}: {v}" for k, v in loop.get("gap_histogram", {}).items()),
    ]
    for path in result.truth_files:
        lines.append(f"  truth: {path}")
    if result.dropped_records:
        lines.append(f"  truth records dropped: {result.dropped_records}")
    return "\n".join(lines)


__all__ = [
    "EmulateOptions",
    "EmulateResult",
    "Emulator",
    "HostSession",
    "HostTracker",
    "LoopStats",
    "describe_result",
    "shift_faults",
    "truth_path_for",
    "FaultKind",
]
