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
import io
import json
import mmap
import operator
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal
import zlib
from array import array

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from mrm_hil.errors import LogError
from mrm_hil.log.schema import RecordType, fields_json, file_descriptor_set, message_class, units_json
from mrm_hil.log.topics import EVENT, TOPIC_EVENTS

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

SESSION_METADATA = "mrm_hil"
END_METADATA = "mrm_hil.end"
RESERVED_PREFIX = "log."
FORMAT_VERSION = "1"

DEFAULT_CHUNK_SIZE_BYTES = 32 * 1024
MAX_CHUNK_SIZE_BYTES = 64 * 1024 - 256  # chunk record (header + data) stays <= 64 KiB
DEFAULT_FLUSH_INTERVAL_NS = 100_000_000
DEFAULT_BATCH_INTERVAL_NS = 10_000_000
DEFAULT_BATCH_MAX_RECORDS = 512
DEFAULT_MAX_INFLIGHT_BATCHES = 64
DEFAULT_COMPRESSION = "zstd"

Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION = ("zstd", "lz4", "none")

_MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log, publish time
_MAX_BAD_RECORD_EVENTS = 10

_MEDIA_TYPES = {
    ".json": "application/json",
    ".toml": "application/toml",
    ".yaml": "application/yaml",
    ".yml": "application/yaml",
    ".csv": "text/csv",
    ".txt": "text/plain",
    ".md": "text/markdown",
    ".dbc": "text/plain",
}


@dataclass(frozen=True)
class LogSummary:
    """What close() reports (the same numbers are in the file's "mrm_hil.end" metadata)."""

    path: str
    records_written: dict[str, int]
    dropped_records: int
    bad_records: int
    chunks: int
    file_bytes: int
    end_reason: str
    writer_busy_s: float

    @property
    def total_written(self) -> int:
        return sum(self.records_written.values())


# --------------------------------------------------------------------------------------------
# validation shared by both writers (runs in the caller, so errors surface at construction)


@dataclass(frozen=True)
class _Spec:
    path: str
    topics: tuple[str, ...]
    types: tuple[RecordType, ...]
    metadata: dict[str, str]
    attachments: tuple[tuple[str, str, bytes], ...]
    chunk_size: int
    compression: str
    flush_interval_ns: int


