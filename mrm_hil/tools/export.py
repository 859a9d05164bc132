"""Export a session log to other tools' formats: CSV tables, candump logs, Vector ASC and BLF.

    export_log(path, "csv")        /cycle as CSV (any topic with topic=): one column per field,
                                   repeated fields expanded (q_rad[0], q_rad[1], ...); one header
                                   row of column names, then one row per record, so that
                                   pandas.read_csv, spreadsheets and the csv module read numbers.
                                   The names carry the units (q_rad, tau_cmd_nm, t_ns);
                                   units_row=True (--units-row) adds a second header row with
                                   the units spelled out ("rad", "N*m"), for readers that skip it
    export_log(path, "candump")    /can as a candump -L log: "(seconds) channel ID#DATA" lines, read
                                   by can-utils (canplayer, log2asc) and by python-can's LogReader
    export_log(path, "asc"|"blf")  /can through python-can's ASCWriter / BLFWriter

The log is streamed (constant memory). Values are written exactly: floats as Python's shortest
round-trip repr (nan, inf, -inf as such), bools as 1/0, bytes as upper-case hex, times in integer
ns for CSV; candump timestamps are the integer ns rounded to microseconds (its format's 6 digits).

Times are the log's clock: session time, 0 at the session start. time_base="wall" adds the
session's wall-clock start (metadata start_wall_ns) for real-time logs; lock-step logs have none.

Output: a new path or a regular file is written under a temporary name beside it and renamed
over it at the end (no half-written export under its name). Anything else that exists there (a
device such as /dev/null, a FIFO, a terminal) is written in place and never replaced; BLF, which
rewrites its header at the end, refuses a FIFO or a socket. A log that is not finished (cut,
its writer killed, a damaged chunk) exports what it holds, and ExportResult.log_damage says
what is missing (the reader's one line).

Progress: progress=callable(done, total) is called about every PROGRESS_EVERY records (total:
the records to read, None if the log cannot say); the CLI draws it with mrm_hil.cli.progress (a
bar on stderr when it is a terminal, once an export has run a second; never in a pipe or a test).

Errors: LogError (exit 5) for an unreadable log or an output that cannot be written; ConfigError
(exit 2) for an unknown format, topic, direction or time base.
"""

from __future__ import annotations

import csv
import math
import os
import stat
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, TextIO

from mrm_hil.errors import ConfigError, LogError
from mrm_hil.log import TOPIC_CAN, TOPIC_CYCLE, open_log
from mrm_hil.log.reader import LogFile

__all__ = ["FORMATS", "ExportResult", "export_log", "csv_columns", "default_output", "STDOUT"]

FORMATS = ("csv", "candump", "asc", "blf")
_SUFFIX = {"csv": ".csv", "candump": ".log", "asc": ".asc", "blf": ".blf"}
STDOUT = "-"
_DIRECTIONS = ("both", "rx", "tx")
_TIME_BASES = ("session", "wall")
PROGRESS_EVERY = 4096  # records between two progress calls (a call costs far less than the records)

#: progress(done, total): records read so far, and the records to read (None: unknown)
Progress = Callable[[int, "int | None"], None]


@dataclass(frozen=True)
class ExportResult:
    path: str  # "-" for stdout
    format: str
    topic: str
    rows: int  # CSV rows or CAN frames written
    elapsed_s: float
    complete: bool = True  # False: standard output was closed early (a pipe into head)
    log_damage: str | None = None  # the log is not finished: what the reader says is missing

    @property
    def rate_per_s(self) -> float:
        return self.rows / self.elapsed_s if self.elapsed_s > 0 else float("inf")


def default_output(log_path: Path, fmt: str, topic: str = TOPIC_CYCLE) -> Path:
    """x.mcap -> x.csv (x-truth.csv for --topic /truth), x.log, x.asc, x.blf next to the log."""
    suffix = _SUFFIX[fmt]
    stem = log_path.stem
    if fmt == "csv" and topic != TOPIC_CYCLE:
        stem += "-" + topic.strip("/").replace("/", "-")
    return log_path.with_name(stem + suffix)


