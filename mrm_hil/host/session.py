"""The scheduler: the one place that combines clock, transport, protocol, core and log.

One Session runs one fixed-rate loop. Every period k it sends the torque command (which doubles
as SYNC), collects the modules' answers, supervises them, runs the phase logic (discover, home,
enable, run, stop) and the controller, and hands the cycle's record to the log writer. Lock-step
and real time run the same code; only the clock differs, and in lock-step the in-process emulator
is serviced and advanced exactly one period per cycle.
"""

from __future__ import annotations

import gc
import json
import math
import sys
import threading
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

from mrm_hil import __version__
from mrm_hil.io.clock import RealTimeClock, SteppedClock, perf_ns, wall_time_ns
from mrm_hil.config import Profile
from mrm_hil.control.factory import HoldController, make_controller, nominal_drive, nominal_geometry
from mrm_hil.host import feedback_cycle
from mrm_hil.model import compliance, kinematics
from mrm_hil.control.controllers import ControlInput
from mrm_hil.control.filters import DifferentiatorVector
from mrm_hil.host.joint_state import NO_INT, JointState
from mrm_hil.host.measurement import EncoderSpec, JointTracker, home_count
from mrm_hil.host.supervisor import OK, Decision, StopBounds, Supervisor, Verdict
from mrm_hil.protocol import host as events
from mrm_hil.protocol.registry import load_protocol
from mrm_hil.protocol.types import RUN_FLAGS, RUN_FLAGS_MASK, DriveFlag, DriveState, Request, RequestResult
from mrm_hil.fault_specs import FaultSpec, check_faults
from mrm_hil.errors import BusError, LogError, ModuleMissingError, MrmHilError, ProtocolError, SafetyStop
from mrm_hil.log import topics
from mrm_hil.log.writer import DEFAULT_BATCH_INTERVAL_NS, LogWriter
from mrm_hil.io.realtime import RealtimeOptions, apply_realtime_options
from mrm_hil.io.transport import RawFrame, Transport, parse_bus_spec


class SessionState(str, Enum):
    init = "init"
    discovering = "discovering"
    homing = "homing"
    enabling = "enabling"
    running = "running"
    holding = "holding"
    stopping = "stopping"
    stopped = "stopped"
    faulted = "faulted"


@dataclass(frozen=True)
class SessionOptions:
    controller: str | None = None  # None: the profile's default
    duration_s: float | None = None  # None: the profile's default
    lockstep: bool = False
    bus: str | None = None  # INTERFACE[:CHANNEL], None: the profile's bus
    emulate: bool | None = None  # None: emulate exactly when the bus is virtual
    faults: tuple[FaultSpec, ...] = ()
    log_path: Path | None = None
    seed: int = 0
    human: bool | None = None  # None: the profile says
    live_status: bool = False
    realtime: RealtimeOptions = RealtimeOptions()
    calibration: object | None = None  # a TorqueDatabase; None: loaded by make_controller if needed
    zero_copy_bus: bool = True  # in-process virtual bus without python-can's per-frame deepcopy
    arm_emulated: bool | None = None  # None: the arm is emulated when this session emulates it (replay sets the logged value)


def session_emulates(profile: Profile, options: SessionOptions) -> bool:
    """Whether a session starts the in-process emulator: as asked, else exactly on a virtual bus."""
    if options.emulate is not None:
        return options.emulate
    interface = parse_bus_spec(options.bus)[0] if options.bus else profile.bus.interface
    return interface == "virtual"


@dataclass
class SessionResult:
    state: SessionState
    exit_code: int
    reason: str
    cycles: int
    skipped_periods: int
    log_path: Path | None
    dropped_records: int = 0
    stats: dict = field(default_factory=dict)


# Periods the phases wait, at most, for what they asked (the profile's rate converts them)
BRAKE_SETTLE_S = 0.05
STOP_TORQUE_RAMP_S = 0.02
STOP_TAIL_CYCLES = 3
LINK_VELOCITY_CORNER_HZ = 50.0  # the link-side velocity filter (q_d)
MOTOR_VELOCITY_CORNER_HZ = 200.0  # the motor-side velocity filter (theta_m_d / gamma)
PHASE_BUDGET_S = 5.0  # set-up and stop may take this long beyond the run's duration, no more
STOP_REST_SPEED_RAD_S = 0.01  # link-referred motor speed below which the arm counts as at rest
LOCKSTEP_LOG_BATCH_NS = 50_000_000  # log time a batch of records spans in lock-step (see _open_log)


