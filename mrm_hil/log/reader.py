"""Read an mrm-hil session log (MCAP + protobuf), finished or not.

``open_log(path)`` scans the file once, record by record, as a stream: it checks every chunk
(decompression and CRC), counts messages, and collects metadata, attachments, schemas and
channels. A file whose writer was killed, or that was cut, is read up to its last complete
chunk. Where the stream stops at a damaged record and the file still has its summary, the
chunks (and metadata, attachments) after that record are read through the summary's indexes,
so one bad chunk hides only its own records. ``.finished`` says whether the footer and summary
are there and nothing was damaged; ``.truncated`` whether the file ends before its summary (cut,
or its writer stopped first); ``.damage`` is one line saying what is wrong and how far the file
reads; ``.skipped_chunks`` and ``.skipped_records`` count what a damage hid. Messages are
decoded with the schemas stored in the file (FileDescriptorSet), not with this package's record
definitions, so older logs read.

Errors: LogError with a one-line message for a missing, empty, non-MCAP or corrupt file, and for a
file that is not an mrm-hil log (no "mrm_hil" metadata record).
"""

from __future__ import annotations

import io
import json
import operator
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FieldDescriptor
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)

from mrm_hil.errors import LogError
from mrm_hil.log.schema import RecordType, record_type_from_json
from mrm_hil.log.writer import END_METADATA, RESERVED_PREFIX, SESSION_METADATA
from mrm_hil.log.mcap_file import MCAP_MAGIC

__all__ = ["open_log", "LogFile"]

_HEAD = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQ")  # channel id, sequence, log time (publish time follows)
_MSG_DATA = 2 + 4 + 8 + 8
_DTYPES = {  # numpy dtype names (numpy is imported when columns() is first used)
    "double": "float64",
    "int64": "int64",
    "uint64": "uint64",
    "uint32": "uint32",
    "bool": "bool",
    "string": object,
    "bytes": object,
}


class _Damage(Exception):
    pass


class _Truncated(_Damage):
    """The file ends before its summary."""


_FOOTER_RECORD_BYTES = 9 + 8 + 8 + 4


@dataclass(frozen=True)
class _Segment:
    """Where messages live: a chunk record's body, or one top-level message record."""

    offset: int  # of the record body
    length: int
    is_chunk: bool
    channels: frozenset[int]


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise _Damage(f"unsupported chunk compression {compression!r}")


def _chunk_records(body: bytes) -> bytes:
    """Check a chunk record body (lengths, decompression, CRC); return its records."""
    if len(body) < 8 + 8 + 8 + 4 + 4:
        raise _Damage("chunk record too short")
    _t0, _t1, size, crc, clen = struct.unpack_from("<QQQII", body, 0)
    pos = 32
    compression = body[pos : pos + clen].decode("utf-8")
    pos += clen
    (dlen,) = struct.unpack_from("<Q", body, pos)
    pos += 8
    if pos + dlen > len(body):
        raise _Damage("chunk data longer than its record")
    try:
        data = _decompress(compression, body[pos : pos + dlen], size)
    except _Damage:
        raise
    except Exception as e:  # zstd/lz4 errors
        raise _Damage(f"chunk does not decompress ({type(e).__name__}: {e})") from None
    if len(data) != size:
        raise _Damage(f"chunk decompresses to {len(data)} bytes, header says {size}")
    if crc and zlib.crc32(data) != crc:
        raise _Damage("chunk CRC mismatch")
    return data


def _inner_records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of each record in a chunk's records."""
    pos, n = 0, len(data)
    while pos < n:
        if pos + 9 > n:
            raise _Damage("chunk ends inside a record header")
        op, length = _HEAD.unpack_from(data, pos)
        start = pos + 9
        end = start + length
        if end > n:
            raise _Damage("chunk record runs past the chunk")
        yield op, start, end
        pos = end


