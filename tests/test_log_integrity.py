"""Logs are never silently lost or misread (issue 14, item 5; issue 15).

A log path that exists is refused (never overwritten, also not by the writer process); an export
never replaces a device or a FIFO; a truncated or damaged log says so and how far it reads, and a
damaged chunk hides only itself; the end record's exit code is the process's; python-can's
logger writing .mcap leaves a file mcap's own reader reads after SIGTERM and after SIGKILL.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from _waits import EVENT_TIMEOUT_S, wait_until, kill_if_running
from mcap.reader import make_reader

from mrm_hil.errors import ConfigError, LogError
from mrm_hil.log import InlineLogWriter, LogWriter, open_log, session_record_types
from mrm_hil.host.session import Session, SessionOptions
from _session_logs import make_lockstep_log

CLI = [sys.executable, "-m", "mrm_hil.cli"]


def _cli(*args: str, timeout_s: float = 300.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout_s, **kw)


def _one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got: {text!r}"
    assert "Traceback" not in text
    return lines[0]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _mcap_messages(path: Path) -> list:
    """Every message mcap's own (seeking) reader yields."""
    with open(path, "rb") as f:
        return list(make_reader(f).iter_messages())


def _mcap_count_or_none(path: Path) -> int | None:
    try:
        return len(_mcap_messages(path))
    except Exception:  # noqa: BLE001 - not readable (yet): the caller waits or fails
        return None


@pytest.fixture(scope="module")
def session_log(tmp_path_factory):
    """A short lock-step session's log (a few chunks of /cycle, /can, /truth)."""
    return make_lockstep_log(tmp_path_factory, "test-log-integrity", 0.5, seed=3)


# ------------------------------------------------------------- 1. a log is created exclusively


def test_a_second_session_on_the_same_log_path_is_refused_and_the_first_log_survives(tmp_path):
    log = tmp_path / "x.mcap"
    args = ("run", "mrm2", "--lockstep", "--duration", "1", "--controller", "pd", "--log", str(log), "--no-live", "--json")
    first = _cli(*args)
    assert first.returncode == 0, first.stderr
    before = _digest(log)
    second = _cli(*args)
    assert second.returncode == 5, second.stdout + second.stderr
    line = _one_line(second.stderr)
    assert str(log) in line and "exists" in line, line
    assert json.loads(second.stdout)["log"] is None  # its summary does not present the other log as its own
    assert _digest(log) == before  # the first session's log, byte for byte
    kept = open_log(log)
    assert kept.finished and kept.end["exit_code"] == "0"


def test_an_open_log_path_is_refused_by_every_writer_and_nothing_is_truncated(tmp_path):
    path = tmp_path / "open.mcap"
    types = session_record_types(2)
    first = LogWriter(path, types, {"session": "first"})
    try:
        for writer_cls in (LogWriter, InlineLogWriter):
            with pytest.raises(LogError, match="exists") as info:
                writer_cls(path, types, {"session": "second"})
            assert str(path) in str(info.value) and "\n" not in str(info.value)
        first.event(5, "state", "runtime", "still mine")
    finally:
        first.close()
    log = open_log(path)
    assert log.finished and log.session == {"session": "first"} and log.topic_counts["/events"] == 1
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match="exists"):
        InlineLogWriter(empty, types, {})  # an existing file of any size: refused, not reused


def test_the_writer_process_writes_the_file_its_parent_created_and_truncates_nothing(tmp_path, monkeypatch):
    """Between the parent creating the log and the writer process starting, the path comes to name
    another file: the writer process must write its own file, not open (and truncate) that one."""
    path = tmp_path / "mine.mcap"
    precious = b"another session's log\n" * 200
    real_popen = subprocess.Popen

    def popen_then_swap(*args, **kwargs):
        proc = real_popen(*args, **kwargs)  # the writer process waits for its boot record
        other = tmp_path / "other.mcap"
        other.write_bytes(precious)
        os.replace(other, path)
        return proc

    monkeypatch.setattr(subprocess, "Popen", popen_then_swap)
    w = LogWriter(path, session_record_types(2), {"k": "v"}, wait_ready=False, on_full="block")
    monkeypatch.setattr(subprocess, "Popen", real_popen)
    w.event(1, "state", "runtime", "x")
    w.close()
    assert path.read_bytes() == precious


# --------------------------------------------------- 2. an export never replaces a device or FIFO


