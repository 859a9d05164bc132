"""python-can plugin: read and write CAN traffic as MCAP (the /can topic of an mrm-hil log).

python-can has no MCAP support of its own. Installing mrm-hil registers two classes in
python-can's log-format entry points (pyproject.toml):

    can.io.message_writer  ".mcap" -> McapWriter   (can.Logger, python -m can.logger)
    can.io.message_reader  ".mcap" -> McapReader   (can.LogReader, python -m can.player)

so that, without importing mrm_hil::

    with can.Logger("trace.mcap") as log:     # writes a /can topic mrm-hil tools read
        log(msg)
    for msg in can.LogReader("logs/run.mcap"): # /can of any mrm-hil session log
        print(msg)

The writer produces an mrm-hil log with only /can (and /events): ``mrm-hil inspect``,
``mrm-hil export`` and Foxglove open it. The reader yields every /can frame of any mrm-hil log
(both directions, or one with ``direction="rx"|"tx"``), timestamps in seconds of the log's
clock (session time for session logs).

Timestamps round-trip exactly: a float timestamp is stored as the nearest integer nanosecond
and read back as the float nearest to that (both conversions are correctly rounded).

Limits of the /can record (mrm_hil.log.topics.CAN_FRAME): it has no remote-request, CAN FD,
bit-rate-switch or error-state flags. The reader infers a remote frame from dlc > 0 with no data
and an FD frame from more than 8 data bytes; the BRS and ESI flags are not kept.

Stopped without stop(): ``python -m can.logger`` dies on SIGTERM (it handles only Ctrl-C), which
left a file without its summary. Created in the main thread of a process whose SIGTERM is at its default action,
the writer installs a handler that finishes every live McapWriter and then lets SIGTERM end the
process as before (a program with its own SIGTERM handler keeps it and calls stop() itself).
After SIGKILL the file is still a valid MCAP file up to its last chunk (the log writer ends the
file after every chunk; mrm_hil.log.writer), and a chunk is finished at most
DEFAULT_FLUSH_INTERVAL_NS after its first frame even when no frame follows (a timer thread).
"""

from __future__ import annotations

import atexit
import os
import signal
import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
from can.io.generic import MessageReader, SizedMessageWriter

from mrm_hil.errors import LogError

__all__ = ["McapWriter", "McapReader", "seconds_to_ns", "ns_to_seconds", "frame_to_message", "DIRECTIONS"]

DIRECTIONS = ("both", "rx", "tx")
_NS_PER_S = 1_000_000_000


def seconds_to_ns(timestamp_s: float) -> int:
    """The integer nanosecond nearest to a float timestamp (exact; negative clamps to 0)."""
    if timestamp_s is None or timestamp_s <= 0.0:
        return 0
    num, den = float(timestamp_s).as_integer_ratio()
    return (2 * num * _NS_PER_S + den) // (2 * den)


def ns_to_seconds(timestamp_ns: int) -> float:
    """Seconds as the float nearest to timestamp_ns / 1e9 (Python's int / int rounds correctly)."""
    return int(timestamp_ns) / _NS_PER_S


def frame_to_message(rec: dict[str, Any], channel: Any = "__logged__") -> can.Message:
    """A /can record (as LogFile.messages yields it) -> can.Message. channel: what to put in
    Message.channel ("__logged__" keeps the logged string, None leaves it unset)."""
    data = bytes(rec.get("data", b""))
    dlc = int(rec.get("dlc", len(data)))
    is_error = bool(rec.get("is_error_frame", False))
    is_remote = not is_error and not data and dlc > 0
    return can.Message(
        timestamp=ns_to_seconds(rec.get("timestamp_ns", rec.get("log_time_ns", 0))),
        arbitration_id=int(rec.get("arbitration_id", 0)),
        is_extended_id=bool(rec.get("is_extended", False)),
        is_remote_frame=is_remote,
        is_error_frame=is_error,
        is_fd=len(data) > 8,
        is_rx=rec.get("direction", "rx") != "tx",
        dlc=dlc if (is_remote or len(data) > 8) else len(data),
        data=None if is_remote else data,
        channel=(rec.get("channel") or None) if channel == "__logged__" else channel,
        check=False,
    )