class LogFile:
    """A scanned log. Cheap to keep; messages are read from the file on demand."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.attachment_media_types: dict[str, str] = {}
        self.finished = False
        self.truncated = False
        self.damage: str | None = None
        self.skipped_chunks = 0
        self.skipped_records: int | None = 0  # None: unknown (no summary statistics to count against)
        self.chunks_read = 0
        self.header: Header | None = None
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._counts: dict[int, int] = {}
        self._segments: list[_Segment] = []
        self._classes: dict[int, Any] = {}
        self._last_log_time: int | None = None
        self._first_log_time: int | None = None
        self.size_bytes = 0
        self.valid_bytes = 0

    # ---- scanning

    def _scan(self) -> None:
        size = self.path.stat().st_size
        self.size_bytes = size
        with open(self.path, "rb") as f:
            if f.read(8) != MCAP_MAGIC:
                raise LogError(f"{self.path}: not an MCAP file (bad magic)")
            pos = 8
            footer: Footer | None = None
            why: str | None = None
            ran_out = False  # the stream stopped because the file ends, not at a damaged record
            try:
                while True:
                    head = f.read(9)
                    if len(head) < 9:
                        if head:
                            raise _Truncated(f"ends inside a record header at byte {pos}")
                        raise _Truncated(f"ends at byte {pos} without a footer")
                    op, length = _HEAD.unpack(head)
                    if length > size - pos - 9:
                        raise _Truncated(f"the record at byte {pos} ({length} bytes) runs past the end of the file")
                    body = f.read(length)
                    if self.header is None and op != Opcode.HEADER:
                        raise LogError(f"{self.path}: corrupt MCAP: first record is not a header")
                    if op == Opcode.FOOTER:
                        footer = Footer.read(ReadDataStream(io.BytesIO(body)))
                        break
                    self._record(op, body, pos + 9)
                    pos += 9 + length
                    if op != Opcode.DATA_END:
                        self.valid_bytes = pos
                if f.read(8) != MCAP_MAGIC:
                    raise _Damage("footer not followed by the closing magic")
                if footer.summary_start == 0:
                    # what the writer leaves after every chunk until it finishes (writer.py)
                    self.truncated = True
                    raise _Damage(f"no summary after byte {self.valid_bytes} (the writer stopped before finishing the file)")
            except _Damage as e:
                why = str(e)
                ran_out = isinstance(e, _Truncated)
            except (struct.error, UnicodeDecodeError, ValueError, IndexError, McapError) as e:
                why = f"corrupt record at byte {pos} ({type(e).__name__}: {e})"
            if why is None:
                self.finished = True
            elif footer is not None:  # nothing after the footer to read
                self.damage = f"{'truncated: ' if self.truncated else ''}{why}; {self._extent()}"
            else:
                self.damage = self._read_past(f, size, pos, why, ran_out)
        if self.header is None:
            raise LogError(f"{self.path}: corrupt MCAP: {self.damage or 'no header'}")
        if SESSION_METADATA not in self.metadata:
            if self.damage:
                raise LogError(f"{self.path}: corrupt or truncated before its session metadata: {self.damage}")
            raise LogError(f"{self.path}: not an mrm-hil log (no {SESSION_METADATA!r} metadata record)")

    def _extent(self) -> str:
        t = self._last_log_time
        span = f", log time up to {t / 1e9:.3f} s" if t is not None else ""
        return (f"reads {self.valid_bytes} of {self.size_bytes} bytes: {self.chunks_read} chunks, "
                f"{sum(self._counts.values())} records{span}")

    def _read_past(self, f: Any, size: int, stop: int, why: str, ran_out: bool) -> str:
        """The stream stopped at byte stop (the file ends there, or a damaged record): read the
        chunks, metadata and attachments after it through the summary's indexes, if the file
        still has its summary. Returns the one-line damage report."""
        summary = self._summary(f, size, stop)
        if isinstance(summary, str):
            if ran_out:
                return f"truncated: {why}; {self._extent()}"
            if self.truncated:
                return f"{why}; and truncated ({summary}): nothing after the damage is read; {self._extent()}"
            return f"{why}; nothing after it is read ({summary}); {self._extent()}"
        chunk_indexes, other_indexes, stats = summary
        for ci in chunk_indexes:
            if ci.chunk_start_offset < stop:
                continue  # read by the stream already
            try:
                self._read_indexed(f, ci.chunk_start_offset, ci.chunk_length, Opcode.CHUNK)
            except (_Damage, struct.error, UnicodeDecodeError, ValueError, IndexError, McapError):
                self.skipped_chunks += 1
        for offset, length, op in other_indexes:
            if offset >= stop:
                try:
                    self._read_indexed(f, offset, length, op)
                except (_Damage, struct.error, UnicodeDecodeError, ValueError, IndexError, McapError):
                    pass  # a damaged metadata record or attachment: not there, as if never written
        read = sum(self._counts.values())
        self.skipped_records = max(0, stats.message_count - read) if stats is not None else None
        records = f"{self.skipped_records} records" if self.skipped_records is not None else "records not counted"
        after = sum(1 for ci in chunk_indexes if ci.chunk_start_offset >= stop) - self.skipped_chunks
        return (f"{why}; skipped {self.skipped_chunks} of {len(chunk_indexes)} chunks ({records}); read the {after} "
                f"after it through the summary's chunk index ({read} records in all)")

    def _summary(self, f: Any, size: int, stop: int) -> Any:
        """(chunk indexes, [(offset, length, opcode)] of metadata and attachments, statistics)
        from the file's summary, or a string saying why there is none to use."""
        tail = _FOOTER_RECORD_BYTES + len(MCAP_MAGIC)
        f.seek(max(0, size - tail))
        data = f.read(tail)
        if len(data) < tail or data[-len(MCAP_MAGIC):] != MCAP_MAGIC or _HEAD.unpack_from(data, 0) != (
            Opcode.FOOTER, _FOOTER_RECORD_BYTES - 9
        ):
            self.truncated = True  # the file ends before its footer
            return "no footer"
        summary_start, offsets_start, crc = struct.unpack_from("<QQI", data, 9)
        length = _FOOTER_RECORD_BYTES - 9
        if summary_start == 0:
            self.truncated = True  # a writer's stream end: it stopped before the summary
            return "no summary"
        if not stop < summary_start <= size - tail:
            return "the summary starts before the damage"
        f.seek(summary_start)
        section = f.read(size - tail - summary_start)
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, length, summary_start, offsets_start)
        if crc and zlib.crc32(footer_head, zlib.crc32(section)) != crc:  # as MCAP defines it (writer.py)
            return "the summary is damaged too (CRC mismatch)"
        chunks: list[ChunkIndex] = []
        others: list[tuple[int, int, int]] = []
        stats: Statistics | None = None
        try:
            for rop, start, end in _inner_records(section):
                stream = ReadDataStream(io.BytesIO(section[start:end]))
                if rop == Opcode.CHUNK_INDEX:
                    chunks.append(ChunkIndex.read(stream))
                elif rop == Opcode.METADATA_INDEX:
                    m = MetadataIndex.read(stream)
                    others.append((m.offset, m.length, Opcode.METADATA))
                elif rop == Opcode.ATTACHMENT_INDEX:
                    a = AttachmentIndex.read(stream)
                    others.append((a.offset, a.length, Opcode.ATTACHMENT))
                elif rop == Opcode.STATISTICS:
                    stats = Statistics.read(stream)
                elif rop == Opcode.SCHEMA:
                    sch = Schema.read(stream)
                    self._schemas.setdefault(sch.id, sch)
                elif rop == Opcode.CHANNEL:
                    ch = Channel.read(stream)
                    self._channels.setdefault(ch.id, ch)
        except (_Damage, struct.error, UnicodeDecodeError, ValueError, IndexError, McapError) as e:
            return f"the summary does not parse ({e})"
        chunks.sort(key=lambda ci: ci.chunk_start_offset)
        return chunks, sorted(others), stats

    def _read_indexed(self, f: Any, offset: int, length: int, want: int) -> None:
        """Read the record an index points at (offset and length of the whole record)."""
        f.seek(offset)
        head = f.read(9)
        if len(head) < 9:
            raise _Damage(f"indexed record at byte {offset} is past the end")
        op, body_length = _HEAD.unpack(head)
        if op != want or 9 + body_length != length:
            raise _Damage(f"indexed record at byte {offset} is not what the index says")
        self._record(op, f.read(body_length), offset + 9)

    def _record(self, op: int, body: bytes, body_offset: int) -> None:
        if op == Opcode.HEADER:
            self.header = Header.read(ReadDataStream(io.BytesIO(body)))
        elif op == Opcode.METADATA:
            m = Metadata.read(ReadDataStream(io.BytesIO(body)))
            self.metadata[m.name] = dict(m.metadata)
        elif op == Opcode.ATTACHMENT:
            (crc,) = struct.unpack_from("<I", body, len(body) - 4)
            if crc != 0 and zlib.crc32(body[:-4]) != crc:  # crc 0 = not computed
                raise _Damage(f"attachment at byte {body_offset - 9}: CRC mismatch")
            a = Attachment.read(ReadDataStream(io.BytesIO(body)))
            self.attachments[a.name] = a.data
            self.attachment_media_types[a.name] = a.media_type
        elif op == Opcode.SCHEMA:
            s = Schema.read(ReadDataStream(io.BytesIO(body)))
            self._schemas.setdefault(s.id, s)
        elif op == Opcode.CHANNEL:
            c = Channel.read(ReadDataStream(io.BytesIO(body)))
            self._channels.setdefault(c.id, c)
        elif op == Opcode.MESSAGE:
            cid, _seq, t = _MSG.unpack_from(body, 0)
            self._count(cid, t)
            self._segments.append(_Segment(body_offset, len(body), False, frozenset((cid,))))
        elif op == Opcode.CHUNK:
            try:
                data = _chunk_records(body)
            except _Damage as e:
                raise _Damage(f"chunk at byte {body_offset - 9}: {e}") from None
            # the whole chunk is checked before anything of it counts: a damaged chunk is skipped whole
            stamps: list[tuple[int, int]] = []
            schemas: list[Schema] = []
            channels: list[Channel] = []
            try:
                for iop, start, end in _inner_records(data):
                    if iop == Opcode.MESSAGE:
                        if end - start < _MSG_DATA:
                            raise _Damage("short message record")
                        cid, _seq, t = _MSG.unpack_from(data, start)
                        stamps.append((cid, t))
                    elif iop == Opcode.SCHEMA:
                        schemas.append(Schema.read(ReadDataStream(io.BytesIO(data[start:end]))))
                    elif iop == Opcode.CHANNEL:
                        channels.append(Channel.read(ReadDataStream(io.BytesIO(data[start:end]))))
            except _Damage as e:
                raise _Damage(f"chunk at byte {body_offset - 9}: {e}") from None
            for cid, t in stamps:
                self._count(cid, t)
            for sch in schemas:
                self._schemas.setdefault(sch.id, sch)
            for ch in channels:
                self._channels.setdefault(ch.id, ch)
            seen = frozenset(cid for cid, _t in stamps)
            self._segments.append(_Segment(body_offset, len(body), True, seen))
            self.chunks_read += 1
        # indexes, statistics, summary offsets, data end: nothing to keep (the scan recounts)

    def _count(self, cid: int, t: int) -> None:
        self._counts[cid] = self._counts.get(cid, 0) + 1
        if self._last_log_time is None or t > self._last_log_time:
            self._last_log_time = t
        if self._first_log_time is None or t < self._first_log_time:
            self._first_log_time = t

    # ---- what the file holds

    @property
    def session(self) -> dict[str, str]:
        """The session metadata record "mrm_hil" without the writer's "log.*" keys."""
        return {k: v for k, v in self.metadata.get(SESSION_METADATA, {}).items() if not k.startswith(RESERVED_PREFIX)}

    @property
    def end(self) -> dict[str, str]:
        """The "mrm_hil.end" metadata record ({} if the writer never wrote it)."""
        return dict(self.metadata.get(END_METADATA, {}))

    @property
    def producer_lost(self) -> bool:
        return self.end.get(RESERVED_PREFIX + "producer_lost") == "true"

    @property
    def dropped_records(self) -> int | None:
        key = RESERVED_PREFIX + "dropped_records"
        v = self.end.get(key)
        if v is None:
            return None
        try:
            return int(v)
        except ValueError:
            raise LogError(f"{self.path}: end metadata {key} is not an integer ({v[:40]!r})") from None

    @property
    def topics(self) -> list[str]:
        return [c.topic for c in self._channels.values()]

    @property
    def topic_counts(self) -> dict[str, int]:
        """Messages per topic actually readable in the file."""
        out = {c.topic: 0 for c in self._channels.values()}
        for cid, n in self._counts.items():
            topic = self._channels[cid].topic if cid in self._channels else f"<channel {cid}>"
            out[topic] = out.get(topic, 0) + n
        return out

    @property
    def log_time_range_ns(self) -> tuple[int, int] | None:
        if self._first_log_time is None or self._last_log_time is None:
            return None
        return self._first_log_time, self._last_log_time

    @property
    def units(self) -> dict[str, dict[str, str]]:
        """topic -> {field: unit} from the session metadata."""
        raw = self.metadata.get(SESSION_METADATA, {}).get(RESERVED_PREFIX + "units")
        if not raw:
            return {}
        try:
            return {t: dict(m) for t, m in json.loads(raw).items()}
        except (ValueError, AttributeError, TypeError) as e:
            raise LogError(f"{self.path}: session metadata {RESERVED_PREFIX}units is not valid JSON ({e})") from e

    def record_type(self, topic: str) -> RecordType:
        """The declared record of a topic (kinds, sizes, units, docs) from the session metadata."""
        raw = self.metadata.get(SESSION_METADATA, {}).get(RESERVED_PREFIX + "fields")
        try:
            table = json.loads(raw) if raw else {}
            if topic in table:
                return record_type_from_json(table[topic])
        except (ValueError, KeyError, TypeError) as e:
            raise LogError(f"{self.path}: session metadata {RESERVED_PREFIX}fields is not valid ({e})") from e
        raise LogError(f"{self.path}: no record description for topic {topic!r}")

    # ---- messages

    def _channel_ids(self, topic: str) -> list[int]:
        ids = [c.id for c in self._channels.values() if c.topic == topic]
        if not ids:
            raise LogError(f"{self.path}: no topic {topic!r} (topics: {', '.join(self.topics) or 'none'})")
        return ids

    def _class(self, cid: int) -> Any:
        cls = self._classes.get(cid)
        if cls is None:
            ch = self._channels[cid]
            schema = self._schemas.get(ch.schema_id)
            if schema is None or schema.encoding != "protobuf" or ch.message_encoding != "protobuf":
                raise LogError(f"{self.path}: topic {ch.topic} is not protobuf-encoded; cannot decode it")
            try:
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                pool = descriptor_pool.DescriptorPool()
                for fd in fds.file:
                    pool.Add(fd)
                cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            except Exception as e:
                raise LogError(f"{self.path}: schema {schema.name!r} of {ch.topic} is unusable ({e})") from e
            self._classes[cid] = cls
        return cls

    def raw_messages(self, topic: str) -> Iterator[tuple[int, int, bytes]]:
        """(channel id, log_time_ns, serialized protobuf) in file order."""
        ids = frozenset(self._channel_ids(topic))
        with open(self.path, "rb") as f:
            for seg in self._segments:
                if not (seg.channels & ids):
                    continue
                f.seek(seg.offset)
                body = f.read(seg.length)
                if not seg.is_chunk:
                    cid, _seq, t = _MSG.unpack_from(body, 0)
                    yield cid, t, body[_MSG_DATA:]
                    continue
                try:
                    data = _chunk_records(body)
                except _Damage as e:  # the file changed since the scan
                    raise LogError(f"{self.path}: chunk at byte {seg.offset - 9}: {e}") from None
                for op, start, end in _inner_records(data):
                    if op == Opcode.MESSAGE:
                        cid, _seq, t = _MSG.unpack_from(data, start)
                        if cid in ids:
                            yield cid, t, data[start + _MSG_DATA : end]

    def messages(self, topic: str) -> Iterator[dict[str, Any]]:
        """Decoded records in file (write) order: {"log_time_ns": t, field: value, ...};
        repeated fields as lists."""
        for _cid, t, names, reps, row in self._rows(topic):
            rec: dict[str, Any] = {"log_time_ns": t}
            for name, rep, v in zip(names, reps, row):
                rec[name] = list(v) if rep else v
            yield rec

    def _rows(self, topic: str) -> Iterator[tuple[int, int, tuple[str, ...], tuple[bool, ...], tuple[Any, ...]]]:
        """(channel id, log time, field names, repeated flags, field values) per message."""
        shapes: dict[int, tuple[Any, tuple[str, ...], tuple[bool, ...], Any]] = {}
        for cid, t, data in self.raw_messages(topic):
            shape = shapes.get(cid)
            if shape is None:
                cls = self._class(cid)
                fds = list(cls.DESCRIPTOR.fields)
                names = tuple(fd.name for fd in fds)
                shape = (cls, names, tuple(_is_repeated(fd) for fd in fds), operator.attrgetter(*names))
                shapes[cid] = shape
            cls, names, reps, getter = shape
            try:
                msg = cls.FromString(data)
            except Exception as e:
                raise LogError(f"{self.path}: a {topic} message at log time {t} does not decode ({e})") from e
            row = getter(msg)
            yield cid, t, names, reps, row if len(names) > 1 else (row,)

    def columns(self, topic: str) -> dict[str, Any]:
        """Every field of a topic as a numpy array: scalars 1-D (n,), repeated fields 2-D
        (n, size) (a 1-D object array of lists if their lengths vary); strings and bytes as
        object arrays; plus "log_time_ns" (int64)."""
        import numpy as np

        kinds: dict[str, tuple[str, bool, int]] = {}
        try:
            rt = self.record_type(topic)
            kinds = {f.name: (f.kind, f.repeated, f.size) for f in rt.fields}
        except LogError:
            pass
        times: list[int] = []
        rows: list[tuple[Any, ...]] = []
        names: tuple[str, ...] = tuple(kinds)
        reps: tuple[bool, ...] = tuple(k[1] for k in kinds.values())
        for _cid, t, names, reps, row in self._rows(topic):
            times.append(t)
            rows.append(row)
        out: dict[str, Any] = {"log_time_ns": np.asarray(times, dtype=np.int64)}
        for i, (name, rep) in enumerate(zip(names, reps)):
            kind, _rep, size = kinds.get(name, ("", rep, 0))
            values = [list(r[i]) for r in rows] if rep else [r[i] for r in rows]
            out[name] = _column(values, _DTYPES.get(kind), rep, size)
        return out


