"""`mrm-hil plot`: the standard figures of a short session, drawn headless, and any field over time."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import textwrap

import pytest
from typer.testing import CliRunner

from mrm_hil.cli import app
from mrm_hil.config import load_profile
from mrm_hil.plot import FIGURES, plot_fields, plot_session
from mrm_hil.runtime import Session, SessionOptions

runner = CliRunner()


@pytest.fixture(scope="module")
def session_log(tmp_path_factory):
    profile = load_profile("mrm2").with_overrides(bus={"channel": "test-plot-1"}, human={"ramp_in_s": 0.1})
    path = tmp_path_factory.mktemp("plot") / "s.mcap"
    result = Session(profile, SessionOptions(controller="pd", duration_s=0.5, lockstep=True, log_path=path, seed=2)).run()
    assert result.exit_code == 0, result.reason
    return path


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


_HEADLESS = textwrap.dedent(
    """
    import json, sys
    from mrm_hil.plot import plot_session
    r = plot_session(sys.argv[1], sys.argv[2])
    print(json.dumps({"files": [str(f) for f in r.files], "notes": r.notes,
                      "pyplot": "matplotlib.pyplot" in sys.modules}))
    """
)


@pytest.mark.slow
def test_standard_figures_are_written_without_a_display(session_log, tmp_path):
    # no display, and a GUI backend asked for that is not even installed: Agg canvases need neither
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["MPLBACKEND"] = "qtagg"
    out = subprocess.run([sys.executable, "-c", _HEADLESS, str(session_log), str(tmp_path / "figs")],
                         capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["pyplot"] is False
    names = sorted(os.path.basename(f) for f in r["files"])
    assert names == sorted(f"{n}.png" for n in FIGURES)
    for f in r["files"]:
        w, h = _png_size(tmp_path / "figs" / os.path.basename(f))
        assert w >= 600 and h >= 400, (f, w, h)
    # the PD controller logs no torque, force or intention estimate: skipped with a note
    notes = " ".join(r["notes"])
    assert "tau_f_hat_nm is all NaN" in notes and "f_ext_hat_n is all NaN" in notes and "z_hd_hat_m is all NaN" in notes


def test_a_figure_with_nothing_to_draw_is_not_written(session_log, tmp_path):
    # without /truth and without estimates (pd), torque and force have nothing to draw
    from mrm_hil.log import InlineLogWriter, open_log

    log = open_log(session_log)
    topics = [t for t in log.topics if t != "/truth"]
    copy = tmp_path / "no-truth.mcap"
    with InlineLogWriter(copy, {t: log.record_type(t) for t in topics}, metadata=log.session) as w:
        for t in topics:
            names = log.record_type(t).field_names
            for rec in log.messages(t):
                w.write(t, rec["log_time_ns"], tuple(rec[n] for n in names))
    r = plot_session(copy, tmp_path / "figs")
    written = {p.stem for p in r.files}
    assert "torque" not in written and "force" not in written
    assert {"position", "tracking_error", "control_torque", "timing", "hand_path"} <= written
    assert any(n.startswith("torque.png skipped") for n in r.notes)


@pytest.mark.slow
def test_fields_over_time_one_file_or_one_per_field(session_log, tmp_path):
    r = plot_fields(session_log, ["q_rad", "/truth.f_h_n[1]", "state"], tmp_path)
    assert len(r.files) == 1 and r.files[0].name.startswith("fields-cycle_q_rad0-cycle_q_rad1-truth_f_h_n1")
    w, h = _png_size(r.files[0])
    assert h > 4 * 150  # four panels: q_rad[0], q_rad[1], f_h_n[1], state
    r = plot_fields(session_log, ["tau_f_hat_nm[0]"], tmp_path)
    assert r.notes == ["/cycle.tau_f_hat_nm[0] is all NaN: nothing to draw"]
    r = plot_fields(session_log, topic="/truth", out_dir=tmp_path / "truth")
    assert {p.name for p in r.files} >= {"truth_q_rad.png", "truth_f_h_n.png", "truth_z_hd_m.png"}


def test_cli_plot(session_log, tmp_path):
    result = runner.invoke(app, ["plot", str(session_log), "--out", str(tmp_path), "--figure", "force", "--figure", "timing"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["force.png", "timing.png"]
    assert "note: force.png: f_ext_hat_n is all NaN" in result.stdout
    result = runner.invoke(app, ["plot", str(session_log), "--out", str(tmp_path), "--field", "tau_cmd_nm[1]"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "fields-cycle_tau_cmd_nm1.png").is_file()


@pytest.mark.parametrize(
    "args, code, text",
    [
        (["--field", "no_such_field"], 2, "/cycle has no such field"),
        (["--field", "q_rad[7]"], 2, "index out of range"),
        (["--field", "/nope.q_rad"], 2, "no topic /nope"),
        (["--topic", "/nope"], 2, "--topic /nope: not in"),
        (["--field", "/can.data"], 2, "bytes field cannot be plotted"),
        (["--field", "q rad"], 2, "expected [/topic.]field[[index]]"),
        (["--figure", "pie"], 2, "figure 'pie'"),
    ],
)
def test_bad_arguments_are_one_line_errors(session_log, tmp_path, args, code, text):
    result = runner.invoke(app, ["plot", str(session_log), "--out", str(tmp_path), *args])
    assert result.exit_code == code, result.output
    assert text in result.output
    # an error the CLI reports, not an exception escaping it (the runner catches those: no traceback in the output)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert len(result.output.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_unreadable_logs_exit_5(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"GIF89a" + b"\x00" * 64)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for path in (tmp_path / "missing.mcap", junk, empty):
        result = runner.invoke(app, ["plot", str(path)])
        assert result.exit_code == 5, result.output
        assert result.output.startswith("mrm-hil: error: ")
        assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