def _reject_unknown(cls_name: str, kwargs: dict[str, Any]) -> None:
    if kwargs:
        names = ", ".join(sorted(kwargs))
        raise TypeError(f"{cls_name}: unknown option(s) {names}")


def _path_of(cls_name: str, file: Any) -> Path:
    if isinstance(file, (str, os.PathLike)):
        return Path(file)
    raise TypeError(f"{cls_name} needs a file path (str or PathLike), got {type(file).__name__}")


# ---- finishing on SIGTERM (see the module doc)

_LIVE_WRITERS: weakref.WeakSet[McapWriter] = weakref.WeakSet()
_TERM = {"main_inside": 0, "pending": False, "dying": False}


def _install_sigterm_finish() -> None:
    if threading.current_thread() is not threading.main_thread():
        return  # Python sets handlers only there
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _on_sigterm)


def _remove_sigterm_finish() -> None:
    """The last live writer stopped: SIGTERM back to its default action (if it is still ours)."""
    if _LIVE_WRITERS or threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) is _on_sigterm:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _on_sigterm(signum: int, frame: Any) -> None:
    # The handler runs in the main thread between two bytecodes: if that thread is inside a
    # writer (its chunk half-appended, or its own stop()), finish once it leaves (_main_inside).
    if _TERM["main_inside"]:
        _TERM["pending"] = True
        return
    _finish_all_and_terminate()


def _finish_all_and_terminate() -> None:
    if _TERM["dying"]:
        return
    _TERM["dying"] = True
    _TERM["pending"] = False
    for writer in list(_LIVE_WRITERS):
        try:
            writer.stop()
        except Exception:  # noqa: BLE001 - finish the others; the process ends either way
            pass
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.kill(os.getpid(), signal.SIGTERM)  # end as SIGTERM would have: same exit status


@contextmanager
def _main_inside() -> Iterator[None]:
    """Marks the main thread being inside a writer's write or stop (a SIGTERM waits for it)."""
    main = threading.current_thread() is threading.main_thread()
    if main:
        _TERM["main_inside"] += 1
    try:
        yield
    finally:
        if main:
            _TERM["main_inside"] -= 1
            if _TERM["pending"] and not _TERM["main_inside"]:
                _finish_all_and_terminate()


