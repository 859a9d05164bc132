"""The arm as a session sees it, in the shape ros2_control made familiar: a hardware interface with
a lifecycle (`open`, `close`), `read(t)` for the answers to the last command and `write(t, ...)`
for the next one. Behind it, the protocol's HostLink on a python-can bus; the session never
builds, sends or reads a frame itself.

EmulatedArmRunner is the in-process emulated arm on the same bus (its own bus participant): in
lock-step the session services and advances it exactly one period per cycle, in real time it runs
on a thread of its own.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

from mrm_hil.io.transport import RawFrame, Transport
from mrm_hil.protocol.host import OutFrame


class BusHardware:
    """A HostLink on a bus: the frames of a cycle out and in, the answers' receive window."""

    def __init__(self, profile, link, clock, interface: str, channel: str, *, transport=None, zero_copy: bool = True):
        """transport: an object with Transport's send / receive / drain / close used instead of
        opening the bus (replay, bus-fault doubles)."""
        self.profile = profile
        self.link = link
        self.clock = clock
        self.interface, self.channel = interface, channel
        self._injected_transport = transport
        self._zero_copy = zero_copy
        self.transport = None
        self.sent: list[RawFrame] = []  # this cycle's frames, as the bus stamped them
        self.command_ns = 0  # when the last command went out: the drives sampled then
        self._carried: list[RawFrame] = []  # read at the session's start, for its first cycle
        self._window_ns = int(profile.bus.receive_window_s * 1e9)

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> None:
        if self._injected_transport is not None:
            self.transport = self._injected_transport
            return
        bus = self.profile.bus
        self.transport = Transport(
            self.interface, self.channel, bus.bitrate_bps, self.clock.now_ns, receive_ids=self.link.receive_ids,
            zero_copy=self._zero_copy, busy_poll=bus.busy_poll and self.interface != "virtual",
        )

    @property
    def warnings(self) -> Sequence[str]:
        """What the bus said on opening (udp_multicast opened to the LAN); a test double may say nothing."""
        return getattr(self.transport, "warnings", ())

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def discard_before_start(self) -> int:
        """At session time 0 (the clock just restarted): drop the frames that arrived before it
        (other nodes' periodic frames, queued while the session set up: stamped before time 0,
        no log time can hold them) and keep any later one for the first read; returns how many
        were dropped."""
        frames = self.transport.drain()
        self._carried = [f for f in frames if f.timestamp_ns >= 0]
        return len(frames) - len(self._carried)

    # ----------------------------------------------------------------- a cycle
    def read(self, deadline_ns: int) -> list[RawFrame]:
        """The frames that arrived since the last read. In real time, while the last command's
        answers are not all in, it waits for them until the receive window after the command
        (normally over: they arrived while the loop slept); lock-step takes what is there. It
        begins the cycle: what the cycle sends is collected from here (a cycle may send nothing)."""
        self.sent = []
        if not self.clock.is_realtime:
            return self.transport.drain()
        frames = self.transport.drain()
        if self._carried:
            frames, self._carried = self._carried + frames, []
        expected = self.link.answers_per_cycle
        # only the last command's answers count: an older one (late, or its counter aliasing after
        # a stall) must not end the wait
        current, t_cmd = self.link.is_current_answer, self.command_ns
        answers = sum(1 for f in frames if current(f.arbitration_id, f.data, f.timestamp_ns, t_cmd))
        window_end = t_cmd + self._window_ns
        while answers < expected:
            remaining = (window_end - self.clock.now_ns()) * 1e-9
            if remaining <= 0:
                break
            frame = self.transport.receive(remaining)
            if frame is None:
                break
            frames.append(frame)
            if current(frame.arbitration_id, frame.data, frame.timestamp_ns, t_cmd):
                answers += 1
        if answers >= expected:
            frames.extend(self.transport.drain())
        return frames

    def write(self, deadline_ns: int, torque_nm: Sequence[float], enable: Sequence[bool],
              command_sent: Callable[[], None]) -> None:
        """The cycle's command (motor-side torques; the drives sample when it arrives), then the
        queued requests and the host's periodic frames. command_sent() runs once the command is
        on the bus (what the session records as sent, only if it was)."""
        link = self.link
        for frame in link.command_frames(torque_nm, enable):
            self._send(frame)
        self.command_ns = self.sent[0].timestamp_ns  # no answer to it can have arrived earlier
        command_sent()
        for frame in link.request_frames():
            self._send(frame)
        for frame in link.heartbeat_frames(deadline_ns):
            self._send(frame)

    def request(self, joint: int, request, argument: int = 0) -> int:
        """Queue a bring-up or stop step for one drive (sent with the next write); its ticket."""
        return self.link.request(joint, request, argument)

    def _send(self, frame: OutFrame) -> None:
        self.sent.append(self.transport.send(*frame))


class EmulatedArmRunner:
    """The in-process emulated arm, its own participant on the session's bus."""

    def __init__(self, profile, options, faults, clock, interface: str, channel: str, truth_sink):
        from mrm_hil.emulator.arm import EmulatedArm
        from mrm_hil.emulator.node import EmulatorNode

        arm = EmulatedArm(profile, options.seed, faults, human=options.human)
        transport = Transport(interface, channel, profile.bus.bitrate_bps, clock.now_ns, zero_copy=options.zero_copy_bus)
        self.node = EmulatorNode(arm, transport, truth_sink)
        self.clock = clock
        self.failure: str | None = None  # the emulator raised: it is not serviced any more
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start_realtime(self) -> None:
        """Run on a thread of its own, answering while the session's loop waits."""
        self._thread = threading.Thread(target=self.node.run, args=(self.clock.now_ns, self._stop), name="emulator",
                                        daemon=True)
        self._thread.start()

    def fail(self, error: BaseException) -> str:
        self.failure = f"emulator: {type(error).__name__}: {error}"
        return self.failure

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.node.transport.close()
