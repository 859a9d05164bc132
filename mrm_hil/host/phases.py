"""The phases of a session (discover, home, enable, run, stop) as the states of one machine
(host/states.py holds the states and the table of transitions), and the requests each phase asks
of the drives through the hardware interface. Its other half, Reactions (host/reactions.py), is
how a fault changes phase.

The machine owns the session's state, exit code and reason, the phase's own steps and the stop's
bookkeeping; it reads the measurements (Measurement), asks the Commander for commands and queues
requests on the hardware. One call a cycle: step().
"""

from __future__ import annotations

from mrm_hil.control.factory import HoldController, nominal_drive
from mrm_hil.errors import ModuleMissingError, SafetyStop
from mrm_hil.host.measurement import home_count
from mrm_hil.host.reactions import Reactions
from mrm_hil.host.states import SETUP_STATES as _SETUP_STATES
from mrm_hil.host.states import TRANSITIONS, SessionState
from mrm_hil.model import compliance, kinematics
from mrm_hil.protocol.types import DriveFlag, Request, RequestResult

# Periods the phases wait, at most, for what they asked (the profile's rate converts them)
BRAKE_SETTLE_S = 0.05
STOP_TORQUE_RAMP_S = 0.02
STOP_TAIL_CYCLES = 3
STOP_REST_SPEED_RAD_S = 0.01  # link-referred motor speed below which the arm counts as at rest
_FAULT_FLAG = int(DriveFlag.FAULT)
_BRAKE_FLAG = int(DriveFlag.BRAKE_ENGAGED)


