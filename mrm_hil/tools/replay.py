"""Replay a session log offline through the runtime's own code and compare every cycle.

The feedback a session received (/can rx) is fed back, cycle by cycle, into a real
:class:`mrm_hil.host.session.Session` built from the log: the logged, resolved profile (metadata
"mrm_hil" key "profile"), the logged controller, the calibration table attached to the log
("calibration.npz", when present), a :class:`~mrm_hil.io.clock.SteppedClock`, and period_plan = the
logged period indices (so a real-time log's skipped periods are skipped again). Frame decoding,
supervision, the phase logic, the estimator and the controller all run exactly as they did; no
bus is opened and no emulator runs.

Every recomputed /cycle record is compared with the logged one, field by field: every field
except the wall-clock timing (wake_lateness_ns, compute_ns). The frames the replayed host sends
(/can tx: torque commands, control requests, heartbeats) are compared too. Equality is exact:
two floats are equal when == holds, and NaN equals NaN. A lock-step log replays bit for bit.

Grouping of the logged frames into cycles: the runtime logs each cycle's frames in the cycle's
order, the rx frames it read, then the tx frames it sent (stamped with the cycle's t_ns), so in
file order a cycle's frames are the rx frames up to its first tx frame, then its tx frames. This
is exact for real-time logs too, whatever the frames' arrival stamps (a frame that arrived while
cycle k computed is read, and logged, by cycle k+1).

What-if replays: overrides (e.g. "controllers.pd.stiffness_nm_per_rad=300") change the profile
through Profile.with_overrides before the session is built; the report then names the first
cycle and field where the changed session departs from the log. The measurements stay the
logged ones (open loop): a replay answers "what would the controller have commanded", not "what
would the arm have done".

Errors: LogError for a log that cannot be replayed (unreadable, no /cycle or /can, a stored
profile or calibration this version cannot read, a field list that differs from what the
runtime records now); ConfigError for a bad override and for a logged controller the registry
cannot build (mrm_hil/control/registry.py: an injected one, an unknown name, a plugin that is
not importable here); a MODULE:ATTR plugin is imported again (from sys.path).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mrm_hil.errors import ConfigError, LogError, MrmHilError
from mrm_hil.log import topics
from mrm_hil.log.reader import LogFile, open_log
from mrm_hil.io.transport import RawFrame

__all__ = [
    "EXCLUDED_FIELDS",
    "EXIT_DIFFERS",
    "FieldReport",
    "ReplayReport",
    "parse_overrides",
    "replay_log",
    "render_report",
]

EXCLUDED_FIELDS = ("wake_lateness_ns", "compute_ns", "sample_t_ns")  # wall-clock timing: not recomputable
EXIT_DIFFERS = 1  # `mrm-hil replay` exit code when the replay departs from the log


# ------------------------------------------------------------------------------ overrides


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """["controllers.pd.stiffness_nm_per_rad=300", ...] -> nested dict for Profile.with_overrides.
    The value is read as JSON when it parses (numbers, true/false, lists), else as a string."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        parts = key.split(".")
        if not sep or not key or any(not p for p in parts) or not raw.strip():
            raise ConfigError(f"--set {item!r}: expected KEY.PATH=VALUE, e.g. controllers.pd.stiffness_nm_per_rad=300")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw.strip()
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"--set {item!r}: must be a finite number")
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: {p} was set to a value above")
            node = nxt
        if isinstance(node.get(parts[-1]), dict):
            raise ConfigError(f"--set {item!r}: {key} is a table, set one of its keys")
        node[parts[-1]] = value
    return out


# --------------------------------------------------------------------------------- report


@dataclass
class FieldReport:
    """How one /cycle field of the replay compares with the log."""

    name: str
    kind: str
    unit: str
    differing_cycles: int = 0
    max_deviation: float | None = 0.0  # None: a string field (no numeric deviation)
    first_period_index: int | None = None

    def to_dict(self) -> dict[str, Any]:
        dev = self.max_deviation
        return {
            "field": self.name,
            "unit": self.unit,
            "differing_cycles": self.differing_cycles,
            "max_deviation": None if dev is None or not math.isfinite(dev) else dev,
            "max_deviation_text": _dev_text(dev, self.differing_cycles),
            "first_period_index": self.first_period_index,
        }


def _dev_text(dev: float | None, n: int) -> str:
    if dev is None:
        return "differs" if n else "0"
    if math.isinf(dev):
        return "inf (NaN vs number, or length)"
    return repr(dev) if dev else "0"


