"""`mrm-hil replay`: the logged feedback back through the runtime, every cycle compared."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mrm_hil.cli import app
from mrm_hil.config import load_profile
from mrm_hil.log import InlineLogWriter, open_log
from mrm_hil.tools.replay import EXCLUDED_FIELDS, parse_overrides, replay_log
from mrm_hil.host.session import Session, SessionOptions
from _session_logs import make_lockstep_log

runner = CliRunner()
GAIN = "controllers.pd.stiffness_nm_per_rad"


@pytest.fixture(scope="module")
def lockstep_log(tmp_path_factory):
    # the human pushes from 0.1 s on, so that the arm (and a changed gain's command) moves early
    return make_lockstep_log(tmp_path_factory, "test-replay-1", 0.5, seed=5, human={"ramp_in_s": 0.1})


def test_lockstep_log_replays_bit_for_bit(lockstep_log):
    report = replay_log(lockstep_log)
    log = open_log(lockstep_log)
    n = log.topic_counts["/cycle"]
    assert report.identical, report.one_line()
    assert report.exit_code == 0
    assert report.cycles_logged == report.cycles_replayed == report.cycles_compared == n
    assert report.max_deviation == 0.0
    compared = {f.name for f in report.fields}
    assert compared == set(log.record_type("/cycle").field_names) - set(EXCLUDED_FIELDS)
    assert {"tau_cmd_nm", "q_hat_rad", "tau_f_hat_nm", "state"} <= compared
    assert all(f.differing_cycles == 0 and f.first_period_index is None for f in report.fields)
    tx = [r for r in log.messages("/can") if r["direction"] == "tx"]
    assert report.tx_frames_compared == len(tx) > n  # every command frame, plus control and heartbeats
    assert report.first_difference is None and report.tx_first_difference is None


def test_changed_gain_reports_the_first_differing_cycle(lockstep_log):
    report = replay_log(lockstep_log, [f"{GAIN}=300"])
    assert not report.identical and report.exit_code == 1
    d = report.first_difference
    assert d is not None and d["field"] == "tau_cmd_nm"
    cyc = open_log(lockstep_log).columns("/cycle")
    k = d["cycle"]
    running_from = int(np.nonzero(cyc["state"] == "running")[0][0])
    assert k > running_from  # the PD gain acts only once the controller runs
    assert d["period_index"] == cyc["period_index"][k]
    assert d["logged"] == cyc["tau_cmd_nm"][k, d["element"]] != d["replayed"]
    tau = next(f for f in report.fields if f.name == "tau_cmd_nm")
    assert tau.first_period_index == d["period_index"] and tau.max_deviation > 0
    assert "first at cycle" in report.one_line() and "tau_cmd_nm" in report.one_line()
    # open loop: the logged measurements are fed back whatever the controller commands
    q = next(f for f in report.fields if f.name == "q_rad")
    assert q.differing_cycles == 0


def test_override_equal_to_the_default_gain_replays_identically(lockstep_log):
    report = replay_log(lockstep_log, [f"{GAIN}=200.0"])
    assert report.identical, report.one_line()


def _copy_log(src, dst, edit_cycle=None, edit_can=None):
    """Rewrite a log record by record, changing one /cycle or /can record on the way."""
    log = open_log(src)
    types = {t: log.record_type(t) for t in log.topics}
    with InlineLogWriter(dst, types, metadata=log.session, attachments=log.attachments) as out:
        for topic in log.topics:
            names = types[topic].field_names
            for i, rec in enumerate(log.messages(topic)):
                if topic == "/cycle" and edit_cycle:
                    rec = edit_cycle(i, rec)
                if topic == "/can" and edit_can:
                    rec = edit_can(i, rec)
                out.write(topic, rec["log_time_ns"], tuple(rec[n] for n in names))
    return dst


def test_a_changed_logged_value_is_found_at_its_cycle(lockstep_log, tmp_path):
    def edit(i, rec):
        if i == 300:
            rec["tau_cmd_nm"] = [rec["tau_cmd_nm"][0], rec["tau_cmd_nm"][1] + 1e-9]
        return rec

    report = replay_log(_copy_log(lockstep_log, tmp_path / "edited.mcap", edit_cycle=edit))
    d = report.first_difference
    assert (d["cycle"], d["field"], d["element"]) == (300, "tau_cmd_nm", 1)
    tau = next(f for f in report.fields if f.name == "tau_cmd_nm")
    assert tau.differing_cycles == 1 and tau.max_deviation == pytest.approx(1e-9, rel=1e-3)
    assert sum(f.differing_cycles for f in report.fields) == 1


def test_replay_uses_the_logged_feedback_frames(lockstep_log, tmp_path):
    records = [r for r in open_log(lockstep_log).messages("/can")]
    target = next(i for i, r in enumerate(records) if r["direction"] == "rx" and r["arbitration_id"] == 0x101 and r["timestamp_ns"] >= 300_000_000)

    def edit(i, rec):
        if i == target:
            data = bytearray(rec["data"])
            data[1] ^= 0x01  # a motor-count bit: the CRC no longer matches, the frame is rejected
            rec["data"] = bytes(data)
        return rec

    report = replay_log(_copy_log(lockstep_log, tmp_path / "frame.mcap", edit_can=edit))
    d = report.first_difference
    # the answer sampled at t_k is read at the start of the next period (read -> compute -> write)
    assert d is not None and d["t_s"] == pytest.approx(records[target]["timestamp_ns"] * 1e-9 + 1e-3)
    # the first field in record order that the lost sample changes: the held link angle (if the
    # link moved a count since the sample before), its velocity, or the flag
    assert d["field"] in ("q_rad", "qd_rad_s", "feedback_ok") and d["element"] == 0


def test_parse_overrides():
    assert parse_overrides([f"{GAIN}=300", "safety.force_safe_n=5.5", "bus.channel=abc"]) == {
        "controllers": {"pd": {"stiffness_nm_per_rad": 300}},
        "safety": {"force_safe_n": 5.5},
        "bus": {"channel": "abc"},
    }


def test_cli_replay_exit_codes_and_json(lockstep_log):
    result = runner.invoke(app, ["replay", str(lockstep_log)])
    assert result.exit_code == 0, result.output
    assert "replay identical to the log" in result.stdout and "max deviation 0" in result.stdout
    result = runner.invoke(app, ["replay", str(lockstep_log), "--set", f"{GAIN}=300"])
    assert result.exit_code == 1, result.output
    assert "replay differs from the log: first at cycle" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    result = runner.invoke(app, ["replay", str(lockstep_log), "--set", f"{GAIN}=300", "--json"])
    assert result.exit_code == 1
    report = json.loads(result.stdout)
    assert report["identical"] is False and report["first_difference"]["field"] == "tau_cmd_nm"
    assert {f["field"]: f["max_deviation"] for f in report["fields"]}["q_rad"] == 0


@pytest.mark.parametrize(
    "args, code, text",
    [
        (["--set", "nonsense"], 2, "expected KEY.PATH=VALUE"),
        (["--set", "controllers.pd.stifness_nm_per_rad=300"], 2, "unknown gain"),
        (["--set", "no_such_section.key=1"], 2, "unknown key"),
    ],
)
def test_bad_overrides_are_one_line_errors(lockstep_log, args, code, text):
    result = runner.invoke(app, ["replay", str(lockstep_log), *args])
    assert result.exit_code == code, result.output
    assert text in result.output
    # an error the CLI reports, not an exception escaping it (the runner catches those: no traceback in the output)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert len(result.output.strip().splitlines()) == 1


def test_unreadable_logs_exit_5(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    for path in (tmp_path / "missing.mcap", junk):
        result = runner.invoke(app, ["replay", str(path)])
        assert result.exit_code == 5, result.output
        assert len(result.output.strip().splitlines()) == 1
        assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)


def test_a_log_without_cycles_cannot_be_replayed(tmp_path):
    import can

    path = tmp_path / "trace.mcap"
    with can.Logger(str(path)) as w:  # a python-can trace: /can only
        w(can.Message(arbitration_id=0x101, data=b"\x00" * 8, is_extended_id=False))
    result = runner.invoke(app, ["replay", str(path)])
    assert result.exit_code == 5 and "no /cycle records" in result.output


def test_a_proposed_controller_log_replays_bit_for_bit(tmp_path):
    """The full estimator chain with its calibration table from the log's attachment, and the
    controller built as in the logged (emulated) session: no tare where the session had none."""
    import _method_support as ms

    profile = load_profile("mrm2").with_overrides(bus={"channel": "test-replay-proposed"}, human={"ramp_in_s": 0.2})
    path = tmp_path / "proposed.mcap"
    result = Session(profile, SessionOptions(controller="proposed", duration_s=0.6, lockstep=True, log_path=path,
                                             seed=2, calibration=ms.gravity_table(profile))).run()
    assert result.exit_code == 0, result.reason
    assert "calibration.npz" in open_log(path).attachments
    report = replay_log(path)
    assert report.identical, report.one_line()
    assert report.max_deviation == 0.0 and report.cycles_compared == result.cycles