def _check_int(name: str, value: Any, lo: int, hi: int | None = None) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < lo or (hi is not None and value > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise LogError(f"log writer: {name} must be an int {rng}, got {value!r}")
    return value


def _check_str_map(what: str, data: Mapping[str, str] | None) -> dict[str, str]:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise LogError(f"{what} must be a dict of str -> str, got {type(data).__name__}")
    out: dict[str, str] = {}
    for k, v in data.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise LogError(f"{what}: key {k!r} -> {type(v).__name__}: keys and values must be str")
        if k.startswith(RESERVED_PREFIX):
            raise LogError(f"{what}: key {k!r} uses the prefix {RESERVED_PREFIX!r}, reserved for the log writer")
        out[k] = v
    return out


def _make_spec(
    path: str | os.PathLike[str],
    record_types: Mapping[str, RecordType],
    metadata: Mapping[str, str] | None,
    attachments: Mapping[str, bytes] | None,
    chunk_size_bytes: int,
    compression: str,
    flush_interval_ns: int,
) -> _Spec:
    path_s = os.fspath(path)
    if not isinstance(record_types, Mapping) or not record_types:
        raise LogError(f"log {path_s}: record_types must be a non-empty dict topic -> RecordType")
    types: dict[str, RecordType] = {}
    for topic, rt in record_types.items():
        if not isinstance(topic, str) or not topic.startswith("/") or len(topic) < 2:
            raise LogError(f"log {path_s}: topic {topic!r} must be a string starting with '/'")
        if not isinstance(rt, RecordType):
            raise LogError(f"log {path_s}: topic {topic}: {rt!r} is not a RecordType")
        message_class(rt)  # LogError if protobuf rejects it
        types[topic] = rt
    if TOPIC_EVENTS not in types:
        types[TOPIC_EVENTS] = EVENT  # the writer reports drops and bad records there
    elif types[TOPIC_EVENTS] != EVENT:
        raise LogError(f"log {path_s}: {TOPIC_EVENTS} must use the EVENT record type (the writer writes to it)")
    meta = _check_str_map(f"log {path_s}: metadata", metadata)
    meta[RESERVED_PREFIX + "format"] = FORMAT_VERSION
    meta[RESERVED_PREFIX + "fields"] = fields_json(types)
    meta[RESERVED_PREFIX + "units"] = units_json(types)
    atts: list[tuple[str, str, bytes]] = []
    for name, data in (attachments or {}).items():
        if not isinstance(name, str) or not name:
            raise LogError(f"log {path_s}: attachment name {name!r} must be a non-empty str")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise LogError(f"log {path_s}: attachment {name!r} must be bytes, got {type(data).__name__}")
        media = _MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")
        atts.append((name, media, bytes(data)))
    _check_int("chunk_size_bytes", chunk_size_bytes, 1024, MAX_CHUNK_SIZE_BYTES)
    _check_int("flush_interval_ns", flush_interval_ns, 1)
    if compression not in _COMPRESSION:
        raise LogError(f"log writer: compression must be one of {', '.join(_COMPRESSION)}, got {compression!r}")
    try:
        _compressor(compression)
    except ImportError as e:
        raise LogError(f"log writer: compression {compression!r} needs a package that is not installed ({e})") from e
    return _Spec(
        path=path_s,
        topics=tuple(types),
        types=tuple(types.values()),
        metadata=meta,
        attachments=tuple(atts),
        chunk_size=chunk_size_bytes,
        compression=compression,
        flush_interval_ns=flush_interval_ns,
    )


def _os_reason(e: OSError) -> str:
    return e.strerror or str(e)


def _close_quietly(fd: int) -> None:
    try:
        os.close(fd)
    except OSError:
        pass


def create_log_file(path: str | os.PathLike[str]) -> int:
    """Create a new log file and return its descriptor (write-only, close-on-exec). Never opens a
    file that exists, of any kind: a log is never overwritten, and two sessions given one path
    must not both write into one file (the second would destroy the first's log while both
    end normally). LogError, one line naming the path, otherwise."""
    shown = os.fspath(path)
    try:
        return os.open(shown, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
    except FileExistsError:
        raise LogError(
            f"cannot create log {shown}: it exists (a log is never overwritten: give another path, "
            "or move that file away first)"
        ) from None
    except OSError as e:
        raise LogError(f"cannot create log {shown}: {_os_reason(e)}") from e


def discard_created_log(fd: int, path: str) -> None:
    """Close and remove a log file create_log_file made that holds no record (a writer that could
    not start): it must not block the path. Removed only while the path still names that file."""
    try:
        mine = os.fstat(fd)
        there = os.stat(path, follow_symlinks=False)
        if (mine.st_dev, mine.st_ino) == (there.st_dev, there.st_ino):
            os.unlink(path)
    except OSError:
        pass
    _close_quietly(fd)


# --------------------------------------------------------------------------------------------
# a small chunked MCAP writer. mcap.writer.Writer spends ~4 us of Python per message (a record
# builder call per field); here a message is one struct.pack into the open chunk, and the other
# records (few) are written with mcap's own record classes. Layout as the MCAP spec gives it.

MCAP_MAGIC = b"\x89MCAP0\r\n"
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log, publish
_MSG_FIXED = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, records byte length
_BIG_ENDIAN = sys.byteorder != "little"


def _compressor(name: str) -> Any:
    if name == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=1).compress  # ratio of level 3 within 1 %, 30 % faster (bench_log)
    if name == "lz4":
        import lz4.frame

        return lz4.frame.compress
    return None


def _write_at(fd: int, data: bytes | bytearray, offset: int) -> None:
    """pwrite all of data at offset (a regular file takes it in one call; loop for the rest)."""
    view = memoryview(data)
    while view:
        done = os.pwrite(fd, view, offset)
        view = view[done:]
        offset += done


def _stream_end() -> bytes:
    """Data end, a footer without summary, the closing magic: what every commit leaves after the
    last complete record, so a file whose writer is killed is still a valid MCAP file (mcap's own
    readers read it to its last chunk). The next commit writes over it."""
    rb = RecordBuilder()
    DataEnd(data_section_crc=0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    return rb.end() + MCAP_MAGIC


_STREAM_END = _stream_end()


class _McapFile:
    """Writes one chunked, indexed MCAP file to a file descriptor (data section first, summary
    and footer at finish()). Records collect in memory and reach the file at commits (the
    preamble, every finished chunk, the finish), each one pwrite that ends in _STREAM_END."""

    def __init__(self, fd: int, compression: str, library: str) -> None:
        self._fd = fd
        self._rb = RecordBuilder()
        self._pos = 0  # offset of the next record (pending bytes included)
        self._pending = bytearray()
        self.committed_bytes = 0  # bytes of real records in the file (the stream end follows them)
        self._compression = "" if compression == "none" else compression
        self._compress = _compressor(compression)
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._t_start: int | None = None
        self._t_end = 0
        self._chunk = bytearray()
        self._index: dict[int, array] = {}
        self._c_min = 0
        self._c_max = 0
        self.chunk_count = 0
        self._raw(MCAP_MAGIC)
        Header(profile="", library=library).write(self._rb)
        self._emit()

    def _raw(self, data: bytes | bytearray | memoryview) -> None:
        self._pending += data
        self._pos += len(data)

    def commit(self) -> None:
        """Hand everything pending to the OS, followed by the stream end (OSError as it comes)."""
        _write_at(self._fd, self._pending + _STREAM_END, self.committed_bytes)
        self.committed_bytes = self._pos
        self._pending = bytearray()

    def rollback(self) -> None:
        """After a failed commit: drop what was pending and cut the file back to the last commit
        (a half-written end record must not claim how the session ended). Best effort: the
        failure itself has been raised already."""
        self._pending = bytearray()
        self._pos = self.committed_bytes
        try:
            os.ftruncate(self._fd, self.committed_bytes)
            _write_at(self._fd, _STREAM_END, self.committed_bytes)
        except OSError:
            pass

    def _emit(self) -> int:
        data = self._rb.end()
        self._raw(data)
        return len(data)

    # top-level records

    def metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._pos
        Metadata(name=name, metadata=data).write(self._rb)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._emit(), name=name))

    def attachment(self, name: str, media_type: str, data: bytes, log_time: int = 0, create_time: int = 0) -> None:
        offset = self._pos
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data).write(
            self._rb
        )
        length = self._emit()
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        sch = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(sch)
        sch.write(self._rb)
        self._emit()
        return sch.id

    def channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] | None = None) -> int:
        ch = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            metadata=dict(metadata or {}),
            schema_id=schema_id,
        )
        self._channels.append(ch)
        self._index[ch.id] = array("Q")
        ch.write(self._rb)
        self._emit()
        return ch.id

    # messages

    @property
    def chunk_bytes(self) -> int:
        """Uncompressed size of the open chunk."""
        return len(self._chunk)

    def message(self, channel_id: int, sequence: int, log_time: int, data: bytes) -> None:
        chunk = self._chunk
        index = self._index[channel_id]
        if not chunk:
            self._c_min = self._c_max = log_time
        elif log_time < self._c_min:
            self._c_min = log_time
        elif log_time > self._c_max:
            self._c_max = log_time
        index.append(log_time)
        index.append(len(chunk))
        chunk += _MSG_HEAD.pack(Opcode.MESSAGE, _MSG_FIXED + len(data), channel_id, sequence, log_time, log_time)
        chunk += data

    def flush_chunk(self) -> bool:
        """Write the open chunk (if any) and its message indexes; flush the file object."""
        raw = self._chunk
        if not raw:
            return False
        body = bytes(raw)
        crc = zlib.crc32(body)
        data = self._compress(body) if self._compress is not None else body
        comp = self._compression.encode()
        start = self._pos
        length = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(data)
        self._raw(
            _CHUNK_HEAD.pack(Opcode.CHUNK, length, self._c_min, self._c_max, len(body), crc)
            + struct.pack("<I", len(comp))
            + comp
            + struct.pack("<Q", len(data))
        )
        self._raw(data)
        index_start = self._pos
        offsets: dict[int, int] = {}
        parts: list[bytes] = []
        pos = index_start
        for cid, idx in self._index.items():
            if not idx:
                continue
            n = len(idx) // 2
            self._counts[cid] = self._counts.get(cid, 0) + n
            self._message_count += n
            if _BIG_ENDIAN:  # MCAP is little-endian
                idx.byteswap()
            rec = _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + 16 * n, cid, 16 * n) + idx.tobytes()
            offsets[cid] = pos
            pos += len(rec)
            parts.append(rec)
            del idx[:]
        self._raw(b"".join(parts))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._c_min,
                message_end_time=self._c_max,
                chunk_start_offset=start,
                chunk_length=index_start - start,
                message_index_offsets=offsets,
                message_index_length=pos - index_start,
                compression=self._compression,
                compressed_size=len(data),
                uncompressed_size=len(body),
            )
        )
        if self._t_start is None or self._c_min < self._t_start:
            self._t_start = self._c_min
        self._t_end = max(self._t_end, self._c_max)
        self.chunk_count += 1
        self._chunk = bytearray()
        self.commit()
        return True

    def finish(self) -> None:
        """Last chunk, data end, summary (schemas, channels, statistics, indexes), footer."""
        self.flush_chunk()
        DataEnd(data_section_crc=0).write(self._rb)
        self._emit()
        summary_start = self._pos
        rb = self._rb
        groups: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list[Any]) -> None:
            if not records:
                return
            begin = rb.count
            for r in records:
                r.write(rb)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin, group_length=rb.count - begin))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(
            Opcode.STATISTICS,
            [
                Statistics(
                    attachment_count=len(self._attachment_indexes),
                    channel_count=len(self._channels),
                    channel_message_counts={c.id: self._counts.get(c.id, 0) for c in self._channels},
                    chunk_count=self.chunk_count,
                    message_count=self._message_count,
                    message_end_time=self._t_end,
                    message_start_time=self._t_start or 0,
                    metadata_count=len(self._metadata_indexes),
                    schema_count=len(self._schemas),
                )
            ],
        )
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offsets_start = summary_start + rb.count
        for g in groups:
            g.write(rb)
        summary = rb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offsets_start), crc)
        self._raw(summary)
        Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc).write(self._rb)
        self._emit()
        self._raw(MCAP_MAGIC)
        _write_at(self._fd, self._pending, self.committed_bytes)
        self.committed_bytes = self._pos
        self._pending = bytearray()
        os.ftruncate(self._fd, self._pos)  # nothing of an earlier stream end may follow the magic


