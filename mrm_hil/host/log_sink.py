"""Where a session's records go: the MCAP log by default, or any sink a caller gives (replay's
comparison, a benchmark's timing, a live view), through one narrow interface.

A sink is made once the session knows its record types (they depend on the controller's terms)
by a factory `sink(record_types, metadata, attachments)`, and then gets `write(topic, t_ns,
values)` for every record, `drain()` (optional: everything but the end record is written) and
`close(final)` with the end record's metadata; `dropped_records` counts what a full channel
dropped. A sink that raises LogError makes the session stop the arm under control (exit 5).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from mrm_hil import __version__
from mrm_hil.io.clock import wall_time_ns
from mrm_hil.log import topics
from mrm_hil.log.writer import DEFAULT_BATCH_INTERVAL_NS, LogWriter

LOCKSTEP_LOG_BATCH_NS = 50_000_000  # log time a batch of records spans in lock-step (see mcap_sink)


class LogSink(Protocol):
    dropped_records: int

    def write(self, topic: str, t_ns: int, values: tuple) -> None: ...

    def close(self, final: dict) -> None: ...


#: sink(record_types, metadata, attachments) -> LogSink
SinkFactory = Callable[[dict, dict, dict], LogSink]


def record_types(session) -> dict:
    """The session's record types: /cycle with its controller's terms, /truth when emulated."""
    n = session.n
    return topics.session_record_types(n, session.controller.log_fields(), truth=session.emulate,
                                       cartesian_dim=3 if n == 3 else 2)


def session_metadata(session) -> dict:
    """The log's session metadata: what ran, on what, with which profile (replay rebuilds from it)."""
    profile, options = session.profile, session.options
    metadata = {
        "profile": profile.canonical_json(),
        "profile_name": profile.name,
        "profile_hash": profile.hash,
        "plant_hash": profile.plant_hash,
        "software_version": __version__,
        "controller": session.controller_name,
        "seed": str(options.seed),
        "lockstep": str(bool(options.lockstep)).lower(),
        "bus": session.log_channel,
        "emulated": str(bool(session.emulate)).lower(),
        "faults": json.dumps([f.text for f in session.faults]),
        "duration_s": repr(session.duration_s),
        "period_ns": str(session.period_ns),
        # Wall-clock time the log was opened (metadata only; 0 in lock-step, which must not
        # depend on the wall clock). Session time 0 is later: see the /events "clock" record.
        "start_wall_ns": "0" if options.lockstep else str(wall_time_ns()),
    }
    if session.emulate:
        from dataclasses import asdict

        from mrm_hil.emulator.build import true_drives

        metadata["emulator_true_drives"] = json.dumps([asdict(d) for d in true_drives(profile)])
    return metadata


def session_attachments(controller) -> dict:
    """The controller's calibration table (replay rebuilds the controller from it)."""
    table = getattr(controller, "calibration_bytes", None)
    return {"calibration.npz": table} if table else {}


def mcap_sink(path: Path, realtime: bool) -> SinkFactory:
    """The factory of the MCAP log at `path` (created, never overwritten: LogWriter refuses a path
    that exists)."""

    def make(types: dict, metadata: dict, attachments: dict) -> LogWriter:
        # Lock-step must lose nothing and stay reproducible, so it waits for the writer when the
        # channel is full; real time never blocks the loop: a full channel drops and counts.
        # Lock-step does not wait for the writer process to start (~0.1 s, a third of a 3 s
        # session's wall time): its records queue in the pipe meanwhile. Real time waits, so that
        # the start's CPU burst is over before the loop's first deadline.
        # Lock-step hands batches of 50 ms of log time to the writer instead of 10 ms: each pipe
        # write (waking the writer process) cost 30-50 us, 3-5 us a cycle; a crash of a lock-step
        # run is not a real arm's, and 50 ms of its log time is ~10 ms of wall time.
        return LogWriter(Path(path), types, metadata, attachments, on_full="drop" if realtime else "block",
                         wait_ready=realtime, batch_interval_ns=DEFAULT_BATCH_INTERVAL_NS if realtime else LOCKSTEP_LOG_BATCH_NS)

    return make


def write_cycle(log: LogSink, session, k: int, deadline: int, lateness: int, compute_ns: int, received: list) -> None:
    """One cycle's records: its frames on /can in the order of the cycle (read, then sent: replay
    groups them into cycles by that order), then its /cycle record."""
    channel, m = session.log_channel, session.measurement
    for raw in received:
        t = raw.timestamp_ns
        log.write(topics.TOPIC_CAN, t, (t, raw.arbitration_id, raw.is_extended, len(raw.data), raw.data, "rx", channel, raw.is_error_frame))
    for raw in session.hardware.sent:
        log.write(topics.TOPIC_CAN, deadline, (deadline, raw.arbitration_id, False, len(raw.data), raw.data, "tx", channel, False))
    terms = session.controller.log_values(session.commander.last_output)
    # q, qd, theta_m, torsion, u_sent, feedback_ok: fresh objects every cycle (Measurement.refresh, Commander.sent)
    record = (k, deadline, session.sample_t_ns, lateness, compute_ns, session.skipped, session.phases.state.value, m.q, m.qd,
              m.theta_m, m.torsion_rad, session.commander.u_sent, m.feedback_ok) + terms
    log.write(topics.TOPIC_CYCLE, deadline, record)
