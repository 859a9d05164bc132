"""Waiting for events, never for a time: what the tests of processes and buses share.

A test that waits for another process waits for something that process does (a line on a pipe,
a frame on the bus, a file appearing, a cycle counter it publishes), with a generous timeout that
only a broken program reaches: a machine under load is slow, but what is awaited does come.

- EVENT_TIMEOUT_S: the one timeout of such waits.
- wait_until(predicate, what): poll a predicate until it holds (AssertionError naming `what`).
- LineReader(pipe): a thread that reads a child's text pipe; wait_for(text) blocks until a line
  holding it was read; text() is all that was read (the pipe is read to its end in the thread,
  so a chatty child never blocks on a full pipe).
- kill_if_running(proc): a child the test is done with, killed and reaped if it still runs.
- free_udp_port(): a UDP port no socket on this machine is bound to (the kernel's choice), so two
  tests (two xdist workers, or two pytest runs side by side) never share a udp_multicast bus.
- observed_cli(progress, *args) / read_progress(progress): `mrm-hil ARGS` in a child process
  that also publishes, in the 8-byte file `progress`, the period index of the last cycle the
  session handed to its log writer and the session's state (an observer wrapped around
  Session._write_cycle, nothing else changed): a test waits for "running for N cycles" and, after
  a SIGKILL, knows how many cycles the session had produced.
"""

from __future__ import annotations

import os
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import IO, Callable

EVENT_TIMEOUT_S = 120.0

_handed_out: set[int] = set()


def wait_until(predicate: Callable[[], object], what: str, timeout_s: float = EVENT_TIMEOUT_S, poll_s: float = 0.02,
               alive: Callable[[], bool] | None = None):
    """predicate()'s first truthy value; AssertionError after timeout_s, or at once when alive()
    turns False (the process awaited has ended: what it did not do by then it will never do)."""
    end = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if alive is not None and not alive():
            value = predicate()  # what it did just before it ended
            if value:
                return value
            raise AssertionError(f"{what}: the process ended first")
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not within {timeout_s:g} s")
        time.sleep(poll_s)


class LineReader:
    """Reads a text pipe to its end on a daemon thread; lines are kept in order."""

    def __init__(self, pipe: IO[str]):
        self._lines: list[str] = []
        self._cond = threading.Condition()
        self._eof = False
        self._thread = threading.Thread(target=self._read, args=(pipe,), daemon=True)
        self._thread.start()

    def _read(self, pipe: IO[str]) -> None:
        try:
            for line in pipe:
                with self._cond:
                    self._lines.append(line)
                    self._cond.notify_all()
        finally:
            with self._cond:
                self._eof = True
                self._cond.notify_all()

    def wait_for(self, text: str, timeout_s: float = EVENT_TIMEOUT_S, after: int = 0) -> int:
        """Index of the first line from `after` on that holds `text`; AssertionError (with all
        that was read) if the pipe ends or timeout_s passes first."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for i in range(after, len(self._lines)):
                    if text in self._lines[i]:
                        return i
                left = end - time.monotonic()
                if self._eof or left <= 0:
                    why = "the pipe ended" if self._eof else f"not within {timeout_s:g} s"
                    raise AssertionError(f"no line with {text!r} ({why}):\n" + "".join(self._lines))
                self._cond.wait(left)

    def join(self, timeout_s: float = EVENT_TIMEOUT_S) -> None:
        self._thread.join(timeout_s)

    def text(self) -> str:
        with self._cond:
            return "".join(self._lines)


def kill_if_running(proc) -> None:
    """A child process the test is done with: killed and reaped if it still runs (a failed test's
    finally must not leave it behind)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def free_udp_port() -> int:
    """A port the kernel reports free for UDP on every address right now (bound to port 0 and
    let go), never the same twice in this process."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("", 0))
            port = s.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port
    raise RuntimeError("no free UDP port")


# ------------------------------------------------------------------ an observed `mrm-hil` process

_OBSERVER = Path(__file__).with_name("_observed_cli.py")
_STATES = ("init", "discovering", "homing", "enabling", "running", "holding", "stopping", "stopped", "faulted")


def observed_cli(progress: Path, *args: str) -> list[str]:
    """The command line of `mrm-hil ARGS` publishing its progress in `progress` (see above)."""
    return [sys.executable, str(_OBSERVER), str(progress), *args]


def read_progress(progress: Path) -> tuple[int, str] | None:
    """(period index of the last cycle handed to the log writer, session state), or None before
    the first cycle."""
    try:
        with open(progress, "rb") as f:
            data = f.read(8)
            while True:  # the child writes 8 bytes at once; read until two reads agree
                f.seek(0)
                again = f.read(8)
                if again == data:
                    break
                data = again
    except FileNotFoundError:
        return None
    if len(data) < 8:
        return None
    (word,) = struct.unpack("<q", data)
    if word < 0:
        return None
    return word >> 4, _STATES[word & 0xF]


def wait_running(progress: Path, proc, cycles: int, what: str = "session") -> int:
    """Block until the observed session has run `cycles` cycles in its running phase; the period
    index of the cycle seen then. Fails at once if the process ends first."""
    first: list[int] = []

    def running_long_enough():
        p = read_progress(progress)
        if p is None or p[1] != "running":
            return None
        if not first:
            first.append(p[0])
        return p[0] if p[0] - first[0] >= cycles else None

    return wait_until(running_long_enough, f"{what} running for {cycles} cycles", alive=lambda: proc.poll() is None)


def process_is_idle_in_a_wait(pid: int) -> bool | None:
    """Every thread of process `pid` blocked in a futex wait (Linux /proc): e.g. a program parked in
    its receive loop. None where /proc cannot tell."""
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
        return all("futex" in Path(f"/proc/{pid}/task/{t}/wchan").read_text() for t in tasks)
    except OSError:
        return None