def _column(values: list[Any], dtype: Any, repeated: bool, size: int) -> Any:
    import numpy as np

    if not repeated:
        if dtype is object or (dtype is None and values and isinstance(values[0], (str, bytes))):
            arr = np.empty(len(values), dtype=object)
            arr[:] = values
            return arr
        return np.asarray(values, dtype=dtype)
    lengths = {len(v) for v in values}
    if len(lengths) <= 1 and dtype is not object:
        width = lengths.pop() if lengths else size
        if not values:
            return np.empty((0, width), dtype=dtype or "float64")
        return np.asarray(values, dtype=dtype).reshape(len(values), width)
    arr = np.empty(len(values), dtype=object)
    arr[:] = values
    return arr


def _is_repeated(fd: FieldDescriptor) -> bool:
    try:
        return bool(fd.is_repeated)  # protobuf >= 5.x
    except AttributeError:  # pragma: no cover
        return fd.label == FieldDescriptor.LABEL_REPEATED


def open_log(path: str | os.PathLike[str]) -> LogFile:
    """Scan a log file; LogError (one line) if it is missing, empty, not MCAP, corrupt, or not
    an mrm-hil log. A truncated/unfinished file opens with .finished False."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise LogError(f"{p}: no such log file") from None
    except OSError as e:
        raise LogError(f"{p}: cannot read ({e.strerror or e})") from e
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not a log file")
    if st.st_size == 0:
        raise LogError(f"{p}: empty file, not an MCAP log")
    if st.st_size < len(MCAP_MAGIC):
        raise LogError(f"{p}: not an MCAP file ({st.st_size} bytes)")
    log = LogFile(p)
    try:
        log._scan()
    except OSError as e:
        raise LogError(f"{p}: cannot read ({e.strerror or e})") from e
    return log