def _devices(tmp_path: Path) -> tuple[Path, Path]:
    """Character devices like /dev/null and /dev/full. As root: private nodes of the same devices
    in tmp_path, because an export that replaces its target (the bug this guards against) would
    replace the machine's /dev/null. Otherwise the system's (which then cannot be replaced)."""
    nodes = (tmp_path / "null", os.makedev(1, 3)), (tmp_path / "full", os.makedev(1, 7))
    try:
        for node, device in nodes:
            os.mknod(node, stat.S_IFCHR | 0o666, device)
        return nodes[0][0], nodes[1][0]
    except PermissionError:
        return Path("/dev/null"), Path("/dev/full")


def test_export_writes_into_devices_and_fifos_and_never_replaces_them(session_log, tmp_path):
    null, full = _devices(tmp_path)
    out = _cli("export", str(session_log), "-F", "csv", "--out", str(null))
    assert out.returncode == 0, out.stderr
    assert stat.S_ISCHR(os.stat(null).st_mode), f"{null} was replaced"
    for fmt in ("csv", "asc"):
        out = _cli("export", str(session_log), "-F", fmt, "--out", str(full))
        assert out.returncode == 5, out.stdout + out.stderr
        line = _one_line(out.stderr)
        assert str(full) in line and "No space left" in line, line
        assert stat.S_ISCHR(os.stat(full).st_mode), f"{full} was replaced"
    assert not Path(f"{full}.part").exists() and not Path(f"{null}.part").exists()

    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    received = tmp_path / "received.csv"
    with open(received, "wb") as sink:
        cat = subprocess.Popen(["cat", str(fifo)], stdout=sink)
        try:
            out = _cli("export", str(session_log), "-F", "csv", "--out", str(fifo), timeout_s=120)
            assert out.returncode == 0, out.stderr
            cat.wait(timeout=EVENT_TIMEOUT_S)
        finally:
            if cat.poll() is None:
                cat.kill()
                cat.wait()
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    rows = received.read_text().splitlines()
    assert rows[0].startswith("period_index") and len(rows) > 400
    blf = _cli("export", str(session_log), "-F", "blf", "--out", str(fifo))
    assert blf.returncode == 5 and "seekable" in _one_line(blf.stderr)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


# ------------------------------------------------------- 3. truncated and damaged logs say so


def test_a_truncated_log_says_so_in_inspect_and_export(session_log, tmp_path):
    data = session_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    log = open_log(cut)
    assert not log.finished and log.truncated
    assert log.damage.startswith("truncated") and f"of {len(data) // 2} bytes" in log.damage

    report = _cli("inspect", str(cut), "--json")
    assert report.returncode == 0, report.stderr
    rep = json.loads(report.stdout)
    assert rep["truncated"] is True and rep["finished"] is False
    assert rep["readable_bytes"] == log.valid_bytes < rep["file_bytes"] == len(data) // 2
    assert rep["damage"] == log.damage and rep["exit_code"] is None
    text = _cli("inspect", str(cut))
    assert text.returncode == 0 and "truncated" in text.stdout

    export = _cli("export", str(cut), "-F", "csv", "--out", str(tmp_path / "cut.csv"))
    assert export.returncode == 0, export.stderr
    warning = _one_line(export.stderr)
    assert "not a finished log" in warning and "truncated" in warning and "reads" in warning, warning