def _check_choice(what: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{what} {value!r}: choose one of {', '.join(choices)}")


def export_log(
    log_path: str | os.PathLike[str],
    fmt: str,
    out: str | os.PathLike[str] | None = None,
    *,
    topic: str | None = None,
    units_row: bool = False,
    direction: str = "both",
    channel: str | None = None,
    time_base: str = "session",
    progress: Progress | None = None,
) -> ExportResult:
    """Write one export; see the module doc. out None: next to the log (default_output);
    "-": standard output (text formats only). topic: CSV only (default /cycle); the CAN formats
    always read /can. units_row: CSV only, a second header row with the units (default: none,
    the column names carry them). channel: the candump interface name (default: the logged bus's
    channel, e.g. "mrm2" of "virtual:mrm2") or the ASC/BLF channel number (default 1).
    progress: called as progress(records read, records to read) while the log is read."""
    _check_choice("--format", fmt, FORMATS)
    _check_choice("--direction", direction, _DIRECTIONS)
    _check_choice("--time", time_base, _TIME_BASES)
    if topic is not None and fmt != "csv" and topic != TOPIC_CAN:
        raise ConfigError(f"--topic {topic}: the {fmt} format exports {TOPIC_CAN} only")
    log_path = Path(log_path)
    log = open_log(log_path)
    topic = topic or (TOPIC_CYCLE if fmt == "csv" else TOPIC_CAN)
    if topic not in log.topics:
        raise ConfigError(f"--topic {topic}: not in {log_path} (topics: {', '.join(sorted(log.topics)) or 'none'})")
    offset_ns = _time_offset(log, time_base)
    target = Path(out) if out is not None and str(out) != STDOUT else None
    if out is None:
        target = default_output(log_path, fmt, topic)
    if target is None and fmt in ("asc", "blf"):
        raise ConfigError(f"--out -: {fmt.upper()} is written through python-can's writer; give a file path")
    if target is not None:
        if target.exists() and os.path.samefile(target, log_path):
            raise ConfigError(f"--out {target}: that is the log itself")
        if target.is_dir():
            raise ConfigError(f"--out {target}: is a directory; give a file path")
    t0 = time.perf_counter()
    complete = True
    records = _counted(log, topic, progress)
    try:
        if fmt == "csv":
            with _text_out(target, fmt) as f:
                rows = _write_csv(log, topic, f, units_row, offset_ns, records)
        elif fmt == "candump":
            with _text_out(target, fmt) as f:
                rows = _write_candump(log, f, direction, channel, offset_ns, records)
        else:
            rows = _write_python_can(log, fmt, target, direction, channel, offset_ns, records)
    except BrokenPipeError as e:
        if target is not None:
            raise LogError(f"cannot write {target}: {e.strerror or e}") from e
        # `... --out - | head`: the reader left. Stop quietly; point stdout at /dev/null so that
        # the interpreter's final flush cannot fail either.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        rows, complete = 0, False
    except OSError as e:
        raise LogError(f"cannot write {target or 'standard output'}: {e.strerror or e}") from e
    return ExportResult(
        str(target) if target is not None else STDOUT, fmt, topic, rows, time.perf_counter() - t0, complete,
        None if log.finished else (log.damage or "not finished"),
    )


def _counted(log: LogFile, topic: str, progress: Progress | None) -> Iterator[dict[str, Any]]:
    """The topic's records, calling progress(done, total) every PROGRESS_EVERY of them and once
    at the end."""
    if progress is None:
        yield from log.messages(topic)
        return
    total = log.topic_counts.get(topic) or None
    done = 0
    progress(0, total)
    for rec in log.messages(topic):
        yield rec
        done += 1
        if not done % PROGRESS_EVERY:
            progress(done, total)
    progress(done, total)


def _time_offset(log: LogFile, time_base: str) -> int:
    if time_base == "session":
        return 0
    raw = log.session.get("start_wall_ns", "0")
    try:
        start = int(raw)
    except ValueError:
        start = 0
    if start <= 0:
        raise ConfigError(f"--time wall: {log.path} has no wall-clock start (lock-step logs do not depend on the wall clock)")
    return start


@contextmanager
def _written_as(target: Path, fmt: str) -> Iterator[Path]:
    """The path to write an export to (see the module doc, "Output"). Renaming over a device
    would put a regular file where it was (as root: /dev/null or /dev/full gone), so only a
    regular file, or nothing, is ever replaced."""
    try:
        mode = os.stat(target).st_mode  # through a symlink: /dev/stdout is what it points at
    except FileNotFoundError:
        mode = None
    except OSError as e:
        raise LogError(f"cannot write {target}: {e.strerror or e}") from e
    if mode is not None and not stat.S_ISREG(mode):
        if fmt == "blf" and (stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode)):
            raise LogError(
                f"cannot write {target}: BLF rewrites its header at the end and needs a seekable file, not a FIFO or socket"
            )
        yield target
        return
    final = Path(os.path.realpath(target))  # a symlink to a file stays a symlink
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(final.name + ".part")
    try:
        yield tmp
        os.replace(tmp, final)  # no half-written export under the final name
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def _text_out(target: Path | None, fmt: str) -> Iterator[TextIO]:
    if target is None:
        yield sys.stdout
        sys.stdout.flush()
        return
    with _written_as(target, fmt) as path:
        with open(path, "w", newline="", encoding="utf-8") as f:
            yield f


# ------------------------------------------------------------------------------------ CSV


