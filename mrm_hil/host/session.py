"""The scheduler: one fixed-rate loop that combines the clock, the hardware interface, the
measurements, the phases, the controller and the log.

Every period k the cycle reads -> measures and supervises -> steps the phase (whose running phase
runs the controller) -> writes -> logs, in one short function (_cycle). Lock-step and real time run
the same code; only the clock differs, and in lock-step the in-process emulator is serviced and
advanced exactly one period per cycle. The parts, each with its own state:

    hardware.py   BusHardware: the protocol's HostLink on the bus (read, write, requests);
                  EmulatedArmRunner: the in-process emulated arm
    measuring.py  Measurement: frames -> angles, velocities, torsion, status; per-sample checks
    commanding.py Commander: the controller's input and its output checked into the next command
    phases.py     PhaseMachine: discover, home, enable, run, stop (states.py: the transitions);
    reactions.py  ... and what a fault does to them
    log_sink.py   where the records go (MCAP, or a caller's sink)
"""

from __future__ import annotations

import gc
import json
import math
import sys
from pathlib import Path

from mrm_hil.config import Profile
from mrm_hil.control.factory import make_controller
from mrm_hil.errors import BusError, LogError, MrmHilError, SafetyStop
from mrm_hil.fault_specs import check_faults
from mrm_hil.host import log_sink
from mrm_hil.host.commanding import Commander
from mrm_hil.host.hardware import BusHardware, EmulatedArmRunner
from mrm_hil.host.joint_state import JointState
from mrm_hil.host.measuring import LINK_VELOCITY_CORNER_HZ, Measurement
from mrm_hil.host.options import SessionOptions, SessionResult, live_status, session_emulates, session_stats
from mrm_hil.host.phases import PhaseMachine
from mrm_hil.host.states import ENDED_STATES, SessionState
from mrm_hil.host.supervisor import Supervisor, Verdict
from mrm_hil.io.clock import RealTimeClock, SteppedClock, perf_ns, wall_time_ns
from mrm_hil.io.realtime import apply_realtime_options
from mrm_hil.io.transport import RawFrame, parse_bus_spec
from mrm_hil.log import topics
from mrm_hil.protocol.registry import load_protocol

__all__ = ["Session", "SessionOptions", "SessionResult", "SessionState", "session_emulates"]

PHASE_BUDGET_S = 5.0  # set-up and stop may take this long beyond the run's duration, no more


