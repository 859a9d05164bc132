"""The emulated modules as a participant on a CAN bus, stepped (lock-step) or free-running.

Lock-step: the scheduler calls service(t_k) after it has sent its frames of period k, then
advance_to(t_k+1); the emulator is still a separate bus participant (its own python-can bus
instance), it just runs when the scheduler lets it. Real time: run() loops on its own thread or
process, integrating the plant up to the clock's time whenever a frame arrives or 0.5 ms pass.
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

    def run(self, now_ns: Callable[[], int], stop: threading.Event, idle_timeout_s: float = 0.0005) -> None:
        """Free-running loop until `stop` is set: the real-time emulator."""
        truth_every_ns = self.arm.period_ns
        next_truth_ns = 0
        while not stop.is_set():
            frame = self.transport.receive(idle_timeout_s)
            now = now_ns()
            self.arm.advance_to(now)
            if frame is not None:
                self._send_all(self.arm.handle(frame.arbitration_id, frame.data, now))
            self._send_all(self.arm.periodic(now))
            if self.truth_sink is not None and now >= next_truth_ns:
                next_truth_ns = now + truth_every_ns
                self.truth_sink(now, self.arm.truth())
