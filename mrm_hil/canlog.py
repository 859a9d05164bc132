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
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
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


class McapWriter(SizedMessageWriter):
    """Write CAN messages to an MCAP file as an mrm-hil /can topic (python-can MessageWriter).

    file: path of the .mcap file (created or truncated; MCAP cannot be appended to).
    append: must be False (python -m can.logger always passes it).
    channel: text for frames whose Message.channel is None (default "").
    compression: "zstd" (default), "lz4" or "none".
    Thread-safe: a can.Notifier may call it from its thread while another thread stops it.

    Raises TypeError for an unknown option or a file object, ValueError for append=True,
    mrm_hil.errors.LogError if the file cannot be created.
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

        self.path = _path_of("McapWriter", file)
        self.default_channel = str(channel)
        self._lock = threading.Lock()
        self._topic = TOPIC_CAN
        self._writer = InlineLogWriter(
            self.path,
            {TOPIC_CAN: CAN_FRAME},
            metadata={
                "producer": "python-can (mrm_hil.canlog.McapWriter)",
                "software_version": __version__,
                "python_can_version": can.__version__,
            },
            compression=compression,  # type: ignore[arg-type]
        )
        self.frames_written = 0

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
        with self._lock:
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
        with self._lock:
            writer, self._writer = self._writer, None
        if writer is not None:
            writer.close({"frames": str(self.frames_written)})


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
