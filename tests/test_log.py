"""The session log: schemas, writers (process and inline), reader, crash behaviour.

Independent checks use mcap's own readers (StreamReader, SeekingReader) and a bare protobuf
DescriptorPool built from the schema bytes in the file, as Foxglove would.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.records import Attachment, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from _waits import EVENT_TIMEOUT_S, wait_until

from mrm_hil.errors import LogError, MrmHilError
from mrm_hil.log import (
    CAN_FRAME,
    EVENT,
    Field,
    InlineLogWriter,
    LogWriter,
    RecordType,
    cycle_record_type,
    open_log,
    session_record_types,
    truth_record_type,
)

EXTRA = tuple(Field(f"term{i}", "double", unit="N*m", doc=f"controller term {i}") for i in range(20))
TYPES = session_record_types(2, EXTRA, truth=True)
N_CYCLE = len(TYPES["/cycle"].fields)
META = {"profile": "mrm2", "profile_hash": "abc123", "controller": "proposed", "seed": "7", "version": "0.1.0"}
ATTACH = {"calibration.json": b'{"k_f0": [1.0, 2.0]}'}
MS = 1_000_000


def cycle_values(k: int, t: int, q0: float = 0.1) -> tuple:
    return (
        k,
        t,
        t - MS,
        1200 + k % 7,
        40_000 + k % 13,
        0,
        "RUNNING",
        (q0 + 1e-3 * math.sin(k / 50), -0.4 + 1e-3 * math.cos(k / 70)),
        (0.01 * math.cos(k / 50), -0.02),
        (q0 * 100.0, -40.0),
        (1e-4 * math.sin(k / 30), -2e-4),
        (0.05 * math.sin(k / 40), 0.02),
        (True, k % 100 != 0),
    ) + tuple(0.001 * i * math.sin(k / (i + 5)) for i in range(20))


def can_values(t: int, j: int) -> tuple:
    return (t + j, 0x100 + j, False, 8, bytes((j, 1, 2, 3, 4, 5, 6, 7)), "tx" if j == 0 else "rx", "virtual:0", False)


def truth_values(t: int) -> tuple:
    return (
        t,
        (0.1, -0.4),
        (0.0, 0.01),
        (10.0, -40.0),
        (1.5, -0.7),
        (0.01, -0.02),
        (3.0, -1.0),
        (0.35, 0.12),
        (0.36, 0.12),
        (False, False),
    )


def write_session(w, cycles: int, can_per_cycle: int = 5, truth: bool = True, t0: int = 0) -> int:
    """Unpaced synthetic session; returns the number of records written."""
    n = 0
    for k in range(cycles):
        t = t0 + k * MS
        w.write("/cycle", t, cycle_values(k, t))
        for j in range(can_per_cycle):
            w.write("/can", t + j, can_values(t, j))
        n += 1 + can_per_cycle
        if truth:
            w.write("/truth", t, truth_values(t))
            n += 1
    return n


def stream_records(path: Path, **kw) -> list:
    """Every record as mcap's own StreamReader sees it."""
    with open(path, "rb") as f:
        return list(StreamReader(f, **kw).records)