def test_a_damaged_chunk_hides_only_its_own_records(session_log, tmp_path):
    with open(session_log, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4
    bad = chunks[len(chunks) // 2]
    data = bytearray(session_log.read_bytes())
    data[bad.chunk_start_offset + bad.chunk_length - 20] ^= 0xFF  # inside its compressed data
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(bytes(data))

    log = open_log(flipped)
    full = open_log(session_log)
    assert not log.finished and not log.truncated
    assert log.skipped_chunks == 1
    lost = full.topic_counts["/cycle"] - log.topic_counts["/cycle"]
    assert 0 < lost < full.topic_counts["/cycle"] // 2
    assert log.skipped_records == sum(full.topic_counts.values()) - sum(log.topic_counts.values()) > 0
    periods = [m["period_index"] for m in log.messages("/cycle")]
    assert periods[-1] == full.topic_counts["/cycle"] - 1  # the chunks after the damaged one are read
    assert len(periods) == log.topic_counts["/cycle"]
    assert log.end == full.end  # the end record after the damage, through the metadata index
    assert f"skipped 1 of {len(chunks)} chunks ({log.skipped_records} records)" in log.damage, log.damage

    rep = json.loads(_cli("inspect", str(flipped), "--json").stdout)
    assert rep["skipped_chunks"] == 1 and rep["skipped_records"] == log.skipped_records
    assert rep["exit_code"] == 0 and rep["cycles"] == len(periods)


def test_metadata_that_does_not_parse_is_a_one_line_log_error(tmp_path):
    path = tmp_path / "badmeta.mcap"
    with InlineLogWriter(path, session_record_types(2), {"profile": "{not json", "seed": "1"}) as w:
        w.event(1, "state", "runtime", "x")
    out = _cli("inspect", str(path))
    assert out.returncode == 5, out.stdout + out.stderr
    line = _one_line(out.stderr)
    assert str(path) in line and "'profile'" in line, line


# --------------------------------------------- 4. the end record's exit code is the process's


_FAILING_RUN = textwrap.dedent("""
    import sys
    from mrm_hil.host import measuring
    from mrm_hil.errors import ConfigError

    mode = sys.argv[1]

    def fail(self, frames):  # raised by the set-up after the log is open
        raise ConfigError("injected: the compiled step refuses") if mode == "config" else RuntimeError("injected")

    measuring.Measurement.steady_step = fail
    from mrm_hil.cli import main

    sys.argv = ["mrm-hil", *sys.argv[2:]]
    main()
""")


def test_the_end_records_exit_code_is_the_process_exit_code(tmp_path):
    script = tmp_path / "failing_run.py"
    script.write_text(_FAILING_RUN)
    common = ("run", "mrm2", "--lockstep", "--duration", "1", "--controller", "pd", "--no-live")
    cases = {
        "normal": (0, [*CLI, *common]),
        "safety": (4, [*CLI, *common, "--fault", "module-fault:at=0.3,joint=2,code=4"]),
        "config": (2, [sys.executable, str(script), "config", *common]),  # ConfigError after the log opened
        "crash": (1, [sys.executable, str(script), "crash", *common]),  # a traceback: Python's exit 1
    }
    for name, (expected, cmd) in cases.items():
        log = tmp_path / f"{name}.mcap"
        done = subprocess.run([*cmd, "--log", str(log)], capture_output=True, text=True, timeout=300)
        assert done.returncode == expected, f"{name}: {done.stdout}{done.stderr}"
        end = open_log(log).end
        assert end, f"{name}: no end record"
        assert int(end["exit_code"]) == done.returncode, f"{name}: end record {end['exit_code']}, process {done.returncode}"


def test_a_log_that_fails_at_close_is_stated_in_the_end_record(mrm2, tmp_path, channel, monkeypatch):
    """The last records cannot be sent at the end (the channel fails): exit 5, and the end record,
    written after that failure, says 5 too (not the 0 the session had until then)."""
    real_drain = LogWriter._drain

    def drain(self, deadline):
        if deadline is not None and deadline != float("inf"):  # the end of the session, not the loop
            raise LogError(f"log {self.path}: injected: the channel failed at the end")
        return real_drain(self, deadline)

    monkeypatch.setattr(LogWriter, "_drain", drain)
    path = tmp_path / "close.mcap"
    profile = mrm2.with_overrides(bus={"channel": channel})
    result = Session(profile, SessionOptions(controller="pd", duration_s=0.3, lockstep=True, log_path=path)).run()
    assert result.exit_code == 5 and "injected" in result.reason
    assert open_log(path).end["exit_code"] == "5"


def test_an_exception_out_of_the_session_is_the_exit_code_of_its_end_record(mrm2, tmp_path, channel, monkeypatch):
    def refuse(self, frames):
        raise ConfigError("injected after the log opened")

    from mrm_hil.host.measuring import Measurement

    monkeypatch.setattr(Measurement, "steady_step", refuse)
    path = tmp_path / "raised.mcap"
    profile = mrm2.with_overrides(bus={"channel": channel})
    with pytest.raises(ConfigError):
        Session(profile, SessionOptions(controller="pd", duration_s=0.3, lockstep=True, log_path=path)).run()
    end = open_log(path).end
    assert end["exit_code"] == "2" and "injected" in end["reason"]
    # an exception an outer caller is handling is not this session's
    monkeypatch.undo()
    other = tmp_path / "inside_except.mcap"
    try:
        raise RuntimeError("handled by the caller")
    except RuntimeError:
        result = Session(profile, SessionOptions(controller="pd", duration_s=0.1, lockstep=True, log_path=other)).run()
    assert result.exit_code == 0 and open_log(other).end["exit_code"] == "0"


def test_a_finish_that_fails_leaves_no_end_record(tmp_path):
    """The file may not grow past its last chunk (RLIMIT_FSIZE, like a full disk): room for the end
    record, not for the summary after it. The close fails, and the file holds no end record that
    would state an outcome the process did not have."""
    path = tmp_path / "full.mcap"
    script = tmp_path / "fsize.py"
    script.write_text(textwrap.dedent(f"""
        import resource, signal, sys
        from mrm_hil.errors import LogError
        from mrm_hil.log import InlineLogWriter, session_record_types
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of the signal
        w = InlineLogWriter({str(path)!r}, session_record_types(2), {{"k": "v"}})
        for i in range(200):
            w.event(i * 1000, "state", "runtime", "record %d" % i)
        w.flush()  # the chunk into the file: what follows is the end record and the summary
        size = __import__("os").path.getsize({str(path)!r})
        resource.setrlimit(resource.RLIMIT_FSIZE, (size + 1500, resource.RLIM_INFINITY))
        try:
            w.close({{"exit_code": "0"}})
        except LogError as e:
            print("close failed:", e)
            sys.exit(5)
        sys.exit(0)
    """))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 5, done.stdout + done.stderr
    assert "cannot finish log" in done.stdout
    log = open_log(path)
    assert not log.end, f"an end record without its summary: {log.end}"
    assert log.truncated and log.topic_counts["/events"] == 200
    assert _mcap_count_or_none(path) == 200  # and the file is still one mcap's reader reads


# ------------------------------------- 5. python-can's logger: SIGTERM finishes, SIGKILL keeps


_CAN_LOGGER_SCRIPT = textwrap.dedent("""
    import sys
    import can

    path, n = sys.argv[1], int(sys.argv[2])
    logger = can.Logger(path)  # the .mcap plugin (mrm_hil.log.canlog.McapWriter)
    for i in range(n):
        logger(can.Message(timestamp=1.0 + i * 1e-3, arbitration_id=0x100 + i, data=bytes([i % 256]) * 8))
    print("logged", flush=True)
    sys.stdin.read()  # until the test stops this process
""")


def _start_can_logger_script(tmp_path: Path, name: str, n: int) -> tuple[subprocess.Popen, Path]:
    script = tmp_path / "can_logger.py"
    script.write_text(_CAN_LOGGER_SCRIPT)
    path = tmp_path / f"{name}.mcap"
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(n)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if line.strip() != "logged":
        proc.kill()
        pytest.fail(f"the logger did not start: {line!r} {proc.communicate()[1]}")
    return proc, path


def test_python_can_logger_finishes_its_mcap_file_on_sigterm(tmp_path):
    path = tmp_path / "logger.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "virtual", "-c", "test-integrity-logger",
                             "-f", str(path)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(path.exists, "can.logger creating its file", alive=lambda: proc.poll() is None)
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=EVENT_TIMEOUT_S)
    finally:
        kill_if_running(proc)
    assert proc.returncode == -signal.SIGTERM, output  # it still ends as SIGTERM ends it
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        assert [m.name for m in reader.iter_metadata()] == ["mrm_hil", "mrm_hil.end"]
    assert open_log(path).finished

    proc, framed = _start_can_logger_script(tmp_path, "framed", 300)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=EVENT_TIMEOUT_S)
    assert proc.returncode == -signal.SIGTERM
    with open(framed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == 300
    assert [m.log_time for _s, _c, m in _mcap_messages(framed)] == [(1_000 + i) * 1_000_000 for i in range(300)]


def test_python_can_logger_killed_leaves_an_mcap_file_readable_to_its_last_chunk(tmp_path):
    n = 300
    proc, path = _start_can_logger_script(tmp_path, "killed", n)
    try:
        # no more frames come: the frames logged must reach the file by themselves
        wait_until(lambda: _mcap_count_or_none(path) == n, "the logged frames in the file", alive=lambda: proc.poll() is None)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    messages = _mcap_messages(path)
    assert [m.log_time for _s, _c, m in messages] == [(1_000 + i) * 1_000_000 for i in range(n)]
    log = open_log(path)
    assert log.truncated and not log.finished and log.topic_counts["/can"] == n
    assert "truncated" in log.damage


def test_a_killed_writer_process_leaves_an_mcap_file_readable_to_its_last_chunk(tmp_path):
    path = tmp_path / "writer_killed.mcap"
    w = LogWriter(path, session_record_types(2), {"k": "v"}, on_full="block")
    try:
        for i in range(500):
            w.event(i * 1_000_000, "state", "runtime", f"record {i}")
        w.flush()
        wait_until(lambda: _mcap_count_or_none(path) == 500, "the records in the file",
                   alive=lambda: w._proc.poll() is None)
        os.kill(w.writer_pid, signal.SIGKILL)
        w._proc.wait(EVENT_TIMEOUT_S)
    finally:
        with pytest.raises(LogError):
            w.close()
    assert _mcap_count_or_none(path) == 500
    log = open_log(path)
    assert log.truncated and not log.end and log.topic_counts["/events"] == 500