# --------------------------------------------------------------------------------------------
# the MCAP side: protobuf encoding and chunking (writer process, or InlineLogWriter's thread)


class _BadRecord(Exception):
    pass


class _Encoder:
    __slots__ = ("topic", "cls", "names", "n", "bytes_idx", "sized", "channel_id", "seq")

    def __init__(self, topic: str, rt: RecordType, channel_id: int) -> None:
        self.topic = topic
        self.cls = message_class(rt)
        self.names = rt.field_names
        self.n = len(rt.fields)
        self.bytes_idx = tuple(i for i, f in enumerate(rt.fields) if f.kind == "bytes" and not f.repeated)
        self.sized = tuple((i, f.size) for i, f in enumerate(rt.fields) if f.repeated and f.size)
        self.channel_id = channel_id
        self.seq = 0

    def encode(self, values: tuple[Any, ...]) -> bytes:
        try:
            if len(values) != self.n:
                raise _BadRecord(f"{self.topic}: {len(values)} values for {self.n} fields")
            kw = dict(zip(self.names, values))
            for i in self.bytes_idx:
                v = values[i]
                if isinstance(v, (bytearray, memoryview)):
                    kw[self.names[i]] = bytes(v)
            for i, size in self.sized:
                if len(values[i]) != size:
                    raise _BadRecord(f"{self.topic}.{self.names[i]}: {len(values[i])} values, expected {size}")
            return self.cls(**kw).SerializeToString()
        except (TypeError, ValueError, OverflowError, AttributeError) as e:
            raise _BadRecord(f"{self.topic}: {type(e).__name__}: {e}"[:500]) from None


