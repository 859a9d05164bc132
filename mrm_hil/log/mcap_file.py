"""The file side of the session log: an MCAP file written record by record by the writer process,
crash-safe at every chunk (writer.py says how the file is laid out and why), the encoding of the
records (protobuf, their schemas and channels) and the specs they are checked against."""

from __future__ import annotations

import json
import operator
import os
import struct
import sys
import time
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


SESSION_METADATA = "mrm_hil"


END_METADATA = "mrm_hil.end"


RESERVED_PREFIX = "log."


FORMAT_VERSION = "1"


DEFAULT_CHUNK_SIZE_BYTES = 32 * 1024


MAX_CHUNK_SIZE_BYTES = 64 * 1024 - 256  # chunk record (header + data) stays <= 64 KiB


DEFAULT_FLUSH_INTERVAL_NS = 100_000_000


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