@dataclass
class ReplayReport:
    log: str
    profile: str
    controller: str
    lockstep: bool
    overrides: tuple[str, ...]
    cycles_logged: int
    cycles_replayed: int = 0
    cycles_compared: int = 0
    fields: list[FieldReport] = field(default_factory=list)
    excluded_fields: tuple[str, ...] = EXCLUDED_FIELDS
    first_difference: dict[str, Any] | None = None
    tx_frames_compared: int = 0
    tx_first_difference: dict[str, Any] | None = None
    end: str = ""
    replayed_state: str = ""
    notes: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def identical(self) -> bool:
        return (
            self.first_difference is None
            and self.tx_first_difference is None
            and self.cycles_compared == self.cycles_logged == self.cycles_replayed
        )

    @property
    def exit_code(self) -> int:
        return 0 if self.identical else EXIT_DIFFERS

    @property
    def max_deviation(self) -> float:
        """The largest numeric deviation over every compared field (0.0 when identical)."""
        devs = [f.max_deviation for f in self.fields if f.max_deviation is not None]
        return max(devs, default=0.0)

    @property
    def cycles_per_s(self) -> float:
        return self.cycles_replayed / self.elapsed_s if self.elapsed_s > 0 else float("inf")

    def one_line(self) -> str:
        """Why the replay is not identical (or that it is)."""
        if self.identical:
            return f"replay identical to the log: {self.cycles_compared} cycles, max deviation 0"
        d = self.first_difference
        if d is not None:
            where = f"{d['field']}[{d['element']}]" if d.get("element") is not None else d["field"]
            return (
                f"replay differs from the log: first at cycle {d['cycle']} (period {d['period_index']}, "
                f"t {d['t_s']:.3f} s), field {where}: logged {d['logged']!r}, replayed {d['replayed']!r}"
            )
        t = self.tx_first_difference
        if t is not None:
            return f"replay differs from the log: first at cycle {t['cycle']} (period {t['period_index']}): sent frames differ ({t['what']})"
        return f"replay differs from the log: {self.end}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "log": self.log,
            "profile": self.profile,
            "controller": self.controller,
            "lockstep": self.lockstep,
            "overrides": list(self.overrides),
            "identical": self.identical,
            "exit_code": self.exit_code,
            "summary": self.one_line(),
            "cycles_logged": self.cycles_logged,
            "cycles_replayed": self.cycles_replayed,
            "cycles_compared": self.cycles_compared,
            "max_deviation": self.max_deviation if math.isfinite(self.max_deviation) else None,
            "first_difference": _jsonable(self.first_difference),
            "tx_frames_compared": self.tx_frames_compared,
            "tx_first_difference": _jsonable(self.tx_first_difference),
            "excluded_fields": list(self.excluded_fields),
            "fields": [f.to_dict() for f in self.fields],
            "end": self.end,
            "replayed_state": self.replayed_state,
            "notes": list(self.notes),
            "elapsed_s": self.elapsed_s,
            "cycles_per_s": self.cycles_per_s,
        }


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, bytes):
        return v.hex()
    return v


def render_report(report: ReplayReport) -> str:
    """Plain-text report: header, one line per field, the verdict."""
    lines = [
        f"replay of {report.log}",
        f"  profile {report.profile}, controller {report.controller}, "
        f"{'lock-step' if report.lockstep else 'real-time'} log"
        + (f", overrides: {', '.join(report.overrides)}" if report.overrides else ""),
        f"  cycles: {report.cycles_logged} logged, {report.cycles_replayed} replayed, {report.cycles_compared} compared"
        f" ({report.elapsed_s:.2f} s, {report.cycles_per_s:,.0f} cycles/s)",
        f"  sent frames compared: {report.tx_frames_compared}",
        f"  not compared (wall-clock timing): {', '.join(report.excluded_fields)}",
    ]
    width = max((len(f.name) for f in report.fields), default=5)
    lines.append(f"  {'field':<{width}}  {'max deviation':<24} {'differing cycles':>16}  first period")
    for f in report.fields:
        first = "" if f.first_period_index is None else str(f.first_period_index)
        unit = f" {f.unit}" if f.unit and f.max_deviation and math.isfinite(f.max_deviation) else ""
        lines.append(f"  {f.name:<{width}}  {_dev_text(f.max_deviation, f.differing_cycles) + unit:<24} {f.differing_cycles:>16}  {first}")
    for note in report.notes:
        lines.append(f"  note: {note}")
    if report.end:
        lines.append(f"  end: {report.end}")
    lines.append(report.one_line())
    return "\n".join(lines)


