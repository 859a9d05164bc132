"""MCAP session log writers: the control thread never touches MCAP or protobuf.

:class:`LogWriter` (production) splits the work three ways:

* the calling (control) thread: ``write(topic, log_time_ns, values)`` appends a tuple to a
  deque (~0.3 us). Once the log time has advanced by ``batch_interval_ns`` (10 ms), or
  ``batch_max_records`` records are waiting, it pickles them (~2 us a 2-joint cycle) and
  writes the frame with one non-blocking ``writev`` into a pipe. (A sender thread doing this
  was measured first: its GIL hand-offs slowed the control thread's own work by ~40 %.) The
  channel is bounded (frames in flight and bytes, checked against counters the writer process
  publishes in shared memory): if it is full the frame is dropped and its records counted in
  ``dropped_records``; the next frame that gets through tells the writer process, which writes
  an ``/events`` record (kind ``log_drop``). Never blocks, never silent. (``on_full="block"``
  waits instead, for lock-step runs.)
* a writer process (a fresh interpreter started with subprocess, holding only its own pipe
  ends) encodes protobuf, builds MCAP chunks (<= ``chunk_size_bytes``, finished early once
  ``flush_interval_ns`` of log or wall time has passed) and hands every finished chunk to the OS
  at once. It notices the death of its producer (EOF on the pipe, or its parent pid changing) and
  finishes the file by itself, with ``log.producer_lost = "true"`` in the end metadata: a
  SIGKILLed runtime loses only what had not reached the pipe (<= one batch interval, 10 ms);
  bytes already in the pipe survive the producer and are written.

:class:`InlineLogWriter` has the same API and does everything in the calling thread (tests,
tools, comparisons).

File layout: Header, Metadata "mrm_hil" (the session: caller's keys plus ``log.*`` keys holding the
record descriptions and units as JSON), the attachments, the schemas (protobuf
FileDescriptorSets) and channels, then chunks with their message indexes, then Metadata
"mrm_hil.end" (counts, end reason, the caller's final keys), then the summary (schemas,
channels, statistics, chunk/attachment/metadata indexes), summary offsets and the footer.

The file is created exclusively (create_log_file: an existing path is refused, never
truncated; the writer process writes the descriptor its parent created and never opens the path).
Until it is finished the file ends, after every chunk, in a data end and a footer without a
summary, which the next chunk overwrites (one write each): a writer killed at any moment outside
that write leaves a valid MCAP file that any MCAP reader reads up to its last chunk
(mrm_hil.log.reader reports it as truncated). A finish that fails is cut back to the last chunk,
so an "mrm_hil.end" record is only ever followed by its summary.
"""

from __future__ import annotations

import atexit
import collections
import ctypes
import json
import mmap
import os
import pickle
import select
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from collections.abc import Iterable, Mapping
from typing import Any, Literal


from mrm_hil.errors import LogError
from mrm_hil.log.schema import RecordType
from mrm_hil.log.topics import TOPIC_EVENTS
from mrm_hil.log.mcap_file import (
    Compression, DEFAULT_CHUNK_SIZE_BYTES, DEFAULT_COMPRESSION, DEFAULT_FLUSH_INTERVAL_NS, END_METADATA,
    LogSummary, RESERVED_PREFIX, SESSION_METADATA, _BadRecord, _Sink, _Spec, _check_int, _check_str_map,
    _make_spec, _os_reason, create_log_file, discard_created_log,
)
from mrm_hil.log.writer_process import _FRAME, _KIND_BATCH, _KIND_CLOSE, _PAGE, _dumps_unshared, _grow_pipe

__all__ = [
    "LogWriter",
    "InlineLogWriter",
    "LogSummary",
    "Compression",
    "SESSION_METADATA",
    "END_METADATA",
    "RESERVED_PREFIX",
    "DEFAULT_CHUNK_SIZE_BYTES",
    "DEFAULT_FLUSH_INTERVAL_NS",
    "DEFAULT_COMPRESSION",
]


DEFAULT_BATCH_INTERVAL_NS = 10_000_000
DEFAULT_BATCH_MAX_RECORDS = 512
DEFAULT_MAX_INFLIGHT_BATCHES = 64


# --------------------------------------------------------------------------------------------
# validation shared by both writers (runs in the caller, so errors surface at construction)


