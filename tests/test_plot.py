"""`mrm-hil plot`: the standard figures of a short session, drawn headless, and any field over time."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

from mrm_hil.cli import app
from mrm_hil.config import load_profile
from mrm_hil.tools.plot import FIGURES, plot_fields, plot_session
from mrm_hil.host.session import Session, SessionOptions
from _session_logs import make_lockstep_log

runner = CliRunner()


@pytest.fixture(scope="module")
def session_log(tmp_path_factory):
    return make_lockstep_log(tmp_path_factory, "test-plot-1", 0.5, seed=2, human={"ramp_in_s": 0.1})


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


_HEADLESS = textwrap.dedent(
    """
    import json, sys
    from mrm_hil.tools.plot import plot_session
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
    r = plot_fields(session_log, ["q_rad", "/truth.f_h_n[1]", "overruns"], tmp_path)
    assert len(r.files) == 1 and r.files[0].name.startswith("fields-cycle_q_rad0-cycle_q_rad1-truth_f_h_n1")
    w, h = _png_size(r.files[0])
    assert h > 4 * 150  # four panels: q_rad[0], q_rad[1], f_h_n[1], overruns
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
        (["--field", "/can.data"], 2, "--field /can.data: a bytes field cannot be plotted"),
        (["--topic", "/can", "--field", "direction"], 2, "--field /can.direction: a text field cannot be plotted"),
        (["--topic", "/can", "--field", "channel"], 2, "--field /can.channel: a text field cannot be plotted"),
        (["--field", "state"], 2, "--field /cycle.state: a text field cannot be plotted"),
        (["--topic", "/events"], 2, "--topic /events: no numeric field to plot"),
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


def test_topic_plots_its_numeric_fields_and_notes_the_others(session_log, tmp_path):
    r = plot_fields(session_log, topic="/can", out_dir=tmp_path)
    assert {p.name for p in r.files} == {"can_arbitration_id.png", "can_is_extended.png", "can_dlc.png",
                                          "can_is_error_frame.png"}
    assert r.notes == ["/can: not plotted (text or bytes, not numbers): data, direction, channel"]


def _keep_figures(monkeypatch, module):
    """The Figure objects a module saves (each still written), in the order saved."""
    kept = []
    real = module._save

    def save(fig, *args):
        kept.append(fig)
        return real(fig, *args)

    monkeypatch.setattr(module, "_save", save)
    return kept


def _assert_equal_aspect_window_around(ax, paths_of=None):
    """ax draws at equal scale, in a window tight around the paths of the axes paths_of (default
    [ax]: its own)."""
    assert ax.get_aspect() == 1.0 and ax.get_adjustable() == "box"
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    lines = [ln for a in (paths_of or [ax]) for ln in a.get_lines() if len(ln.get_xdata()) > 1]
    xs = np.concatenate([ln.get_xdata() for ln in lines])
    ys = np.concatenate([ln.get_ydata() for ln in lines])
    assert x0 <= xs.min() and xs.max() <= x1 and y0 <= ys.min() and ys.max() <= y1  # the whole path
    dw, dh = xs.max() - xs.min(), ys.max() - ys.min()
    w, h = x1 - x0, y1 - y0
    # tight around it: each side its path's span plus a margin, or widened to 1:2.5 (or 20 mm)
    for span, data, other in ((w, dw, h), (h, dh, w)):
        assert span <= max(data + 0.2 * max(dw, dh), other / 2.5, 20.0) + 1e-6, (span, data, other)
    # the axes box has the window's shape: equal scale in x and y
    bbox = ax.get_window_extent()
    assert bbox.height / bbox.width == pytest.approx(h / w, rel=0.02)


def test_hand_path_is_drawn_at_equal_scale_in_a_window_around_the_path(session_log, tmp_path, monkeypatch):
    from mrm_hil.tools import plot

    kept = _keep_figures(monkeypatch, plot)
    r = plot_session(session_log, tmp_path, figures=("hand_path",))
    assert [p.name for p in r.files] == ["hand_path.png"] and len(kept) == 1
    (ax,) = kept[0].axes
    kept[0].canvas.draw()
    _assert_equal_aspect_window_around(ax)
    # the legend is outside the axes: it hides no part of the path
    (legend,) = kept[0].legends
    assert not legend.get_window_extent().overlaps(ax.get_window_extent())