# ------------------------------------------------------------------------ replay machinery


class _ReplayEnd(Exception):
    """The log has no more cycles: raised inside the session's receive to end the run."""


class _ReplayAbort(Exception):
    """The replay cannot go on (message in args[0]); raised through the session's run()."""


class _Cycles:
    """The logged /cycle records, one ahead: .current is the cycle being replayed."""

    def __init__(self, records: Iterator[dict[str, Any]]) -> None:
        self._it = records
        self.current = next(records, None)
        self.next = next(records, None) if self.current is not None else None
        self.index = 0

    def advance(self) -> None:
        self.current, self.next = self.next, (next(self._it, None) if self.next is not None else None)
        self.index += 1


class _Frames:
    """The logged /can records in file order, handed out per cycle by time."""

    def __init__(self, records: Iterator[dict[str, Any]]) -> None:
        self._it = records
        self._peek = next(records, None)

    def take_cycle(self, t_ns: int) -> list[dict[str, Any]]:
        """The frames of the cycle at t_ns: rx frames up to the first tx frame, then the tx
        frames stamped t_ns."""
        out = []
        peek, it = self._peek, self._it
        while peek is not None and peek["direction"] != "tx":
            out.append(peek)
            peek = next(it, None)
        while peek is not None and peek["direction"] == "tx" and peek["timestamp_ns"] == t_ns:
            out.append(peek)
            peek = next(it, None)
        self._peek = peek
        return out


class _ReplayTransport:
    """Transport double: sends go nowhere; drain() returns the logged rx frames of the cycle."""

    def __init__(self, cycles: _Cycles, frames: _Frames, clock) -> None:
        self._cycles = cycles
        self._frames = frames
        self._clock = clock
        self.logged_tx: list[dict[str, Any]] = []
        self.closed = False

    def send(self, arbitration_id: int, data: bytes) -> RawFrame:
        return RawFrame(self._clock.now_ns(), arbitration_id, bytes(data), False)

    def receive(self, timeout_s: float) -> RawFrame | None:  # real-time path only; not used
        return None

    def drain(self) -> list[RawFrame]:
        cur = self._cycles.current
        if cur is None:
            raise _ReplayEnd()
        if self._clock.now_ns() != cur["t_ns"]:
            raise _ReplayAbort(
                f"replay clock at {self._clock.now_ns()} ns but the logged cycle {cur['period_index']} is at {cur['t_ns']} ns"
            )
        recs = self._frames.take_cycle(cur["t_ns"])
        rx: list[RawFrame] = []
        tx: list[dict[str, Any]] = []
        for r in recs:
            if r["direction"] == "tx":
                tx.append(r)
            else:
                rx.append(
                    RawFrame(
                        int(r["timestamp_ns"]),
                        int(r["arbitration_id"]),
                        bytes(r["data"]),
                        True,
                        bool(r["is_error_frame"]),
                        bool(r["is_extended"]),
                    )
                )
        self.logged_tx = tx
        return rx

    def close(self) -> None:
        self.closed = True


