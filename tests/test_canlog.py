"""The python-can plugin: MCAP through can.Logger / can.LogReader via the installed entry points."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from importlib.metadata import entry_points

import can
import pytest
from _waits import EVENT_TIMEOUT_S, LineReader, process_is_idle_in_a_wait, wait_until, kill_if_running

from mrm_hil.log.canlog import McapReader, McapWriter, ns_to_seconds, seconds_to_ns
from mrm_hil.errors import LogError
from mrm_hil.log import open_log
from _session_logs import make_lockstep_log


@pytest.fixture(scope="module", params=["mrm2", "mrm2-cia402", "mrm2-mit"])  # mrmcan's, CiA 402's, MIT's and CiA 406's frames
def session_log(tmp_path_factory, request):
    return make_lockstep_log(tmp_path_factory, f"test-canlog-{request.param}", 0.2, profile_name=request.param)


def test_entry_points_are_registered_in_python_cans_groups():
    writers = {ep.name: ep.value for ep in entry_points(group="can.io.message_writer")}
    readers = {ep.name: ep.value for ep in entry_points(group="can.io.message_reader")}
    assert writers.get(".mcap") == "mrm_hil.log.canlog:McapWriter"
    assert readers.get(".mcap") == "mrm_hil.log.canlog:McapReader"


# Run in a fresh interpreter that never imports mrm_hil itself: python-can must find the plugin
# through the installed package's entry points.
_ROUNDTRIP = textwrap.dedent(
    """
    import json, sys
    import can
    path = sys.argv[1]
    sent = [
        can.Message(timestamp=1_700_000_000.123457, arbitration_id=0x101, data=bytes(range(8)), is_extended_id=False, is_rx=True, channel="can0"),
        can.Message(timestamp=1_700_000_000.123458, arbitration_id=0x080, data=b"\\x01\\x02", is_extended_id=False, is_rx=False, channel="can0"),
        can.Message(timestamp=1_700_000_000.5, arbitration_id=0x1ABCDEF0 & 0x1FFFFFFF, data=b"\\xff" * 8, is_extended_id=True, channel="vcan1"),
        can.Message(timestamp=1_700_000_001.000001, arbitration_id=0x7FF, data=b"", is_extended_id=False, channel=None),
        can.Message(timestamp=1_700_000_002.25, arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False, channel="can0"),
        can.Message(timestamp=1_700_000_003.0, arbitration_id=0x555, data=bytes(range(64)), is_fd=True, is_extended_id=False, channel="can0"),
        can.Message(timestamp=0.000001, arbitration_id=0x10, data=b"\\x00", is_extended_id=False, channel="can0"),
    ]
    writer = can.Logger(path)
    writer_class = type(writer).__module__ + "." + type(writer).__name__
    imported_before = "mrm_hil" in sys.modules
    for m in sent:
        writer(m)
    writer.stop()
    back = list(can.LogReader(path))
    reader_class = type(can.LogReader(path)).__module__
    same = [a.equals(b, timestamp_delta=None) and a.timestamp == b.timestamp for a, b in zip(sent, back)]
    print(json.dumps({"writer": writer_class, "reader": reader_class, "n_sent": len(sent), "n_back": len(back),
                      "same": same, "channels": [b.channel for b in back], "rx": [b.is_rx for b in back]}))
    """
)


def test_can_logger_and_logreader_round_trip_identical_frames(tmp_path):
    path = tmp_path / "trace.mcap"
    out = subprocess.run([sys.executable, "-c", _ROUNDTRIP, str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["writer"] == "mrm_hil.log.canlog.McapWriter" and r["reader"] == "mrm_hil.log.canlog"
    assert r["n_sent"] == r["n_back"] == 7
    assert all(r["same"]), r["same"]
    assert r["channels"][:4] == ["can0", "can0", "vcan1", None]
    assert r["rx"][:2] == [True, False]
    # the file is an mrm-hil log with a /can topic: the project's own reader opens it
    log = open_log(path)
    assert log.finished and log.topic_counts["/can"] == 7
    assert [rec["arbitration_id"] for rec in log.messages("/can")][:2] == [0x101, 0x080]


def test_logreader_yields_every_frame_of_a_session_log(session_log):
    log = open_log(session_log)
    records, bus = list(log.messages("/can")), log.metadata["mrm_hil"]["bus"]
    msgs = list(can.LogReader(session_log))
    assert len(msgs) == len(records) > 0
    for rec, msg in zip(records, msgs):
        assert (msg.arbitration_id, bytes(msg.data), msg.is_rx) == (rec["arbitration_id"], rec["data"], rec["direction"] == "rx")
        assert seconds_to_ns(msg.timestamp) == rec["timestamp_ns"]
        assert msg.channel == bus
    rx = list(McapReader(session_log, direction="rx"))
    assert len(rx) == sum(r["direction"] == "rx" for r in records) and all(m.is_rx for m in rx)


@pytest.mark.slow
def test_python_m_can_player_plays_an_mcap_file(session_log):
    out = subprocess.run(
        [sys.executable, "-m", "can.player", "-i", "virtual", "-c", "test-canlog-player", "--ignore-timestamps", "-g", "0", str(session_log)],
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.slow
def test_python_m_can_logger_writes_a_finished_mcap_file(tmp_path):
    path = tmp_path / "logger.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "virtual", "-c", "test-canlog-logger", "-f", str(path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        # can.logger handles KeyboardInterrupt only in its receive loop: wait until it is there,
        # its file written (a readable MCAP) and the process parked in its receive (every thread
        # in a futex wait, three looks in a row)
        wait_until(lambda: _readable(path), "can.logger's file", alive=lambda: proc.poll() is None)
        idle = []
        wait_until(lambda: idle.append(process_is_idle_in_a_wait(proc.pid) is not False) or idle[-3:] == [True] * 3,
                   "can.logger in its receive loop", alive=lambda: proc.poll() is None, poll_s=0.05)
        proc.send_signal(signal.SIGINT)  # can.logger stops on KeyboardInterrupt and calls stop()
        output, _ = proc.communicate(timeout=EVENT_TIMEOUT_S)
    finally:
        kill_if_running(proc)
    assert proc.returncode == 0, output
    log = open_log(path)
    assert log.finished and log.topic_counts.get("/can") == 0


# python -m can.logger itself (runpy, as -m runs it) on a virtual bus, with a feeder thread in
# the same process (a virtual bus reaches only its own process): each line "N" on stdin sends N
# numbered frames and then prints "feeder sent <total>". Nothing leaves the process.
_LOGGER_WITH_FEEDER = textwrap.dedent(
    """
    import runpy, sys, threading
    import can
    channel = sys.argv[sys.argv.index("-c", 1) + 1]  # argv[0] is "-c" itself
    def feed():
        bus = can.Bus(interface="virtual", channel=channel)
        sent = 0
        for line in sys.stdin:
            for _ in range(int(line)):
                bus.send(can.Message(arbitration_id=0x100 + sent % 0x100, data=sent.to_bytes(4, "little"),
                                     is_extended_id=False))
                sent += 1
            print(f"feeder sent {sent}", flush=True)
    threading.Thread(target=feed, daemon=True).start()
    sys.argv = ["can.logger", *sys.argv[1:]]
    runpy.run_module("can.logger", run_name="__main__", alter_sys=True)
    """
)


def _frames_in(path):
    """The /can frames our reader finds in the file now, or None while it cannot be read (not
    there yet, or read between two of the writer's writes)."""
    try:
        return [(r["arbitration_id"], bytes(r["data"])) for r in open_log(path).messages("/can")]
    except LogError:
        return None


def _sent(k):
    return (0x100 + k % 0x100, k.to_bytes(4, "little"))


@pytest.mark.slow
def test_python_m_can_logger_leaves_a_readable_mcap_file_after_sigkill(tmp_path):
    import mcap.reader

    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _LOGGER_WITH_FEEDER, "-i", "virtual", "-c", "test-canlog-sigkill", "-f", str(path)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    out = LineReader(proc.stdout)
    alive = lambda: proc.poll() is None  # noqa: E731
    try:
        # the logger's bus opens before its file: once the file reads, frames sent reach the logger
        wait_until(lambda: _frames_in(path) == [], "can.logger's file", alive=alive)
        proc.stdin.write("200\n")
        proc.stdin.flush()
        out.wait_for("feeder sent 200")
        # the writer's timer finishes the chunk within the flush interval, no further frame needed
        wait_until(lambda: _frames_in(path) == [_sent(k) for k in range(200)], "the first 200 frames in a chunk",
                   alive=alive)
        size = path.stat().st_size
        proc.stdin.write("300\n")
        proc.stdin.flush()
        out.wait_for("feeder sent 500")
        # killed as soon as one more chunk has reached the file: more frames may be in the open one
        wait_until(lambda: path.stat().st_size > size, "a chunk of the next 300 frames", alive=alive, poll_s=0.005)
        proc.kill()
        proc.wait(timeout=EVENT_TIMEOUT_S)
    finally:
        kill_if_running(proc)
    assert proc.returncode == -signal.SIGKILL, out.text()
    # the mcap library reads the file (no summary: its reader falls back to the data section)
    with open(path, "rb") as f:
        lib = [(ch.topic, msg.log_time) for _s, ch, msg in mcap.reader.make_reader(f).iter_messages()]
    lib_can = [t for topic, t in lib if topic == "/can"]
    # our reader: every frame up to the last finished chunk, in order, exactly as sent
    log = open_log(path)
    assert not log.finished and log.truncated
    frames = [(r["arbitration_id"], bytes(r["data"])) for r in log.messages("/can")]
    assert 200 < len(frames) <= 500
    assert frames == [_sent(k) for k in range(len(frames))]
    assert len(lib_can) == len(frames)
    assert lib_can == [r["log_time_ns"] for r in log.messages("/can")]
    assert [m.arbitration_id for m in can.LogReader(path)] == [f[0] for f in frames]


def _readable(path):
    try:
        return open_log(path) is not None
    except LogError:  # not there yet, or caught between two of its writes
        return False


def test_timestamps_convert_exactly():
    for t in (0.0, 1e-9, 0.123456789, 1_700_000_000.123456, 1_797_087_043.6379676, 12345.000001):
        assert ns_to_seconds(seconds_to_ns(t)) == t
    assert seconds_to_ns(1.5) == 1_500_000_000 and seconds_to_ns(-1.0) == 0


def test_bad_options_fail_at_construction(tmp_path, session_log):
    with pytest.raises(ValueError, match="cannot be appended"):
        McapWriter(tmp_path / "a.mcap", append=True)
    with pytest.raises(TypeError, match="unknown option"):
        McapWriter(tmp_path / "b.mcap", chanel="can0")
    with pytest.raises(TypeError, match="file path"):
        McapWriter(open(os.devnull, "wb"))
    with pytest.raises(ValueError, match="direction"):
        McapReader(session_log, direction="sideways")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not mcap" * 10)
    with pytest.raises(LogError, match="not an MCAP file"):
        can.LogReader(junk)
    w = McapWriter(tmp_path / "c.mcap")
    w.stop()
    w.stop()  # idempotent
    with pytest.raises(ValueError, match="after stop"):
        w(can.Message(arbitration_id=1, data=b""))
