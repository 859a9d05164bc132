"""A CANopen host's consumer of its devices' heartbeats (CiA 301 heartbeat consumer): once a device's
bring-up is done it must say NMT operational in a heartbeat, and then send one at most its limit
apart and stay operational. A device that stops, or says stopped or pre-operational, is lost; the
driver turns that into the protocol interface's DriveLost event with the text given here.
"""

from __future__ import annotations

from collections.abc import Sequence

NMT_OPERATIONAL = 0x05
NMT_STATE_NAMES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}


class HeartbeatWatch:
    """The heartbeats of devices 0..n-1 (a driver's own numbering), each with its limit in ns."""

    def __init__(self, timeouts_ns: Sequence[int]):
        n = len(timeouts_ns)
        self.timeout_ns = [int(t) for t in timeouts_ns]
        self.watching = [False] * n
        self.operational = [False] * n  # a heartbeat since the watch began said operational
        self.last_ns: list[int | None] = [None] * n
        self.lost = [False] * n

    def watch(self, i: int) -> None:
        """Device i's bring-up is done: from the next cycle on, its heartbeats are due."""
        self.watching[i], self.operational[i], self.last_ns[i], self.lost[i] = True, False, None, False

    def heard(self, i: int, state: int, arrival_ns: int) -> str | None:
        """A heartbeat of device i (state: its NMT state); the reason it is lost, once, if it
        says it is not operational."""
        if not self.watching[i]:
            return None
        if state == NMT_OPERATIONAL:
            self.operational[i] = True
        if not self.operational[i]:
            return None  # one sent before the device heard NMT start can still come; it does not count
        self.last_ns[i] = arrival_ns
        if state != NMT_OPERATIONAL and not self.lost[i]:
            self.lost[i] = True
            return f"NMT state {NMT_STATE_NAMES.get(state, f'0x{state:02X}')} (heartbeat), not operational"
        return None

    def overdue(self, i: int, now_ns: int) -> bool:
        """Device i, watched and not lost yet, has sent no heartbeat for longer than its limit (the
        watch starts at the first cycle after its bring-up)."""
        if not self.watching[i] or self.lost[i]:
            return False
        if self.last_ns[i] is None:
            self.last_ns[i] = now_ns
            return False
        return now_ns - self.last_ns[i] > self.timeout_ns[i]

    def due(self, now_ns: int) -> list[tuple[int, str]]:
        """The devices lost by now for want of a heartbeat, each once, with the reason."""
        lost = []
        for i in range(len(self.watching)):
            if self.overdue(i, now_ns):
                last = self.last_ns[i]
                self.lost[i] = True
                what = "operational " if not self.operational[i] else ""
                lost.append((i, f"no {what}heartbeat for {(now_ns - last) * 1e-6:.0f} ms (limit "
                                f"{self.timeout_ns[i] * 1e-6:.0f} ms)"))
        return lost
