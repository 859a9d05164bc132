"""`mrm-hil export`: /cycle as CSV, /can as candump (read back by python-can and can-utils), ASC, BLF."""

from __future__ import annotations

import csv
import math
import re
import shutil
import subprocess

import can
import numpy as np
import pytest
from typer.testing import CliRunner

from mrm_hil.cli import app
from mrm_hil.tools.export import export_log
from mrm_hil.log import open_log
from _session_logs import make_lockstep_log

runner = CliRunner()


# every export over each protocol's frames: mrmcan's, and CiA 402's (SYNC with no data, RPDOs,
# TPDOs, SDO, NMT, heartbeats)
@pytest.fixture(scope="module", params=["mrm2", "mrm2-cia402", "mrm2-mit"])
def session_log(tmp_path_factory, request):
    return make_lockstep_log(tmp_path_factory, f"test-export-{request.param}", 0.5, seed=3, profile_name=request.param)


def _expected_columns(log, topic):
    names, units = [], []
    for f in log.record_type(topic).fields:
        if f.repeated:
            assert f.size > 0
            names += [f"{f.name}[{i}]" for i in range(f.size)]
            units += [f.unit] * f.size
        else:
            names.append(f.name)
            units.append(f.unit)
    return names, units


def test_csv_has_one_row_per_cycle_and_the_schema_columns(session_log, tmp_path):
    out = tmp_path / "cycle.csv"
    result = export_log(session_log, "csv", out, units_row=True)  # the opt-in second header row
    log = open_log(session_log)
    n_cycles = log.topic_counts["/cycle"]
    assert result.rows == n_cycles
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    names, units = _expected_columns(log, "/cycle")
    assert rows[0] == names
    assert rows[1] == units
    assert "q_rad[0]" in names and "q_rad[1]" in names and "tau_cmd_nm[1]" in names
    data = rows[2:]
    assert len(data) == n_cycles
    assert all(len(r) == len(names) for r in data)
    # values are exact: the CSV text parses back to the logged doubles, NaN included
    cols = log.columns("/cycle")
    k = names.index("period_index")
    assert [int(r[k]) for r in data] == cols["period_index"].tolist()
    for name, field, i in (("tau_cmd_nm[1]", "tau_cmd_nm", 1), ("q_rad[0]", "q_rad", 0), ("tau_f_hat_nm[0]", "tau_f_hat_nm", 0)):
        j = names.index(name)
        got = np.array([float(r[j]) for r in data])
        want = cols[field][:, i]
        assert np.array_equal(got, want, equal_nan=True), name
    assert math.isnan(float(data[0][names.index("tau_f_hat_nm[0]")]))  # pd: no estimate, written as nan
    j = names.index("feedback_ok[0]")
    assert {r[j] for r in data} <= {"0", "1"}
    assert data[-1][names.index("state")] == cols["state"][-1]


def test_csv_of_another_topic_and_without_units_row(session_log, tmp_path):
    out = tmp_path / "truth.csv"
    export_log(session_log, "csv", out, topic="/truth", units_row=False)
    log = open_log(session_log)
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == _expected_columns(log, "/truth")[0]
    assert len(rows) - 1 == log.topic_counts["/truth"]


def _read_numeric_table(path):
    """{column: values} as a reader of CSV files gets them: pandas.read_csv when pandas is
    installed (its dtypes), else the csv module with every cell parsed as a number where it is
    one (its "dtype": float, or str for a column with any non-number)."""
    try:
        import pandas as pd
    except ImportError:
        pd = None
    if pd is not None:
        frame = pd.read_csv(path)
        return {c: (str(frame[c].dtype), frame[c].tolist()) for c in frame.columns}
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    table = {}
    for j, name in enumerate(rows[0]):
        cells = [r[j] for r in rows[1:]]
        try:
            table[name] = ("float64", [float(c) for c in cells])
        except ValueError:
            table[name] = ("object", cells)
    return table