def csv_columns(log: LogFile, topic: str) -> list[tuple[str, str, str, bool, int]]:
    """(column name, unit, field name, repeated, index) for every column of a topic's CSV,
    from the declared record (repeated fields expanded by their declared size, or by the first
    record's length when the size is free)."""
    rt = log.record_type(topic)
    sizes: dict[str, int] = {f.name: f.size for f in rt.fields if f.repeated}
    if any(s == 0 for s in sizes.values()):
        first = next(iter(log.messages(topic)), None)
        for name, s in sizes.items():
            if s == 0:
                sizes[name] = len(first.get(name, [])) if first else 0
    cols = []
    for f in rt.fields:
        if f.repeated:
            cols.extend((f"{f.name}[{i}]", f.unit, f.name, True, i) for i in range(sizes[f.name]))
        else:
            cols.append((f.name, f.unit, f.name, False, 0))
    return cols


def _cell(v: Any) -> Any:
    if v is True:
        return 1
    if v is False:
        return 0
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return repr(v)  # shortest round-trip; inf/-inf as such
    if isinstance(v, (bytes, bytearray)):
        return bytes(v).hex().upper()
    return v


def _write_csv(log: LogFile, topic: str, f: TextIO, units_row: bool, offset_ns: int,
               records: Iterator[dict[str, Any]]) -> int:
    cols = csv_columns(log, topic)
    rt = log.record_type(topic)
    time_fields = {fd.name for fd in rt.fields if fd.unit == "ns" and fd.name in ("t_ns", "timestamp_ns")}
    w = csv.writer(f, lineterminator="\n")
    w.writerow([c[0] for c in cols])
    if units_row:
        w.writerow([c[1] for c in cols])
    rows = 0
    getters = [(name, rep, i) for _c, _u, name, rep, i in cols]
    for rec in records:
        row = []
        for name, rep, i in getters:
            v = rec.get(name)
            if rep:
                v = v[i] if v is not None and i < len(v) else ""
            elif offset_ns and name in time_fields:
                v = v + offset_ns
            row.append(_cell(v))
        w.writerow(row)
        rows += 1
    return rows


# -------------------------------------------------------------------------------- candump


def _candump_channel(log: LogFile, channel: str | None) -> str:
    if channel is None:
        bus = log.session.get("bus", "")
        channel = bus.partition(":")[2] or bus or "can0"
    name = "".join(ch if (ch.isalnum() or ch in "_-.") else "_" for ch in channel)
    if not name:
        raise ConfigError(f"--channel {channel!r}: not usable as an interface name")
    return name


def _frames(records: Iterator[dict[str, Any]], direction: str) -> Iterator[dict[str, Any]]:
    want = None if direction == "both" else direction
    for rec in records:
        if want is None or rec.get("direction") == want:
            yield rec


def _write_candump(log: LogFile, f: TextIO, direction: str, channel: str | None, offset_ns: int,
                   records: Iterator[dict[str, Any]]) -> int:
    ifname = _candump_channel(log, channel)
    n = 0
    write = f.write
    for rec in _frames(records, direction):
        t_us = (int(rec["timestamp_ns"]) + offset_ns + 500) // 1000
        sec, usec = divmod(t_us, 1_000_000)
        data = bytes(rec["data"]).hex().upper()
        if rec.get("is_error_frame"):
            ident = "20000080"  # CAN_ERR_FLAG | CAN_ERR_BUSERROR, as python-can writes it
        elif rec.get("is_extended"):
            ident = f"{int(rec['arbitration_id']) & 0x1FFFFFFF:08X}"
        else:
            ident = f"{int(rec['arbitration_id']) & 0x7FF:03X}"
        dlc = int(rec.get("dlc", 0))
        if not data and dlc and not rec.get("is_error_frame"):
            body = f"R{dlc}"  # remote request (dlc without data)
        elif len(data) > 16:
            body = "#0" + data  # CAN FD frame, no flags known
        else:
            body = data
        write(f"({sec}.{usec:06d}) {ifname} {ident}#{body}\n")
        n += 1
    return n


# --------------------------------------------------------------------------- ASC and BLF


def _write_python_can(
    log: LogFile, fmt: str, target: Path | None, direction: str, channel: str | None, offset_ns: int,
    records: Iterator[dict[str, Any]],
) -> int:
    import can

    from mrm_hil.log.canlog import frame_to_message

    number = 1
    if channel is not None:
        try:
            number = int(channel)
        except ValueError:
            raise ConfigError(f"--channel {channel!r}: {fmt.upper()} channels are numbers (1, 2, ...)") from None
        if number < 1:
            raise ConfigError(f"--channel {channel}: {fmt.upper()} channels start at 1")
    writer_cls = can.ASCWriter if fmt == "asc" else can.BLFWriter
    assert target is not None
    n = 0
    with _written_as(target, fmt) as path:
        writer = writer_cls(str(path), channel=number)
        try:
            for rec in _frames(records, direction):
                msg = frame_to_message(rec, channel=None)  # the writer's channel number applies
                if offset_ns:
                    msg.timestamp = (int(rec["timestamp_ns"]) + offset_ns) / 1_000_000_000
                writer.on_message_received(msg)
                n += 1
        finally:
            writer.stop()
    return n