def mcap_summary(path: Path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


@pytest.fixture(params=["process", "inline"])
def writer_cls(request):
    return LogWriter if request.param == "process" else InlineLogWriter


def same(a, b) -> bool:
    """Exact equality, NaN equal to NaN, -0.0 distinct from 0.0, element-wise for lists."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        fa, fb = float(a), float(b)
        if math.isnan(fa) or math.isnan(fb):
            return math.isnan(fa) and math.isnan(fb)
        return fa == fb and math.copysign(1.0, fa) == math.copysign(1.0, fb)
    return a == b


# ---------------------------------------------------------------------------- schema


def test_field_and_record_validation():
    with pytest.raises(LogError, match="kind"):
        Field("x", "float")  # type: ignore[arg-type]
    with pytest.raises(LogError, match="identifier"):
        Field("q rad", "double")
    with pytest.raises(LogError, match="identifier"):
        Field("class", "double")
    with pytest.raises(LogError, match="size"):
        Field("x", "double", size=2)
    with pytest.raises(LogError, match="twice"):
        RecordType("A", (Field("x", "double"), Field("x", "int64")))
    with pytest.raises(LogError, match="CamelCase"):
        RecordType("my record", (Field("x", "double"),))
    with pytest.raises(LogError, match="clashes"):
        cycle_record_type(2, [Field("q_rad", "double")])
    with pytest.raises(LogError, match="n_joints"):
        cycle_record_type(0)
    assert issubclass(LogError, MrmHilError)


def test_record_types_have_the_contracted_fields():
    cyc = cycle_record_type(3, EXTRA)
    names = cyc.field_names
    assert names[:13] == (
        "period_index", "t_ns", "sample_t_ns", "wake_lateness_ns", "compute_ns", "overruns", "state",
        "q_rad", "qd_rad_s", "theta_m_rad", "torsion_rad", "tau_cmd_nm", "feedback_ok",
    )
    assert names[13:] == tuple(f.name for f in EXTRA)
    assert cyc.field("q_rad").repeated and cyc.field("q_rad").size == 3
    assert cyc.field("feedback_ok").kind == "bool"
    tr = truth_record_type(2, cartesian_dim=3)
    assert tr.field("z_m").size == 3 and tr.field("brake_engaged").size == 2
    assert CAN_FRAME.field_names == (
        "timestamp_ns", "arbitration_id", "is_extended", "dlc", "data", "direction", "channel", "is_error_frame",
    )
    assert CAN_FRAME.field("timestamp_ns").kind == "uint64" and CAN_FRAME.field("data").kind == "bytes"
    assert EVENT.field_names == ("timestamp_ns", "kind", "source", "message", "state")


# ---------------------------------------------------------------------------- round trip


SPECIAL_CYCLE = (
    -(2**63),
    2**63 - 1,
    -(2**63),
    -5,
    0,
    3,
    "SAFE_HOLD ✓",
    (math.nan, math.inf),
    (-math.inf, -0.0),
    (5e-324, 1.7976931348623157e308),
    (0.0, -1.5),
    (float("nan"), 1e-300),
    (False, True),
) + (math.nan, math.inf, -math.inf, -0.0) + tuple(float(i) / 3.0 for i in range(16))

SPECIAL_CAN = [
    (2**64 - 1, 0x1FFFFFFF, True, 8, b"\x00\xff\x00\x01\x02\x03\x04\x05", "rx", "udp_multicast:239.0.0.1", False),
    (0, 0, False, 0, b"", "tx", "", True),
    (123, 0x7FF, False, 8, bytearray(b"\x10\x20\x30\x40\x50\x60\x70\x80"), "tx", "virtual:0", False),
]
SPECIAL_EVENT = (42, "fault", "module 2", "stuck encoder: motor moved 0.3 rad, link 0.0 rad", "SAFE_STOP")


def test_write_then_read_every_topic_exactly(tmp_path, writer_cls):
    path = tmp_path / "roundtrip.mcap"
    with writer_cls(path, TYPES, META, ATTACH) as w:
        w.write("/cycle", 10, SPECIAL_CYCLE)
        w.write("/cycle", 11, cycle_values(1, 11))
        for i, can in enumerate(SPECIAL_CAN):
            w.write("/can", 20 + i, can)
        w.write("/events", 30, SPECIAL_EVENT)
        w.write("/truth", 40, truth_values(40))
        w.write("/truth", 41, (41, (math.nan, 0.0), (1.0, 2.0), (3.0, 4.0), (5.0, 6.0), (7.0, 8.0),
                               (math.inf, -math.inf), (0.1, 0.2), (0.3, 0.4), (True, False)))
    summary = w.close()  # idempotent: returns the same summary
    assert summary.records_written == {"/can": 3, "/events": 1, "/cycle": 2, "/truth": 2}
    assert summary.dropped_records == 0 and summary.bad_records == 0

    log = open_log(path)
    assert log.finished and log.damage is None
    assert log.topic_counts == {"/can": 3, "/events": 1, "/cycle": 2, "/truth": 2}
    assert log.session == META
    assert log.attachments == ATTACH
    assert log.end["log.records_written"] and not log.producer_lost and log.dropped_records == 0

    cycles = list(log.messages("/cycle"))
    names = TYPES["/cycle"].field_names
    assert [c["log_time_ns"] for c in cycles] == [10, 11]
    for got, want in zip(cycles, (SPECIAL_CYCLE, cycle_values(1, 11))):
        assert list(got) == ["log_time_ns", *names]
        for name, value in zip(names, want):
            assert same(got[name], list(value) if isinstance(value, tuple) else value), name
    cans = list(log.messages("/can"))
    for got, want in zip(cans, SPECIAL_CAN):
        for name, value in zip(CAN_FRAME.field_names, want):
            assert same(got[name], bytes(value) if isinstance(value, bytearray) else value), name
        assert isinstance(got["data"], bytes)
    (ev,) = log.messages("/events")
    assert tuple(ev[n] for n in EVENT.field_names) == SPECIAL_EVENT
    truth = list(log.messages("/truth"))
    assert same(truth[1]["q_rad"], [math.nan, 0.0]) and truth[1]["brake_engaged"] == [True, False]
    assert same(truth[1]["f_h_n"], [math.inf, -math.inf])


def test_units_docs_and_columns(tmp_path):
    path = tmp_path / "columns.mcap"
    with InlineLogWriter(path, TYPES, META) as w:
        write_session(w, 50)
    log = open_log(path)
    assert log.units["/cycle"]["q_rad"] == "rad"
    assert log.units["/cycle"]["term3"] == "N*m"
    assert log.units["/truth"]["f_h_n"] == "N"
    assert log.record_type("/cycle").field("term3").doc == "controller term 3"
    cols = log.columns("/cycle")
    assert cols["q_rad"].shape == (50, 2) and cols["q_rad"].dtype == np.float64
    assert cols["feedback_ok"].shape == (50, 2) and cols["feedback_ok"].dtype == np.bool_
    assert cols["period_index"].tolist() == list(range(50))
    assert cols["log_time_ns"].dtype == np.int64
    assert cols["state"][0] == "RUNNING"
    assert np.array_equal(cols["q_rad"][:, 1], np.array([cycle_values(k, 0)[7][1] for k in range(50)]))
    can = log.columns("/can")
    assert can["data"].dtype == object and can["data"][0] == bytes((0, 1, 2, 3, 4, 5, 6, 7))
    assert can["arbitration_id"].dtype == np.uint32
    empty = log.columns("/events")
    assert empty["log_time_ns"].shape == (0,)


# ---------------------------------------------------------------------------- file layout


def test_metadata_first_attachments_early_and_small_chunks(tmp_path):
    path = tmp_path / "layout.mcap"
    with LogWriter(path, TYPES, META, ATTACH, on_full="block") as w:  # unpaced: wait, never drop
        total = write_session(w, 2000)
    records = stream_records(path, emit_chunks=True, validate_crcs=True)
    assert isinstance(records[0], Header)
    assert isinstance(records[1], Metadata) and records[1].name == "mrm_hil"
    assert records[1].metadata["profile"] == "mrm2"
    assert isinstance(records[2], Attachment) and records[2].name == "calibration.json"
    first_chunk = next(i for i, r in enumerate(records) if isinstance(r, Chunk))
    schemas = [r for r in records[:first_chunk] if isinstance(r, Schema)]
    assert {s.name for s in schemas} == {"mrm_hil.Cycle", "mrm_hil.CanFrame", "mrm_hil.Event", "mrm_hil.Truth"}
    assert all(s.encoding == "protobuf" for s in schemas)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert len(chunks) > 10
    for c in chunks:
        record_bytes = 9 + 8 + 8 + 8 + 4 + 4 + len(c.compression) + 8 + len(c.data)
        assert record_bytes <= 64 * 1024
        assert c.uncompressed_size <= 64 * 1024
    ends = [r for r in records if isinstance(r, Metadata) and r.name == "mrm_hil.end"]
    assert len(ends) == 1 and ends[0].metadata["log.end_reason"] == "closed"

    # the summary, as a seeking reader sees it
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert max(ci.chunk_length for ci in summary.chunk_indexes) <= 64 * 1024
        assert summary.statistics.message_count == total
        n_messages = sum(1 for _ in reader.iter_messages())
        assert n_messages == total
        assert [m.name for m in reader.iter_metadata()] == ["mrm_hil", "mrm_hil.end"]


def test_generic_protobuf_reader_decodes_from_the_schema_alone(tmp_path):
    path = tmp_path / "generic.mcap"
    with LogWriter(path, TYPES, META) as w:
        w.write("/cycle", 5 * MS, SPECIAL_CYCLE)
        w.write("/can", 5 * MS, SPECIAL_CAN[0])
    with open(path, "rb") as f:
        messages = list(make_reader(f).iter_messages())
    decoded = {}
    for schema, channel, message in messages:
        assert schema is not None and schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        pool = descriptor_pool.DescriptorPool()  # nothing of mrm_hil in it
        for fd in fds.file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        decoded[channel.topic] = cls.FromString(message.data)
        assert message.log_time == message.publish_time == 5 * MS
    cyc = decoded["/cycle"]
    assert [f.name for f in cyc.DESCRIPTOR.fields][:7] == list(TYPES["/cycle"].field_names[:7])
    assert math.isnan(cyc.q_rad[0]) and cyc.q_rad[1] == math.inf  # Foxglove path /cycle.q_rad[1]
    assert cyc.period_index == -(2**63) and cyc.state == "SAFE_HOLD ✓"
    assert math.isnan(cyc.term0) and cyc.term1 == math.inf
    can = decoded["/can"]
    assert can.timestamp_ns == 2**64 - 1 and can.arbitration_id == 0x1FFFFFFF and can.data[:2] == b"\x00\xff"


# ---------------------------------------------------------------------------- 1 kHz session


@pytest.mark.slow
def test_1khz_5s_session_loses_nothing_and_counts_are_exact(tmp_path):
    path = tmp_path / "session.mcap"
    cycles = 5000
    costs = []
    w = LogWriter(path, TYPES, META, ATTACH)
    t0 = time.perf_counter_ns()
    for k in range(cycles):
        deadline = t0 + k * MS
        now = time.perf_counter_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        t = k * MS
        c = cycle_values(k, t)
        cans = [can_values(t, j) for j in range(5)]
        tr = truth_values(t)
        a = time.perf_counter_ns()
        w.write("/cycle", t, c)
        for j, can in enumerate(cans):
            w.write("/can", t + j, can)
        w.write("/truth", t, tr)
        costs.append(time.perf_counter_ns() - a)
    summary = w.close()
    assert w.dropped_records == 0
    assert summary.records_written == {"/can": 5 * cycles, "/events": 0, "/cycle": cycles, "/truth": cycles}
    log = open_log(path)
    assert log.finished
    assert log.topic_counts == summary.records_written
    assert log.columns("/cycle")["period_index"].tolist() == list(range(cycles))
    costs.sort()
    print(
        f"\nlogging cost per 1 kHz cycle (7 writes): median {costs[len(costs) // 2] / 1e3:.1f} us, "
        f"p99 {costs[int(len(costs) * 0.99)] / 1e3:.1f} us; {summary.chunks} chunks, {summary.file_bytes} bytes"
    )


# ---------------------------------------------------------------------------- full channel


def test_full_channel_drops_whole_batches_and_counts_them(tmp_path):
    path = tmp_path / "stalled.mcap"
    w = LogWriter(path, TYPES, META, max_inflight_batches=4)
    os.kill(w.writer_pid, signal.SIGSTOP)  # a stalled writer process
    try:
        total = write_session(w, 2000)
        assert w.dropped_records > 0
        assert w.in_flight_batches <= 4
    finally:
        os.kill(w.writer_pid, signal.SIGCONT)
    # after the stall the channel drains and later batches get through again
    total += write_session(w, 200, t0=3000 * MS)
    summary = w.close()
    assert summary.dropped_records == w.dropped_records
    data_written = sum(n for topic, n in summary.records_written.items() if topic != "/events")
    assert data_written + w.dropped_records == total
    log = open_log(path)
    assert log.dropped_records == w.dropped_records
    drops = [e for e in log.messages("/events") if e["kind"] == "log_drop"]
    assert drops, "the writer must say on /events that records were dropped"
    reported = sum(int(e["message"].split(": ")[1].split(" records")[0]) for e in drops)
    assert reported == w.dropped_records
    assert drops[0]["source"] == "log"


def test_burst_faster_than_the_writer_is_never_silent(tmp_path):
    path = tmp_path / "burst.mcap"
    w = LogWriter(path, TYPES, META, max_inflight_batches=2)
    total = write_session(w, 3000)
    summary = w.close()
    data_written = sum(n for topic, n in summary.records_written.items() if topic != "/events")
    assert data_written + summary.dropped_records == total


def test_block_mode_writes_everything(tmp_path):
    path = tmp_path / "block.mcap"
    w = LogWriter(path, TYPES, META, max_inflight_batches=2, on_full="block")
    total = write_session(w, 3000)
    summary = w.close()
    assert summary.dropped_records == 0
    assert summary.total_written == total
    assert w._proc.returncode == 0  # the writer process left cleanly once the file was finished
    assert open_log(path).topic_counts["/cycle"] == 3000


def test_a_backlog_handed_over_with_write_all_waits_for_a_stalled_writer_and_loses_nothing(tmp_path):
    # the emulator's way at a host session's end: seconds of truth at once. Through write() the
    # same burst, with the writer process stalled, drops (the control case); write_all waits.
    def backlog(t0: int):
        return [("/cycle", t0 + k * MS, cycle_values(k, t0 + k * MS)) for k in range(2000)]

    w = LogWriter(tmp_path / "backlog.mcap", TYPES, META, max_inflight_batches=4)
    os.kill(w.writer_pid, signal.SIGSTOP)
    resumed = False
    try:
        for topic, t, values in backlog(0):
            w.write(topic, t, values)
        w.flush()
        dropped_by_write = w.dropped_records
        assert dropped_by_write > 0  # the channel holds 4 batches: the rest of the burst is gone
        done = threading.Event()
        handing = threading.Thread(target=lambda: (w.write_all(backlog(10_000 * MS)), done.set()), daemon=True)
        handing.start()
        # no timing asserted: it cannot finish while the writer process is stopped, unless it drops
        assert not done.wait(0.5)
        assert w.dropped_records == dropped_by_write
        os.kill(w.writer_pid, signal.SIGCONT)
        resumed = True
        assert done.wait(EVENT_TIMEOUT_S)
    finally:
        if not resumed:
            os.kill(w.writer_pid, signal.SIGCONT)
    summary = w.close()
    assert summary.dropped_records == dropped_by_write
    cycles = list(open_log(tmp_path / "backlog.mcap").columns("/cycle")["t_ns"])
    assert sum(1 for t in cycles if t >= 10_000 * MS) == 2000  # all of the backlog, in order
    assert cycles == sorted(cycles)



def test_writer_started_without_waiting_logs_everything(tmp_path):
    # lock-step's way: construction returns before the writer process is up; the records queue
    # in the pipe meanwhile and none is lost
    path = tmp_path / "nowait.mcap"
    w = LogWriter(path, TYPES, META, on_full="block", wait_ready=False)
    assert not w._ready  # returned before the writer process could report (it takes ~0.1 s)
    total = write_session(w, 3000)
    summary = w.close()
    assert summary.dropped_records == 0 and summary.total_written == total
    assert open_log(path).topic_counts["/cycle"] == 3000


def test_writer_that_dies_before_it_is_ready_is_a_log_error_at_close(tmp_path):
    path = tmp_path / "dies.mcap"
    w = LogWriter(path, TYPES, META, on_full="block", wait_ready=False)
    os.kill(w.writer_pid, signal.SIGKILL)  # before it could report ready
    with pytest.raises(LogError, match="writer process"):
        write_session(w, 200)
        w.close()
    with pytest.raises(LogError):
        w.close()  # still an error, not a hang



def test_batches_larger_than_an_unenlarged_pipe_are_split(tmp_path, monkeypatch):
    # where F_SETPIPE_SZ is refused the pipe stays at 64 KiB; a lock-step batch of 50 ms of log
    # time pickles to more than that
    import mrm_hil.log.writer as writer_module

    monkeypatch.setattr(writer_module, "_grow_pipe", lambda fd: 64 * 1024)
    path = tmp_path / "small_pipe.mcap"
    w = LogWriter(path, TYPES, META, on_full="block", batch_interval_ns=1_000_000_000, batch_max_records=512)
    total = write_session(w, 2000)
    summary = w.close()
    assert summary.dropped_records == 0 and summary.total_written == total
    assert open_log(path).topic_counts["/cycle"] == 2000


def test_writer_that_never_gets_ready_is_a_log_error_not_a_hang(tmp_path, monkeypatch):
    import mrm_hil.log.writer as writer_module

    monkeypatch.setattr(writer_module, "_CHILD_CODE", "import time; time.sleep(60)")
    w = LogWriter(tmp_path / "hang.mcap", TYPES, META, on_full="block", wait_ready=False, start_timeout_s=1.0,
                  max_inflight_batches=2)
    t0 = time.monotonic()
    with pytest.raises(LogError, match="not ready after 1 s"):
        for _ in range(100_000):  # the channel fills; the blocked write gives up at the start timeout
            write_session(w, 50)
    assert time.monotonic() - t0 < 60  # gave up at its start timeout (not a deadline: not a hang)
    with pytest.raises(LogError):
        w.close()


# ---------------------------------------------------------------------------- crashes


RUNTIME = textwrap.dedent(
    """
    import math, mmap, os, struct, sys, time
    from mrm_hil.log import Field, LogWriter, session_record_types

    def main():
        extra = [Field(f"term{i}", "double") for i in range(20)]
        # the last period index begun to be handed to the writer, where the test reads it even after a SIGKILL
        fd = os.open(sys.argv[2], os.O_RDWR | os.O_CREAT, 0o644)
        os.ftruncate(fd, 8)
        progress = mmap.mmap(fd, 8)
        progress[:8] = struct.pack("<q", -1)
        w = LogWriter(sys.argv[1], session_record_types(2, extra), {"profile": "kill-test"})
        print(w.writer_pid, flush=True)
        t0 = time.monotonic_ns()
        k = 0
        while True:
            deadline = t0 + k * 1_000_000
            now = time.monotonic_ns()
            if deadline > now:
                time.sleep((deadline - now) / 1e9)
            t = time.time_ns()
            # marked before it is handed: a kill between the write and a mark after it left a
            # record in the file one cycle past the mark (a fresh-clone CI run saw it)
            progress[:8] = struct.pack("<q", k)
            w.write("/cycle", t, (k, t, t, 0, 0, 0, "RUNNING", (0.1, 0.2), (0.0, 0.0), (1.0, 2.0),
                                  (0.0, 0.0), (0.5, -0.5), (True, True)) + (math.sin(k),) * 20)
            for j in range(5):
                w.write("/can", t, (t, 0x100 + j, False, 8, b"12345678", "tx", "virtual:0", False))
            k += 1

    if __name__ == "__main__":
        main()
    """
)


def _start_runtime(tmp_path: Path) -> tuple[subprocess.Popen, int, Path, Path]:
    script = tmp_path / "runtime.py"
    script.write_text(RUNTIME)
    path, progress = tmp_path / "killed.mcap", tmp_path / "progress"
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(progress)], stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    proc.stdout.close()
    assert line.strip().isdigit(), f"runtime did not start: {line!r}"
    return proc, int(line), path, progress


def _produced(progress: Path) -> int:
    """The last period index the runtime script began to hand to its writer (-1: none yet)."""
    return struct.unpack("<q", progress.read_bytes()[:8])[0]


def _run_until(proc, progress: Path, k: int) -> None:
    """Wait until the runtime script has handed `k` cycles to its writer (an event, not a time)."""
    wait_until(lambda: _produced(progress) >= k, f"the runtime writing {k} cycles", alive=lambda: proc.poll() is None)


def _finished_or_none(path: Path):
    try:
        log = open_log(path)
    except LogError:  # caught between the writer's create and its first write
        return None
    return log if log.finished else None


def _check_cover(log, produced: int) -> int:
    """Every record that reached the file, in order, and no more than a quarter second (250 cycles
    at 1 kHz) of what the runtime had produced missing at the end. Counted in cycles, not against
    the wall clock: a loaded machine may stall the runtime just before the kill."""
    periods = log.columns("/cycle")["period_index"].tolist()
    assert periods == list(range(len(periods))), "a gap inside the records that made it"
    lost = produced - periods[-1]
    assert 0 <= lost <= 250, f"lost {lost} cycles before the kill (produced up to {produced}, logged up to {periods[-1]})"
    return lost


@pytest.mark.slow
def test_sigkill_of_the_runtime_the_writer_process_finishes_the_file(tmp_path):
    proc, writer_pid, path, progress = _start_runtime(tmp_path)
    try:
        _run_until(proc, progress, 1500)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(EVENT_TIMEOUT_S)
        produced = _produced(progress)
        log = wait_until(lambda: _finished_or_none(path), "the orphaned writer finishing the file")
    finally:
        proc.kill()
        try:
            os.kill(writer_pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert log.finished, f"the orphaned writer did not finish the file: {log.damage}"
    assert log.producer_lost and log.end["log.end_reason"] == "producer_lost"
    assert any(e["kind"] == "log_producer_lost" for e in log.messages("/events"))
    lost = _check_cover(log, produced)
    print(f"\nruntime SIGKILL: {lost} cycles lost of {produced + 1}")


@pytest.mark.slow
def test_sigkill_of_runtime_and_writer_leaves_a_stream_readable_file(tmp_path):
    proc, writer_pid, path, progress = _start_runtime(tmp_path)
    try:
        _run_until(proc, progress, 1500)
        # both go at once: the runtime frozen first (what it produced is known), then both killed
        os.kill(proc.pid, signal.SIGSTOP)
        produced = _produced(progress)
        os.kill(writer_pid, signal.SIGKILL)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(EVENT_TIMEOUT_S)
    finally:
        proc.kill()
    log = open_log(path)
    assert not log.finished and log.damage
    assert not log.end  # nobody wrote the end record
    lost = _check_cover(log, produced)
    print(f"\nruntime+writer SIGKILL: {lost} cycles lost of {produced + 1} ({log.damage})")


def _mcap_stream_count(path: Path, topic_channel: int) -> int:
    """How many messages of a channel mcap's own StreamReader yields before it stops."""
    n = 0
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, validate_crcs=True).records:
                if isinstance(r, Message) and r.channel_id == topic_channel:
                    n += 1
        except Exception:
            pass
    return n


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_truncated_file_reads_as_a_stream_up_to_the_cut(tmp_path, compression):
    full = tmp_path / "full.mcap"
    with InlineLogWriter(full, TYPES, META, ATTACH, chunk_size_bytes=4096, compression=compression) as w:
        write_session(w, 1000)
    data = full.read_bytes()
    cycle_channel = next(c.id for c in mcap_summary(full).channels.values() if c.topic == "/cycle")
    for fraction in (0.2, 0.5, 0.77, 0.999):
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        log = open_log(cut)
        assert not log.finished and log.damage
        assert log.session == META and log.attachments == ATTACH
        periods = [m["period_index"] for m in log.messages("/cycle")]
        assert periods == list(range(len(periods)))
        assert len(periods) == log.topic_counts["/cycle"]
        assert len(periods) == _mcap_stream_count(cut, cycle_channel)
        if fraction < 0.99:
            assert 0.5 * fraction * 1000 < len(periods) < min(1000, 1.5 * fraction * 1000 + 20)
        else:
            assert len(periods) == 1000  # only the summary was cut


