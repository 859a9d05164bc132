"""What a session is asked (SessionOptions) and what it answers (SessionResult)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mrm_hil.config import Profile
from mrm_hil.fault_specs import FaultSpec
from mrm_hil.host.states import SessionState
from mrm_hil.io.realtime import RealtimeOptions
from mrm_hil.io.transport import parse_bus_spec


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


def live_status(session, lateness_ns: int, compute_ns: int) -> dict:
    """What a live status display shows of a running session (its status_sink gets it)."""
    out = session.commander.last_output
    return {
        "period_index": session.k,
        "cycles": session.cycles,
        "state": session.phases.state.value,
        "rate_hz": session.profile.control.rate_hz,
        "wake_lateness_us": lateness_ns / 1e3,
        "compute_us": compute_ns / 1e3,
        "wake_lateness_max_us": session.lateness_max_ns / 1e3,
        "compute_max_us": session.compute_max_ns / 1e3,
        "overruns": session.skipped,
        "force_n": getattr(out, "interaction_force_n", None) if out is not None else None,
        "feedback_lost": [j.lost_total for j in session.supervisor.counters.joints],
    }


def session_stats(session) -> dict:
    """The session's counters: in its result and its log's end record."""
    c = session.supervisor.counters
    return {
        "cycles": session.cycles,
        "skipped_periods": session.skipped,
        "feedback_lost": [j.lost_total for j in c.joints],
        "frames_rejected": [j.rejected_total for j in c.joints],
        "crc_errors": [j.crc_errors for j in c.joints],
        "implausible_samples": [j.implausible_total for j in c.joints],
        "torque_saturated_cycles": [j.saturated_total for j in c.joints],
        "nonfinite_outputs": c.nonfinite_total,
        "command_held_cycles": session.commander.command_held_cycles,
        "loop_wall_s": getattr(session, "loop_wall_s", None),
        "max_estimated_force_n": session.commander.max_force_n,
    }
