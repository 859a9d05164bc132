"""The only place in mrm-hil that reads time. Integer nanoseconds throughout, as MCAP uses.

Two clocks share one interface:
- RealTimeClock: absolute deadlines on CLOCK_MONOTONIC; sleeps until a spin window before the
  deadline, then spins, because time.sleep alone wakes ~50-100 us late on these VMs. A spin
  window of a whole period or more never sleeps: the loop keeps its CPU busy (a dedicated core),
  which on these VMs halves the compute of every cycle.
- SteppedClock: lock-step; time moves only when the scheduler waits for the next deadline, so a
  run depends on nothing but its inputs. Tests inject late wake-ups through `lateness_ns`.
"""

from __future__ import annotations

import time
from typing import Callable, Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...

    def wait_until(self, deadline_ns: int) -> int:
        """Block until deadline_ns (session time); return the session time of the wake-up."""
        ...

    @property
    def is_realtime(self) -> bool: ...


_PURE_SPIN_NS = 20_000  # the end of the spin window: no syscalls


class RealTimeClock:
    """Session time = CLOCK_MONOTONIC minus the session's start, in ns."""

    is_realtime = True

    def __init__(self, spin_window_ns: int = 200_000):
        if spin_window_ns < 0:
            raise ValueError("spin_window_ns must be >= 0")
        self.spin_window_ns = spin_window_ns
        self.yield_gil = False  # set when another thread of this process needs the GIL meanwhile
        self._origin_ns = time.monotonic_ns()

    def restart(self) -> None:
        """Session time 0 is now (called when the loop starts, after the set-up's slow parts)."""
        self._origin_ns = time.monotonic_ns()

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._origin_ns

    def wait_until(self, deadline_ns: int) -> int:
        target = deadline_ns + self._origin_ns
        sleep_until = target - self.spin_window_ns
        now = time.monotonic_ns()
        if now < sleep_until:
            time.sleep((sleep_until - now) * 1e-9)
        # Busy the rest of the way, syscall-free for sub-microsecond wake precision: on these VMs
        # a vCPU that idled ran the next cycle's work ~2x slower (docs/TARGETS.md, "Busy wait"). With
        # yield_gil (an emulator thread in this process), sleep(0) hands it the GIL until the
        # last stretch: a pure spin keeps it for up to the 5 ms switch interval. (sleep(0) is a
        # scheduling point: without another thread it only let other processes in, 5x the skips.)
        if self.yield_gil:
            yield_until = target - _PURE_SPIN_NS
            while (now := time.monotonic_ns()) < yield_until:
                time.sleep(0)
        while (now := time.monotonic_ns()) < target:
            pass
        return now - self._origin_ns


class SteppedClock:
    """Lock-step clock: wait_until jumps to the deadline (plus injected lateness)."""

    is_realtime = False

    def __init__(self, lateness_ns: Callable[[int], int] | None = None):
        self._now_ns = 0
        self._lateness_ns = lateness_ns

    def now_ns(self) -> int:
        return self._now_ns

    def restart(self) -> None:
        """Lock-step time starts at 0 anyway."""

    def advance(self, duration_ns: int) -> None:
        """Let time pass inside a cycle (a test double's compute time)."""
        self._now_ns += duration_ns

    def wait_until(self, deadline_ns: int) -> int:
        late = self._lateness_ns(deadline_ns) if self._lateness_ns else 0
        self._now_ns = max(self._now_ns, deadline_ns + late)
        return self._now_ns


def wall_time_ns() -> int:
    """Wall-clock time for metadata only (session start); never used for control or log times."""
    return time.time_ns()


def perf_ns() -> int:
    """A monotonic counter for measuring compute time (reported, never used to decide anything)."""
    return time.perf_counter_ns()