def test_path_window():
    from mrm_hil.tools.plot import path_window

    # a nearly straight path 4 mm wide and 100 mm tall: padded, then widened to 1:2.5 about its centre
    x0, x1, y0, y1 = path_window([(np.array([298.0, 302.0]), np.array([-350.0, -250.0]))])
    assert (y1 - y0) == pytest.approx(100 * 1.16) and (x1 - x0) == pytest.approx(100 * 1.16 / 2.5)
    assert (x0 + x1) / 2 == pytest.approx(300.0) and (y0 + y1) / 2 == pytest.approx(-300.0)
    # a path that hardly moves still gets a readable window; NaN is ignored
    x0, x1, y0, y1 = path_window([(np.array([1.0, 1.0, np.nan]), np.array([2.0, 2.0, 5.0]))])
    assert (x1 - x0, y1 - y0) == (20.0, 20.0)


@pytest.fixture(scope="module")
def controller_logs(tmp_path_factory):
    """Short lock-step sessions of two controllers with the same seed (what `mrm-hil experiment`
    compares), on the rigid-body gravity table (the figures, not the table, are tested here)."""
    from _method_support import gravity_table

    profile = load_profile("mrm2").with_overrides(bus={"channel": "test-plot-exp"}, human={"ramp_in_s": 0.1})
    db = gravity_table(profile)
    folder = tmp_path_factory.mktemp("plot-exp")
    logs = {}
    for name in ("proposed", "drc"):
        logs[name] = folder / f"{name}.mcap"
        opts = SessionOptions(controller=name, duration_s=0.8, lockstep=True, seed=1, log_path=logs[name], calibration=db)
        result = Session(profile, opts).run()
        assert result.exit_code == 0, result.reason
    return profile, logs


@pytest.mark.slow
def test_experiment_figures_keep_fast_traces_apart_and_paths_at_equal_scale(controller_logs, tmp_path, monkeypatch):
    from mrm_hil.tools import experiment

    profile, logs = controller_logs
    kept = _keep_figures(monkeypatch, experiment)
    files = experiment.write_figures(profile, logs, tmp_path, seed=1)
    assert [p.name for p in files] == ["torque_estimate.png", "torque_reversal.png", "intention.png", "tracking.png",
                                       "control_torque.png", "force.png"]
    figs = dict(zip((p.stem for p in files), kept))
    n_samples = len(experiment._load_run("proposed", logs["proposed"], profile.human.ramp_in_s).t)
    error_axes = [ax for ax in figs["torque_estimate"].axes if "error" in ax.get_ylabel()]
    assert len(error_axes) == profile.n_joints
    for ax in error_axes:
        lines = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]  # not the zero line
        raw = [ln for ln in lines if len(ln.get_xdata()) == n_samples]
        smooth = [ln for ln in lines if ln not in raw]
        assert len(raw) == len(smooth) == len(logs)  # one of each per controller's run
        assert all(ln.get_alpha() <= 0.3 and ln.get_linewidth() < 1.0 for ln in raw)  # faint
        assert all((ln.get_alpha() or 1.0) == 1.0 and ln.get_linewidth() >= 1.0 for ln in smooth)
        assert all(len(ln.get_xdata()) <= n_samples / 3 for ln in smooth)  # decimated
        assert min(ln.get_zorder() for ln in smooth) > max(ln.get_zorder() for ln in raw)  # on top
        assert {ln.get_color() for ln in raw} == {ln.get_color() for ln in smooth}
        # the legend names the controllers by their smoothed lines, above the panel
        legend = ax.get_legend()
        assert [t.get_text().split(":")[0] for t in legend.get_texts()] == list(logs)
        assert all(h.get_linewidth() >= 1.0 and (h.get_alpha() or 1.0) == 1.0 for h in legend.legend_handles)
    fig = figs["intention"]
    fig.canvas.draw()
    path_axes = [ax for ax in fig.axes if ax.get_xlabel() == "x, mm"]
    assert len(path_axes) == len(logs)
    for ax in path_axes:
        _assert_equal_aspect_window_around(ax, path_axes)
    assert len({ax.get_xlim() for ax in path_axes}) == 1  # one window: the runs compare at a glance
    # no legend covers a panel's data: every legend lies outside its axes
    for f in figs.values():
        for ax in f.axes:
            legend = ax.get_legend()
            if legend is not None:
                f.canvas.draw()
                inside = legend.get_window_extent().intersection(legend.get_window_extent(), ax.get_window_extent())
                assert inside is None or inside.width * inside.height < 1.0, ax.get_title()