def test_damaged_chunk_is_skipped_and_the_chunks_after_it_read_through_the_summary(tmp_path):
    path = tmp_path / "flipped.mcap"
    with InlineLogWriter(path, TYPES, META, chunk_size_bytes=4096) as w:
        write_session(w, 500)
    chunks = mcap_summary(path).chunk_indexes
    middle = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[middle.chunk_start_offset + middle.chunk_length - 20] ^= 0xFF  # inside its compressed data
    path.write_bytes(bytes(data))
    log = open_log(path)
    assert not log.finished and not log.truncated and "chunk" in log.damage and log.skipped_chunks == 1
    periods = [m["period_index"] for m in log.messages("/cycle")]
    assert 0 < len(periods) < 500 and periods[-1] == 499  # one chunk's records missing, not the rest
    first_gap = next(i for i, k in enumerate(periods) if k != i)
    assert periods[first_gap:] == list(range(periods[first_gap], 500))
    # without its summary (cut as well), the stream stops at the damaged chunk
    cut = tmp_path / "flipped_and_cut.mcap"
    cut.write_bytes(bytes(data[: len(data) - 100]))
    log = open_log(cut)
    assert not log.finished and log.truncated and log.skipped_chunks == 0
    periods = [m["period_index"] for m in log.messages("/cycle")]
    assert periods == list(range(len(periods))) and len(periods) == first_gap