class Session:
    def __init__(
        self,
        profile: Profile,
        options: SessionOptions = SessionOptions(),
        *,
        clock=None,
        core_hook=None,
        transport=None,
        period_plan=None,
        status_sink=None,
        status_every: int = 100,
        controller=None,
    ):
        """clock: a Clock (default from options.lockstep). core_hook(k, output) -> output: a test
        double of the core (e.g. NaN injection). transport: an object with Transport's send /
        receive / drain / close used instead of opening the bus (replay, bus-fault doubles); the
        emulator still starts when options say so (pass emulate=False for replay). period_plan: iterator of the period indices to execute
        (replay of a real-time log with skipped periods). status_sink(dict): called every
        `status_every` cycles with the live status (rate, lateness, overruns, force, state)."""
        self.profile = profile
        self.options = options
        self.n = profile.n_joints
        self.period_ns = profile.period_ns
        self.dt_s = self.period_ns * 1e-9
        self.controller_name = options.controller or profile.control.controller
        self.duration_s = options.duration_s if options.duration_s is not None else profile.control.duration_s
        # before anything starts: an infinite run has no cycle limit, numpy takes no negative seed
        from mrm_hil.config import check_duration, check_seed

        check_duration(self.duration_s, "--duration")
        check_seed(options.seed, "--seed")
        if options.bus:
            interface, channel = parse_bus_spec(options.bus)
            self.interface, self.channel = interface, channel or profile.bus.channel
        else:
            self.interface, self.channel = profile.bus.interface, profile.bus.channel
        self._log_channel = f"{self.interface}:{self.channel}"  # /can's channel field
        self.emulate = session_emulates(profile, options)
        from mrm_hil.fault_specs import parse_fault

        self.faults = tuple(parse_fault(text) for text in profile.emulator.faults) + tuple(options.faults)
        check_faults(self.faults, self.n)
        if self.faults and not self.emulate:
            raise MrmHilError("--fault needs the in-process emulator (or give the faults to `mrm-hil emulate`)")
        self.clock = clock or (SteppedClock() if options.lockstep else RealTimeClock(int(profile.control.spin_window_s * 1e9)))
        self._core_hook = core_hook  # test double: may replace controller output (NaN injection)
        self._injected_transport = transport
        self._period_plan = iter(period_plan) if period_plan is not None else None
        self._status_sink = status_sink
        self._status_every = max(1, int(status_every))
        self._ack_timeout_s = profile.safety.ack_timeout_s
        self._injected_controller = controller  # calibration sweeps and tests bring their own
        self.state = SessionState.init
        self.reason = ""
        self.exit_code = 0
        self._stop_requested: str | None = None
        # The measurement state of every joint (trackers, supervisor counters, velocity filters,
        # the last accepted sample): one store, shared by the compiled steady-state step and
        # the Python path (host/joint_state.py).
        self.joint_state = js = JointState(self.n)
        self.supervisor = Supervisor(profile, js)
        # the protocol's host side: the session hands it commands and requests, it hands back
        # frames to send and events of the frames that arrived (mrm_hil/protocol/host.py)
        self.link = load_protocol(profile.bus.protocol).host_link(profile)
        self.specs = [
            EncoderSpec(j.motor_encoder_counts_per_rev, j.link_encoder_bits, j.link_encoder_zero_count, j.gear_ratio)
            for j in profile.joints
        ]
        self.trackers = [JointTracker(s, js, i, self.link.motor_count_bits) for i, s in enumerate(self.specs)]
        self.gammas = [j.gear_ratio for j in profile.joints]
        self.limits_nm = [j.torque_limit_nm for j in profile.joints]
        self.geometry = nominal_geometry(profile)
        self.sensor_node = profile.emulator.force_sensor.node_id if profile.emulator.force_sensor.present else None
        # Host state of the measurements
        # q and theta_m: copies of the JointState's rows, refreshed each cycle (what the
        # controller, the log and the phases read); the rows below are the store itself.
        js.q_rad[:] = profile.arm.start_pose_rad
        self.q = js.q_rad.tolist()
        self.theta_m = js.theta_m_rad.tolist()
        self.feedback_seen = js.feedback_seen
        self.status_flags = js.status_flags
        self.fault_codes = [0] * self.n
        self.f_sensor: tuple[float, float] | None = None
        self.q_vel = DifferentiatorVector(self.n, LINK_VELOCITY_CORNER_HZ, self.dt_s, rows=(js.q_vel_x_prev, js.q_vel_v))
        self.m_vel = DifferentiatorVector(self.n, MOTOR_VELOCITY_CORNER_HZ, self.dt_s, rows=(js.m_vel_x_prev, js.m_vel_v))
        # a stop's first command acts one period later and shows in the link velocity after the
        # filter settles (three time constants): before that, its measured speed still rises
        self._stop_reaction_cycles = 1 + math.ceil(3 / (2 * math.pi * LINK_VELOCITY_CORNER_HZ) / self.dt_s)
        self.qd = (0.0,) * self.n
        self.md = (0.0,) * self.n
        self._md_prev, self._md_prev_k, self._md_k = self.md, 0, 0  # the motor velocity one refresh ago, and when
        self.torsion_rad = tuple([t / g - q for t, g, q in zip(self.theta_m, self.gammas, self.q)])
        self.u_next = [0.0] * self.n
        self.enable_next = [False] * self.n
        self.u_sent = [0.0] * self.n
        # Phase bookkeeping
        self._phase_k0 = 0
        self._acks: dict[tuple[int, int], events.Answered] = {}  # (joint, ticket) -> the drive's answer
        self.feedback_ok = [False] * self.n
        self._fresh_home = js.fresh_home
        self._last_ok_k = js.last_ok_k
        self._t_cmd_ns = 0
        self._sample_t_ns = 0
        # glob[G_FRESH_T]: arrival of the last set of new samples of every joint (NO_INT: none);
        # glob[G_BLACKOUT]: the time since the set before it (a period: nothing lost), 0 if none now
        self._glob = np.array([NO_INT, 0], np.int64)
        # what the protocol's compiled decoder writes: every joint's sample, the sensor's force
        self._samples = np.zeros((self.n, len(events.SAMPLE_COLUMNS)), np.int64)
        self._force = np.zeros(2)
        self._feedback_constants = feedback_cycle.FeedbackConstants(profile, self.q_vel, self.m_vel, self.supervisor,
                                                                    self.dt_s, self.link.motor_count_bits)
        self.compiled_feedback = True  # False: every cycle on the Python path (tests compare the two)
        self._resync_ns = int(profile.control.resync_gap_s * 1e9) if profile.control.resync_gap_s > 0 else None
        self._resync_max_gap = max(1, round(profile.control.resync_gap_s / self.dt_s))
        self.error_frames = 0
        self._prev_k = -1  # the period index of the cycle executed before this one
        self._bus_fault_reason: str | None = None
        self._last_control_k: int | None = None
        self._last_control_sample_ns: int | None = None  # the newest joint sample the controller last stepped on
        self._control_sample_ns = NO_INT
        self.command_held_cycles = 0  # running cycles without a new sample of any joint (the command is held)
        self._lateness_max_ns = 0
        self._compute_max_ns = 0
        self.f_sensor_fresh = False
        self._last_output = None
        self._awaiting: dict[int, tuple[int, int]] = {}  # joint -> (request, ticket)
        self._phase_step = 0
        self._run_k0: int | None = None
        self._hold: HoldController | None = None
        self._stop_k0 = 0
        self._stop_target_state = SessionState.stopped
        self._stop_bounds: StopBounds | None = None  # what a controlled stop must stay inside
        self._stop_cause: tuple = ()  # the Decision.cause that began the stop
        self._category0 = False  # brakes engaged and torque off at once (no hold, no ramp)
        self._brake_release_sent = False  # from then on the arm may be free: a stop needs the hold law
        self._log_failure: str | None = None  # the log cannot be written any more (the loop goes on)
        self._emu_failure: str | None = None  # the lock-step emulator raised: it is not serviced any more
        self._abandoned = False  # nothing can be sent any more: the modules' own timeout is the last line
        self.controller = None
        self.cycles = 0
        self.skipped = 0
        self.k = 0
        self._log: LogWriter | None = None
        self.log_path: Path | None = None
        self._emu = None
        self._emu_thread: threading.Thread | None = None
        self._emu_stop = threading.Event()
        self._transport: Transport | None = None
        self._frames_tx: list[RawFrame] = []
        self._last_lateness_ns = 0
        self.max_force_n = 0.0

    # ================================================================== public
    def request_stop(self, why: str) -> None:
        """Ask for a controlled stop (signal handlers call this); exit 0."""
        if self._stop_requested is None:
            self._stop_requested = why

    def run(self) -> SessionResult:
        restore_signals = self._install_signal_handlers()
        switch_interval = sys.getswitchinterval()
        if self.clock.is_realtime and self.emulate:
            # The in-process emulator thread must get the GIL within the receive window, not
            # after Python's default 5 ms switch interval.
            sys.setswitchinterval(50e-6)
        try:
            self._setup()
            self._loop()
        except BusError as e:
            self._fail(SessionState.faulted, 3, str(e))
        except SafetyStop as e:
            self._fail(SessionState.faulted, 4, str(e))
        except LogError as e:
            self._fail(SessionState.faulted, 5, str(e))
        except BaseException as e:
            # leaving run() with an exception (a refused profile in set-up, a crash, Ctrl-C outside
            # the handlers): the process ends with its code, and the end record must say that code,
            # not the 0 of a session that never reached its end
            self.exit_code = e.exit_code if isinstance(e, MrmHilError) else 1
            self.reason = str(e) if isinstance(e, MrmHilError) else f"{type(e).__name__}: {e}"
            raise
        finally:
            self._teardown()
            restore_signals()
            sys.setswitchinterval(switch_interval)
        return SessionResult(
            state=self.state,
            exit_code=self.exit_code,
            reason=self.reason,
            cycles=self.cycles,
            skipped_periods=self.skipped,
            log_path=self.log_path,
            dropped_records=self._log.dropped_records if self._log else 0,
            stats=self._stats(),
        )

    # =================================================================== setup
    def _install_signal_handlers(self):
        from mrm_hil.io.signals import install_stop_signals

        return install_stop_signals(self.request_stop)

    def _setup(self) -> None:
        from mrm_hil.host.busload import check_busload
        from mrm_hil.emulator.arm import EmulatedArm
        from mrm_hil.emulator.integrity import check_plant
        from mrm_hil.emulator.node import EmulatorNode

        busload_warning = check_busload(self.profile)  # ConfigError above 100 %: nothing starts
        if self.emulate:
            check_plant(self.profile)  # an emulated arm that cannot be integrated: exit 2, before the log exists

        self.controller = self._injected_controller or make_controller(
            self.controller_name, self.profile, self.options.calibration,
            emulated=self.emulate if self.options.arm_emulated is None else self.options.arm_emulated,
        )
        if self._injected_controller is not None:  # the log names what ran: its name, else injected:<class>
            from mrm_hil.control.registry import injected_name

            self.controller_name = injected_name(self._injected_controller)
        receive_ids = self.link.receive_ids
        self._open_log()
        if self._injected_transport is not None:
            self._transport = self._injected_transport
        else:
            self._transport = Transport(
                self.interface, self.channel, self.profile.bus.bitrate_bps, self.clock.now_ns, receive_ids=receive_ids,
                zero_copy=self.options.zero_copy_bus, busy_poll=self.profile.bus.busy_poll and self.interface != "virtual",
            )
        if self.emulate:
            arm = EmulatedArm(self.profile, self.options.seed, self.faults, human=self.options.human)
            emu_transport = Transport(
                self.interface, self.channel, self.profile.bus.bitrate_bps, self.clock.now_ns,
                zero_copy=self.options.zero_copy_bus,
            )
            sink = self._write_truth if self._log else None
            self._emu = EmulatorNode(arm, emu_transport, sink)
        # loads the compiled steps now, not in a real-time loop (no frames, no homed joint: nothing changes)
        self._steady_step([])
        self._steady_measurement()
        if busload_warning:
            self._event("warning", "bus", f"{busload_warning} (keep the worst-case load at or below 70 %)")
        for warning in getattr(self._transport, "warnings", ()):  # e.g. udp_multicast opened to the LAN
            self._event("warning", "bus", warning)
        if self.clock.is_realtime:
            for warning in apply_realtime_options(self.options.realtime):
                self._event("warning", "runtime", warning)
        # Session time 0 is the loop's start: the set-up above (writer process, imports, numba's
        # cache) can take hundreds of ms and must not count as overrun periods.
        self.clock.restart()
        if self.clock.is_realtime:
            # the wall time of session time 0, for joining with outside observations (a kill)
            self._event("clock", "runtime", f"session clock started at wall time {wall_time_ns()} ns")
        if self._emu is not None and self.clock.is_realtime:
            self._emu_thread = threading.Thread(
                target=self._emu.run, args=(self.clock.now_ns, self._emu_stop), name="emulator", daemon=True
            )
            self._emu_thread.start()
            self.clock.yield_gil = True  # the emulator thread answers while the loop waits

    def _open_log(self) -> None:
        path = self.options.log_path
        if path is None:
            return
        terms = self.controller.log_fields()
        record_types = topics.session_record_types(
            self.n, terms, truth=self.emulate, cartesian_dim=3 if self.n == 3 else 2
        )
        metadata = {
            "profile": self.profile.canonical_json(),
            "profile_name": self.profile.name,
            "profile_hash": self.profile.hash,
            "plant_hash": self.profile.plant_hash,
            "software_version": __version__,
            "controller": self.controller_name,
            "seed": str(self.options.seed),
            "lockstep": str(bool(self.options.lockstep)).lower(),
            "bus": f"{self.interface}:{self.channel}",
            "emulated": str(bool(self.emulate)).lower(),
            "faults": json.dumps([f.text for f in self.faults]),
            "duration_s": repr(self.duration_s),
            "period_ns": str(self.period_ns),
            # Wall-clock time the log was opened (metadata only; 0 in lock-step, which must not
            # depend on the wall clock). Session time 0 is later: see the /events "clock" record.
            "start_wall_ns": "0" if self.options.lockstep else str(wall_time_ns()),
        }
        if self.emulate:
            from dataclasses import asdict

            from mrm_hil.emulator.build import true_drives

            metadata["emulator_true_drives"] = json.dumps([asdict(d) for d in true_drives(self.profile)])
        attachments = {}
        table = getattr(self.controller, "calibration_bytes", None)
        if table:
            attachments["calibration.npz"] = table
        # Lock-step must lose nothing and stay reproducible, so it waits for the writer when the
        # channel is full; real time never blocks the loop: a full channel drops and counts.
        on_full = "drop" if self.clock.is_realtime else "block"
        # Lock-step does not wait for the writer process to start (~0.1 s, a third of a 3 s
        # session's wall time): its records queue in the pipe meanwhile. Real time waits, so that
        # the start's CPU burst is over before the loop's first deadline.
        # Lock-step hands batches of 50 ms of log time to the writer instead of 10 ms: each pipe
        # write (waking the writer process) cost 30-50 us, 3-5 us a cycle; a crash of a lock-step
        # run is not a real arm's, and 50 ms of its log time is ~10 ms of wall time.
        batch_ns = DEFAULT_BATCH_INTERVAL_NS if self.clock.is_realtime else LOCKSTEP_LOG_BATCH_NS
        self._log = LogWriter(Path(path), record_types, metadata, attachments, on_full=on_full,
                              wait_ready=self.clock.is_realtime, batch_interval_ns=batch_ns)
        # Only a file this session created is its log: a refused path (it exists: LogWriter never
        # overwrites) is another session's, which the result must not point at (the CLI's
        # summary would show that session's figures as this one's).
        self.log_path = Path(path)

    def _teardown(self) -> None:
        self._emu_stop.set()
        if self._emu_thread is not None:
            self._emu_thread.join(timeout=2.0)
        if self._emu is not None:
            self._emu.transport.close()
        if self._transport is not None:
            self._transport.close()
        if self._log is not None:
            # Every record but the end record first: a failure here still changes the exit code
            # the end record states (close() only adds that record, and a close that fails leaves
            # no end record in the file). Replay's comparing sink has nothing to drain.
            drain = getattr(self._log, "drain", None)
            try:
                if drain is not None:
                    drain()
            except LogError as e:
                if self.exit_code == 0:
                    self.exit_code, self.reason = 5, str(e)
            final = {
                "final_state": self.state.value,
                "exit_code": str(self.exit_code),
                "reason": self.reason,
                "cycles": str(self.cycles),
                "skipped_periods": str(self.skipped),
                "stats": json.dumps(self._stats()),
            }
            try:
                self._log.close(final)
            except LogError as e:
                if self.exit_code == 0:
                    self.exit_code, self.reason = 5, str(e)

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
        try:
            self._enter(SessionState.discovering, "session start")
            limit_k = int((self.duration_s + PHASE_BUDGET_S) / self.dt_s)
            while self.state not in (SessionState.stopped, SessionState.faulted):
                if self.k > limit_k and self.state is not SessionState.stopping:
                    self._begin_stop(SessionState.faulted, 4, f"runtime: session still in {self.state.value} after {self.k} periods")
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
        k = self.k
        deadline = k * self.period_ns
        wake = self.clock.wait_until(deadline)
        t_start = perf_ns()
        lateness = wake - deadline
        if lateness > 0 and self._emu is not None and not self.clock.is_realtime and self._emu_failure is None:
            # a late lock-step host (a stepped clock's stall): the acting command keeps driving
            # the plant until the host really wakes, and the answers carry the state at their
            # stamps (the state at the deadline, stamped at the wake-up, read as no motion over
            # the stall and all of it in the next period: 1.1 rad/s as 0.16, then 5.1)
            try:
                self._emu.advance_to(wake)
            except Exception as e:  # noqa: BLE001 - the emulated hardware failed
                self._emulator_failed(e)
        self._frames_tx = []
        # 1. Read: the answers to the last command (real time waits for late ones up to the window).
        self._sample_t_ns = self._t_cmd_ns  # the modules sampled when that command arrived
        try:
            received = self._receive(deadline)
        except BusError as e:
            received = []
            self._fault_in_cycle(e, measured=False)
        # 2. Measurements, supervision, phase logic, controller. Whatever raises here (a codec, the
        # estimator, a controller, a phase's refusal) ends in the safest stop still possible: an
        # exception while measuring leaves nothing to control with (brakes, torque off at once);
        # one in the phase logic or the controller leaves the measurements for a controlled stop.
        try:
            decision = self._process(received)
            if decision.verdict is not Verdict.ok:
                self._react(decision)
        except Exception as e:  # noqa: BLE001 - every failure must end in a stop, never abandon the arm
            self._fault_in_cycle(e, measured=False)
        if self.state not in (SessionState.stopped, SessionState.faulted):
            try:
                self._phase_logic()
            except Exception as e:  # noqa: BLE001 - as above
                self._fault_in_cycle(e, measured=True)
        if self.state is SessionState.faulted and self._abandoned:
            # nothing can be sent: the cycle that ends the session is logged, and that is all
            self.cycles += 1
            self._write_cycle(k, deadline, lateness, perf_ns() - t_start, received)
            self.k = k + 1
            return
        # 3. Write: the command (it doubles as SYNC: the modules sample when it arrives), then
        # the control requests and the heartbeat.
        try:
            self._write_commands(k, deadline)
        except BusError as e:
            self._abandon(3, f"{e}")
            self.cycles += 1
            self._write_cycle(k, deadline, lateness, perf_ns() - t_start, received)
            self.k = k + 1
            return
        # lock-step: the modules answer now (sampled at t_k), read at the next cycle's start
        if self._emu is not None and not self.clock.is_realtime and self._emu_failure is None:
            try:
                self._emu.service(max(deadline, wake))
            except Exception as e:  # noqa: BLE001 - the emulated hardware failed: stop what can be stopped
                self._emulator_failed(e)
        # 4. Log this cycle; lock-step advances the plant one period with the command sent.
        self.cycles += 1
        compute_ns = perf_ns() - t_start
        self._write_cycle(k, deadline, lateness, compute_ns, received)
        # 5. Next period; a missed deadline is skipped and counted (ros2_control's policy).
        next_k = k + 1
        self._prev_k = k
        if self.state in (SessionState.stopped, SessionState.faulted):
            self.k = next_k
            return
        if self._period_plan is not None:
            next_k = next(self._period_plan, next_k)
        else:
            now = self.clock.now_ns()
            if now > next_k * self.period_ns:
                next_k = now // self.period_ns + 1
        if self._emu is not None and not self.clock.is_realtime and self._emu_failure is None:
            try:
                self._emu.advance_to(next_k * self.period_ns)
            except Exception as e:  # noqa: BLE001 - as above
                self._emulator_failed(e)
        skipped = next_k - (k + 1)
        self.skipped += skipped
        timing = self.supervisor.cycle_timing(skipped)
        if timing.verdict is not Verdict.ok:
            self._react(timing)
        self.k = next_k
        self._lateness_max_ns = max(self._lateness_max_ns, lateness)
        self._compute_max_ns = max(self._compute_max_ns, compute_ns)
        if self._status_sink is not None and self.cycles % self._status_every == 0:
            self._status_sink(self._live_status(lateness, compute_ns))
            self._lateness_max_ns = self._compute_max_ns = 0

    def _write_commands(self, k: int, deadline: int) -> None:
        """The command (it doubles as SYNC: the modules sample when it arrives), then the control
        requests and the heartbeat."""
        link = self.link
        for frame in link.command_frames(self.u_next, self.enable_next):
            self._send(frame)
        self._t_cmd_ns = self._frames_tx[0].timestamp_ns  # no answer to it can have arrived earlier
        self.joint_state.u_acting_nm[:] = self.u_sent  # what drove the plant up to the sample the answers will carry
        self.u_sent = list(self.u_next)
        for frame in link.request_frames():
            self._send(frame)
        for frame in link.heartbeat_frames(deadline):
            self._send(frame)

    def _live_status(self, lateness_ns: int, compute_ns: int) -> dict:
        return {
            "period_index": self.k,
            "cycles": self.cycles,
            "state": self.state.value,
            "rate_hz": self.profile.control.rate_hz,
            "wake_lateness_us": lateness_ns / 1e3,
            "compute_us": compute_ns / 1e3,
            "wake_lateness_max_us": self._lateness_max_ns / 1e3,
            "compute_max_us": self._compute_max_ns / 1e3,
            "overruns": self.skipped,
            "force_n": getattr(self._last_output, "interaction_force_n", None) if self._last_output is not None else None,
            "feedback_lost": [j.lost_total for j in self.supervisor.counters.joints],
        }

    def _send(self, frame: events.OutFrame) -> None:
        raw = self._transport.send(*frame)
        self._frames_tx.append(raw)

    def _receive(self, deadline_ns: int) -> list[RawFrame]:
        if not self.clock.is_realtime:
            return self._transport.drain()
        # Everything waiting, and while the last command's answers are not all in, until
        # receive_window_s after it went out (normally over: they arrived while the loop slept).
        frames = self._transport.drain()
        expected = self.link.answers_per_cycle
        # only the last command's answers count: an older one (late, or its counter aliasing after
        # a stall) must not end the wait
        current, t_cmd = self.link.is_current_answer, self._t_cmd_ns
        answers = sum(1 for f in frames if current(f.arbitration_id, f.data, f.timestamp_ns, t_cmd))
        window_end = self._t_cmd_ns + int(self.profile.bus.receive_window_s * 1e9)
        while answers < expected:
            remaining = (window_end - self.clock.now_ns()) * 1e-9
            if remaining <= 0:
                break
            frame = self._transport.receive(remaining)
            if frame is None:
                break
            frames.append(frame)
            if current(frame.arbitration_id, frame.data, frame.timestamp_ns, t_cmd):
                answers += 1
        if answers >= expected:
            frames.extend(self._transport.drain())
        return frames

    # ============================================================ measurements
    def _process(self, frames: list[RawFrame]) -> Decision:
        if self.compiled_feedback and self.state in (SessionState.running, SessionState.holding) and self._steady_step(frames):
            return OK
        return self._process_python(frames)

    def _steady_step(self, frames: list[RawFrame]) -> bool:
        """The compiled steps on an ordinary cycle: the protocol's decoder, then the host's
        measurement (host/feedback_cycle.py); False, with nothing changed, for any other (the
        Python path then handles it)."""
        fresh = self.link.steady_decode(frames, self._t_cmd_ns, self._samples, self._force)
        if fresh < 0 or self._steady_measurement() != feedback_cycle.DONE:
            return False
        self.feedback_ok = [True] * self.n
        self.f_sensor_fresh = fresh == 1
        if fresh == 1:
            fx, fy = self._force.tolist()
            self.f_sensor = (fx, fy)
        self._refresh_measurements()
        return True

    def _steady_measurement(self) -> int:
        c = self._feedback_constants
        js = self.joint_state
        return feedback_cycle.steady_measurement(self._samples, self.k, self._prev_k, self.period_ns, js.ints, js.floats,
                                                 self._glob, c.ints, c.floats, c.scalars)

    def _motor_accel(self) -> list[float]:
        """Link-referred motor acceleration over the last refresh (rad/s^2): for the motor-side
        balance that judges an encoder before a force verdict (not on the hot path)."""
        dt = max(1, self._md_k - self._md_prev_k) * self.dt_s
        return [(a - b) / dt for a, b in zip(self.md, self._md_prev)]

    def _refresh_measurements(self) -> None:
        # fresh objects every cycle, never changed after: the controller input and the log
        # take them as they are
        self._md_prev, self._md_prev_k, self._md_k = self.md, self._md_k, self.k
        js = self.joint_state
        self.q = q = js.q_rad.tolist()
        self.theta_m = theta_m = js.theta_m_rad.tolist()
        self.qd = self.q_vel.value
        self.md = self.m_vel.value
        self.torsion_rad = tuple([t / g - qi for t, g, qi in zip(theta_m, self.gammas, q)])

    @property
    def _blackout_ns(self) -> int:
        return int(self._glob[feedback_cycle.G_BLACKOUT])

    def _process_python(self, frames: list[RawFrame]) -> Decision:
        worst: Decision = OK
        got = [False] * self.n  # a sample of the joint accepted this cycle
        corrupt = [False] * self.n  # the joint's measurement frame was unreadable
        self.f_sensor_fresh = False
        worst = self._absorb(frames, got, corrupt, worst)
        for i in range(self.n):
            if self.status_flags[i] & _FAULT_FLAG and self._module_must_be_healthy():
                code = self.fault_codes[i]
                name = self.link.fault_name(code)
                worst = _worse(worst, self.supervisor.module_fault(i, code, name))
        if self._run_flags_required():
            # running or holding: every module enabled, homed, its brake released, no fault or
            # timeout; a module that leaves that state without being asked is stopped for
            for i in range(self.n):
                if got[i] and not self.status_flags[i] & _FAULT_FLAG:
                    worst = _worse(worst, self.supervisor.module_state(
                        i, int(self.status_flags[i]), RUN_FLAGS, RUN_FLAGS_MASK, self.state.value))
        for i in range(self.n):
            if got[i]:
                self.supervisor.feedback_ok(i)
            elif corrupt[i]:
                pass  # rejected for its checksum and counted there; the last value is held
            elif self.feedback_seen[i]:
                worst = _worse(worst, self.supervisor.feedback_missing(i))
        self.feedback_ok = got
        # A new sample of every joint ends a blackout: the time between such samples on the arm
        # (arrival stamps; after a host stall the first answers read are old, the next ones new).
        sample_t = self.joint_state.sample_t_ns.tolist()
        glob = self._glob
        if all(self._last_ok_k[i] == self.k and sample_t[i] != NO_INT for i in range(self.n)):
            t = min(sample_t)
            fresh_t = int(glob[feedback_cycle.G_FRESH_T])
            glob[feedback_cycle.G_BLACKOUT] = t - fresh_t if fresh_t != NO_INT else 0
            glob[feedback_cycle.G_FRESH_T] = t
        else:
            glob[feedback_cycle.G_BLACKOUT] = 0
        self._update_velocities()
        self._refresh_measurements()
        if self.state in (SessionState.running, SessionState.holding):
            worst = _worse(worst, self.supervisor.limits(self.q, self.qd))
        elif self.state is SessionState.stopping and self._stop_bounds is not None:
            # the stop is supervised too: it must not move the arm faster or further than it was
            bounds = self._stop_bounds.update(self.k - self._phase_k0, self.q, self.qd)
            worst = _worse(worst, self.supervisor.limits(self.q, self.qd, *bounds))
        return worst

    def _absorb(self, frames: list[RawFrame], got: list[bool], corrupt: list[bool], worst: Decision) -> Decision:
        """The protocol's events of the cycle's frames, supervised in their order (the first of two
        equally severe verdicts names the stop); got, corrupt: per joint, updated."""
        supervisor = self.supervisor
        for ev in self.link.absorb(frames, self._t_cmd_ns):
            kind = type(ev)
            if kind is events.Sample:
                i = ev.joint
                got[i] = True
                worst = _worse(worst, self._accept_feedback(i, ev, ev.arrival_ns))
                if self._last_ok_k[i] == self.k:
                    self.joint_state.sample_t_ns[i] = ev.arrival_ns  # its arrival: the time of the sample
            elif kind is events.Rejected:
                supervisor.frame_rejected(ev.joint)  # stale, reordered or duplicated
            elif kind is events.Corrupt:
                corrupt[ev.joint] = corrupt[ev.joint] or ev.measurement
                worst = _worse(worst, supervisor.crc_error(ev.joint))
            elif kind is events.Foreign:
                worst = _worse(worst, supervisor.foreign_frame(ev.text))
            elif kind is events.Force:
                self.f_sensor = (ev.fx_n, ev.fy_n)
                self.f_sensor_fresh = True
            elif kind is events.Answered:
                self._acks[(ev.joint, ev.ticket)] = ev
            elif kind is events.BusErrorFrame:
                worst = _worse(worst, self._error_frame(ev.frame))
            elif kind is events.ModuleStatus:
                i = ev.joint
                self.fault_codes[i] = ev.fault_code
                if ev.state == DriveState.FAULT and self._module_must_be_healthy():
                    self.status_flags[i] |= _FAULT_FLAG
                elif self._run_flags_required() and ev.state != DriveState.ENABLED:
                    worst = _worse(worst, supervisor.module_state(
                        i, ev.flags, RUN_FLAGS, RUN_FLAGS_MASK, f"{self.state.value} (the drive reports {ev.state.name})"))
        return worst

    def _run_flags_required(self) -> bool:
        return self.state in (SessionState.running, SessionState.holding)

    def _error_frame(self, raw: RawFrame) -> Decision:
        """Bus-off: the bus is gone, exit 3 at once. Error-passive: a controlled stop while the bus
        still carries frames (exit 3). Warnings, protocol errors, lost arbitration: an event and a
        count; a single bit error on a real bus must not stop the arm without a ramp."""
        info = getattr(raw, "error", None)
        text = info.describe() if info is not None else f"CAN error frame (id 0x{raw.arbitration_id:X})"
        self.error_frames += 1
        if info is None or info.fatal:
            return Decision(Verdict.bus_stop, f"bus: {text}")
        state = getattr(info, "state", None)
        if state is not None and state.value == "error-passive" and self.state not in (SessionState.stopping,):
            self._bus_fault_reason = f"bus: {text}"
            return Decision(Verdict.stop, self._bus_fault_reason)
        self._event("warning", "bus", text)
        return OK

    def _update_velocities(self) -> None:
        """Velocity filters over the time that really passed between samples, per joint: a joint
        without a new sample holds its velocity; its next sample is spread over the time since its
        last one (skipped periods, lost frames, a stall inside a cycle) by linear interpolation,
        instead of being differentiated over one period (a 79 ms stall at 0.28 rad/s read 4 rad/s)."""
        period = self.period_ns
        js = self.joint_state
        for i in range(self.n):
            t = int(js.sample_t_ns[i])
            vel_t = int(js.vel_t_ns[i])
            if t == NO_INT or t == vel_t:
                continue
            xq, xm = float(js.q_rad[i]), float(js.theta_m_rad[i]) / self.gammas[i]
            pq, pm = float(js.vel_last_q_rad[i]), float(js.vel_last_m_rad[i])
            if pq == pq and vel_t != NO_INT:  # NaN: no sample seen yet
                gap = max(1, round((t - vel_t) / period))
                for j in range(1, min(gap, 1000)):
                    a = j / gap
                    self.q_vel.update_channel(i, pq + (xq - pq) * a)
                    self.m_vel.update_channel(i, pm + (xm - pm) * a)
            self.q_vel.update_channel(i, xq)
            self.m_vel.update_channel(i, xm)
            js.vel_t_ns[i] = t
            js.vel_last_q_rad[i], js.vel_last_m_rad[i] = xq, xm

    def _module_must_be_healthy(self) -> bool:
        return self.state not in (SessionState.discovering, SessionState.stopping)

    def _accept_feedback(self, i: int, msg, arrival_ns: int) -> Decision:
        tracker = self.trackers[i]
        js = self.joint_state
        flags = msg.flags
        self.status_flags[i] = flags
        decision = OK
        theta_m, q = tracker.peek(msg.motor_count, msg.link_count)
        q_last, theta_m_last = float(js.q_rad[i]), float(js.theta_m_rad[i])
        if self._fresh_home[i]:
            self._fresh_home[i] = False
        elif self.feedback_seen[i] and tracker.homed:
            # the bound scales with the time since the last accepted sample (lost frames, skips),
            # counted in periods and in arrival times: after a host stall the first answer read is
            # old and the next one new, a period apart here but the stall apart on the arm
            elapsed_s = (self.k - int(self._last_ok_k[i])) * self.dt_s
            sample_t = int(js.sample_t_ns[i])
            if sample_t != NO_INT:
                elapsed_s = max(elapsed_s, (arrival_ns - sample_t) * 1e-9)
            step = self.supervisor.encoder_step(i, q - q_last, (theta_m - theta_m_last) / self.gammas[i], elapsed_s)
            if step.verdict is not Verdict.ok:
                return _worse(decision, step)  # implausible: keep the last value
        tracker.commit()
        js.theta_m_rad[i], js.q_rad[i] = theta_m, q
        previous_ok_k = int(self._last_ok_k[i])
        self._last_ok_k[i] = self.k
        self.feedback_seen[i] = True
        if tracker.homed:
            torsion = theta_m / self.gammas[i] - q
            decision = _worse(decision, self.supervisor.torsion(i, torsion))
            back_to_back = previous_ok_k == self.k - 1 and self._prev_k == self.k - 1
            supervised = self.state in (SessionState.running, SessionState.holding) or (
                self.state is SessionState.stopping and self._phase_step == 0)  # the stop's hold, brakes still open
            if supervised and not flags & _BRAKE_FLAG and back_to_back:
                decision = _worse(decision, self.supervisor.torque_consistency(i, torsion, float(js.u_acting_nm[i])))
        return decision

    # ================================================================ reaction
    def _react(self, decision: Decision) -> None:
        if decision.verdict is Verdict.bus_stop:
            raise BusError(decision.reason)
        if decision.verdict is Verdict.hold:
            if decision.reason == "implausible encoder step":
                return
            if self.state is SessionState.running:
                self._event("warning", "safety", decision.reason)
                self._hold = HoldController(self.profile, self._motor_positions())
                self._enter(SessionState.holding, decision.reason)
            return
        if self.state is SessionState.stopping:
            self._escalate(decision)
            return
        if self.state in (SessionState.stopped, SessionState.faulted):
            return
        code = 3 if decision.reason == self._bus_fault_reason else 4
        if self.state in _SETUP_STATES:
            self._stop_from_setup(SessionState.faulted, code, decision.reason, decision.cause)
            return
        self._begin_stop(SessionState.faulted, code, decision.reason, decision.cause)

    def _escalate(self, decision: Decision) -> None:
        """A stop verdict during a controlled stop: the stop itself went wrong (it sped the arm up,
        a module was lost, the torques disagree with the encoders), so nothing is held any more:
        brakes and torque off at once. The cause that began the stop does not count again, except
        a speed or position limit, whose bounds are those at the stop's start."""
        if self._category0 or decision.verdict is not Verdict.stop:
            return
        if decision.cause and decision.cause == self._stop_cause and decision.cause[0] not in ("speed", "position"):
            return
        self._category0_stop(decision.reason)

    def _category0_stop(self, reason: str) -> None:
        self._category0 = True
        if self.exit_code == 0:
            self.exit_code = 4
        self.reason = f"{self.reason}; then {reason}: brakes engaged and torque off at once (category 0)"
        self._stop_target_state = SessionState.faulted
        self._event("fault", "safety", f"{reason}: category 0 stop (brakes engaged and torque off at once)")
        self._cut_torque()

    def _cut_torque(self) -> None:
        """Zero torque and no enable bit from this cycle's command on; BRAKE_ENGAGE and DISABLE to
        every module; the stop then waits for the brakes (phase step 5)."""
        self.u_next, self.enable_next = [0.0] * self.n, [False] * self.n
        self._awaiting = {}
        for i in range(self.n):
            self._control(i, Request.BRAKE_ENGAGE)
            self._control(i, Request.DISABLE)
        self._phase_step, self._step_k = 5, self.k

    def _stop_from_setup(self, final: SessionState, exit_code: int, reason: str, cause: tuple = ()) -> None:
        """End the session from discovery, homing or enabling. Until BRAKE_RELEASE went out the
        brakes hold the arm: torque off, BRAKE_ENGAGE and DISABLE, and leave (the brakes are
        never released). After it the arm may be free: a controlled stop like a running one."""
        if self._brake_release_sent:
            self._begin_stop(final, exit_code, reason, cause)
            return
        self._stop_now(exit_code, reason, final)

    def _stop_now(self, exit_code: int, reason: str, final: SessionState = SessionState.faulted) -> None:
        """Brakes and torque off at once, from any state but stopping: nothing is left to hold the
        arm with (set-up before the brakes were released, a failed measurement or emulator)."""
        self.exit_code, self.reason = exit_code, reason
        self._stop_target_state = final
        if final is SessionState.faulted:
            self._event("fault", "safety", reason)
        self._enter(SessionState.stopping, reason)
        self._stop_bounds, self._stop_cause = None, ()
        self._category0 = True  # there is no gentler stop to escalate from
        self._cut_torque()

    def _fault_in_cycle(self, error: BaseException, measured: bool) -> None:
        """An exception inside the cycle becomes the safest stop the bus still allows. measured:
        the cycle's measurements are valid (the failure came later, in the phase logic or the
        controller), so a controlled stop can hold the arm; otherwise brakes and torque off now."""
        if isinstance(error, LogError):
            self._on_log_failure(error)
            return
        if isinstance(error, ModuleMissingError):
            code, reason = 3, str(error)
        elif isinstance(error, BusError):
            # bus-off or a receive failure: the bus carries nothing, so nothing can be sent
            self._abandon(3, str(error))
            return
        elif isinstance(error, MrmHilError):
            code, reason = (4 if isinstance(error, ProtocolError) else error.exit_code), str(error)
        else:
            code, reason = 4, f"internal error in the {self.state.value} cycle: {type(error).__name__}: {error}"
            import traceback

            self._event("fault", "runtime", "".join(traceback.format_exception(error)).strip()[-4000:])
        if self.state is SessionState.stopping:
            if not self._category0:
                self._category0_stop(reason)
            return
        if self.state in (SessionState.stopped, SessionState.faulted):
            return
        if self.state in _SETUP_STATES:
            self._stop_from_setup(SessionState.faulted, code, reason)
        elif measured:
            self._begin_stop(SessionState.faulted, code, reason)
            try:
                # this cycle's command already comes from the hold law, not from what failed
                self._command_from(self._hold, enable=True)
            except Exception:  # noqa: BLE001 - the hold law itself failed: no gentler stop is left
                self._category0_stop("the hold law failed too")
        else:
            self._stop_now(code, reason)

    def _abandon(self, code: int, reason: str) -> None:
        """Nothing can be sent (bus-off, a failing send): say so and end. The modules' own command
        timeout is the last line: each brakes and turns its torque off by itself."""
        self._abandoned = True
        if self.exit_code == 0 or self.state not in (SessionState.stopping,):
            self.exit_code = code
        text = f"{reason}; nothing can be sent on the bus: the modules brake on their own command timeout"
        self.reason = text if self.state is not SessionState.stopping or not self.reason else f"{self.reason}; then {text}"
        self._fail(SessionState.faulted, self.exit_code, self.reason)

    def _emulator_failed(self, error: BaseException) -> None:
        """The in-process emulator (the arm, in lock-step) raised: it is not serviced any more, and
        the session ends as it would with failed hardware: brakes and torque off at once."""
        self._emu_failure = f"emulator: {type(error).__name__}: {error}"
        if self.state in (SessionState.stopped, SessionState.faulted):
            return
        if self.state is SessionState.stopping:
            if not self._category0:
                self._category0_stop(self._emu_failure)
            if self.exit_code in (0, 4):
                self.exit_code = 3
            return
        self._stop_now(3, self._emu_failure)

    def _on_log_failure(self, error: BaseException) -> None:
        """The log cannot be written: the loop goes on without it and stops the arm under control
        (exit 5). Never an abandoned arm because a disk filled up or the writer died."""
        if self._log_failure is not None:
            return
        self._log_failure = str(error)
        reason = f"{error}: controlled stop, the session is not recorded from here"
        if self.state in (SessionState.stopped, SessionState.faulted):
            if self.exit_code == 0:
                self.exit_code, self.reason = 5, f"{self.reason}; then {error}"
            return
        if self.state is SessionState.stopping:
            if self.exit_code == 0:
                self.exit_code, self.reason = 5, f"{self.reason}; then {reason}"
            return
        if self.state in _SETUP_STATES:
            self._stop_from_setup(SessionState.faulted, 5, reason)
        else:
            self._begin_stop(SessionState.faulted, 5, reason)

    def _fail(self, state: SessionState, code: int, reason: str) -> None:
        self.exit_code, self.reason = code, reason
        self._event("fault", "runtime", reason, state)
        self.state = state

    # =================================================================== phases
    def _enter(self, state: SessionState, reason: str) -> None:
        self.state = state
        self._phase_k0 = self.k
        self._phase_step = 0
        self._event("state", "runtime", f"{state.value}: {reason}", state)

    def _elapsed_s(self) -> float:
        return (self.k - self._phase_k0) * self.dt_s

    def _control(self, i: int, request: Request, argument: int = 0) -> None:
        """Ask a drive for a bring-up or stop step (sent with this cycle's command)."""
        self._awaiting[i] = (request, self.link.request(i, request, argument))

    def _all_acked(self) -> bool:
        for i, (command, counter) in list(self._awaiting.items()):
            ack = self._acks.get((i, counter))
            if ack is None:
                return False
        return True

    def _ack_failures(self) -> list[str]:
        failures = []
        for i, (command, counter) in self._awaiting.items():
            ack = self._acks.get((i, counter))
            if ack is not None and ack.result != RequestResult.OK:
                failures.append(f"{self.supervisor.names[i]} rejected {Request(command).name} ({ack.result.name})")
        return failures

    def _control_all(self, command: int) -> None:
        self._awaiting = {}
        for i in range(self.n):
            self._control(i, command)

    def _phase_logic(self) -> None:
        s = self.state
        if self._stop_requested is not None and s in _SETUP_STATES:
            # a stop request in set-up ends the session from there: the brakes are never released
            self._stop_from_setup(SessionState.stopped, 0, f"stop requested ({self._stop_requested}) during {s.value}")
            return
        if s is SessionState.discovering:
            self._phase_discover()
        elif s is SessionState.homing:
            self._phase_home()
        elif s is SessionState.enabling:
            self._phase_enable()
        elif s in (SessionState.running, SessionState.holding):
            self._phase_run()
        elif s is SessionState.stopping:
            self._phase_stop()

    def _phase_discover(self) -> None:
        if self._phase_step == 0:
            self._control_all(Request.PING)
            self._phase_step = 1
            return
        sensor_ok = self.sensor_node is None or self.f_sensor is not None
        if self._phase_step in (2, 3):
            self._await_fault_reset()
            return
        if self._all_acked() and all(self.feedback_seen) and sensor_ok:
            faulted = [i for i in range(self.n) if self.status_flags[i] & DriveFlag.FAULT]
            if faulted:
                # A module left in FAULT (e.g. by its timeout when the last host died) is reset once.
                self._awaiting = {}
                for i in faulted:
                    self._control(i, Request.FAULT_RESET)
                self._phase_step, self._step_k = 2, self.k
                return
            self._enter(SessionState.homing, "all modules answered")
            return
        if self._elapsed_s() > self.profile.safety.discovery_timeout_s:
            missing = [self.supervisor.names[i] for i in range(self.n) if not self.feedback_seen[i]]
            missing += [
                self.supervisor.names[i] for i, (c, n) in self._awaiting.items() if (i, n) not in self._acks
            ]
            if not sensor_ok:
                missing.append(f"force sensor (node 0x{self.sensor_node:X})")
            names = ", ".join(dict.fromkeys(missing))
            raise ModuleMissingError(
                f"{names}: no answer within {self.profile.safety.discovery_timeout_s} s; refusing to enable"
            )

    def _await_fault_reset(self) -> None:
        """Phase steps 2-3 of discovery: the FAULT_RESET answers, then a sample answered after
        them (the one read with an answer was sampled before the module took the reset)."""
        timeout_s = self._ack_timeout_s
        if self._phase_step == 2:
            if self._all_acked():
                rejected = [i for i, (c, n) in self._awaiting.items() if self._acks[(i, n)].result != RequestResult.OK]
                if rejected:
                    names = "; ".join(f"{self.supervisor.names[i]} (fault code {self.fault_codes[i]})" for i in rejected)
                    self._refuse(f"{names}: FAULT_RESET refused, the module's fault persists")
                self._phase_step, self._step_k = 3, self.k
            elif (self.k - self._step_k) * self.dt_s > timeout_s:
                self._refuse(f"{self._unanswered()}: no answer to FAULT_RESET within {timeout_s} s")
            return
        faulted = [i for i in self._awaiting if self.status_flags[i] & _FAULT_FLAG]
        # k > step_k + 1: the commands sent after the answers came back have been answered
        if not faulted and self.k > self._step_k + 1 and all(self.feedback_ok):
            self._event("info", "runtime", "modules left in FAULT were reset: "
                        + ", ".join(self.supervisor.names[i] for i in self._awaiting))
            self._enter(SessionState.homing, "all modules answered")
        elif (self.k - self._step_k) * self.dt_s > timeout_s:
            self._refuse(f"{self.supervisor.names[faulted[0]] if faulted else self._unanswered()} "
                         f"stays in FAULT after an accepted FAULT_RESET ({timeout_s} s)")

    def _unanswered(self) -> str:
        return ", ".join(self.supervisor.names[i] for i, (c, n) in self._awaiting.items() if (i, n) not in self._acks)

    def _refuse(self, reason: str) -> None:
        raise ModuleMissingError(reason)

    def _phase_home(self) -> None:
        if self._phase_step == 0:
            self._control_all(Request.BRAKE_ENGAGE)
            self._phase_step = 1
            return
        if self._phase_step == 1:
            braked = all(f & DriveFlag.BRAKE_ENGAGED for f in self.status_flags)
            if braked and self._all_acked() and self._elapsed_s() >= BRAKE_SETTLE_S:
                self._awaiting = {}
                self._home_values = {}
                tau_g = kinematics.gravity_torque(self.geometry, self.q)
                for i in range(self.n):
                    torsion = compliance.torsion_from_torque(nominal_drive(self.profile, i), tau_g[i])
                    value = home_count(self.specs[i], self.q[i], torsion)
                    self._home_values[i] = value
                    self._control(i, Request.SET_HOME, value)
                self._phase_step = 2
            elif self._elapsed_s() > BRAKE_SETTLE_S + self._ack_timeout_s:
                raise SafetyStop("homing: brakes did not report engaged")
            return
        if self._phase_step == 2 and self._all_acked():
            for i in range(self.n):
                ack = self._acks[(i, self._awaiting[i][1])]
                self.trackers[i].set_home(ack.value)
                self._fresh_home[i] = True  # the next sample re-bases theta_m: no plausibility step
            self._phase_step = 3
            self._home_k = self.k
            return
        if self._phase_step == 3 and self.k > self._home_k:
            if all(f & DriveFlag.HOMED for f in self.status_flags):
                self.theta_m_at_home = list(self.theta_m)
                self._event("info", "runtime", "homed: torsion " + ", ".join(f"{self.theta_m[i] / self.gammas[i] - self.q[i]:+.3e}" for i in range(self.n)) + " rad")
                self.m_vel.reset([self.theta_m[i] / self.gammas[i] for i in range(self.n)])
                self.joint_state.vel_last_q_rad[:] = self.q
                self.joint_state.vel_last_m_rad[:] = [self.theta_m[i] / self.gammas[i] for i in range(self.n)]
                self._enter(SessionState.enabling, "motor-to-link offsets set")
            return
        if self._elapsed_s() > 2 * BRAKE_SETTLE_S + 2 * self._ack_timeout_s:
            raise SafetyStop("homing: modules did not confirm SET_HOME")

    def _phase_enable(self) -> None:
        if self._phase_step == 0:
            self._control_all(Request.ENABLE)
            self._phase_step = 1
            return
        if self._phase_step == 1:
            if self._all_acked():
                failures = self._ack_failures()
                if failures:
                    raise SafetyStop("enable refused: " + "; ".join(failures))
                self._hold = HoldController(self.profile, self._motor_positions())
                self._phase_step = 2
                self._step_k = self.k
            elif self._elapsed_s() > self._ack_timeout_s:
                raise SafetyStop("enable: modules did not acknowledge ENABLE")
            return
        # hold the arm with torque while the brake is still on, then let the brake go
        self._command_from(self._hold, enable=True)
        if self._phase_step == 2 and (self.k - self._step_k) * self.dt_s >= 0.02:
            self._control_all(Request.BRAKE_RELEASE)
            self._brake_release_sent = True
            self._phase_step = 3
            self._step_k = self.k
        elif self._phase_step == 3:
            released = not any(f & DriveFlag.BRAKE_ENGAGED for f in self.status_flags)
            if released and (self.k - self._step_k) * self.dt_s >= 0.01:
                self.controller.reset(self._control_input())
                self._run_k0 = self.k
                self._enter(SessionState.running, "brakes released")
            elif (self.k - self._step_k) * self.dt_s > self._ack_timeout_s + 0.05:
                raise SafetyStop("enable: brakes did not report released")

    def _phase_run(self) -> None:
        if self._stop_requested is not None:
            self._begin_stop(SessionState.stopped, 0, f"stop requested ({self._stop_requested})")
            return
        if (self.k - self._run_k0) * self.dt_s >= self.duration_s:
            self._begin_stop(SessionState.stopped, 0, f"duration {self.duration_s} s reached")
            return
        if self.state is SessionState.holding:
            self._command_from(self._hold, enable=True)
            return
        if self._last_output is not None and not any(self.feedback_ok):
            # Nothing new from any joint (lost or late answers, a stalled bus or module): the
            # controller does not step on a state it has seen; the last command goes out again,
            # and its next step covers the time that passed (or it re-anchors after resync_gap_s).
            # Stepping on stale samples wound it up: its reference moved on while the measured
            # arm stood still, and a 30 ms feedback blackout ended at the speed limit. Past
            # resync_gap_s the held command becomes the gravity hold at the last measured pose:
            # a saturated command held for 50 ms of blackout threw the arm at 1.6 rad/s.
            self.command_held_cycles += 1
            if self._last_control_k is not None and (self.k - self._last_control_k) > self._resync_max_gap:
                self.u_next = self._safe_command()
            return
        self._command_from(self.controller, enable=True)

    def _begin_stop(self, final: SessionState, exit_code: int, reason: str, cause: tuple = ()) -> None:
        self.exit_code, self.reason = exit_code, reason
        self._stop_target_state = final
        if final is SessionState.faulted:
            self._event("fault", "safety", reason)
        # Category 1: ramp the motion to rest under the hold law, then brake, then torque off.
        self._hold = HoldController(self.profile, self._motor_positions())
        self._enter(SessionState.stopping, reason)
        # supervised while it runs: no faster and no further out than the arm was at its start
        self._stop_bounds = StopBounds(self.profile, self.q, self.qd, self._stop_reaction_cycles)
        self._stop_cause = cause

    def _phase_stop(self) -> None:
        profile = self.profile
        elapsed = self._elapsed_s()
        if self._phase_step == 0:
            # at rest (motor-side speeds) or out of time: engage the brakes while still holding
            at_rest = all(abs(v) < STOP_REST_SPEED_RAD_S for v in self.md)
            self._command_from(self._hold, enable=True)
            if at_rest or elapsed >= profile.safety.stop_ramp_s:
                self._control_all(Request.BRAKE_ENGAGE)
                self._phase_step, self._step_k = 4, self.k
            return
        if self._phase_step == 4:
            since = (self.k - self._step_k) * self.dt_s
            engaged = all(f & _BRAKE_FLAG for f, ok in zip(self.status_flags, self.feedback_seen) if ok)
            self._command_from(self._hold, enable=True)
            if (engaged and since >= profile.emulator.brake_engage_s) or since >= profile.emulator.brake_engage_s + self._ack_timeout_s:
                self._phase_step, self._step_k = 1, self.k
            return
        if self._phase_step == 1:
            ramp = 1.0 - (self.k - self._step_k) * self.dt_s / STOP_TORQUE_RAMP_S
            if ramp > 0:
                self._command_from(self._hold, enable=True, scale=ramp)
                return
            self.u_next, self.enable_next = [0.0] * self.n, [False] * self.n
            self._control_all(Request.DISABLE)
            self._phase_step, self._step_k = 2, self.k
            return
        self.u_next, self.enable_next = [0.0] * self.n, [False] * self.n
        if self._phase_step == 5:
            # category 0: torque off and BRAKE_ENGAGE + DISABLE sent; wait for the brakes (those of
            # modules that answer) and the DISABLE answers, or the time they may take
            since = (self.k - self._step_k) * self.dt_s
            engaged = all(f & _BRAKE_FLAG for f, ok in zip(self.status_flags, self.feedback_seen) if ok)
            if (engaged and self._all_acked() and since >= profile.emulator.brake_engage_s) or (
                    since >= profile.emulator.brake_engage_s + self._ack_timeout_s):
                self._phase_step, self._step_k = 3, self.k
            return
        if self._phase_step == 2 and (self._all_acked() or (self.k - self._step_k) * self.dt_s > self._ack_timeout_s):
            self._phase_step, self._step_k = 3, self.k
        elif self._phase_step == 3 and self.k - self._step_k >= STOP_TAIL_CYCLES:
            # the log's last cycles show the modules disabled, braked and torque-free
            self.state = self._stop_target_state
            self._event("state", "runtime", f"{self.state.value}: {self.reason}", self.state)

    # =============================================================== controller
    def _control_input(self) -> ControlInput:
        # the time the samples span since the controller last ran, in periods: one, or more after
        # skipped periods or a blackout; by the samples' own times, not the cycles' (a host that
        # stalls after sending reads, next cycle, samples from before its stall). The newest
        # sample: one joint's lost answer must not hold the time base back (its next sample
        # would then count two periods for one)
        sample_ns = max(self.joint_state.sample_t_ns.tolist())  # a list's max: numpy's costs ~2 us a call
        self._control_sample_ns = sample_ns
        if self._last_control_k is None:
            gap = 1
        elif sample_ns != NO_INT and self._last_control_sample_ns is not None:
            gap = max(1, round((sample_ns - self._last_control_sample_ns) / self.period_ns))
        else:
            gap = max(1, self.k - self._last_control_k)
        if self._resync_ns is not None and gap > self._resync_max_gap:
            # a blackout longer than resync_gap_s is not integrated: the first samples after it
            # are from before it, and the controller re-anchors at the measured state when new
            # ones arrive (a step over the whole 80 ms left the reference 0.03-0.13 rad off)
            gap = 1
        return ControlInput(
            period_index=self.k,
            dt_s=gap * self.dt_s,
            q_rad=tuple(self.q),
            qd_rad_s=tuple(self.qd),
            theta_m_rad=tuple(self.theta_m),
            theta_m_d_rad_s=tuple([v * g for v, g in zip(self.md, self.gammas)]),
            torsion_rad=self.torsion_rad,
            f_sensor_n=self.f_sensor,
            last_torque_cmd_nm=tuple(self.u_sent),
        )

    def _command_from(self, controller, enable: bool, scale: float = 1.0) -> None:
        inp = self._control_input()
        if (
            controller is self.controller
            and self._resync_ns is not None
            and self._blackout_ns > self._resync_ns
            and hasattr(controller, "resync")
        ):
            # re-anchored at the measured state, the controller's step is one period: the
            # blackout's time is not integrated
            inp = inp._replace(dt_s=self.dt_s)
            controller.resync(inp)
            self._event("warning", "runtime", f"controller re-anchored at the measured state after a {self._blackout_ns / 1e6:.0f} ms blackout")
        self._last_control_k = self.k
        self._last_control_sample_ns = self._control_sample_ns if self._control_sample_ns != NO_INT else None
        out = controller.update(inp)
        if self._core_hook is not None and controller is self.controller:
            out = self._core_hook(self.k, out)
        self._last_output = out if controller is self.controller else None
        torques = list(out.torque_nm)
        verdict = self.supervisor.finite(torques, "torque command")
        if verdict.verdict is not Verdict.ok:
            safe = self._safe_command()
            self.u_next, self.enable_next = safe, [True] * self.n
            if self.state not in (SessionState.stopping,):
                self._react(verdict)
            return
        for i in range(self.n):
            t = torques[i] * scale
            lim = self.limits_nm[i]
            if t > lim or t < -lim:
                self.supervisor.saturated(i)
                t = lim if t > 0 else -lim
            torques[i] = t
        self.u_next = torques
        self.enable_next = [enable] * self.n
        force = getattr(out, "interaction_force_n", None)
        if force is not None and self.state is SessionState.running:
            self.max_force_n = max(self.max_force_n, force)
            d = self.supervisor.interaction_force(force)
            if d.verdict is not Verdict.ok:
                # the root cause first: an encoder that froze or slipped makes a phantom force of
                # the torsion it corrupts; the stop names the encoder, not the force
                suspect = self.supervisor.encoder_suspect(self.torsion_rad, self.joint_state.u_acting_nm.tolist(),
                                                          self._motor_accel())
                if suspect.verdict is not Verdict.ok:
                    d = Decision(suspect.verdict, f"{suspect.reason} (its estimated interaction force {force:.1f} N "
                                 "is not trusted)", suspect.cause)
                self._react(d)

    def _motor_positions(self) -> list[float]:
        """Link-referred motor angles theta_m/gamma: what the hold law holds (see control/hold.py)."""
        return [self.theta_m[i] / self.gammas[i] for i in range(self.n)]

    def _safe_command(self) -> list[float]:
        """Gravity hold from the nominal model: what the arm needs to stay put."""
        tau_g = kinematics.gravity_torque(self.geometry, self.q)
        return [max(-self.limits_nm[i], min(self.limits_nm[i], tau_g[i] / self.gammas[i])) for i in range(self.n)]

    # ===================================================================== log
    def _event(self, kind: str, source: str, message: str, state: SessionState | None = None) -> None:
        if self._log is not None and self._log_failure is None:
            t = self.k * self.period_ns
            try:
                self._log.write(topics.TOPIC_EVENTS, t, (t, kind, source, message, (state or self.state).value))
            except LogError as e:
                self._on_log_failure(e)

    def _write_truth(self, t_ns: int, values: tuple) -> None:
        if self._log_failure is None:
            try:
                self._log.write(topics.TOPIC_TRUTH, t_ns, values)
            except LogError as e:
                self._on_log_failure(e)

    def _write_cycle(self, k: int, deadline: int, lateness: int, compute_ns: int, received: list[RawFrame]) -> None:
        if self._log is None or self._log_failure is not None:
            return
        try:
            self._write_cycle_records(k, deadline, lateness, compute_ns, received)
        except LogError as e:
            self._on_log_failure(e)

    def _write_cycle_records(self, k: int, deadline: int, lateness: int, compute_ns: int, received: list[RawFrame]) -> None:
        log = self._log
        channel = self._log_channel
        # in the order of the cycle (read, then write): replay groups frames into cycles by it
        for raw in received:
            t = raw.timestamp_ns
            log.write(topics.TOPIC_CAN, t, (t, raw.arbitration_id, raw.is_extended, len(raw.data), raw.data, "rx", channel, raw.is_error_frame))
        for raw in self._frames_tx:
            log.write(topics.TOPIC_CAN, deadline, (deadline, raw.arbitration_id, False, len(raw.data), raw.data, "tx", channel, False))
        out = getattr(self, "_last_output", None)
        terms = self.controller.log_values(out)
        record = (
            k,
            deadline,
            self._sample_t_ns,
            lateness,
            compute_ns,
            self.skipped,
            self.state.value,
            self.q,  # each of these is a fresh object every cycle (_refresh_measurements, _cycle)
            self.qd,
            self.theta_m,
            self.torsion_rad,
            self.u_sent,
            self.feedback_ok,
        ) + terms
        log.write(topics.TOPIC_CYCLE, deadline, record)

    def _stats(self) -> dict:
        c = self.supervisor.counters
        return {
            "cycles": self.cycles,
            "skipped_periods": self.skipped,
            "feedback_lost": [j.lost_total for j in c.joints],
            "frames_rejected": [j.rejected_total for j in c.joints],
            "crc_errors": [j.crc_errors for j in c.joints],
            "implausible_samples": [j.implausible_total for j in c.joints],
            "torque_saturated_cycles": [j.saturated_total for j in c.joints],
            "nonfinite_outputs": c.nonfinite_total,
            "command_held_cycles": self.command_held_cycles,
            "loop_wall_s": getattr(self, "loop_wall_s", None),
            "max_estimated_force_n": self.max_force_n,
        }


_FAULT_FLAG = int(DriveFlag.FAULT)
_BRAKE_FLAG = int(DriveFlag.BRAKE_ENGAGED)


_SETUP_STATES = (SessionState.discovering, SessionState.homing, SessionState.enabling)
_SEVERITY = {Verdict.ok: 0, Verdict.hold: 1, Verdict.stop: 2, Verdict.bus_stop: 3}


def _worse(a: Decision, b: Decision) -> Decision:
    if b.verdict is Verdict.ok:  # the common case, first
        return a
    return b if _SEVERITY[b.verdict] > _SEVERITY[a.verdict] else a