class McapWriter(SizedMessageWriter):
    """Write CAN messages to an MCAP file as an mrm-hil /can topic (python-can MessageWriter).

    file: path of the .mcap file to create (an existing file is refused, never overwritten; MCAP
        cannot be appended to).
    append: must be False (python -m can.logger always passes it).
    channel: text for frames whose Message.channel is None (default "").
    compression: "zstd" (default), "lz4" or "none".
    Thread-safe: a can.Notifier may call it from its thread while another thread stops it.
    Finishes the file on SIGTERM, and keeps it readable after SIGKILL (see the module doc).

    Raises TypeError for an unknown option or a file object, ValueError for append=True,
    mrm_hil.errors.LogError if the file exists or cannot be created.
    """

    def __init__(
        self,
        file: Any,
        append: bool = False,
        *,
        channel: str = "",
        compression: str = "zstd",
        **kwargs: Any,
    ) -> None:
        _reject_unknown("McapWriter", kwargs)
        if append:
            raise ValueError("McapWriter: an MCAP file cannot be appended to (append=True)")
        from mrm_hil import __version__
        from mrm_hil.log import CAN_FRAME, TOPIC_CAN, InlineLogWriter
        from mrm_hil.log.writer import DEFAULT_FLUSH_INTERVAL_NS

        self.path = _path_of("McapWriter", file)
        self.default_channel = str(channel)
        self._lock = threading.Lock()
        self._topic = TOPIC_CAN
        self.frames_written = 0
        self._stopped = threading.Event()
        # installed before the file exists, and a SIGTERM during the construction waits for it
        # (_main_inside): once the file exists, a SIGTERM finishes it
        _install_sigterm_finish()
        with _main_inside():
            try:
                self._writer = InlineLogWriter(
                    self.path,
                    {TOPIC_CAN: CAN_FRAME},
                    metadata={
                        "producer": "python-can (mrm_hil.log.canlog.McapWriter)",
                        "software_version": __version__,
                        "python_can_version": can.__version__,
                    },
                    compression=compression,  # type: ignore[arg-type]
                )
            except BaseException:
                _remove_sigterm_finish()
                raise
            _LIVE_WRITERS.add(self)
        threading.Thread(
            target=_tick_loop, args=(weakref.ref(self), self._stopped, DEFAULT_FLUSH_INTERVAL_NS / 2e9),
            name=f"McapWriter {self.path.name}", daemon=True,
        ).start()

    def _tick(self) -> bool:
        """Finish the open chunk if it is a flush interval old; False once there is nothing to do."""
        with self._lock:
            if self._writer is None:
                return False
            try:
                self._writer.tick()
            except LogError:
                return False  # the same failure comes back at stop(), where it is raised
        return True

    def on_message_received(self, msg: can.Message) -> None:
        t_ns = seconds_to_ns(msg.timestamp)
        channel = self.default_channel if msg.channel is None else str(msg.channel)
        values = (
            t_ns,
            int(msg.arbitration_id),
            bool(msg.is_extended_id),
            int(msg.dlc),
            bytes(msg.data),
            "rx" if msg.is_rx else "tx",
            channel,
            bool(msg.is_error_frame),
        )
        with _main_inside(), self._lock:
            if self._writer is None:
                raise ValueError("McapWriter: write after stop()")
            self._writer.write(self._topic, t_ns, values)
            self.frames_written += 1

    def file_size(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    def stop(self) -> None:
        """Finish the file (idempotent)."""
        with _main_inside():
            with self._lock:
                writer, self._writer = self._writer, None
            self._stopped.set()
            if writer is not None:
                try:
                    writer.close({"frames": str(self.frames_written)})
                finally:
                    _LIVE_WRITERS.discard(self)
                    _remove_sigterm_finish()


def _tick_loop(ref: weakref.ref[McapWriter], stopped: threading.Event, interval_s: float) -> None:
    """A writer's timer: its open chunk reaches the file even if no frame comes after it (a quiet
    bus must not keep frames out of the file a SIGKILL leaves). Holds the writer weakly."""
    while not stopped.wait(interval_s):
        writer = ref()
        if writer is None or not writer._tick():
            return
        del writer


@atexit.register
def _stop_live_writers_at_exit() -> None:
    """A program that ends without stop() still leaves finished files."""
    for writer in list(_LIVE_WRITERS):
        try:
            writer.stop()
        except Exception:  # noqa: BLE001 - finish the others
            pass


class McapReader(MessageReader):
    """Iterate the /can frames of an mrm-hil MCAP log as can.Message (python-can MessageReader).

    file: path of the log (a finished file, or an unfinished one up to its last complete chunk).
    direction: "both" (default), "rx" (frames the host received) or "tx" (frames it sent).
    Timestamps: seconds of the log's clock; Message.channel: the logged bus ("virtual:mrm2").

    Raises TypeError for an unknown option or a file object, ValueError for a bad direction,
    mrm_hil.errors.LogError for a missing, corrupt or non-mrm-hil file, or one without /can.
    """

    def __init__(self, file: Any, *, direction: str = "both", **kwargs: Any) -> None:
        _reject_unknown("McapReader", kwargs)
        if direction not in DIRECTIONS:
            raise ValueError(f"McapReader: direction {direction!r}: choose one of {', '.join(DIRECTIONS)}")
        from mrm_hil.log import TOPIC_CAN, open_log

        self.path = _path_of("McapReader", file)
        self.direction = direction
        self._log = open_log(self.path)
        if TOPIC_CAN not in self._log.topics:
            raise LogError(f"{self.path}: no {TOPIC_CAN} topic (topics: {', '.join(self._log.topics) or 'none'})")
        self._topic = TOPIC_CAN

    def __iter__(self) -> Iterator[can.Message]:
        want = None if self.direction == "both" else self.direction
        for rec in self._log.messages(self._topic):
            if want is not None and rec.get("direction") != want:
                continue
            yield frame_to_message(rec)

    def stop(self) -> None:
        pass  # the reader opens the file per pass; nothing stays open