class _Comparator:
    """Stands in for the session's log writer: compares every record as the runtime writes it."""

    def __init__(self, report: ReplayReport, cycles: _Cycles, transport: _ReplayTransport, logged_fields) -> None:
        self.report = report
        self.cycles = cycles
        self.transport = transport
        self.logged_fields = logged_fields  # RecordType of the log's /cycle
        self._tx: list[tuple] = []
        self._compare: list[tuple[int, str, FieldReport]] = []
        self.dropped_records = 0

    def bind(self, record_types: dict) -> None:
        replay_names = record_types[topics.TOPIC_CYCLE].field_names
        logged_names = self.logged_fields.field_names
        if replay_names != logged_names:
            missing = [n for n in logged_names if n not in replay_names]
            extra = [n for n in replay_names if n not in logged_names]
            raise _ReplayAbort(
                "the runtime's /cycle record differs from the log's "
                f"(log only: {', '.join(missing) or '-'}; runtime only: {', '.join(extra) or '-'}; or their order)"
            )
        for i, f in enumerate(self.logged_fields.fields):
            if f.name in EXCLUDED_FIELDS:
                continue
            fr = FieldReport(f.name, f.kind, f.unit, max_deviation=None if f.kind == "string" else 0.0)
            self.report.fields.append(fr)
            self._compare.append((i, f.name, fr))

    # the writer API the session uses
    def write(self, topic: str, log_time_ns: int, values: tuple) -> None:
        if topic == topics.TOPIC_CAN:
            if values[5] == "tx":
                self._tx.append(values)
        elif topic == topics.TOPIC_CYCLE:
            self._cycle(values)

    def close(self, final_metadata=None) -> None:
        pass

    # comparison
    def _cycle(self, values: tuple) -> None:
        rep = self.report
        logged = self.cycles.current
        rep.cycles_replayed += 1
        tx, self._tx = self._tx, []
        if logged is None:  # cannot happen: drain ends the run first
            return
        rep.cycles_compared += 1
        k = self.cycles.index
        for i, name, fr in self._compare:
            a, b = logged[name], values[i]
            if a == b:
                continue
            dev, element, la, lb = _deviation(a, b, fr.max_deviation is None)
            if dev is None and la is None:
                continue  # equal after NaN == NaN
            fr.differing_cycles += 1
            if fr.first_period_index is None:
                fr.first_period_index = int(logged["period_index"])
            if fr.max_deviation is not None and dev is not None and dev > fr.max_deviation:
                fr.max_deviation = dev
            if rep.first_difference is None:
                rep.first_difference = {
                    "cycle": k,
                    "period_index": int(logged["period_index"]),
                    "t_s": int(logged["t_ns"]) * 1e-9,
                    "state": logged.get("state", ""),
                    "field": name,
                    "element": element,
                    "logged": la,
                    "replayed": lb,
                }
        self._compare_tx(k, logged, tx)

    def _compare_tx(self, k: int, logged: dict, tx: list[tuple]) -> None:
        rep = self.report
        ref = self.transport.logged_tx
        rep.tx_frames_compared += min(len(ref), len(tx))
        if rep.tx_first_difference is not None:
            return
        what = None
        if len(ref) != len(tx):
            what = f"{len(ref)} logged, {len(tx)} replayed"
        else:
            for r, v in zip(ref, tx):
                if int(r["arbitration_id"]) != v[1] or bytes(r["data"]) != bytes(v[4]):
                    what = f"id 0x{int(r['arbitration_id']):X} {bytes(r['data']).hex()} logged, 0x{v[1]:X} {bytes(v[4]).hex()} replayed"
                    break
        if what is not None:
            rep.tx_first_difference = {"cycle": k, "period_index": int(logged["period_index"]), "what": what}


def _deviation(a: Any, b: Any, is_string: bool) -> tuple[float | None, int | None, Any, Any]:
    """(deviation or None, element index or None, logged value, replayed value) of the first
    differing element; (None, None, None, None) when equal with NaN == NaN."""
    if is_string:
        return None, None, a, b
    if isinstance(a, list) or isinstance(b, (list, tuple)):
        la, lb = list(a), list(b)
        if len(la) != len(lb):
            return math.inf, None, la, lb
        worst, first = None, None
        for j, (x, y) in enumerate(zip(la, lb)):
            d = _scalar_dev(x, y)
            if d is None:
                continue
            if first is None:
                first = j
            worst = d if worst is None or d > worst else worst
        if first is None:
            return None, None, None, None
        return worst, first, la[first], lb[first]
    d = _scalar_dev(a, b)
    if d is None:
        return None, None, None, None
    return d, None, a, b


def _scalar_dev(x: Any, y: Any) -> float | None:
    if x == y:
        return None
    try:
        fx, fy = float(x), float(y)
    except (TypeError, ValueError):
        return math.inf
    if math.isnan(fx) and math.isnan(fy):
        return None
    if math.isnan(fx) or math.isnan(fy):
        return math.inf
    return abs(fx - fy)


# ----------------------------------------------------------------------------- entry point


def _load_profile(log: LogFile):
    from mrm_hil.config import Profile

    raw = log.session.get("profile")
    if not raw:
        raise LogError(f"{log.path}: no profile in the session metadata; cannot replay")
    try:
        return Profile.model_validate_json(raw)
    except Exception as e:  # pydantic ValidationError, JSON errors
        first = str(e).splitlines()
        raise LogError(f"{log.path}: the logged profile does not validate with this version ({first[0] if first else e})") from e


def _load_calibration(log: LogFile):
    data = log.attachments.get("calibration.npz")
    if data is None:
        return None
    from mrm_hil.control.torque_table import TorqueDatabase

    try:
        return TorqueDatabase.from_bytes(data)
    except ConfigError as e:
        raise LogError(f"{log.path}: attachment calibration.npz: {e}") from e


