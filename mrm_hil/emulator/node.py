"""The emulated modules as a participant on a CAN bus, stepped (lock-step) or free-running.

Lock-step: the scheduler calls service(t_k) after it has sent its frames of period k, then
advance_to(t_k+1); the emulator is still a separate bus participant (its own python-can bus
instance), it just runs when the scheduler lets it. Real time: run() is the one loop, on a thread
beside a session or in the emulator process (`mrm-hil emulate`, with hooks of its own), integrating
the plant up to the clock's time whenever a frame arrives or the idle timeout passes.
"""

from __future__ import annotations

import threading
from typing import Callable

from mrm_hil.emulator.arm import EmulatedArm
from mrm_hil.io.transport import Transport

TruthSink = Callable[[int, tuple], None]


class EmulatorNode:
    def __init__(self, arm: EmulatedArm, transport: Transport, truth_sink: TruthSink | None = None):
        self.arm = arm
        self.transport = transport
        self.truth_sink = truth_sink

    def _send_all(self, frames) -> None:
        if frames:
            self.transport.send_all(frames)

    def service(self, now_ns: int) -> None:
        """Handle every frame waiting on the bus at now_ns and send the answers (lock-step)."""
        arm = self.arm
        out = []
        for frame in self.transport.drain():
            out += arm.handle(frame.arbitration_id, frame.data, now_ns)
        out += arm.periodic(now_ns)
        self._send_all(out)  # all at once: in lock-step they leave at the same instant
        if self.truth_sink is not None:
            self.truth_sink(now_ns, self.arm.truth())

    def advance_to(self, t_ns: int) -> None:
        self.arm.advance_to(t_ns)

    def run(self, now_ns: Callable[[], int], stop: threading.Event, idle_timeout_s: float = 0.0005,
            hooks: "LoopHooks | None" = None) -> None:
        """The one real-time emulator loop, until `stop` is set: in a thread beside a session, or
        in `mrm-hil emulate` (emulator/process.py, whose hooks follow host sessions, write its
        truth and poll ahead of the next command). Every frame waiting is answered with the plant
        advanced to the time it is handled; then the periodic frames; the truth once a period.
        A turn answers frames for at most one period: behind a backlog (after a stall, or a host
        faster than this loop) the modules' state reports and the truth still go out every period
        instead of waiting until the backlog is gone (a module's fault reached a host late)."""
        arm, transport = self.arm, self.transport
        receive = hooks.receive if hooks is not None else transport.receive
        truth_every_ns = arm.period_ns
        next_truth_ns = 0
        last = now_ns()
        while not stop.is_set():
            frame = receive(idle_timeout_s)
            now = turn_ns = now_ns()
            if hooks is not None:
                hooks.woke(now, now - last)
            last = now
            arm.advance_to(now)
            while frame is not None:
                if not frame.is_error_frame:
                    if hooks is not None:
                        # the host's clock is read off the frame's arrival (kernel timestamp where the
                        # bus has one), not off when this loop got to it: a stall here must not move it
                        hooks.frame(frame, min(frame.timestamp_ns, now), now)
                    self._send_all(arm.handle(frame.arbitration_id, frame.data, now))
                if now - turn_ns >= truth_every_ns:
                    break  # the rest in the next turn, after this period's reports
                frame = transport.receive(0.0)
                if frame is not None:
                    now = now_ns()  # each frame is answered with the plant as it is when handled
                    arm.advance_to(now)
            self._send_all(arm.periodic(now))
            if self.truth_sink is not None and now >= next_truth_ns:
                next_truth_ns = now + truth_every_ns
                self.truth_sink(now, arm.truth())
            if hooks is not None:
                hooks.tick(now)


class LoopHooks:
    """What an owner adds to the real-time loop (EmulatorNode.run); these do nothing."""

    def receive(self, idle_timeout_s: float):
        """The next frame, waiting up to idle_timeout_s (an owner may poll instead)."""
        raise NotImplementedError

    def woke(self, now_ns: int, since_last_ns: int) -> None:
        """The loop woke at now_ns, since_last_ns after it last did."""

    def frame(self, frame, arrived_ns: int, now_ns: int) -> None:
        """A frame is about to be answered."""

    def tick(self, now_ns: int) -> None:
        """One turn of the loop is done."""