class _Sink:
    """Writes one MCAP file. Not thread-safe; raises LogError on I/O errors."""

    def __init__(self, spec: _Spec, fd: int | None = None) -> None:
        """fd: the log file as create_log_file made it (the writer process gets it from its
        parent); None: create spec.path here."""
        self.spec = spec
        self._fd = create_log_file(spec.path) if fd is None else fd
        try:
            self._w = _McapFile(self._fd, spec.compression, f"mrm-hil/{_version()}")
            self._w.metadata(SESSION_METADATA, dict(spec.metadata))  # first record after the header
            for name, media, data in spec.attachments:
                self._w.attachment(name, media, data)
            self._encoders: list[_Encoder] = []
            for topic, rt in zip(spec.topics, spec.types):
                sid = self._w.schema(rt.full_name, "protobuf", file_descriptor_set(rt))
                self._encoders.append(_Encoder(topic, rt, self._w.channel(topic, "protobuf", sid)))
            self._w.commit()  # header, metadata, attachments, schemas, channels: on disk at once
        except OSError as e:
            discard_created_log(self._fd, spec.path)  # holds no record yet
            raise LogError(f"cannot write log {spec.path}: {_os_reason(e)}") from e
        self._events_ti = spec.topics.index(TOPIC_EVENTS)
        self._counts = [0] * len(spec.topics)
        self._chunk_t0: int | None = None
        self._chunk_wall0 = 0
        self._last_t = 0
        self.chunks = 0
        self.bad_records = 0
        self.dropped_records = 0
        self.busy_ns = 0
        self._finished = False

    # -- records

    def add(self, ti: int, t: Any, values: tuple[Any, ...]) -> None:
        """Encode and add one record; _BadRecord if it cannot be encoded (nothing is added)."""
        try:
            enc = self._encoders[ti]
        except (IndexError, TypeError):
            raise _BadRecord(f"no topic number {ti!r}") from None
        try:
            t = operator.index(t)
        except TypeError:
            raise _BadRecord(f"{enc.topic}: log time {t!r} is not an integer ns") from None
        if not 0 <= t < 1 << 64:
            raise _BadRecord(f"{enc.topic}: log time {t} ns outside 0..2**64-1")
        data = enc.encode(values)
        w = self._w
        if w.chunk_bytes + _MESSAGE_OVERHEAD + len(data) > self.spec.chunk_size and self._chunk_t0 is not None:
            self.flush()
        w.message(enc.channel_id, enc.seq, t, data)
        enc.seq = (enc.seq + 1) & 0xFFFFFFFF
        self._counts[ti] += 1
        self._last_t = t
        if self._chunk_t0 is None:
            self._chunk_t0 = t
            self._chunk_wall0 = time.monotonic_ns()
        elif t - self._chunk_t0 >= self.spec.flush_interval_ns:
            self.flush()

    def add_reporting(self, ti: int, t: Any, values: tuple[Any, ...]) -> None:
        """add(), but a bad record is counted and reported on /events instead of raised."""
        try:
            if values.__class__ is str:  # the producer could not serialize it; says why
                raise _BadRecord(f"{self.spec.topics[ti] if 0 <= ti < len(self.spec.topics) else ti}: {values}")
            self.add(ti, t, values)
        except _BadRecord as e:
            self.bad_records += 1
            if self.bad_records <= _MAX_BAD_RECORD_EVENTS:
                more = " (further bad records are only counted)" if self.bad_records == _MAX_BAD_RECORD_EVENTS else ""
                self.event(t, "log_bad_record", f"record not written: {e}{more}")

    def event(self, t: Any, kind: str, message: str) -> None:
        """An /events record from the log itself (source "log")."""
        try:
            t = operator.index(t)
            if not 0 <= t < 1 << 64:
                raise TypeError
        except TypeError:
            t = self._last_t
        message = message[:1000].encode("utf-8", "replace").decode("utf-8")
        try:
            self.add(self._events_ti, t, (t, kind, "log", message, ""))
        except _BadRecord:  # pragma: no cover - only strings and an int
            pass

    def note_dropped(self, dropped_total: int, t_first: int, t_last: int) -> None:
        """The producer says it has dropped dropped_total records so far: report the news."""
        if dropped_total > self.dropped_records:
            delta = dropped_total - self.dropped_records
            self.dropped_records = dropped_total
            self.event(
                t_first,
                "log_drop",
                f"log channel full: {delta} records dropped between log times {t_first} and {t_last} ns "
                f"({dropped_total} dropped in total)",
            )

    # -- chunks

    def flush(self) -> None:
        """Finish the chunk in progress and hand it to the OS."""
        if self._chunk_t0 is None:
            return
        try:
            self._w.flush_chunk()
        except OSError as e:
            raise LogError(f"cannot write log {self.spec.path}: {_os_reason(e)}") from e
        self.chunks += 1
        self._chunk_t0 = None

    def tick(self, now_ns: int) -> None:
        """Finish the chunk if it has been open for flush_interval_ns of wall time."""
        if self._chunk_t0 is not None and now_ns - self._chunk_wall0 >= self.spec.flush_interval_ns:
            self.flush()

    def counts(self) -> dict[str, int]:
        return dict(zip(self.spec.topics, self._counts))

    def finish(self, end_reason: str, final_metadata: Mapping[str, str] | None = None) -> LogSummary:
        if self._finished:
            raise LogError(f"log {self.spec.path} already finished")
        self._finished = True
        try:
            self.flush()
            counts = self.counts()
            end = {
                RESERVED_PREFIX + "end_reason": end_reason,
                RESERVED_PREFIX + "producer_lost": "true" if end_reason == "producer_lost" else "false",
                RESERVED_PREFIX + "records_written": json.dumps(counts, separators=(",", ":")),
                RESERVED_PREFIX + "dropped_records": str(self.dropped_records),
                RESERVED_PREFIX + "bad_records": str(self.bad_records),
                RESERVED_PREFIX + "chunks": str(self.chunks),
                RESERVED_PREFIX + "writer_busy_s": f"{self.busy_ns / 1e9:.6f}",
            }
            end.update(final_metadata or {})
            self._w.metadata(END_METADATA, end)
            try:
                self._w.finish()
            except OSError:
                self._w.rollback()  # no end record without the summary after it: see rollback()
                raise
            try:
                os.fsync(self._fd)
            except OSError:
                pass
            size = self._w.committed_bytes
        except OSError as e:
            raise LogError(f"cannot finish log {self.spec.path}: {_os_reason(e)}") from e
        finally:
            _close_quietly(self._fd)
        return LogSummary(
            path=self.spec.path,
            records_written=counts,
            dropped_records=self.dropped_records,
            bad_records=self.bad_records,
            chunks=self.chunks,
            file_bytes=size,
            end_reason=end_reason,
            writer_busy_s=self.busy_ns / 1e9,
        )

    def abort(self) -> None:
        """Close the file without a summary (it stays readable as a stream)."""
        if not self._finished:
            self._finished = True
            _close_quietly(self._fd)


