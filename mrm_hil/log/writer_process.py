"""The writer process of the session log and the pipe it reads: the parent hands it batches of
records (pickled without the memo) through a pipe grown to hold many; it encodes and writes them
(mcap_file.py) and answers the parent's close with the file's summary. Started by LogWriter
(writer.py) as python -c, so that it imports nothing but the log."""

from __future__ import annotations

import ctypes
import io
import mmap
import os
import pickle
import select
import signal
import struct
import sys
import time
from typing import Any


from mrm_hil.errors import LogError
from mrm_hil.log.mcap_file import LogSummary, _Sink, _Spec


_KIND_BATCH = 1


_KIND_CLOSE = 2


_FRAME = struct.Struct("<II")  # payload length, kind


_COUNTERS = struct.Struct("<QQ")  # bytes, batches the writer process has taken in


_PAGE = 4096


_F_SETPIPE_SZ = 1031


_F_GETPIPE_SZ = 1032


_WANTED_PIPE_BYTES = 1 << 20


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