def test_default_csv_has_one_header_row_and_reads_as_numbers(session_log, tmp_path):
    out = tmp_path / "cycle.csv"
    result = export_log(session_log, "csv", out)
    log = open_log(session_log)
    names, _units = _expected_columns(log, "/cycle")
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == names and len(rows) == 1 + result.rows  # no units row: the names carry the units
    table = _read_numeric_table(out)
    assert list(table) == names
    text_fields = {f.name for f in log.record_type("/cycle").fields if f.kind in ("string", "bytes")}
    assert text_fields == {"state"}
    for name, (dtype, values) in table.items():
        if name == "state":
            assert dtype == "object"
            continue
        assert dtype.startswith(("int", "float")), (name, dtype)  # a units row would make every column text
        assert len(values) == result.rows
    cols = log.columns("/cycle")
    assert table["period_index"][1] == cols["period_index"].tolist()
    assert np.array_equal(np.asarray(table["q_rad[1]"][1], dtype=float), cols["q_rad"][:, 1])
    assert all(math.isnan(v) for v in table["tau_f_hat_nm[0]"][1])  # pd: no estimate, read as NaN


def test_cli_units_row_is_opt_in(session_log, tmp_path):
    plain, with_units = tmp_path / "plain.csv", tmp_path / "units.csv"
    r = runner.invoke(app, ["export", str(session_log), "--format", "csv", "--out", str(plain)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["export", str(session_log), "--format", "csv", "--out", str(with_units), "--units-row"])
    assert r.exit_code == 0, r.output
    a = plain.read_text().splitlines()
    b = with_units.read_text().splitlines()
    assert b[0] == a[0] and b[2:] == a[1:]
    assert b[1].split(",")[:3] == ["", "ns", "ns"] and "rad" in b[1].split(",")
    assert "units" in runner.invoke(app, ["export", "--help"]).stdout


def test_progress_is_reported_and_the_terminal_bar_only_on_a_terminal(session_log, tmp_path):
    import io

    calls = []
    result = export_log(session_log, "csv", tmp_path / "p.csv", progress=lambda done, total: calls.append((done, total)))
    n = result.rows
    assert calls[0] == (0, n) and calls[-1] == (n, n)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    calls.clear()
    result = export_log(session_log, "candump", tmp_path / "p.log", direction="rx",
                        progress=lambda done, total: calls.append((done, total)))
    frames = open_log(session_log).topic_counts["/can"]
    assert calls[-1] == (frames, frames) and result.rows < frames  # counts the /can records read

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    from mrm_hil.cli.progress import progress

    not_a_terminal = io.StringIO()
    with progress("export", stream=not_a_terminal, unit="records") as update:
        update(0, total=10)
        update(10, total=10)
    assert not_a_terminal.getvalue() == ""
    quick = Terminal()
    with progress("export", show_after_s=3600.0, stream=quick, unit="records") as update:  # shorter than show_after_s
        update(0, total=10)
        update(10, total=10)
    assert quick.getvalue() == ""
    slow = Terminal()
    with progress("export", stream=slow, unit="records") as update:
        update(0, total=10)
        update(10, total=10)
    assert "10/10 records" in slow.getvalue()
    # through the CLI (stderr is not a terminal here): nothing on stderr
    r = runner.invoke(app, ["export", str(session_log), "--format", "csv", "--out", str(tmp_path / "q.csv")])
    assert r.exit_code == 0 and r.stderr == "", r.stderr


def _can_records(path, direction=None):
    return [r for r in open_log(path).messages("/can") if direction is None or r["direction"] == direction]


def test_candump_export_reads_back_in_python_can_as_the_same_frames(session_log, tmp_path):
    out = tmp_path / "s.log"  # .log: python-can's candump (CanutilsLogReader) suffix
    result = export_log(session_log, "candump", out)
    records = _can_records(session_log)
    assert result.rows == len(records) > 0
    line = re.compile(r"^\(\d+\.\d{6}\) [A-Za-z0-9_.-]+ [0-9A-F]{3}#[0-9A-F]{0,16}$")
    text = out.read_text().splitlines()
    assert len(text) == len(records)
    bad = [t for t in text if not line.match(t)]
    assert not bad, bad[:3]
    assert text[0].split()[1] == open_log(session_log).metadata["mrm_hil"]["bus"].split(":")[-1]  # the logged channel names the interface
    back = list(can.LogReader(out))
    assert len(back) == len(records)
    for rec, msg in zip(records, back):
        assert msg.arbitration_id == rec["arbitration_id"]
        assert bytes(msg.data) == rec["data"]
        assert msg.dlc == rec["dlc"]
        assert msg.is_extended_id == rec["is_extended"]
        assert round(msg.timestamp * 1e6) == round(rec["timestamp_ns"] / 1e3)


def test_candump_direction_filter(session_log, tmp_path):
    out = tmp_path / "rx.log"
    result = export_log(session_log, "candump", out, direction="rx")
    rx = _can_records(session_log, "rx")
    assert result.rows == len(rx) and 0 < len(rx) < len(_can_records(session_log))
    assert [m.arbitration_id for m in can.LogReader(out)] == [r["arbitration_id"] for r in rx]


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils not installed")
def test_candump_export_parses_in_can_utils(session_log, tmp_path):
    out = tmp_path / "s.log"
    export_log(session_log, "candump", out, channel="can0")
    asc = tmp_path / "cu.asc"
    subprocess.run(["log2asc", "-I", str(out), "-O", str(asc), "can0"], check=True, timeout=30)
    frames = [ln for ln in asc.read_text().splitlines() if re.match(r"^\s*\d+\.\d+ 1 ", ln)]
    assert len(frames) == len(_can_records(session_log))


@pytest.mark.parametrize("fmt", ["asc", "blf"])
def test_asc_and_blf_through_python_can_writers(session_log, tmp_path, fmt):
    out = tmp_path / f"s.{fmt}"
    result = export_log(session_log, fmt, out)
    records = _can_records(session_log)
    back = list(can.LogReader(out))
    assert result.rows == len(back) == len(records)
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in back] == [
        (r["arbitration_id"], r["data"], r["direction"] == "rx") for r in records
    ]