# --------------------------------------------------------------------------------------------
# a small chunked MCAP writer. mcap.writer.Writer spends ~4 us of Python per message (a record
# builder call per field); here a message is one struct.pack into the open chunk, and the other
# records (few) are written with mcap's own record classes. Layout as the MCAP spec gives it.


# --------------------------------------------------------------------------------------------
# the MCAP side: protobuf encoding and chunking (writer process, or InlineLogWriter's thread)


# --------------------------------------------------------------------------------------------
# InlineLogWriter


class InlineLogWriter:
    """Same API as LogWriter, but encodes and writes in the calling thread (tests, tools,
    comparisons). A record that cannot be encoded raises LogError at write()."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        record_types: Mapping[str, RecordType],
        metadata: Mapping[str, str] | None = None,
        attachments: Mapping[str, bytes] | None = None,
        *,
        chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
        flush_interval_ns: int = DEFAULT_FLUSH_INTERVAL_NS,
        compression: Compression = DEFAULT_COMPRESSION,
    ) -> None:
        spec = _make_spec(path, record_types, metadata, attachments, chunk_size_bytes, compression, flush_interval_ns)
        self.path = spec.path
        self._topic_info = {t: (i, len(rt.fields)) for i, (t, rt) in enumerate(zip(spec.topics, spec.types))}
        self._sink = _Sink(spec)
        self._summary: LogSummary | None = None
        self._closed = False

    @property
    def topics(self) -> tuple[str, ...]:
        return self._sink.spec.topics

    def write(self, topic: str, log_time_ns: int, values: tuple[Any, ...]) -> None:
        info = self._topic_info.get(topic)
        if info is None:
            raise _unknown_topic(self.path, topic, self._closed)
        if len(values) != info[1]:
            raise LogError(f"log {self.path}: {topic} takes {info[1]} values, got {len(values)}")
        try:
            self._sink.add(info[0], log_time_ns, values)
        except _BadRecord as e:
            raise LogError(f"log {self.path}: {e}") from None
        self._sink.tick(time.monotonic_ns())

    def write_all(self, records: Iterable[tuple[str, int, tuple[Any, ...]]], timeout_s: float = 60.0) -> None:
        """Log (topic, log_time_ns, values) records in order (see LogWriter.write_all)."""
        for topic, log_time_ns, values in records:
            self.write(topic, log_time_ns, values)

    def event(self, log_time_ns: int, kind: str, source: str, message: str, state: str = "") -> None:
        """Convenience: one /events record."""
        self.write(TOPIC_EVENTS, log_time_ns, (log_time_ns, kind, source, message, state))

    def flush(self) -> None:
        self._sink.flush()

    def drain(self, timeout_s: float = 60.0) -> None:
        """Every record written so far into the file (LogError if it cannot be), so that a
        failure shows before the caller writes how its session ended (see LogWriter.drain).
        timeout_s: for parity with LogWriter.drain."""
        if not self._closed:
            self._sink.flush()

    def tick(self) -> None:
        """Finish the open chunk once it has been open for flush_interval_ns of wall time. write()
        does this itself; a caller whose records may stop coming calls it from a timer, so that
        what it wrote reaches the file within the flush interval even then."""
        if not self._closed:
            self._sink.tick(time.monotonic_ns())

    @property
    def dropped_records(self) -> int:
        return 0

    @property
    def records_written(self) -> dict[str, int]:
        return self._sink.counts()

    @property
    def summary(self) -> LogSummary | None:
        return self._summary

    def close(self, final_metadata: Mapping[str, str] | None = None, timeout_s: float = 60.0) -> LogSummary:
        """Finish the file (idempotent: a second call returns the first summary). timeout_s is
        accepted for parity with LogWriter.close and not needed here."""
        if self._summary is not None:
            return self._summary
        if self._closed:
            raise LogError(f"log {self.path}: close failed earlier")
        final = _check_str_map(f"log {self.path}: final_metadata", final_metadata)
        self._closed = True
        self._topic_info = {}
        self._summary = self._sink.finish("closed", final)
        return self._summary

    def __enter__(self) -> InlineLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        _close_on_exit(self, exc_type, exc)


def _unknown_topic(path: str, topic: str, closed: bool) -> LogError:
    if closed:
        return LogError(f"log {path}: write after close")
    return LogError(f"log {path}: unknown topic {topic!r}")


def _close_on_exit(writer: Any, exc_type: Any, exc: BaseException | None) -> None:
    if exc_type is None:
        writer.close()
        return
    text = f"{exc_type.__name__}: {exc}"
    try:
        writer.close({"exception": text[:2000]})
    except Exception as e:  # keep the original exception; say why the log did not finish
        if exc is not None:
            exc.add_note(f"and the log could not be closed: {e}")


# --------------------------------------------------------------------------------------------
# LogWriter: control-thread side plus writer process


# The writer process is a fresh interpreter started with subprocess, given exactly its four file
# descriptors (its two pipe ends, the shared counters, the log file its parent created). Unlike
# multiprocessing's spawn it does not re-run the parent's __main__ module (no `if __name__ ==
# "__main__"` guard needed, no CLI imports repeated), and unlike fork it is safe with threads and
# inherits no other descriptor, so EOF on its pipe means what it says.
_CHILD_CODE = (
    "import sys, json; sys.path[:0] = json.loads(sys.stdin.buffer.readline()); "
    "from mrm_hil.log.writer_process import _child_main; _child_main()"
)

_LIVE: weakref.WeakSet[LogWriter] = weakref.WeakSet()


class LogWriter:
    """Session log written by a separate process; ``write()`` is cheap and never blocks.

    path: the .mcap file to create (LogError at construction, naming the path, if it cannot be).
    record_types: topic -> RecordType; ``/events`` is added (EVENT) if absent.
    metadata: the session record "mrm_hil" (str -> str; keys starting with "log." are reserved).
    attachments: name -> bytes (e.g. the calibration table), written right after the metadata.
    chunk_size_bytes: uncompressed chunk size (<= 65280, so a chunk record is <= 64 KiB).
    flush_interval_ns: a chunk is finished once it spans this much log time or has been open
        this long in wall time (bounds what a kill of the writer process itself loses).
    compression: "zstd" (default, measured best here), "lz4" or "none".
    batch_interval_ns / batch_max_records: when the control thread hands a batch over.
    max_inflight_batches: bound of the channel (batches sent, not yet written).
    on_full: "drop" (default, real time: drop the batch, count it, report it) or "block" (lock-step:
        wait for room, so that a session faster than the writer still logs every record).
    start_timeout_s: how long the writer process may take to be ready (~0.1 s).
    wait_ready: construction waits until the writer process is ready (True) or returns at once
        (False, lock-step: records queue in the pipe while it starts on the other CPU; a writer
        that fails at start is reported by a later write() or by close()).

    Thread safety: write() may be called from several threads (a deque append is atomic);
    close() blocks and must not be called from a signal handler (set a flag, close from the loop).
    ``write()`` keeps references to the values until the batch is sent (<= batch_interval_ns of
    log time): pass tuples or fresh lists, never a buffer you mutate afterwards.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        record_types: Mapping[str, RecordType],
        metadata: Mapping[str, str] | None = None,
        attachments: Mapping[str, bytes] | None = None,
        *,
        chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
        flush_interval_ns: int = DEFAULT_FLUSH_INTERVAL_NS,
        compression: Compression = DEFAULT_COMPRESSION,
        batch_interval_ns: int = DEFAULT_BATCH_INTERVAL_NS,
        batch_max_records: int = DEFAULT_BATCH_MAX_RECORDS,
        max_inflight_batches: int = DEFAULT_MAX_INFLIGHT_BATCHES,
        on_full: Literal["drop", "block"] = "drop",
        start_timeout_s: float = 30.0,
        wait_ready: bool = True,
    ) -> None:
        spec = _make_spec(
            os.path.abspath(os.fspath(path)), record_types, metadata, attachments,
            chunk_size_bytes, compression, flush_interval_ns,
        )
        self.path = os.fspath(path)
        self._batch_ns = _check_int("batch_interval_ns", batch_interval_ns, 1)
        self._batch_max = _check_int("batch_max_records", batch_max_records, 1)
        max_inflight = _check_int("max_inflight_batches", max_inflight_batches, 1)
        if on_full not in ("drop", "block"):
            raise LogError(f"log writer: on_full must be 'drop' or 'block', got {on_full!r}")
        self._block = on_full == "block"
        # created here, so that construction fails at once if it cannot be (or exists); the writer
        # process gets this descriptor and never opens the path itself
        log_fd = create_log_file(self.path)

        self._topics = spec.topics
        self._topic_info = {t: (i, len(rt.fields)) for i, (t, rt) in enumerate(zip(spec.topics, spec.types))}
        self._buf: collections.deque[tuple[int, int, tuple[Any, ...]]] = collections.deque()
        self._send_lock = threading.Lock()  # one drain at a time (write() may come from several threads)
        self._batch_t0 = 0
        self._dropped = 0
        self._unreported = 0
        self._drop_t0 = 0
        self._drop_t1 = 0
        self._sent_bytes = 0
        self._sent_batches = 0
        self._summary: LogSummary | None = None
        self._failed: LogError | None = None
        self._close_error: LogError | None = None
        self._closed = False
        self._owner_pid = os.getpid()
        self._fd = -1
        self._res_fd = -1
        self._res_buf = bytearray()
        self._proc: subprocess.Popen[bytes] | None = None
        self._ready = False
        self._start_timeout_s = start_timeout_s
        self._start_deadline = time.monotonic() + start_timeout_s
        try:
            self._start_child(spec, log_fd, start_timeout_s if wait_ready else None)
        except BaseException:
            discard_created_log(log_fd, spec.path)  # the writer process never got to write it
            raise
        os.close(log_fd)  # the writer process holds it now
        capacity = _grow_pipe(self._fd)
        os.set_blocking(self._fd, False)
        # a write into a pipe can waste up to a page per write; keep that much room spare
        self._max_inflight = max(1, min(max_inflight, capacity // (4 * _PAGE)))
        self._budget = capacity - (self._max_inflight + 2) * _PAGE
        _LIVE.add(self)

    def _start_child(self, spec: _Spec, log_fd: int, timeout_s: float | None) -> None:
        if not sys.executable:
            raise LogError(f"log {self.path}: no Python executable to start the writer process")
        data_r, data_w = os.pipe()
        res_r, res_w = os.pipe()
        counters = tempfile.TemporaryFile()  # noqa: SIM115 - mapped, closed with the writer
        try:
            os.ftruncate(counters.fileno(), _PAGE)
            self._counters_map = mmap.mmap(counters.fileno(), _PAGE)
            self._consumed = (ctypes.c_uint64 * 2).from_buffer(self._counters_map)
            boot = pickle.dumps(
                {"spec": spec, "data": data_r, "result": res_w, "counters": counters.fileno(), "parent": os.getpid(),
                 "file": log_fd}
            )
            paths = [os.path.abspath(p) if p else os.getcwd() for p in sys.path]
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _CHILD_CODE],
                stdin=subprocess.PIPE,
                pass_fds=(data_r, res_w, counters.fileno(), log_fd),
                close_fds=True,
            )
            assert self._proc.stdin is not None
            self._proc.stdin.write(json.dumps(paths).encode() + b"\n" + boot)
            self._proc.stdin.close()
        except OSError as e:
            self._kill_child()
            for fd in (data_r, data_w, res_r, res_w):
                os.close(fd)
            counters.close()
            raise LogError(f"log {self.path}: cannot start the writer process: {_os_reason(e)}") from e
        os.close(data_r)
        os.close(res_w)
        counters.close()  # the mapping stays valid
        self._fd = data_w
        self._res_fd = res_r
        self.writer_pid: int = self._proc.pid
        if timeout_s is None:
            return  # ready or not is checked at each hand-over and at close (_check_ready)
        try:
            self._check_ready(timeout_s)
        except LogError:
            self._kill_child()
            os.close(self._fd)
            os.close(self._res_fd)
            raise

    def _check_ready(self, timeout_s: float) -> None:
        """Take the writer process's start report, waiting up to timeout_s (0: only if it has
        come). LogError if it failed at start, exited, or is not ready within start_timeout_s."""
        if self._ready:
            return
        msg = self._recv_result(timeout_s)
        if msg is not None and msg[0] == "ready":
            self._ready = True
            return
        if msg is not None:
            raise LogError(msg[1])
        assert self._proc is not None
        try:
            code = self._proc.wait(1.0) if timeout_s > 0 else self._proc.poll()
        except subprocess.TimeoutExpired:
            code = None
        if code is not None:
            raise LogError(f"log {self.path}: the writer process exited with code {code} at start")
        if timeout_s > 0 or time.monotonic() > self._start_deadline:
            raise LogError(f"log {self.path}: the writer process not ready after {self._start_timeout_s:g} s")

    # ---- control thread

    @property
    def topics(self) -> tuple[str, ...]:
        return self._topics

    def write(self, topic: str, log_time_ns: int, values: tuple[Any, ...]) -> None:
        """Log one record (values in field order): one deque append (~0.3 us); once per batch
        interval also the batch's encoding and a non-blocking pipe write (~10-20 us). Never
        blocks (unless on_full="block").
        LogError for an unknown topic, a wrong number of values, or once the log has failed."""
        buf = self._buf
        buf.append((self._topic_index(topic, values), log_time_ns, values))
        if log_time_ns - self._batch_t0 >= self._batch_ns or len(buf) >= self._batch_max:
            self._hand_over(log_time_ns)

    def _topic_index(self, topic: str, values: tuple[Any, ...]) -> int:
        info = self._topic_info.get(topic)
        if info is None:
            raise _unknown_topic(self.path, topic, self._closed)
        if len(values) != info[1]:
            raise LogError(f"log {self.path}: {topic} takes {info[1]} values, got {len(values)}")
        return info[0]

    def _hand_over(self, log_time_ns: int) -> None:
        # Sent from the calling thread: a batch is ~60 records, encoded in ~10 us and written with
        # one non-blocking writev. A sender thread (measured) cost more than that in GIL hand-offs
        # and slowed the process's other Python work by ~40 %.
        self._batch_t0 = log_time_ns
        if self._failed is not None:
            raise self._failed
        if os.getpid() != self._owner_pid:
            raise LogError(f"log {self.path}: written from a forked child; only the process that opened it may")
        if not self._send_lock.acquire(blocking=False):
            return  # another thread is sending; the next hand-over takes these records
        try:
            if not self._ready:
                self._check_ready(0.0)
            self._drain(float("inf") if self._block else None)
        except LogError as e:
            self._failed = e
            raise
        finally:
            self._send_lock.release()

    def write_all(self, records: Iterable[tuple[str, int, tuple[Any, ...]]], timeout_s: float = 60.0) -> None:
        """Log (topic, log_time_ns, values) records that piled up (a backlog), waiting up to
        timeout_s for room in the channel as drain() does, so that none is dropped. Blocks: not
        for a control loop (a burst of thousands through write() finds the channel full whenever
        the writer process is slow to run, and write() drops what does not fit).
        LogError as write() for a bad record (nothing of the call is logged then)."""
        items = [(self._topic_index(topic, values), t, values) for topic, t, values in records]
        if not items:
            return
        self._buf.extend(items)
        self._batch_t0 = items[-1][1]
        self.drain(timeout_s)

    def event(self, log_time_ns: int, kind: str, source: str, message: str, state: str = "") -> None:
        """Convenience: one /events record."""
        self.write(TOPIC_EVENTS, log_time_ns, (log_time_ns, kind, source, message, state))

    def flush(self) -> None:
        """Send everything written so far now (without blocking; a full channel drops and
        counts, as always)."""
        if not self._closed:
            self._hand_over(self._batch_t0)

    def drain(self, timeout_s: float = 60.0) -> None:
        """Send every record written so far to the writer process, waiting up to timeout_s for
        room (blocks: not for the control loop). close() after it only adds the end record, so a
        LogError here (the writer process gone) comes before the caller composes the end record
        and the record can state the outcome the caller then reports (a close that loses records
        after the end record was written could not)."""
        if self._closed:
            return
        deadline = time.monotonic() + timeout_s
        with self._send_lock:
            if self._failed is not None:
                raise self._failed
            try:
                if not self._ready:
                    self._check_ready(0.0)
                self._drain(deadline)
            except LogError as e:
                self._failed = e
                raise

    @property
    def dropped_records(self) -> int:
        """Records dropped because the channel was full (exact; also reported on /events)."""
        return self._dropped

    @property
    def records_written(self) -> dict[str, int] | None:
        """Per-topic counts the writer process reported at close (None before close)."""
        return None if self._summary is None else dict(self._summary.records_written)

    @property
    def summary(self) -> LogSummary | None:
        return self._summary

    @property
    def in_flight_batches(self) -> int:
        """Frames in the pipe or in the writer process, not yet written."""
        return self._sent_batches - self._consumed[1]

    # ---- the channel: batches of records into the pipe to the writer process

    def _drain(self, deadline: float | None) -> None:
        """Send everything queued, in frames of at most batch_max_records records. deadline:
        None = real time (drop a frame the channel has no room for); else wait until then."""
        buf = self._buf
        pop = buf.popleft
        may_drop = deadline is None and not self._block
        while buf:
            # other threads only append: at least len(buf) records are there to take
            records: list[tuple[int, int, Any]] = [pop() for _ in range(min(len(buf), self._batch_max))]
            self._send_batch(records, deadline, may_drop)

    def _send_batch(self, records: list[tuple[int, int, Any]], deadline: float | None, may_drop: bool) -> None:
        if may_drop and self._sent_batches - self._consumed[1] >= self._max_inflight:
            self._count_dropped(records)  # no room: do not even pickle it
            return
        kind, payload = self._encode_records(records)
        if _FRAME.size + len(payload) > self._budget and len(records) > 1:
            # more than the channel can ever hold (a pipe that could not be enlarged): in halves
            half = len(records) // 2
            self._send_batch(records[:half], deadline, may_drop)
            self._send_batch(records[half:], deadline, may_drop)
            return
        if self._try_send(kind, payload):
            return
        if deadline is not None and self._send_waiting(kind, payload, deadline):
            return
        self._count_dropped(records)

    def _encode_records(self, records: list[tuple[int, int, Any]]) -> tuple[int, bytes]:
        head = (self._dropped, self._drop_t0, self._drop_t1)
        # pickle, not marshal: marshal is ~1 us a cycle faster but turns a numpy array into its
        # raw bytes without a word
        try:
            return _KIND_BATCH, _dumps_unshared((*head, records))
        except Exception:
            # a value that cannot be pickled: send the others, and a marker the writer
            # process turns into a counted, reported bad record
            fixed = []
            for ti, t, values in records:
                try:
                    pickle.dumps(values, 5)
                except Exception as e:
                    values = f"value not serializable: {type(e).__name__}: {e}"
                fixed.append((ti, t, values))
            return _KIND_BATCH, pickle.dumps((*head, fixed), 5)

    def _count_dropped(self, records: list[tuple[int, int, Any]]) -> None:
        if self._unreported == 0:  # log-time range of the drops the writer has not heard of yet
            self._drop_t0 = records[0][1]
        self._drop_t1 = records[-1][1]
        self._unreported += len(records)
        self._dropped += len(records)

    def _try_send(self, kind: int, payload: bytes) -> bool:
        """One non-blocking frame write; False if the channel has no room (nothing written)."""
        n = _FRAME.size + len(payload)
        consumed = self._consumed
        if (
            self._sent_batches - consumed[1] >= self._max_inflight
            or self._sent_bytes - consumed[0] + n > self._budget
        ):
            if n > self._budget:
                raise LogError(f"log {self.path}: a batch of {n} bytes exceeds the channel ({self._budget} bytes)")
            return False
        header = _FRAME.pack(len(payload), kind)
        try:
            done = os.writev(self._fd, (header, payload))
        except BlockingIOError:
            return False
        except OSError as e:  # BrokenPipeError: the writer process is gone
            raise LogError(f"log {self.path}: the writer process is gone ({self._child_reason()})") from e
        if done < n:  # cannot happen within the budget; finish the frame rather than corrupt it
            self._write_rest(memoryview(header + payload)[done:])
        self._sent_bytes += n
        self._sent_batches += 1
        self._unreported = 0  # every frame carries the drop counters
        return True

    def _write_rest(self, rest: memoryview, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while rest:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([], [self._fd], [], left)[1]:
                raise LogError(f"log {self.path}: the writer process stopped reading (channel stuck)")
            try:
                rest = rest[os.write(self._fd, rest) :]
            except BlockingIOError:
                continue
            except OSError as e:
                raise LogError(f"log {self.path}: the writer process is gone ({self._child_reason()})") from e

    def _send_waiting(self, kind: int, payload: bytes, deadline: float) -> bool:
        while True:
            if self._try_send(kind, payload):
                return True
            if not self._ready:
                self._check_ready(0.0)  # a writer process that never gets ready must not hang us
            if time.monotonic() >= deadline or self._proc is None or self._proc.poll() is not None:
                return False
            time.sleep(0.0002)

    # ---- results from the writer process (small pickled frames on a second pipe)

    def _recv_result(self, timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        buf = self._res_buf
        while True:
            if len(buf) >= _FRAME.size:
                length, _kind = _FRAME.unpack_from(buf, 0)
                if len(buf) >= _FRAME.size + length:
                    msg = pickle.loads(bytes(buf[_FRAME.size : _FRAME.size + length]))
                    del buf[: _FRAME.size + length]
                    return msg
            left = max(0.0, deadline - time.monotonic())  # 0: poll once
            if not select.select([self._res_fd], [], [], left)[0]:
                return None
            try:
                chunk = os.read(self._res_fd, 65536)
            except OSError:
                return None
            if not chunk:
                return None  # the writer process closed its end (exited)
            buf += chunk

    def _child_reason(self) -> str:
        msg = None
        try:
            msg = self._recv_result(0.5)
            if msg is not None and msg[0] == "ready":
                self._ready = True
                msg = self._recv_result(0.5)
        except Exception:
            pass
        if msg is not None and msg[0] == "error":
            return msg[1]
        code = None
        if self._proc is not None:
            try:
                code = self._proc.wait(0.5)
            except subprocess.TimeoutExpired:
                pass
        return f"exit code {code}" if code is not None else "no answer"

    # ---- end of session

    def close(self, final_metadata: Mapping[str, str] | None = None, timeout_s: float = 60.0) -> LogSummary:
        """Send what is left, let the writer process write "mrm_hil.end" (counts, end reason,
        plus final_metadata) and the summary, and wait for it. Idempotent: later calls return
        the first summary (or raise the first error). Blocks (up to timeout_s): not for the
        control loop, and not from a signal handler. LogError if the writer process failed
        (the file is then readable as a stream up to its last chunk)."""
        return self._close(final_metadata, timeout_s, "closed")

    def _close(self, final_metadata: Mapping[str, str] | None, timeout_s: float, reason: str) -> LogSummary:
        if self._closed:
            return self._closed_result()
        if os.getpid() != self._owner_pid:
            raise LogError(f"log {self.path}: close() called in a forked child; only the process that opened it may")
        final = _check_str_map(f"log {self.path}: final_metadata", final_metadata)
        self._closed = True
        deadline = time.monotonic() + timeout_s
        try:
            with self._send_lock:
                if self._failed is None:
                    try:
                        self._drain(deadline)  # everything left, waiting for room
                    except LogError as e:
                        self._failed = e
            if self._failed is not None and self._proc is not None and self._proc.poll() is not None:
                raise self._failed  # the writer process is gone: nothing can finish the file
            payload = pickle.dumps((self._dropped, self._drop_t0, self._drop_t1, reason, final), 5)
            if not self._send_waiting(_KIND_CLOSE, payload, deadline):
                raise LogError(f"log {self.path}: the writer process did not take the close request")
            self._check_ready(max(0.0, deadline - time.monotonic()))
            msg = self._recv_result(max(0.0, deadline - time.monotonic()))
            if msg is None and self._proc is not None and self._proc.poll() is None:
                # out of time: stop it before judging, so that what it reported last is final (a
                # file it finished meanwhile is a finished log whose end record states the outcome;
                # one it did not finish gets no end record after this error)
                self._kill_child()
                msg = self._recv_result(0.0)
                if msg is None:
                    raise LogError(f"log {self.path}: the writer process did not finish within {timeout_s:g} s (stopped)")
            if msg is None:
                raise LogError(f"log {self.path}: the writer process did not finish ({self._child_reason()})")
            if msg[0] != "done":
                raise LogError(msg[1])
            self._summary = msg[1]
            if self._failed is not None:  # the file is finished, but the session lost records
                raise self._failed
        except LogError as e:
            self._close_error = e
            raise
        finally:
            self._teardown(kill=self._summary is None)
        return self._summary

    def _closed_result(self) -> LogSummary:
        if self._close_error is not None:
            raise self._close_error
        if self._summary is None:
            raise LogError(f"log {self.path}: close failed earlier")
        return self._summary

    def _teardown(self, kill: bool) -> None:
        self._topic_info = {}
        _LIVE.discard(self)
        for fd in (self._fd, self._res_fd):
            try:
                os.close(fd)
            except OSError:
                pass
        if kill:
            self._kill_child()
        elif self._proc is not None:
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._kill_child()

    def _kill_child(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:  # pragma: no cover
                pass

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        _close_on_exit(self, exc_type, exc)


@atexit.register
def _close_all_at_exit() -> None:
    for w in list(_LIVE):
        if w._owner_pid != os.getpid():  # a forked child exiting: not its log to close
            continue
        try:
            w._close({}, 30.0, "atexit")
        except Exception:
            pass


# ---- the writer process