def replay_log(path: str | Path, overrides: Sequence[str] = ()) -> ReplayReport:
    """Replay a log and compare; see the module doc. overrides: "KEY.PATH=VALUE" strings."""
    from mrm_hil.io.clock import SteppedClock
    from mrm_hil.host.session import SessionOptions

    t0 = time.perf_counter()
    log = open_log(path)
    meta = log.session
    counts = log.topic_counts
    for topic in (topics.TOPIC_CYCLE, topics.TOPIC_CAN):
        if not counts.get(topic):
            raise LogError(f"{log.path}: no {topic} records; nothing to replay")
    profile = _load_profile(log)
    logged_hash = meta.get("profile_hash")
    changes = parse_overrides(overrides)
    if changes:
        profile = profile.with_overrides(**changes)
    name = meta.get("controller") or profile.control.controller
    from mrm_hil.control.registry import spec

    # the registry rebuilds the logged controller (a plugin's MODULE:ATTR imported again); an
    # injected one (calibration's recorder, a test's) or an unknown name: one line, exit 2
    spec(name, f"{log.path}: cannot replay controller {name!r}")
    try:
        duration_s = float(meta["duration_s"])
        seed = int(meta.get("seed", "0"))
    except (KeyError, ValueError) as e:
        raise LogError(f"{log.path}: session metadata lacks a usable duration_s/seed ({e})") from e
    report = ReplayReport(
        log=str(log.path),
        profile=meta.get("profile_name", profile.name),
        controller=name,
        lockstep=meta.get("lockstep") == "true",
        overrides=tuple(overrides),
        cycles_logged=counts[topics.TOPIC_CYCLE],
    )
    if not log.finished:
        report.notes.append(f"the log is not finished ({log.damage}); replaying what it holds")
    if log.dropped_records:
        report.notes.append(f"the log writer dropped {log.dropped_records} records: cycles and frames are missing")
    if not changes and logged_hash and profile.hash != logged_hash:
        report.notes.append(f"the logged profile hashes to {profile.hash} here, {logged_hash} in the log (another version?)")
    if changes:
        report.notes.append(f"profile changed by the overrides: hash {logged_hash} -> {profile.hash}")
    if meta.get("software_version") and meta.get("software_version") != _version():
        report.notes.append(f"log written by mrm-hil {meta['software_version']}, replayed by {_version()}")

    clock = SteppedClock()
    cycles = _Cycles(log.messages(topics.TOPIC_CYCLE))
    frames = _Frames(log.messages(topics.TOPIC_CAN))
    transport = _ReplayTransport(cycles, frames, clock)
    comparator = _Comparator(report, cycles, transport, log.record_type(topics.TOPIC_CYCLE))
    first = cycles.current
    if first is None:
        raise LogError(f"{log.path}: no readable /cycle records")
    if int(first["period_index"]) != 0:
        raise LogError(f"{log.path}: the first logged cycle is period {first['period_index']}, not 0: the log misses its start")

    def plan() -> Iterator[int]:
        while True:
            cycles.advance()
            if cycles.current is None:
                return
            yield int(cycles.current["period_index"])

    options = SessionOptions(
        controller=name,
        duration_s=duration_s,
        lockstep=True,
        bus=meta.get("bus") or None,
        emulate=False,
        # the controller is built as in the logged session (e.g. the tare of a real arm's offsets)
        arm_emulated=meta.get("emulated") == "true",
        faults=(),
        log_path=None,
        seed=seed,
        calibration=_load_calibration(log),
    )
    from mrm_hil.host.session import Session

    def comparing_sink(record_types, metadata, attachments):
        # the comparator takes the records the session writes, built exactly as the runtime builds them
        comparator.bind(record_types)
        return comparator

    session = Session(profile, options, clock=clock, transport=transport, period_plan=plan(),
                      log_sink_factory=comparing_sink)
    try:
        result = session.run()
        report.replayed_state = result.state.value
        report.end = f"the replayed session ended: {result.state.value} ({result.reason})" if result.reason else ""
        if report.cycles_replayed < report.cycles_logged:
            report.end = (
                f"the replayed session stopped after {report.cycles_replayed} cycles; the log has {report.cycles_logged}"
                f" ({result.state.value}: {result.reason})"
            )
    except _ReplayEnd:
        report.replayed_state = session.state.value
        report.end = (
            f"the log ran out after {report.cycles_replayed} cycles while the replayed session was still "
            f"{session.state.value}"
        )
    except _ReplayAbort as e:
        raise LogError(f"{log.path}: cannot replay: {e.args[0]}") from None
    except MrmHilError:
        raise
    report.elapsed_s = time.perf_counter() - t0
    return report


def _version() -> str:
    from mrm_hil import __version__

    return __version__
