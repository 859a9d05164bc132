"""Opt-in real-time features of the host process; each degrades to a warning where refused.

SCHED_FIFO priority, mlockall, CPU affinity and 1 ns timer slack are Linux facilities: on this
VM some are refused (no CAP_SYS_NICE in a container, for instance), and a refusal must not stop
a session, only be said.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RealtimeOptions:
    fifo_priority: int | None = None  # 1..99, SCHED_FIFO
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE)
    cpu: int | None = None  # pin the control thread's process to one CPU
    timer_slack_1ns: bool = False
    gc_freeze: bool = True  # gc.freeze() + gc.disable() inside the loop


def _libc():
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else None


def apply_realtime_options(opts: RealtimeOptions) -> list[str]:
    """Apply what can be applied; return one warning line per feature the system refused."""
    warnings: list[str] = []
    libc = _libc()
    if opts.timer_slack_1ns:
        if libc is None or libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) != 0:
            warnings.append(f"timer slack 1 ns refused (errno {ctypes.get_errno()})")
    if opts.lock_memory:
        if libc is None or libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            warnings.append(f"mlockall refused (errno {ctypes.get_errno()}): pages may fault in the loop")
    if opts.cpu is not None:
        try:
            os.sched_setaffinity(0, {opts.cpu})
        except (OSError, ValueError) as e:
            warnings.append(f"CPU affinity {opts.cpu} refused: {e}")
    if opts.fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.fifo_priority))
        except (OSError, ValueError, AttributeError) as e:
            warnings.append(f"SCHED_FIFO priority {opts.fifo_priority} refused: {e}")
    return warnings


PR_GET_TIMERSLACK = 30


def get_timer_slack_ns() -> int | None:
    """This thread's timer slack in ns (None where prctl is not available)."""
    libc = _libc()
    if libc is None:
        return None
    value = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return None if value < 0 else int(value)


def set_timer_slack_ns(ns: int | None) -> bool:
    """Set this thread's timer slack (>= 1 ns; None does nothing); True if the system took it."""
    if ns is None:
        return False
    libc = _libc()
    return libc is not None and libc.prctl(PR_SET_TIMERSLACK, max(1, int(ns)), 0, 0, 0) == 0


def describe_realtime() -> dict:
    """What the process runs with now: scheduling policy and priority, CPUs, timer slack."""
    out: dict = {}
    try:
        policy = os.sched_getscheduler(0)
        names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)}
        out["policy"] = names.get(policy, str(policy))
        out["priority"] = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        pass
    try:
        out["cpus"] = sorted(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        pass
    out["timer_slack_ns"] = get_timer_slack_ns()
    return out