def test_unreadable_files_raise_one_line_log_errors(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(bytes(range(256)) * 40)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("this is not a log\n")
    fake = tmp_path / "fake.mcap"
    fake.write_bytes(b"\x89MCAP0\r\n" + b"\x07" * 100)
    foreign = tmp_path / "foreign.mcap"
    from mcap.writer import Writer

    with open(foreign, "wb") as f:
        mw = Writer(f)
        mw.start()
        mw.finish()
    cases = {
        tmp_path / "missing.mcap": "no such",
        empty: "empty",
        garbage: "not an MCAP",
        text: "not an MCAP",
        fake: "corrupt",
        foreign: "not an mrm-hil log",
        tmp_path: "directory",
    }
    for path, words in cases.items():
        with pytest.raises(LogError) as info:
            open_log(path)
        msg = str(info.value)
        assert words in msg and str(path) in msg and "\n" not in msg, msg


# ---------------------------------------------------------------------------- API errors


def test_construction_fails_early_naming_the_path(tmp_path, writer_cls):
    bad = tmp_path / "no" / "such" / "dir" / "x.mcap"
    with pytest.raises(LogError, match="cannot create log .*x.mcap"):
        writer_cls(bad, TYPES, META)
    ok = tmp_path / "ok.mcap"
    with pytest.raises(LogError, match="str"):
        writer_cls(ok, TYPES, {"seed": 7})
    with pytest.raises(LogError, match="reserved"):
        writer_cls(ok, TYPES, {"log.units": "x"})
    with pytest.raises(LogError, match="topic"):
        writer_cls(ok, {"cycle": TYPES["/cycle"]}, META)
    with pytest.raises(LogError, match="EVENT"):
        writer_cls(ok, {"/events": CAN_FRAME}, META)
    with pytest.raises(LogError, match="chunk_size_bytes"):
        writer_cls(ok, TYPES, META, chunk_size_bytes=1 << 20)
    with pytest.raises(LogError, match="compression"):
        writer_cls(ok, TYPES, META, compression="gzip")


def test_write_errors_and_close_semantics(tmp_path, writer_cls):
    path = tmp_path / "api.mcap"
    w = writer_cls(path, TYPES, META)
    with pytest.raises(LogError, match="unknown topic"):
        w.write("/nope", 0, ())
    with pytest.raises(LogError, match="takes"):
        w.write("/cycle", 0, (1, 2, 3))
    w.write("/cycle", 0, cycle_values(0, 0))
    with pytest.raises(LogError, match="final_metadata"):
        w.close({"final_state": 3})
    s1 = w.close({"final_state": "STOPPED"})
    assert w.close() is s1
    with pytest.raises(LogError, match="after close"):
        w.write("/cycle", 1, cycle_values(1, 1))
    assert open_log(path).end["final_state"] == "STOPPED"


def test_exception_inside_with_still_finishes_the_file(tmp_path, writer_cls):
    path = tmp_path / "exc.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with writer_cls(path, TYPES, META) as w:
            w.write("/cycle", 0, cycle_values(0, 0))
            raise RuntimeError("boom")
    log = open_log(path)
    assert log.finished and "RuntimeError: boom" in log.end["exception"]
    assert log.topic_counts["/cycle"] == 1


def test_bad_record_is_counted_and_reported_not_silent(tmp_path):
    path = tmp_path / "bad.mcap"
    bad = list(cycle_values(1, MS))
    bad[7] = ("not a float", 0.0)
    short = list(cycle_values(2, 2 * MS))
    short[7] = (0.1,)  # q_rad must have 2 values
    with LogWriter(path, TYPES, META) as w:
        w.write("/cycle", 0, cycle_values(0, 0))
        w.write("/cycle", MS, tuple(bad))
        w.write("/cycle", 2 * MS, tuple(short))
        w.write("/cycle", 3 * MS, cycle_values(3, 3 * MS))
    assert w.summary.bad_records == 2
    log = open_log(path)
    assert [m["period_index"] for m in log.messages("/cycle")] == [0, 3]
    bad_events = [e for e in log.messages("/events") if e["kind"] == "log_bad_record"]
    assert len(bad_events) == 2 and "q_rad" in bad_events[1]["message"]
    inline = InlineLogWriter(tmp_path / "bad_inline.mcap", TYPES, META)
    with pytest.raises(LogError, match="q_rad"):
        inline.write("/cycle", 0, tuple(short))
    inline.close()


def test_numpy_scalars_and_arrays_are_accepted(tmp_path, writer_cls):
    path = tmp_path / "numpy.mcap"
    v = list(cycle_values(0, 0))
    v[0] = np.int64(9)
    v[7] = np.array([0.5, np.nan])
    v[13] = np.float64(2.5)
    with writer_cls(path, TYPES, META) as w:
        w.write("/cycle", np.int64(7), tuple(v))
    (rec,) = open_log(path).messages("/cycle")
    assert rec["period_index"] == 9 and rec["log_time_ns"] == 7 and rec["term0"] == 2.5
    assert rec["q_rad"][0] == 0.5 and math.isnan(rec["q_rad"][1])


def test_message_records_carry_sequence_and_times(tmp_path):
    """Our message records, read by mcap's StreamReader, carry channel, sequence and times."""
    path = tmp_path / "seq.mcap"
    with InlineLogWriter(path, TYPES, META) as w:
        for k in range(3):
            w.write("/cycle", 100 + k, cycle_values(k, 100 + k))
    msgs = [r for r in stream_records(path) if isinstance(r, Message)]
    assert [(m.sequence, m.log_time, m.publish_time) for m in msgs] == [(0, 100, 100), (1, 101, 101), (2, 102, 102)]


@pytest.mark.slow
def test_writer_process_needs_no_main_guard(tmp_path):
    """A script without `if __name__ == "__main__"` (multiprocessing spawn would re-run it)."""
    script = tmp_path / "plain.py"
    path = tmp_path / "plain.mcap"
    script.write_text(textwrap.dedent(f"""
        from mrm_hil.log import LogWriter, session_record_types
        print("top level ran", flush=True)
        with LogWriter({str(path)!r}, session_record_types(2), {{"k": "v"}}) as w:
            w.event(5, "state", "runtime", "enabled", "RUNNING")
    """))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("top level ran") == 1
    log = open_log(path)
    assert log.finished and log.topic_counts["/events"] == 1


def test_dead_writer_process_is_a_log_error_not_silence(tmp_path):
    path = tmp_path / "dead.mcap"
    w = LogWriter(path, TYPES, META)
    write_session(w, 100)
    w.flush()
    # the writer has written those 100 cycles (its chunk finished within its flush interval)
    wait_until(lambda: _cycles_in(path) == 100, "the writer writing 100 cycles")
    os.kill(w.writer_pid, signal.SIGKILL)
    w._proc.wait(EVENT_TIMEOUT_S)  # gone (and reaped)
    with pytest.raises(LogError, match="writer process is gone"):
        for _ in range(500):  # the next hand-over notices and raises
            write_session(w, 20)
    with pytest.raises(LogError):
        w.close()
    with pytest.raises(LogError):
        w.close()  # still an error, not a hang
    log = open_log(path)  # what the writer had finished is readable
    assert not log.finished and log.session == META
    assert log.topic_counts["/cycle"] == 100


def _cycles_in(path: Path) -> int:
    try:
        return open_log(path).topic_counts.get("/cycle", 0)
    except LogError:  # caught between two of the writer's writes
        return -1