def _version() -> str:
    try:
        from mrm_hil import __version__

        return __version__
    except ImportError:  # pragma: no cover
        return "?"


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


_KIND_BATCH = 1
_KIND_CLOSE = 2
_FRAME = struct.Struct("<II")  # payload length, kind
_COUNTERS = struct.Struct("<QQ")  # bytes, batches the writer process has taken in
_PAGE = 4096
_F_SETPIPE_SZ = 1031
_F_GETPIPE_SZ = 1032
_WANTED_PIPE_BYTES = 1 << 20

# The writer process is a fresh interpreter started with subprocess, given exactly its four file
# descriptors (its two pipe ends, the shared counters, the log file its parent created). Unlike
# multiprocessing's spawn it does not re-run the parent's __main__ module (no `if __name__ ==
# "__main__"` guard needed, no CLI imports repeated), and unlike fork it is safe with threads and
# inherits no other descriptor, so EOF on its pipe means what it says.
_CHILD_CODE = (
    "import sys, json; sys.path[:0] = json.loads(sys.stdin.buffer.readline()); "
    "from mrm_hil.log.writer import _child_main; _child_main()"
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
        info = self._topic_info.get(topic)
        if info is None:
            raise _unknown_topic(self.path, topic, self._closed)
        if len(values) != info[1]:
            raise LogError(f"log {self.path}: {topic} takes {info[1]} values, got {len(values)}")
        buf = self._buf
        buf.append((info[0], log_time_ns, values))
        if log_time_ns - self._batch_t0 >= self._batch_ns or len(buf) >= self._batch_max:
            self._hand_over(log_time_ns)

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


def _dumps_unshared(obj: Any) -> bytes:
    """pickle.dumps (protocol 5) without the memo: ~2.4x faster on a batch of records (measured:
    87 vs 212 us for 300 records), which are trees of small values; an object that refers to
    itself raises (RecursionError) instead of pickling, and the caller falls back per record."""
    out = io.BytesIO()
    pickler = pickle.Pickler(out, 5)
    pickler.fast = True  # documented (and deprecated) CPython switch: no memo, no PUT opcodes
    pickler.dump(obj)
    return out.getvalue()


def _grow_pipe(fd: int) -> int:
    """Enlarge the pipe (Linux) and return its capacity in bytes."""
    try:
        import fcntl

        try:
            fcntl.fcntl(fd, _F_SETPIPE_SZ, _WANTED_PIPE_BYTES)
        except OSError:
            pass
        return int(fcntl.fcntl(fd, _F_GETPIPE_SZ))
    except (ImportError, OSError):
        return 64 * 1024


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

_POLL_S = 0.05


def _send_msg(fd: int, msg: Any) -> None:
    payload = pickle.dumps(msg, 5)
    data = memoryview(_FRAME.pack(len(payload), 0) + payload)
    while data:
        data = data[os.write(fd, data) :]


def _send_quietly(fd: int, msg: Any) -> None:
    try:
        _send_msg(fd, msg)
    except OSError:
        pass  # the producer is gone; the file says everything


def _child_main() -> None:
    """Entry point of the writer process (see _CHILD_CODE)."""
    # Ctrl-C and a group SIGTERM reach this process too: the runtime stops gracefully and closes
    # the log, so this process must not die first. It ends on close, on EOF, or when its parent
    # is gone.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    boot = pickle.loads(sys.stdin.buffer.read())
    spec: _Spec = boot["spec"]
    result: int = boot["result"]
    counters_map = mmap.mmap(boot["counters"], _PAGE)
    os.close(boot["counters"])
    consumed = (ctypes.c_uint64 * 2).from_buffer(counters_map)
    try:
        sink = _Sink(spec, boot["file"])
    except LogError as e:
        _send_quietly(result, ("error", str(e)))
        raise SystemExit(1) from None
    except Exception as e:  # pragma: no cover - report anything rather than die silently
        _send_quietly(result, ("error", f"log {spec.path}: writer process failed at start: {type(e).__name__}: {e}"))
        raise SystemExit(1) from None
    _send_quietly(result, ("ready", os.getpid()))
    try:
        summary = _writer_loop(sink, boot["data"], consumed, boot["parent"])
    except LogError as e:
        sink.abort()
        _send_quietly(result, ("error", str(e)))
        raise SystemExit(1) from None
    except BaseException as e:
        sink.abort()
        _send_quietly(result, ("error", f"log {spec.path}: writer process failed: {type(e).__name__}: {e}"))
        raise
    _send_quietly(result, ("done", summary))
    # The file is finished and closed, the summary sent: leave without the interpreter's
    # teardown (~30 ms with protobuf loaded), which every session's close waited for.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _writer_loop(sink: _Sink, fd: int, consumed: Any, parent_pid: int) -> LogSummary:
    buf = bytearray()
    eof = False
    parent_gone = False
    while True:
        if not eof:
            ready = select.select([fd], [], [], _POLL_S)[0]
            if ready:
                chunk = os.read(fd, 1 << 20)
                if chunk:
                    buf += chunk
                else:
                    eof = True
            elif os.getppid() != parent_pid:
                # parent died but someone else still holds the write end: take what is there
                parent_gone = True
                os.set_blocking(fd, False)
                while True:
                    try:
                        chunk = os.read(fd, 1 << 20)
                    except BlockingIOError:
                        break
                    if not chunk:
                        break
                    buf += chunk
                eof = True
        # handle every complete frame in the buffer
        pos = 0
        t_start = time.perf_counter_ns()
        while len(buf) - pos >= _FRAME.size:
            length, kind = _FRAME.unpack_from(buf, pos)
            end = pos + _FRAME.size + length
            if end > len(buf):
                break
            try:
                with memoryview(buf) as view:
                    payload = pickle.loads(view[pos + _FRAME.size : end])
            except Exception as e:  # a corrupt channel: keep what is written, finish the file
                sink.event(sink._last_t, "log_channel_corrupt", f"log channel corrupt ({type(e).__name__}: {e})")
                return sink.finish("channel_corrupt")
            if kind == _KIND_BATCH:
                dropped, d0, d1, records = payload
                sink.note_dropped(dropped, d0, d1)
                add = sink.add_reporting
                for ti, t, values in records:
                    add(ti, t, values)
            elif kind == _KIND_CLOSE:
                dropped, d0, d1, reason, final = payload
                sink.note_dropped(dropped, d0, d1)
                sink.busy_ns += time.perf_counter_ns() - t_start
                return sink.finish(reason, final)
            pos = end
            consumed[0] += _FRAME.size + length
            consumed[1] += 1
        if pos:
            del buf[:pos]
            sink.busy_ns += time.perf_counter_ns() - t_start
        sink.tick(time.monotonic_ns())
        if eof:
            break
    # the producer ended without close(): write what arrived and finish the file
    why = "its parent process is gone" if parent_gone else "the channel reached EOF"
    if buf:
        why += f"; {len(buf)} bytes of an incomplete batch discarded"
    sink.event(sink._last_t, "log_producer_lost", f"log producer lost ({why}); file finished by the writer process")
    return sink.finish("producer_lost")