def test_cli_export_default_path_and_stdout(session_log, tmp_path):
    log = tmp_path / "copy.mcap"
    shutil.copy(session_log, log)
    result = runner.invoke(app, ["export", str(log), "--format", "csv"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "copy.csv").is_file() and "rows of /cycle" in result.stdout
    result = runner.invoke(app, ["export", str(log), "--format", "candump", "--out", "-", "--direction", "tx"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert len(lines) == len(_can_records(session_log, "tx")) and lines[0].startswith("(0.000000) ")


@pytest.mark.parametrize(
    "args, code, text",
    [
        (["--format", "xml"], 2, "--format 'xml': choose one of csv, candump, asc, blf"),
        (["--format", "csv", "--topic", "/nope"], 2, "--topic /nope: not in"),
        (["--format", "candump", "--direction", "up"], 2, "--direction 'up'"),
        (["--format", "candump", "--time", "wall"], 2, "no wall-clock start"),
        (["--format", "blf", "--out", "-"], 2, "give a file path"),
    ],
)
def test_bad_arguments_are_one_line_errors(session_log, args, code, text):
    result = runner.invoke(app, ["export", str(session_log), *args])
    assert result.exit_code == code, result.output
    assert text in result.output
    assert len(result.output.strip().splitlines()) == 1
    # an error the CLI reports, not an exception escaping it (the runner catches those: no traceback in the output)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)


def test_missing_corrupt_and_non_mcap_logs_exit_5(session_log, tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file" * 20)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(session_log.read_bytes()[:20])  # magic + part of the header record
    for path in (tmp_path / "missing.mcap", junk, cut):
        result = runner.invoke(app, ["export", str(path), "--format", "csv"])
        assert result.exit_code == 5, (path, result.output)
        assert result.output.startswith("mrm-hil: error: ") and len(result.output.strip().splitlines()) == 1
        assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
        assert len(result.output.strip().splitlines()) == 1