class Session:
    def __init__(self, profile: Profile, options: SessionOptions = SessionOptions(), *, clock=None, core_hook=None,
                 transport=None, period_plan=None, status_sink=None, status_every: int = 100, controller=None,
                 log_sink_factory: log_sink.SinkFactory | None = None):
        """clock: a Clock (default from options.lockstep). core_hook(k, output) -> output: a test
        double of the core (e.g. NaN injection). transport: an object with Transport's send /
        receive / drain / close used instead of opening the bus (replay, bus-fault doubles); the
        emulator still starts when options say so (pass emulate=False for replay). period_plan:
        iterator of the period indices to execute (replay of a real-time log with skipped periods).
        status_sink(dict): called every `status_every` cycles with the live status (rate,
        lateness, overruns, force, state). controller: a controller object instead of the
        registry's (calibration sweeps, tests). log_sink_factory: where the records go instead of
        options.log_path (host/log_sink.py)."""
        from mrm_hil.config import check_duration, check_seed
        from mrm_hil.fault_specs import parse_fault

        self.profile = profile
        self.options = options
        self.n = profile.n_joints
        self.period_ns = profile.period_ns
        self.dt_s = self.period_ns * 1e-9
        self.controller_name = options.controller or profile.control.controller
        self.duration_s = options.duration_s if options.duration_s is not None else profile.control.duration_s
        # before anything starts: an infinite run has no cycle limit, numpy takes no negative seed
        check_duration(self.duration_s, "--duration")
        check_seed(options.seed, "--seed")
        if options.bus:
            interface, channel = parse_bus_spec(options.bus)
            interface, channel = interface, channel or profile.bus.channel
        else:
            interface, channel = profile.bus.interface, profile.bus.channel
        self.log_channel = f"{interface}:{channel}"  # /can's channel field
        self.emulate = session_emulates(profile, options)
        self.faults = tuple(parse_fault(text) for text in profile.emulator.faults) + tuple(options.faults)
        check_faults(self.faults, self.n)
        if self.faults and not self.emulate:
            raise MrmHilError("--fault needs the in-process emulator (or give the faults to `mrm-hil emulate`)")
        self.clock = clock or (SteppedClock() if options.lockstep else RealTimeClock(int(profile.control.spin_window_s * 1e9)))
        self.core_hook = core_hook  # test double: may replace controller output (NaN injection)
        self.period_plan = iter(period_plan) if period_plan is not None else None
        self.status_sink = status_sink
        self.status_every = max(1, int(status_every))
        self.injected_controller = controller
        self.log_sink_factory = log_sink_factory
        self.stop_requested: str | None = None
        self.controller = None
        self.cycles = 0
        self.skipped = 0
        self.k = 0
        self.prev_k = -1  # the period index of the cycle executed before this one
        self.sample_t_ns = 0  # when the samples this cycle reads were taken (the last command went out)
        self.lateness_max_ns = self.compute_max_ns = 0
        self.log: log_sink.LogSink | None = None
        self.log_path: Path | None = None
        self.log_failure: str | None = None  # the log cannot be written any more (the loop goes on)
        self.emulator: EmulatedArmRunner | None = None
        # lock-step: the emulated arm's steps the cycle calls (None: no in-process arm to step)
        self._emu_service = self._emu_advance = None
        # the parts: the protocol's host side on the bus, the measurements, the commands, the phases
        self.supervisor = Supervisor(profile, JointState(self.n))
        link = load_protocol(profile.bus.protocol).host_link(profile)
        self.hardware = BusHardware(profile, link, self.clock, interface, channel, transport=transport,
                                    zero_copy=options.zero_copy_bus)
        self.measurement = Measurement(self, self.supervisor, link)
        self.commander = Commander(self, self.supervisor, self.measurement)
        # a stop's first command acts one period later and shows in the link velocity after the
        # filter settles (three time constants): before that, its measured speed still rises
        self.phases = PhaseMachine(self, 1 + math.ceil(3 / (2 * math.pi * LINK_VELOCITY_CORNER_HZ) / self.dt_s))

    @property
    def state(self) -> SessionState:
        return self.phases.state

    @property
    def exit_code(self) -> int:
        return self.phases.exit_code

    @property
    def reason(self) -> str:
        return self.phases.reason

    # ================================================================== public
    def request_stop(self, why: str) -> None:
        """Ask for a controlled stop (signal handlers call this); exit 0."""
        if self.stop_requested is None:
            self.stop_requested = why

    def run(self) -> SessionResult:
        from mrm_hil.io.signals import install_stop_signals

        restore_signals = install_stop_signals(self.request_stop)
        switch_interval = sys.getswitchinterval()
        if self.clock.is_realtime and self.emulate:
            # The in-process emulator thread must get the GIL within the receive window, not
            # after Python's default 5 ms switch interval.
            sys.setswitchinterval(50e-6)
        phases = self.phases
        try:
            self._setup()
            self._loop()
        except BusError as e:
            phases.fail(SessionState.faulted, 3, str(e))
        except SafetyStop as e:
            phases.fail(SessionState.faulted, 4, str(e))
        except LogError as e:
            phases.fail(SessionState.faulted, 5, str(e))
        except BaseException as e:
            # leaving run() with an exception (a refused profile in set-up, a crash, Ctrl-C outside
            # the handlers): the process ends with its code, and the end record must say that code,
            # not the 0 of a session that never reached its end
            phases.exit_code = e.exit_code if isinstance(e, MrmHilError) else 1
            phases.reason = str(e) if isinstance(e, MrmHilError) else f"{type(e).__name__}: {e}"
            raise
        finally:
            self._teardown()
            restore_signals()
            sys.setswitchinterval(switch_interval)
        return SessionResult(state=phases.state, exit_code=phases.exit_code, reason=phases.reason, cycles=self.cycles,
                             skipped_periods=self.skipped, log_path=self.log_path,
                             dropped_records=self.log.dropped_records if self.log else 0, stats=session_stats(self))

    # =================================================================== setup
    def _setup(self) -> None:
        from mrm_hil.control.registry import injected_name
        from mrm_hil.emulator.integrity import check_plant
        from mrm_hil.host.busload import check_busload

        busload_warning = check_busload(self.profile)  # ConfigError above 100 %: nothing starts
        if self.emulate:
            check_plant(self.profile)  # an emulated arm that cannot be integrated: exit 2, before the log exists
        self.controller = self.injected_controller or make_controller(
            self.controller_name, self.profile, self.options.calibration,
            emulated=self.emulate if self.options.arm_emulated is None else self.options.arm_emulated,
        )
        if self.injected_controller is not None:  # the log names what ran: its name, else injected:<class>
            self.controller_name = injected_name(self.injected_controller)
        self._open_log()
        self.hardware.open()
        if self.emulate:
            hw = self.hardware
            self.emulator = EmulatedArmRunner(self.profile, self.options, self.faults, self.clock, hw.interface,
                                              hw.channel, self._write_truth if self.log else None)
            if not self.clock.is_realtime:
                self._emu_service, self._emu_advance = self.emulator.node.service, self.emulator.node.advance_to
        self.measurement.warm_up()
        if busload_warning:
            self.log_event("warning", "bus", f"{busload_warning} (keep the worst-case load at or below 70 %)")
        for warning in self.hardware.warnings:  # e.g. udp_multicast opened to the LAN
            self.log_event("warning", "bus", warning)
        if self.clock.is_realtime:
            for warning in apply_realtime_options(self.options.realtime):
                self.log_event("warning", "runtime", warning)
        # Session time 0 is the loop's start: the set-up above (writer process, imports, numba's
        # cache) can take hundreds of ms and must not count as overrun periods.
        self.clock.restart()
        if self.clock.is_realtime:
            # the wall time of session time 0, for joining with outside observations (a kill)
            self.log_event("clock", "runtime", f"session clock started at wall time {wall_time_ns()} ns")
            if before := self.hardware.discard_before_start():  # other nodes' periodic frames while it set up
                self.log_event("info", "bus", f"{before} frames from before the session's time 0 not read or logged")
            if self.emulator is not None:
                self.emulator.start_realtime()
                self.clock.yield_gil = True  # the emulator thread answers while the loop waits

    def _open_log(self) -> None:
        factory, path = self.log_sink_factory, self.options.log_path
        if factory is None and path is None:
            return
        if factory is None:
            factory = log_sink.mcap_sink(path, self.clock.is_realtime)
        self.log = factory(log_sink.record_types(self), log_sink.session_metadata(self),
                           log_sink.session_attachments(self.controller))
        # Only a file this session created is its log: a refused path (it exists: LogWriter never
        # overwrites) is another session's, which the result must not point at (the CLI's
        # summary would show that session's figures as this one's).
        self.log_path = Path(path) if self.log_sink_factory is None else None

    def _teardown(self) -> None:
        if self.emulator is not None:
            self.emulator.close()
        self.hardware.close()
        if self.log is None:
            return
        phases = self.phases
        # Every record but the end record first: a failure here still changes the exit code the
        # end record states (close() only adds that record, and a close that fails leaves no end
        # record in the file). A sink may have nothing to drain.
        drain = getattr(self.log, "drain", None)
        try:
            if drain is not None:
                drain()
        except LogError as e:
            if phases.exit_code == 0:
                phases.exit_code, phases.reason = 5, str(e)
        final = {"final_state": phases.state.value, "exit_code": str(phases.exit_code), "reason": phases.reason,
                 "cycles": str(self.cycles), "skipped_periods": str(self.skipped), "stats": json.dumps(session_stats(self))}
        try:
            self.log.close(final)
        except LogError as e:
            if phases.exit_code == 0:
                phases.exit_code, phases.reason = 5, str(e)

    # ==================================================================== loop
    def _loop(self) -> None:
        gc_was_enabled = gc.isenabled()
        if self.clock.is_realtime and self.options.realtime.gc_freeze:
            gc.freeze()
            gc.disable()
        # Lock-step keeps the collector on (a cycle made per period must not pile up) but moves
        # the ~140k objects alive at the start (numba, numpy, protobuf, the profile) out of its
        # reach: every full collection traversed them all, ~5-10 % of a lock-step session
        # (measured: 145-154 vs 144-242 us a cycle, PD, mrm2). unfreeze() gives them back after;
        # a process that froze objects of its own keeps its arrangement (unfreeze would undo it).
        freeze_lockstep = not self.clock.is_realtime and gc.get_freeze_count() == 0
        if freeze_lockstep:
            gc.freeze()
        loop_t0 = perf_ns()
        phases = self.phases
        try:
            phases.enter(SessionState.discovering, "session start")
            limit_k = int((self.duration_s + PHASE_BUDGET_S) / self.dt_s)
            while phases.state not in ENDED_STATES:
                if self.k > limit_k and phases.state is not SessionState.stopping:
                    phases.begin_stop(SessionState.faulted, 4, f"runtime: session still in {phases.state.value} after {self.k} periods")
                self._cycle()
        finally:
            self.loop_wall_s = (perf_ns() - loop_t0) * 1e-9
            if freeze_lockstep:
                gc.unfreeze()
            if gc_was_enabled and not gc.isenabled():
                gc.enable()

    def _cycle(self) -> None:
        # read -> compute -> write (ros2_control's order): the answers to the last command arrived
        # while the loop slept, so the cycle's busy time is its own work, not a bus round trip.
        # The physics is the same as sending at the period's start and waiting for the answers:
        # a sample taken when the command of period k-1 arrived drives the command of period k,
        # which acts until the next one (one period of delay, METHOD.md 9).
        k, phases, hardware, commander = self.k, self.phases, self.hardware, self.commander
        deadline = k * self.period_ns
        wake = self.clock.wait_until(deadline)
        t_start = perf_ns()
        lateness = wake - deadline
        if lateness > 0:
            # a late lock-step host (a stepped clock's stall): the acting command keeps driving
            # the plant until the host really wakes, and the answers carry the state at their
            # stamps (the state at the deadline, stamped at the wake-up, read as no motion over
            # the stall and all of it in the next period: 1.1 rad/s as 0.16, then 5.1)
            self._emulator_step(self._emu_advance, wake)
        # 1. Read: the answers to the last command (real time waits for late ones up to the window).
        self.sample_t_ns = hardware.command_ns  # the modules sampled when that command arrived
        try:
            received = hardware.read(deadline)
        except BusError as e:
            received = []
            phases.fault_in_cycle(e, measured=False)
        # 2. Measure and supervise, step the phase (the running phase runs the controller).
        # Whatever raises here (a codec, the estimator, a controller, a phase's refusal) ends in
        # the safest stop still possible: an exception while measuring leaves nothing to control
        # with (brakes, torque off at once); one in the phase or the controller leaves the
        # measurements for a controlled stop.
        try:
            decision = self.measurement.process(received)
            if decision.verdict is not Verdict.ok:
                phases.react(decision)
        except Exception as e:  # noqa: BLE001 - every failure must end in a stop, never abandon the arm
            phases.fault_in_cycle(e, measured=False)
        if phases.state not in ENDED_STATES:
            try:
                phases.step()
            except Exception as e:  # noqa: BLE001 - as above
                phases.fault_in_cycle(e, measured=True)
        # 3. Write: the command (it doubles as SYNC: the modules sample when it arrives), then
        # the requests and the heartbeat; nothing when nothing can be sent any more.
        sent = not (phases.state is SessionState.faulted and phases.abandoned)
        if sent:
            try:
                hardware.write(deadline, commander.u_next, commander.enable_next, commander.sent)
            except BusError as e:
                phases.abandon(3, f"{e}")
                sent = False
        if sent:
            self._emulator_step(self._emu_service, max(deadline, wake))  # lock-step: the modules answer now
        # 4. Log this cycle.
        self.cycles += 1
        compute_ns = perf_ns() - t_start
        self._write_cycle(k, deadline, lateness, compute_ns, received)
        if not sent:
            self.k = k + 1
            return
        # 5. Next period; a missed deadline is skipped and counted (ros2_control's policy); in
        # lock-step the plant advances to it with the command sent.
        next_k = k + 1
        self.prev_k = k
        if phases.state in ENDED_STATES:
            self.k = next_k
            return
        if self.period_plan is not None:
            next_k = next(self.period_plan, next_k)
        else:
            now = self.clock.now_ns()
            if now > next_k * self.period_ns:
                next_k = now // self.period_ns + 1
        self._emulator_step(self._emu_advance, next_k * self.period_ns)
        skipped = next_k - (k + 1)
        self.skipped += skipped
        timing = self.supervisor.cycle_timing(skipped)
        if timing.verdict is not Verdict.ok:
            phases.react(timing)
        self.k = next_k
        self.lateness_max_ns = max(self.lateness_max_ns, lateness)
        self.compute_max_ns = max(self.compute_max_ns, compute_ns)
        if self.status_sink is not None and self.cycles % self.status_every == 0:
            self.status_sink(live_status(self, lateness, compute_ns))
            self.lateness_max_ns = self.compute_max_ns = 0

    def _emulator_step(self, step, t_ns: int) -> None:
        """Lock-step: service or advance the in-process emulated arm (step: its node's method);
        its failure is the hardware's (brakes and torque off at once), and it is not stepped again."""
        if step is None or self.emulator.failure is not None:
            return
        try:
            step(t_ns)
        except Exception as e:  # noqa: BLE001 - the emulated hardware failed: stop what can be stopped
            self.phases.emulator_failed(self.emulator.fail(e))

    # ===================================================================== log
    def log_event(self, kind: str, source: str, message: str, state: SessionState | None = None) -> None:
        if self.log is not None and self.log_failure is None:
            t = self.k * self.period_ns
            try:
                self.log.write(topics.TOPIC_EVENTS, t, (t, kind, source, message, (state or self.phases.state).value))
            except LogError as e:
                self.phases.on_log_failure(e)

    def _write_truth(self, t_ns: int, values: tuple) -> None:
        if self.log_failure is None:
            try:
                self.log.write(topics.TOPIC_TRUTH, t_ns, values)
            except LogError as e:
                self.phases.on_log_failure(e)

    def _write_cycle(self, k: int, deadline: int, lateness: int, compute_ns: int, received: list[RawFrame]) -> None:
        if self.log is None or self.log_failure is not None:
            return
        try:
            log_sink.write_cycle(self.log, self, k, deadline, lateness, compute_ns, received)
        except LogError as e:
            self.phases.on_log_failure(e)
