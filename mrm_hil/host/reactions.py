"""How a session reacts to what goes wrong: a supervisor's verdict, an exception anywhere in a
cycle, a bus that carries nothing, a failed emulator, a log that cannot be written. Each ends in
the safest stop still possible (docs/SAFETY.md): a controlled stop under the hold law while the
measurements hold, brakes and torque off at once (category 0) when they do not, and when nothing
can be sent the modules' own command timeout. Never a motor left on a stale or foreign torque.

Reactions is the half of the PhaseMachine (host/phases.py) that changes phase for a fault; it
works on the machine's own state (state, exit_code, reason, phase_step, hold, stop bounds).
"""

from __future__ import annotations

from mrm_hil.control.factory import HoldController
from mrm_hil.errors import BusError, LogError, ModuleMissingError, MrmHilError, ProtocolError
from mrm_hil.host.states import SETUP_STATES as _SETUP_STATES
from mrm_hil.host.states import SessionState
from mrm_hil.host.supervisor import Decision, StopBounds, Verdict
from mrm_hil.protocol.types import Request


class Reactions:
    """The fault reactions of a PhaseMachine."""

    def react(self, decision: Decision) -> None:
        if decision.verdict is Verdict.bus_stop:
            raise BusError(decision.reason)
        if decision.verdict is Verdict.hold:
            if decision.reason == "implausible encoder step":
                return
            if self.state is SessionState.running:
                self.s.log_event("warning", "safety", decision.reason)
                self.hold = HoldController(self.profile, self.m.motor_positions())
                self.enter(SessionState.holding, decision.reason)
            return
        if self.state is SessionState.stopping:
            self.escalate(decision)
            return
        if self.state in (SessionState.stopped, SessionState.faulted):
            return
        code = 3 if decision.reason == self.m.bus_fault_reason else 4
        if self.state in _SETUP_STATES:
            self.stop_from_setup(SessionState.faulted, code, decision.reason, decision.cause)
            return
        self.begin_stop(SessionState.faulted, code, decision.reason, decision.cause)

    def escalate(self, decision: Decision) -> None:
        """A stop verdict during a controlled stop: the stop itself went wrong (it sped the arm up,
        a module was lost, the torques disagree with the encoders), so nothing is held any more:
        brakes and torque off at once. The cause that began the stop does not count again, except
        a speed or position limit, whose bounds are those at the stop's start."""
        if self.category0 or decision.verdict is not Verdict.stop:
            return
        if decision.cause and decision.cause == self.stop_cause and decision.cause[0] not in ("speed", "position"):
            return
        self.category0_stop(decision.reason)

    def category0_stop(self, reason: str) -> None:
        self.category0 = True
        if self.exit_code == 0:
            self.exit_code = 4
        self.reason = f"{self.reason}; then {reason}: brakes engaged and torque off at once (category 0)"
        self.stop_target_state = SessionState.faulted
        self.s.log_event("fault", "safety", f"{reason}: category 0 stop (brakes engaged and torque off at once)")
        self.cut_torque()

    def cut_torque(self) -> None:
        """Zero torque and no enable bit from this cycle's command on; BRAKE_ENGAGE and DISABLE to
        every module; the stop then waits for the brakes (phase step 5)."""
        self.c.torque_off()
        self.awaiting = {}
        for i in range(self.n):
            self.control(i, Request.BRAKE_ENGAGE)
            self.control(i, Request.DISABLE)
        self.phase_step, self.step_k = 5, self.s.k

    def stop_from_setup(self, final: SessionState, exit_code: int, reason: str, cause: tuple = ()) -> None:
        """End the session from discovery, homing or enabling. Until BRAKE_RELEASE went out the
        brakes hold the arm: torque off, BRAKE_ENGAGE and DISABLE, and leave (the brakes are
        never released). After it the arm may be free: a controlled stop like a running one."""
        if self.brake_release_sent:
            self.begin_stop(final, exit_code, reason, cause)
            return
        self.stop_now(exit_code, reason, final)

    def stop_now(self, exit_code: int, reason: str, final: SessionState = SessionState.faulted) -> None:
        """Brakes and torque off at once, from any state but stopping: nothing is left to hold the
        arm with (set-up before the brakes were released, a failed measurement or emulator)."""
        self.exit_code, self.reason = exit_code, reason
        self.stop_target_state = final
        if final is SessionState.faulted:
            self.s.log_event("fault", "safety", reason)
        self.enter(SessionState.stopping, reason)
        self.stop_bounds, self.stop_cause = None, ()
        self.category0 = True  # there is no gentler stop to escalate from
        self.cut_torque()

    def begin_stop(self, final: SessionState, exit_code: int, reason: str, cause: tuple = ()) -> None:
        self.exit_code, self.reason = exit_code, reason
        self.stop_target_state = final
        if final is SessionState.faulted:
            self.s.log_event("fault", "safety", reason)
        # Category 1: ramp the motion to rest under the hold law, then brake, then torque off.
        self.hold = HoldController(self.profile, self.m.motor_positions())
        self.enter(SessionState.stopping, reason)
        # supervised while it runs: no faster and no further out than the arm was at its start
        self.stop_bounds = StopBounds(self.profile, self.m.q, self.m.qd, self.stop_reaction_cycles)
        self.stop_cause = cause

    def fault_in_cycle(self, error: BaseException, measured: bool) -> None:
        """An exception inside the cycle becomes the safest stop the bus still allows. measured:
        the cycle's measurements are valid (the failure came later, in the phase logic or the
        controller), so a controlled stop can hold the arm; otherwise brakes and torque off now."""
        if isinstance(error, LogError):
            self.on_log_failure(error)
            return
        if isinstance(error, ModuleMissingError):
            code, reason = 3, str(error)
        elif isinstance(error, BusError):
            # bus-off or a receive failure: the bus carries nothing, so nothing can be sent
            self.abandon(3, str(error))
            return
        elif isinstance(error, MrmHilError):
            code, reason = (4 if isinstance(error, ProtocolError) else error.exit_code), str(error)
        else:
            code, reason = 4, f"internal error in the {self.state.value} cycle: {type(error).__name__}: {error}"
            import traceback

            self.s.log_event("fault", "runtime", "".join(traceback.format_exception(error)).strip()[-4000:])
        if self.state is SessionState.stopping:
            if not self.category0:
                self.category0_stop(reason)
            return
        if self.state in (SessionState.stopped, SessionState.faulted):
            return
        if self.state in _SETUP_STATES:
            self.stop_from_setup(SessionState.faulted, code, reason)
        elif measured:
            self.begin_stop(SessionState.faulted, code, reason)
            try:
                # this cycle's command already comes from the hold law, not from what failed
                self.c.command_from(self.hold, enable=True)
            except Exception:  # noqa: BLE001 - the hold law itself failed: no gentler stop is left
                self.category0_stop("the hold law failed too")
        else:
            self.stop_now(code, reason)

    def abandon(self, code: int, reason: str) -> None:
        """Nothing can be sent (bus-off, a failing send): say so and end. The modules' own command
        timeout is the last line: each brakes and turns its torque off by itself."""
        self.abandoned = True
        if self.exit_code == 0 or self.state not in (SessionState.stopping,):
            self.exit_code = code
        text = f"{reason}; nothing can be sent on the bus: the modules brake on their own command timeout"
        self.reason = text if self.state is not SessionState.stopping or not self.reason else f"{self.reason}; then {text}"
        self.fail(SessionState.faulted, self.exit_code, self.reason)

    def emulator_failed(self, failure: str) -> None:
        """The in-process emulator (the arm, in lock-step) raised (failure: what, in one line): it
        is not serviced any more, and the session ends as it would with failed hardware: brakes
        and torque off at once."""
        self.emu_failure = failure
        if self.state in (SessionState.stopped, SessionState.faulted):
            return
        if self.state is SessionState.stopping:
            if not self.category0:
                self.category0_stop(self.emu_failure)
            if self.exit_code in (0, 4):
                self.exit_code = 3
            return
        self.stop_now(3, self.emu_failure)

    def on_log_failure(self, error: BaseException) -> None:
        """The log cannot be written: the loop goes on without it and stops the arm under control
        (exit 5). Never an abandoned arm because a disk filled up or the writer died."""
        if self.s.log_failure is not None:
            return
        self.s.log_failure = str(error)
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
            self.stop_from_setup(SessionState.faulted, 5, reason)
        else:
            self.begin_stop(SessionState.faulted, 5, reason)

    def fail(self, state: SessionState, code: int, reason: str) -> None:
        """The session ends here (a failure outside the cycle's own handling, or nothing can be sent)."""
        self.exit_code, self.reason = code, reason
        self.s.log_event("fault", "runtime", reason, state)
        self.go(state)