class PhaseMachine(Reactions):
    """A session's phases and reactions; `s` is the session (its period index k, its controller,
    its stop request, its log), `m` its Measurement, `c` its Commander, `hw` its hardware."""

    def __init__(self, session, stop_reaction_cycles: int):
        self.s = session
        self.m = session.measurement
        self.c = session.commander
        self.hw = session.hardware
        self.profile = session.profile
        self.n = session.n
        self.dt_s = session.dt_s
        self.names = session.supervisor.names
        self.ack_timeout_s = self.profile.safety.ack_timeout_s
        # a stop's first command acts one period later and shows in the link velocity after the
        # filter settles: before that, its measured speed still rises (StopBounds)
        self.stop_reaction_cycles = stop_reaction_cycles
        self.state = SessionState.init
        self.reason = ""
        self.exit_code = 0
        self.phase_k0 = 0  # the period index the phase began at
        self.phase_step = 0  # the phase's own step
        self.step_k = 0  # the period index the step began at
        self.home_k = 0
        self.awaiting: dict[int, tuple[int, int]] = {}  # joint -> (request, ticket)
        self.run_k0: int | None = None
        self.hold: HoldController | None = None
        self.stop_target_state = SessionState.stopped
        self.stop_bounds = None  # StopBounds: what a controlled stop must stay inside
        self.stop_cause: tuple = ()  # the Decision.cause that began the stop
        self.category0 = False  # brakes engaged and torque off at once (no hold, no ramp)
        self.brake_release_sent = False  # from then on the arm may be free: a stop needs the hold law
        self.emu_failure: str | None = None  # the lock-step emulator raised: it is not serviced any more
        self.abandoned = False  # nothing can be sent any more: the modules' own timeout is the last line

    def go(self, state: SessionState) -> None:
        """The one way the session's state changes: along TRANSITIONS, or an internal error."""
        if state not in TRANSITIONS[self.state]:
            raise RuntimeError(f"session: no transition from {self.state.value} to {state.value}")
        self.state = state

    def enter(self, state: SessionState, reason: str) -> None:
        """Begin a phase (said on /events)."""
        self.go(state)
        self.phase_k0 = self.s.k
        self.phase_step = 0
        self.s.log_event("state", "runtime", f"{state.value}: {reason}", state)

    def elapsed_s(self) -> float:
        return (self.s.k - self.phase_k0) * self.dt_s

    def run_flags_required(self) -> bool:
        return self.state in (SessionState.running, SessionState.holding)

    def module_must_be_healthy(self) -> bool:
        return self.state not in (SessionState.discovering, SessionState.stopping)

    def control(self, i: int, request: Request, argument: int = 0) -> None:
        """Ask a drive for a bring-up or stop step (sent with this cycle's command)."""
        self.awaiting[i] = (request, self.hw.request(i, request, argument))

    def control_all(self, command: int) -> None:
        self.awaiting = {}
        for i in range(self.n):
            self.control(i, command)

    def all_acked(self) -> bool:
        for i, (command, counter) in list(self.awaiting.items()):
            ack = self.m.acks.get((i, counter))
            if ack is None:
                return False
        return True

    def ack_failures(self) -> list[str]:
        failures = []
        for i, (command, counter) in self.awaiting.items():
            ack = self.m.acks.get((i, counter))
            if ack is not None and ack.result != RequestResult.OK:
                failures.append(f"{self.names[i]} rejected {Request(command).name} ({ack.result.name})")
        return failures

    def unanswered(self) -> str:
        return ", ".join(self.names[i] for i, (c, n) in self.awaiting.items() if (i, n) not in self.m.acks)

    def refuse(self, reason: str) -> None:
        raise ModuleMissingError(reason)

    def step(self) -> None:
        s = self.state
        if self.s.stop_requested is not None and s in _SETUP_STATES:
            # a stop request in set-up ends the session from there: the brakes are never released
            self.stop_from_setup(SessionState.stopped, 0, f"stop requested ({self.s.stop_requested}) during {s.value}")
            return
        if s is SessionState.discovering:
            self.phase_discover()
        elif s is SessionState.homing:
            self.phase_home()
        elif s is SessionState.enabling:
            self.phase_enable()
        elif s in (SessionState.running, SessionState.holding):
            self.phase_run()
        elif s is SessionState.stopping:
            self.phase_stop()

    def phase_discover(self) -> None:
        if self.phase_step == 0:
            self.control_all(Request.PING)
            self.phase_step = 1
            return
        sensor_ok = self.m.sensor_node is None or self.m.f_sensor is not None
        if self.phase_step in (2, 3):
            self.await_fault_reset()
            return
        if self.all_acked() and all(self.m.feedback_seen) and sensor_ok:
            faulted = [i for i in range(self.n) if self.m.status_flags[i] & DriveFlag.FAULT]
            if faulted:
                # A module left in FAULT (e.g. by its timeout when the last host died) is reset once.
                self.awaiting = {}
                for i in faulted:
                    self.control(i, Request.FAULT_RESET)
                self.phase_step, self.step_k = 2, self.s.k
                return
            self.enter(SessionState.homing, "all modules answered")
            return
        if self.elapsed_s() > self.profile.safety.discovery_timeout_s:
            missing = [self.names[i] for i in range(self.n) if not self.m.feedback_seen[i]]
            missing += [
                self.names[i] for i, (c, n) in self.awaiting.items() if (i, n) not in self.m.acks
            ]
            if not sensor_ok:
                missing.append(f"force sensor (node 0x{self.m.sensor_node:X})")
            names = ", ".join(dict.fromkeys(missing))
            raise ModuleMissingError(
                f"{names}: no answer within {self.profile.safety.discovery_timeout_s} s; refusing to enable"
            )

    def await_fault_reset(self) -> None:
        """Phase steps 2-3 of discovery: the FAULT_RESET answers, then a sample answered after
        them (the one read with an answer was sampled before the module took the reset)."""
        timeout_s = self.ack_timeout_s
        if self.phase_step == 2:
            if self.all_acked():
                rejected = [i for i, (c, n) in self.awaiting.items() if self.m.acks[(i, n)].result != RequestResult.OK]
                if rejected:
                    names = "; ".join(f"{self.names[i]} (fault code {self.m.fault_codes[i]})" for i in rejected)
                    self.refuse(f"{names}: FAULT_RESET refused, the module's fault persists")
                self.phase_step, self.step_k = 3, self.s.k
            elif (self.s.k - self.step_k) * self.dt_s > timeout_s:
                self.refuse(f"{self.unanswered()}: no answer to FAULT_RESET within {timeout_s} s")
            return
        faulted = [i for i in self.awaiting if self.m.status_flags[i] & _FAULT_FLAG]
        # k > step_k + 1: the commands sent after the answers came back have been answered
        if not faulted and self.s.k > self.step_k + 1 and all(self.m.feedback_ok):
            self.s.log_event("info", "runtime", "modules left in FAULT were reset: "
                        + ", ".join(self.names[i] for i in self.awaiting))
            self.enter(SessionState.homing, "all modules answered")
        elif (self.s.k - self.step_k) * self.dt_s > timeout_s:
            self.refuse(f"{self.names[faulted[0]] if faulted else self.unanswered()} "
                         f"stays in FAULT after an accepted FAULT_RESET ({timeout_s} s)")

    def phase_home(self) -> None:
        if self.phase_step == 0:
            self.control_all(Request.BRAKE_ENGAGE)
            self.phase_step = 1
            return
        if self.phase_step == 1:
            braked = all(f & DriveFlag.BRAKE_ENGAGED for f in self.m.status_flags)
            if braked and self.all_acked() and self.elapsed_s() >= BRAKE_SETTLE_S:
                self.awaiting = {}
                tau_g = kinematics.gravity_torque(self.c.geometry, self.m.q)
                for i in range(self.n):
                    torsion = compliance.torsion_from_torque(nominal_drive(self.profile, i), tau_g[i])
                    value = home_count(self.m.specs[i], self.m.q[i], torsion)
                    self.control(i, Request.SET_HOME, value)
                self.phase_step = 2
            elif self.elapsed_s() > BRAKE_SETTLE_S + self.ack_timeout_s:
                raise SafetyStop("homing: brakes did not report engaged")
            return
        if self.phase_step == 2 and self.all_acked():
            self.m.set_home([self.m.acks[(i, self.awaiting[i][1])].value for i in range(self.n)])
            self.phase_step = 3
            self.home_k = self.s.k
            return
        if self.phase_step == 3 and self.s.k > self.home_k:
            if all(f & DriveFlag.HOMED for f in self.m.status_flags):
                self.s.log_event("info", "runtime", "homed: torsion " + ", ".join(f"{self.m.theta_m[i] / self.m.gammas[i] - self.m.q[i]:+.3e}" for i in range(self.n)) + " rad")
                self.m.homed()
                self.enter(SessionState.enabling, "motor-to-link offsets set")
            return
        if self.elapsed_s() > 2 * BRAKE_SETTLE_S + 2 * self.ack_timeout_s:
            raise SafetyStop("homing: modules did not confirm SET_HOME")

    def phase_enable(self) -> None:
        if self.phase_step == 0:
            self.control_all(Request.ENABLE)
            self.phase_step = 1
            return
        if self.phase_step == 1:
            if self.all_acked():
                failures = self.ack_failures()
                if failures:
                    raise SafetyStop("enable refused: " + "; ".join(failures))
                self.hold = HoldController(self.profile, self.m.motor_positions())
                self.phase_step = 2
                self.step_k = self.s.k
            elif self.elapsed_s() > self.ack_timeout_s:
                raise SafetyStop("enable: modules did not acknowledge ENABLE")
            return
        # hold the arm with torque while the brake is still on, then let the brake go
        self.c.command_from(self.hold, enable=True)
        if self.phase_step == 2 and (self.s.k - self.step_k) * self.dt_s >= 0.02:
            self.control_all(Request.BRAKE_RELEASE)
            self.brake_release_sent = True
            self.phase_step = 3
            self.step_k = self.s.k
        elif self.phase_step == 3:
            released = not any(f & DriveFlag.BRAKE_ENGAGED for f in self.m.status_flags)
            if released and (self.s.k - self.step_k) * self.dt_s >= 0.01:
                self.s.controller.reset(self.c.control_input())
                self.run_k0 = self.s.k
                self.enter(SessionState.running, "brakes released")
            elif (self.s.k - self.step_k) * self.dt_s > self.ack_timeout_s + 0.05:
                raise SafetyStop("enable: brakes did not report released")

    def phase_run(self) -> None:
        if self.s.stop_requested is not None:
            self.begin_stop(SessionState.stopped, 0, f"stop requested ({self.s.stop_requested})")
            return
        if (self.s.k - self.run_k0) * self.dt_s >= self.s.duration_s:
            self.begin_stop(SessionState.stopped, 0, f"duration {self.s.duration_s} s reached")
            return
        if self.state is SessionState.holding:
            self.c.command_from(self.hold, enable=True)
            return
        if self.c.last_output is not None and not any(self.m.feedback_ok):
            # Nothing new from any joint (lost or late answers, a stalled bus or module): the
            # controller does not step on a state it has seen; the last command goes out again,
            # and its next step covers the time that passed (or it re-anchors after resync_gap_s).
            # Stepping on stale samples wound it up: its reference moved on while the measured
            # arm stood still, and a 30 ms feedback blackout ended at the speed limit. Past
            # resync_gap_s the held command becomes the gravity hold at the last measured pose:
            # a saturated command held for 50 ms of blackout threw the arm at 1.6 rad/s.
            self.c.hold_last_command()
            return
        self.c.command_from(self.s.controller, enable=True)

    def phase_stop(self) -> None:
        profile = self.profile
        elapsed = self.elapsed_s()
        if self.phase_step == 0:
            # at rest (motor-side speeds) or out of time: engage the brakes while still holding
            at_rest = all(abs(v) < STOP_REST_SPEED_RAD_S for v in self.m.md)
            self.c.command_from(self.hold, enable=True)
            if at_rest or elapsed >= profile.safety.stop_ramp_s:
                self.control_all(Request.BRAKE_ENGAGE)
                self.phase_step, self.step_k = 4, self.s.k
            return
        if self.phase_step == 4:
            since = (self.s.k - self.step_k) * self.dt_s
            engaged = all(f & _BRAKE_FLAG for f, ok in zip(self.m.status_flags, self.m.feedback_seen) if ok)
            self.c.command_from(self.hold, enable=True)
            if (engaged and since >= profile.emulator.brake_engage_s) or since >= profile.emulator.brake_engage_s + self.ack_timeout_s:
                self.phase_step, self.step_k = 1, self.s.k
            return
        if self.phase_step == 1:
            ramp = 1.0 - (self.s.k - self.step_k) * self.dt_s / STOP_TORQUE_RAMP_S
            if ramp > 0:
                self.c.command_from(self.hold, enable=True, scale=ramp)
                return
            self.c.torque_off()
            self.control_all(Request.DISABLE)
            self.phase_step, self.step_k = 2, self.s.k
            return
        self.c.torque_off()
        if self.phase_step == 5:
            # category 0: torque off and BRAKE_ENGAGE + DISABLE sent; wait for the brakes (those of
            # modules that answer) and the DISABLE answers, or the time they may take
            since = (self.s.k - self.step_k) * self.dt_s
            engaged = all(f & _BRAKE_FLAG for f, ok in zip(self.m.status_flags, self.m.feedback_seen) if ok)
            if (engaged and self.all_acked() and since >= profile.emulator.brake_engage_s) or (
                    since >= profile.emulator.brake_engage_s + self.ack_timeout_s):
                self.phase_step, self.step_k = 3, self.s.k
            return
        if self.phase_step == 2 and (self.all_acked() or (self.s.k - self.step_k) * self.dt_s > self.ack_timeout_s):
            self.phase_step, self.step_k = 3, self.s.k
        elif self.phase_step == 3 and self.s.k - self.step_k >= STOP_TAIL_CYCLES:
            # the log's last cycles show the modules disabled, braked and torque-free
            self.go(self.stop_target_state)
            self.s.log_event("state", "runtime", f"{self.state.value}: {self.reason}", self.state)
