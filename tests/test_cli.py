"""The CLI through typer's test runner: run -> inspect --json, busload, profile check, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mrm_hil.cli import app

runner = CliRunner()


def test_run_lockstep_then_inspect_json(tmp_path):
    log = tmp_path / "session.mcap"
    result = runner.invoke(app, ["run", "mrm2", "--controller", "pd", "--lockstep", "--duration", "0.3", "--log", str(log), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["state"] == "stopped" and summary["exit_code"] == 0
    result = runner.invoke(app, ["inspect", str(log), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    for key in ("cycles", "duration_s", "controller", "overruns", "faults"):
        assert key in report
    assert report["controller"] == "pd"
    assert report["cycles"] == summary["cycles"]
    assert report["overruns"] == 0 and report["faults"] == []
    assert report["final_state"] == "stopped" and report["finished"] is True
    m = report["metrics"]
    assert len(m["tracking_rms_rad"]) == 2
    # the human's force, from the log's /truth: at most the largest the emulator logged
    from mrm_hil.log.reader import open_log

    f_true = np.linalg.norm(np.asarray(open_log(log).columns("/truth")["f_h_n"])[:, :2], axis=1)
    assert 0 < m["force_rms_n"] <= m["force_peak_n"] <= f_true.max()


def test_run_at_another_rate(tmp_path):
    """--rate overrides the profile's control rate: 0.5 s at 500 Hz is 250 running cycles of 2 ms."""
    log = tmp_path / "r500.mcap"
    result = runner.invoke(app, ["run", "mrm2", "--controller", "pd", "--lockstep", "--rate", "500", "--duration", "0.5",
                                 "--log", str(log), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(runner.invoke(app, ["inspect", str(log), "--json"]).stdout)
    assert report["period_ns"] == 2_000_000
    assert 250 <= report["cycles"] < 250 + 200  # + discovery, homing, enabling, stop


@pytest.mark.parametrize("name, joints, sensor_load_max", [("mrm2", 2, 0.70), ("mrm3", 3, 0.70)])
def test_busload_on_shipped_profiles(name, joints, sensor_load_max):
    result = runner.invoke(app, ["busload", name])
    assert result.exit_code == 0, result.output
    assert f"{joints} joints" in result.stdout
    total, rates = result.stdout.strip().splitlines()[-2:]
    load = float(total.split("worst-case load ")[1].split("%")[0]) / 100
    assert 0.3 < load <= sensor_load_max
    assert "FEEDBACK_1" in result.stdout and "FT_FEEDBACK" in result.stdout
    # the highest rate under 70 %: the load grows with the rate, and at 1 kHz it is under 70 %
    warn_hz = float(rates.split("70 %: ")[1].split(" Hz")[0])
    assert 1000 <= warn_hz and abs(load * warn_hz / 1000 - 0.70) < 0.01


def test_profile_check_prints_the_resolved_profile():
    result = runner.invoke(app, ["profile", "check", "mrm2"])
    assert result.exit_code == 0
    assert '"gear_ratio": 100.0' in result.stdout and "valid, 2 joints" in result.stdout


@pytest.mark.parametrize(
    "args, code, text",
    [
        (["run", "no-such-profile", "--lockstep"], 2, "not a file and not a shipped profile"),
        (["run", "mrm2", "--lockstep", "--controller", "mpc"], 2, "--controller 'mpc'"),
        (["run", "mrm2", "--lockstep", "--fault", "meteor"], 2, "unknown kind 'meteor'"),
        (["run", "mrm2", "--lockstep", "--duration", "-1"], 2, "--duration"),
        (["run", "mrm2", "--lockstep", "--rate", "5"], 2, "control.rate_hz"),
        (["emulate", "mrm2", "--bus", "udp_multicast", "--rate", "nan"], 2, "control.rate_hz"),
        (["inspect", "missing.mcap"], 5, "no such log file"),
        (["profile", "check", "nope.toml"], 2, "no such file"),
    ],
)
def test_bad_input_is_one_line_and_a_code(tmp_path, args, code, text):
    result = runner.invoke(app, args)
    assert result.exit_code == code, result.output
    assert text in result.output
    # an error the CLI reports, not an exception escaping it (the runner catches those: no traceback in the output)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)


def test_inspect_rejects_non_mcap_and_empty_files(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all" * 10)
    for path in (empty, junk):
        result = runner.invoke(app, ["inspect", str(path)])
        assert result.exit_code == 5, result.output
        assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)


@pytest.mark.parametrize(
    "args, code",
    [(["inspect", "/nonexistent.mcap"], 5), (["run", "mrm2", "--bogus-option"], 2), (["run", "no-such-profile"], 2),
     (["profile", "check", "mrm2"], 0)],
)
@pytest.mark.slow
def test_console_script_exit_codes(args, code, tmp_path):
    """Through the installed console script, not typer's runner: the shell sees the codes."""
    import shutil
    import subprocess

    exe = shutil.which("mrm-hil")
    assert exe, "the console script mrm-hil is not installed"
    done = subprocess.run([exe, *args], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == code, done.stderr
    assert "Traceback" not in done.stderr
    if code:
        assert done.stderr.startswith("mrm-hil: error: ") and len(done.stderr.strip().splitlines()) == 1
