"""The comparison experiment (METHOD.md 7): one emulated handshake, three controllers.

``run_experiment(profile, out)``:

1. the profile's torque table: loaded from its default path, or calibrated now (and saved there)
   when there is none (or when ``recalibrate``);
2. one lock-step session per controller (proposed, drc, dismc) with the same seed, hence the same
   human, intention trajectory and sensor noise, the same duration and the same table; logs in
   ``out/logs/<controller>.mcap``;
3. the metrics of METHOD.md 7 from each log (:func:`mrm_hil.tools.metrics.inspect_log`: the same numbers
   ``mrm-hil inspect --json`` prints; truth only from /truth), written as one table, one row per
   controller: ``out/comparison.md`` and ``out/comparison.csv`` (``out/comparison.json`` holds the
   full metric dicts);
4. the figures, PNG (matplotlib Agg, no display): ``out/figures/``

   torque_estimate.png       tau_f vs tau_f_hat per joint, and the error of each controller's run
   torque_reversal.png       a zoom around motor reversals: the estimate follows the torque jumps
   intention.png             z_Hd vs z_Hd_hat (x and y) and the hand's path in the plane, per controller
   tracking.png              q vs q_hat and e_q per joint, per controller
   control_torque.png        motor torque per joint, per controller, with a 0.3 s zoom (chattering)
   force.png                 |f_h| (truth) and the estimate each controller acted on, with the safe band
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from mrm_hil.config import Profile
from mrm_hil.errors import LogError
from mrm_hil.tools.metrics import sample_times_ns

__all__ = ["ExperimentResult", "run_experiment", "comparison_rows", "write_figures", "label_of", "color_of"]

#: Colours of the runs, in the registry's order of the controllers (a plugin's: the next free one).
PALETTE = ("#d62728", "#1f77b4", "#2ca02c", "#7f7f7f", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")


def label_of(name: str) -> str:
    """The controller's label in tables and figures (the registry's)."""
    from mrm_hil.control.registry import spec

    return spec(name).title


def color_of(name: str) -> str:
    from mrm_hil.control.registry import names

    known = names()
    return PALETTE[(known.index(name) if name in known else len(known)) % len(PALETTE)]


def _default_controllers() -> tuple[str, ...]:
    from mrm_hil.control.registry import interaction_names

    return interaction_names()
TRUTH_COLOR = "#222222"
DPI = 90


@dataclass
class ExperimentResult:
    profile: str
    seed: int
    duration_s: float
    controllers: tuple[str, ...]
    metrics: dict[str, dict]
    rows: list[dict]
    out_dir: Path
    files: list[Path] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    calibration: dict = field(default_factory=dict)

    def markdown_table(self) -> str:
        return markdown_table(self.rows, self.force_safe_n)

    @property
    def force_safe_n(self) -> float:
        for m in self.metrics.values():
            if "force_safe_n" in m:
                return float(m["force_safe_n"])
        return 7.5


# ------------------------------------------------------------------------------ table


def _fmt_joints(values, scale: float = 1.0, digits: int = 2) -> str:
    if values is None:
        return "-"
    return " / ".join("-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v * scale:.{digits}f}"
                      for v in values)


def comparison_rows(metrics: dict[str, dict]) -> list[dict]:
    """One flat row per controller (CSV columns; joint values as _j1, _j2, ...)."""
    rows = []
    for name, m in metrics.items():
        row: dict = {"controller": name}
        per_joint = {
            "tracking_rms_mrad": ("tracking_rms_rad", 1e3),
            "tracking_max_mrad": ("tracking_max_rad", 1e3),
            "torque_est_rms_nm": ("torque_est_rms_nm", 1.0),
            "torque_est_max_nm": ("torque_est_max_nm", 1.0),
            "torque_est_rms_rel_peak_pct": ("torque_est_rms_rel_peak", 100.0),
            "control_torque_rms_mnm": ("control_torque_rms_nm", 1e3),
            "control_torque_peak_mnm": ("control_torque_peak_nm", 1e3),
            "chattering_index_mnm": ("chattering_index_nm", 1e3),
        }
        for col, (key, scale) in per_joint.items():
            vals = m.get(key) or []
            for i, v in enumerate(vals):
                row[f"{col}_j{i + 1}"] = None if v is None else v * scale
        for col, key, scale in (
            ("intention_rms_mm", "intention_rms_mm", 1.0),
            ("intention_max_mm", "intention_max_mm", 1.0),
            ("force_rms_n", "force_rms_n", 1.0),
            ("force_peak_n", "force_peak_n", 1.0),
            ("force_above_safe_pct", "force_above_safe_share", 100.0),
            ("estimated_force_rms_n", "estimated_force_rms_n", 1.0),
        ):
            v = m.get(key)
            row[col] = None if v is None else v * scale
        row["window_s"] = m.get("window_s")
        rows.append(row)
    return rows


def _joint_values(row: dict, col: str) -> list:
    out = []
    i = 1
    while f"{col}_j{i}" in row:
        out.append(row[f"{col}_j{i}"])
        i += 1
    return out


def _num(v, digits=2) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def markdown_table(rows: list[dict], force_safe_n: float = 7.5) -> str:
    head = (
        "| controller | tracking RMS / max, mrad (per joint) | intention RMS / max, mm | torque est. RMS, N·m (per joint) "
        "| torque est. max, N·m | torque est. RMS / peak, % | force RMS / peak, N | time above "
        f"F_safe = {force_safe_n:g} N, % | control torque RMS / peak, mN·m (motor) | chattering, mN·m/cycle |"
    )
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        tr = _fmt_joints(_joint_values(r, "tracking_rms_mrad"), digits=2)
        tm = _fmt_joints(_joint_values(r, "tracking_max_mrad"), digits=2)
        lines.append(
            f"| {label_of(r['controller'])} | {tr} ; max {tm} | "
            f"{_num(r.get('intention_rms_mm'), 1)} / {_num(r.get('intention_max_mm'), 1)} | "
            f"{_fmt_joints(_joint_values(r, 'torque_est_rms_nm'), digits=3)} | "
            f"{_fmt_joints(_joint_values(r, 'torque_est_max_nm'), digits=2)} | "
            f"{_fmt_joints(_joint_values(r, 'torque_est_rms_rel_peak_pct'), digits=1)} | "
            f"{_num(r.get('force_rms_n'))} / {_num(r.get('force_peak_n'))} | {_num(r.get('force_above_safe_pct'), 2)} | "
            f"{_fmt_joints(_joint_values(r, 'control_torque_rms_mnm'), digits=1)} ; peak "
            f"{_fmt_joints(_joint_values(r, 'control_torque_peak_mnm'), digits=0)} | "
            f"{_fmt_joints(_joint_values(r, 'chattering_index_mnm'), digits=2)} |"
        )
    return "\n".join(lines)


def _write_csv(rows: list[dict], path: Path) -> None:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})


# ------------------------------------------------------------------------------ run


def run_experiment(
    profile: Profile,
    out_dir: Path,
    *,
    seed: int = 0,
    duration_s: float | None = None,
    controllers: Sequence[str] | None = None,
    recalibrate: bool = False,
    calibration=None,
    progress: Callable[[str], None] | None = None,
    figures: bool = True,
    bus: str | None = None,
    on_step: Callable[[float, float, str], None] | None = None,
) -> ExperimentResult:
    """The experiment (module doc). ``progress`` gets its lines; ``on_step(done_s, total_s, what)``
    how far it is in session time, calibration included (the CLI's progress bar)."""
    from mrm_hil import calibration as cal
    from mrm_hil.tools.metrics import inspect_log
    from mrm_hil.outputs import output_folder
    from mrm_hil.host.session import Session, SessionOptions

    say = progress or (lambda m: None)
    controllers = tuple(controllers) if controllers is not None else _default_controllers()
    out_dir = Path(out_dir)
    output_folder(out_dir / "logs", f"the experiment's results to {out_dir}")
    # logs are never overwritten: a second experiment into the same folder is refused before
    # anything runs, not after the first controller's session
    existing = [out_dir / "logs" / f"{name}.mcap" for name in controllers if (out_dir / "logs" / f"{name}.mcap").exists()]
    if existing:
        from mrm_hil.errors import LogError

        raise LogError(f"cannot write the experiment's logs: {existing[0]} exists (a log is never overwritten: "
                       f"give another --out, or move {out_dir} away first)")
    duration = float(duration_s if duration_s is not None else profile.control.duration_s)
    step = on_step or (lambda done_s, total_s, what: None)
    calibrating = calibration is None and (recalibrate or cal.find_table(profile) is None)
    calibration_s = cal.planned_duration_s(profile) if calibrating else 0.0
    total_s = calibration_s + len(controllers) * duration
    # 1. the table
    if calibration is not None:
        from mrm_hil.control.paper import resolve_calibration

        db = resolve_calibration(profile, calibration)
        say("calibration: the given table")
    else:
        path = cal.calibration_path(profile)
        found = cal.find_table(profile)
        if found is not None and not recalibrate:
            db = cal.load_calibration(profile, found)
            say(f"calibration: {found} (plant hash {profile.plant_hash})")
        else:
            result = cal.run_calibration(profile, progress=say, bus=bus,
                                         on_step=lambda t, _, what: step(t, total_s, f"calibration: {what}"))
            for line in result.report_lines():
                say(line)
            cal.save_calibration(result.database, path)
            db = result.database
            say(f"calibration written to {path}")
    # 2. one session per controller, same seed
    metrics: dict[str, dict] = {}
    failed: list[str] = []
    logs: dict[str, Path] = {}
    for i, name in enumerate(controllers):
        log_path = out_dir / "logs" / f"{name}.mcap"
        t0 = time.perf_counter()
        opts = SessionOptions(controller=name, duration_s=duration, lockstep=True, seed=seed, log_path=log_path,
                              calibration=db, bus=bus)
        start_s, what = calibration_s + i * duration, f"{name} ({i + 1} of {len(controllers)})"
        step(start_s, total_s, what)

        def sink(status: dict, start_s=start_s, what=what) -> None:
            step(start_s + status["cycles"] / profile.control.rate_hz, total_s, what)

        res = Session(profile, opts, status_sink=sink).run()
        wall = time.perf_counter() - t0
        say(f"{name}: {res.state.value} ({res.reason}), {res.cycles} cycles, {duration:.1f} s in {wall:.1f} s")
        if res.exit_code != 0:
            failed.append(f"{name}: exit {res.exit_code}: {res.reason}")
        report = inspect_log(log_path)
        m = dict(report.get("metrics", {}))
        m["exit_code"] = res.exit_code
        m["reason"] = res.reason
        metrics[name] = m
        logs[name] = log_path
    rows = comparison_rows({k: v for k, v in metrics.items()})
    result = ExperimentResult(profile.name, seed, duration, tuple(controllers), metrics, rows, out_dir, failed=failed,
                              calibration=db.info if db is not None else {})
    # 3. the table files
    md = out_dir / "comparison.md"
    md.write_text(
        f"Comparison on profile {profile.name} (plant hash {profile.plant_hash}), seed {seed}, {duration:g} s per controller, "
        f"lock-step; metrics after the {profile.human.ramp_in_s:g} s ramp-in (METHOD.md 7). Truth from /truth.\n\n"
        + result.markdown_table() + "\n"
    )
    csv_path = out_dir / "comparison.csv"
    _write_csv(rows, csv_path)
    js = out_dir / "comparison.json"
    js.write_text(json.dumps({"profile": profile.name, "plant_hash": profile.plant_hash, "seed": seed,
                              "duration_s": duration, "metrics": metrics}, indent=1, default=_json_default,
                             allow_nan=False))
    result.files += [md, csv_path, js]
    st = out_dir / "stability.md"
    st.write_text(stability_markdown(profile, db, _analysed(controllers) or _default_controllers()[:1]) + "\n")
    result.files.append(st)
    # 4. figures
    if figures:
        step(total_s, total_s, "figures")
        result.files += write_figures(profile, logs, out_dir / "figures", seed=seed)
    return result


def _json_default(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)


# ------------------------------------------------------------------------------ figures


@dataclass
class _Run:
    name: str
    t: np.ndarray  # s since the running phase started
    cyc: dict
    truth: dict
    window: np.ndarray  # running and after the ramp-in

    def c(self, key):
        return np.asarray(self.cyc[key], dtype=float)[self.sel]

    def tr(self, key):
        return np.asarray(self.truth[key], dtype=float)[self.tj]


def _load_run(name: str, path: Path, ramp_s: float) -> _Run:
    from mrm_hil.log import topics
    from mrm_hil.log.reader import open_log

    log = open_log(path)
    cyc = log.columns(topics.TOPIC_CYCLE)
    truth = log.columns(topics.TOPIC_TRUTH)
    if not truth or not len(truth.get("t_ns", [])):
        raise LogError(f"{path}: no /truth records: the experiment's figures need the emulator's truth")
    t_ns = np.asarray(cyc["t_ns"], dtype=np.int64)
    running = np.asarray(cyc["state"]) == "running"
    if not running.any():
        raise LogError(f"{path}: the session never ran")
    sel = np.nonzero(running)[0][1:]  # the first running cycle logs the reset (no output)
    tt = np.asarray(truth["t_ns"], dtype=np.int64)
    tj = np.clip(np.searchsorted(tt, sample_times_ns(cyc)[sel], side="right") - 1, 0, len(tt) - 1)
    t = (t_ns[sel] - t_ns[sel][0]) * 1e-9
    run = _Run(name, t, cyc, truth, t >= ramp_s)
    run.sel = sel
    run.tj = tj
    return run


def _figure(rows: int, cols: int, width: float = 12.0, height: float = 2.4, sharex=True, sharey=False,
            height_ratios: Sequence[float] | None = None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    total = sum(height_ratios) if height_ratios else rows
    fig = Figure(figsize=(width, 0.9 + height * total), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    kw = {"gridspec_kw": {"height_ratios": list(height_ratios)}} if height_ratios else {}
    axes = fig.subplots(rows, cols, sharex=sharex, sharey=sharey, squeeze=False, **kw)
    return fig, axes


_LEGEND_COLS = 4


def _finish(ax, ylabel=None, xlabel=None, legend=True):
    if ylabel:
        ax.set_ylabel(ylabel)
    if xlabel:
        ax.set_xlabel(xlabel)
    ax.grid(True, alpha=0.3)
    ax.margins(x=0)
    if legend:
        handles, labels = ax.get_legend_handles_labels()
        if handles:  # above the panel, left-aligned: a legend never hides data
            ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), fontsize=7, frameon=False,
                      ncols=min(_LEGEND_COLS, len(handles)), borderaxespad=0.1, handlelength=1.8, columnspacing=1.0)


def _title(ax, text: str, fontsize: float = 9) -> None:
    """A panel title above its legend (call after _finish): raised by the legend's rows."""
    leg = ax.get_legend()
    rows = math.ceil(len(leg.get_texts()) / _LEGEND_COLS) if leg is not None and leg.get_bbox_to_anchor() else 0
    ax.set_title(text, fontsize=fontsize, pad=4 + 11 * rows)


def _save(fig, path: Path, title: str) -> Path:
    from mrm_hil.outputs import output_folder

    fig.suptitle(title, fontsize=10)
    output_folder(path.parent, f"figure {path}")
    try:
        fig.savefig(path)
    except OSError as e:
        raise LogError(f"cannot write {path}: {e.strerror or e}") from e
    return path


SMOOTH_S = 0.025  # the moving mean drawn over a fast trace


def _smoothed(t: np.ndarray, y: np.ndarray, window_s: float = SMOOTH_S) -> tuple[np.ndarray, np.ndarray]:
    """A fast trace's slow part: its moving mean over window_s (NaN-aware, centred), one point
    per fifth of the window. Drawn over the raw trace made faint, so that several controllers'
    1 kHz traces in one panel stay apart."""
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    if len(t) < 3:
        return t, y
    dt = float(np.median(np.diff(t)))
    k = max(1, int(round(window_s / dt))) if dt > 0 else 1
    ok = np.isfinite(y)
    c = np.concatenate([[0.0], np.cumsum(np.where(ok, y, 0.0))])
    n = np.concatenate([[0], np.cumsum(ok)])
    lo = np.clip(np.arange(len(y)) - k // 2, 0, len(y))
    hi = np.clip(lo + k, 0, len(y))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (c[hi] - c[lo]) / (n[hi] - n[lo])
    step = max(1, k // 5)
    return t[::step], mean[::step]


def _fast_traces(ax, traces: Sequence[tuple[np.ndarray, np.ndarray, str, str]], window_s: float = SMOOTH_S) -> None:
    """Overlapping fast traces (t, y, colour, label): every raw trace faint and thin underneath,
    then each one's moving mean (_smoothed) as a solid line on top, carrying the label."""
    for t, y, color, _label in traces:
        ax.plot(t, y, color=color, lw=0.4, alpha=0.18, zorder=1, rasterized=True)
    for t, y, color, label in traces:
        ts, ys = _smoothed(t, y, window_s)
        ax.plot(ts, ys, color=color, lw=1.5, alpha=1.0, zorder=3, label=label)


def _reversals(v: np.ndarray, min_speed: float = 0.01, gap: int = 20) -> list[int]:
    s = np.sign(v)
    idx = np.nonzero((s[:-1] != s[1:]) & (s[:-1] != 0))[0]
    out, last = [], -10 * gap
    for k in idx:
        if k - last < gap or k < 10 or k + 10 >= len(v):
            continue
        if abs(v[k - 10]) > min_speed and abs(v[k + 10]) > min_speed and np.sign(v[k - 10]) != np.sign(v[k + 10]):
            out.append(int(k))
            last = k
    return out


def write_figures(profile: Profile, logs: dict[str, Path], out: Path, seed: int = 0) -> list[Path]:
    from mrm_hil.tools.plot import path_window, set_equal_window

    ramp = profile.human.ramp_in_s
    runs = [_load_run(name, path, ramp) for name, path in logs.items()]
    n = profile.n_joints
    f_safe = profile.safety.force_safe_n
    sub = f"{profile.name}, seed {seed}, lock-step emulation; truth from the emulator"
    files = []
    jn = [j.name for j in profile.joints]
    t_label = "time in the running phase, s"

    # --- joint torque vs its estimate
    ref = runs[0]
    fig, ax = _figure(n, 2, width=13)
    for i in range(n):
        a = ax[i][0]
        a.plot(ref.t, ref.tr("tau_f_nm")[:, i], color=TRUTH_COLOR, lw=1.2, label="true tau_f")
        a.plot(ref.t, ref.c("tau_f_hat_nm")[:, i], color=color_of(ref.name), lw=0.8, ls="--",
               label=f"tau_f_hat ({ref.name})")
        _finish(a, f"{jn[i]}: N·m")
        b = ax[i][1]
        traces = []
        for r in runs:
            e = r.c("tau_f_hat_nm")[:, i] - r.tr("tau_f_nm")[:, i]
            rms = float(np.sqrt(np.nanmean(e[r.window] ** 2)))
            traces.append((r.t, e, color_of(r.name), f"{r.name}: RMS {rms:.3f} N·m"))
        _fast_traces(b, traces)
        b.axhline(0.0, color="k", lw=0.5, zorder=2)
        _finish(b, f"{jn[i]}: error, N·m")
    ax[-1][0].set_xlabel(t_label)
    ax[-1][1].set_xlabel(t_label)
    _title(ax[0][0], "joint torque and its estimate (eq. 13, calibrated drive law)")
    _title(ax[0][1], f"estimation error tau_f_hat - tau_f per run: faint every cycle, line its {SMOOTH_S * 1e3:g} ms mean")
    files.append(_save(fig, out / "torque_estimate.png", f"Joint torque estimate vs truth - {sub}"))

    # --- zoom on motor reversals (first joint with reversals in the proposed run)
    thm = ref.tr("theta_m_rad")
    gam = np.array([j.gear_ratio for j in profile.joints])
    v = np.gradient(thm, 1e-3, axis=0) / gam
    fig, ax = _figure(n, 1, width=12, height=2.6, sharex=False)
    for i in range(n):
        a = ax[i][0]
        revs = [k for k in _reversals(v[:, i]) if ref.window[k]]
        if revs:
            k0 = revs[len(revs) // 2]
        else:
            k0 = int(len(ref.t) // 2)
        lo, hi = max(0, k0 - 250), min(len(ref.t), k0 + 250)
        tt = ref.t[lo:hi]
        a.plot(tt, ref.tr("tau_f_nm")[lo:hi, i], color=TRUTH_COLOR, lw=1.3, label="true tau_f")
        a.plot(tt, ref.c("tau_f_hat_nm")[lo:hi, i], color=color_of(ref.name), lw=1.0, ls="--", label="tau_f_hat")
        for j, k in enumerate(k for k in revs if lo <= k < hi):
            a.axvline(ref.t[k], color="#9467bd", lw=0.8, alpha=0.7, label="motor reversal" if j == 0 else None)
        a2 = a.twinx()
        a2.plot(tt, v[lo:hi, i], color="#9467bd", lw=0.6, alpha=0.6)
        a2.set_ylabel("motor speed (link side), rad/s", color="#9467bd", fontsize=8)
        a.plot([], [], color="#9467bd", lw=0.6, alpha=0.6, label="motor speed (right axis)")
        peaks = [float(np.max(np.abs(ref.c("tau_f_hat_nm")[k:k + 20, i] - ref.tr("tau_f_nm")[k:k + 20, i]))) for k in revs]
        note = (f"{len(revs)} motor reversals after the ramp-in; peak |error| in the 20 ms after each: max "
                f"{max(peaks):.3f}, median {np.median(peaks):.3f} N·m") if peaks else "no motor reversal in this run"
        _finish(a, "N·m", t_label)
        _title(a, f"{jn[i]}: {note}", fontsize=8)
    files.append(_save(fig, out / "torque_reversal.png", f"Estimate at motor reversals ({ref.name} run) - {sub}"))

    # --- intention and the hand's path
    fig, ax = _figure(3, len(runs), width=4.6 * len(runs), height=2.6, sharex=False, height_ratios=(1, 1, 1.7))
    paths = [(r.tr(key)[:, 0] * 1e3, r.tr(key)[:, 1] * 1e3) for r in runs for key in ("z_hd_m", "z_m")]
    window = path_window(paths)  # one window for every run: their paths compare at a glance
    for c, r in enumerate(runs):
        zt = r.tr("z_hd_m")
        zh = r.c("z_hd_hat_m")
        z = r.tr("z_m")
        d = np.linalg.norm(zh[:, :2] - zt[:, :2], axis=1) * 1e3
        rms = float(np.sqrt(np.nanmean(d[r.window] ** 2)))
        for row, k, lab in ((0, 1, "y"), (1, 0, "x")):
            a = ax[row][c]
            a.plot(r.t, zt[:, k] * 1e3, color=TRUTH_COLOR, lw=1.2, label=f"z_Hd {lab} (true)")
            a.plot(r.t, zh[:, k] * 1e3, color=color_of(r.name), lw=0.9, ls="--", label=f"z_Hd_hat {lab}")
            a.plot(r.t, z[:, k] * 1e3, color="#999999", lw=0.7, label=f"hand {lab}")
            _finish(a, f"{lab}, mm", t_label if row == 1 else None)
        _title(ax[0][c], f"{label_of(r.name)}: |z_Hd_hat - z_Hd| RMS {rms:.1f} mm")
        a = ax[2][c]
        a.plot(zt[:, 0] * 1e3, zt[:, 1] * 1e3, color=TRUTH_COLOR, lw=1.0, label="intention z_Hd")
        a.plot(z[:, 0] * 1e3, z[:, 1] * 1e3, color=color_of(r.name), lw=0.6, alpha=0.8, label="hand z")
        set_equal_window(a, window)
        _finish(a, "y, mm", "x, mm", legend=False)
        a.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False,
                 title="path in the plane\n(equal scale)", title_fontsize=7, alignment="left")
    files.append(_save(fig, out / "intention.png", f"Human intention vs its estimate, and the hand's path - {sub}"))

    # --- tracking
    fig, ax = _figure(2 * n, len(runs), width=4.6 * len(runs), height=1.9)
    for c, r in enumerate(runs):
        q = r.c("q_rad")
        qh = r.c("q_hat_rad")
        for i in range(n):
            a = ax[2 * i][c]
            a.plot(r.t, q[:, i], color=TRUTH_COLOR, lw=1.0, label="q")
            a.plot(r.t, qh[:, i], color=color_of(r.name), lw=0.8, ls="--", label="q_hat")
            _finish(a, f"{jn[i]}, rad")
            e = (q[:, i] - qh[:, i]) * 1e3
            rms = float(np.sqrt(np.nanmean(e[r.window] ** 2)))
            b = ax[2 * i + 1][c]
            b.plot(r.t, e, color=color_of(r.name), lw=0.6, label=f"e_q RMS {rms:.2f} mrad")
            _finish(b, f"{jn[i]} e_q, mrad")
        _title(ax[0][c], label_of(r.name))
        ax[-1][c].set_xlabel(t_label)
    files.append(_save(fig, out / "tracking.png", f"Joint tracking q vs q_hat and error e_q - {sub}"))

    # --- control torque
    fig, ax = _figure(2 * n, len(runs), width=4.6 * len(runs), height=1.9, sharex=False)
    lim = [j.torque_limit_nm for j in profile.joints]
    for c, r in enumerate(runs):
        u = r.c("tau_cmd_nm")
        for i in range(n):
            a = ax[2 * i][c]
            a.plot(r.t, u[:, i] * 1e3, color=color_of(r.name), lw=0.6)
            _finish(a, f"{jn[i]} u, mN·m", legend=False)
            mid = len(r.t) // 2
            lo, hi = mid, min(len(r.t), mid + 300)
            b = ax[2 * i + 1][c]
            du = np.mean(np.abs(np.diff(u[r.window, i]))) * 1e3
            b.plot(r.t[lo:hi], u[lo:hi, i] * 1e3, color=color_of(r.name), lw=0.8, marker=".", ms=1.5,
                   label=f"0.3 s zoom; chattering {du:.2f} mN·m/cycle")
            _finish(b, "zoom, mN·m")
        _title(ax[0][c], f"{label_of(r.name)} (limit ±{1e3 * lim[0]:.0f} mN·m)")
        ax[-1][c].set_xlabel(t_label)
    files.append(_save(fig, out / "control_torque.png", f"Motor torque command (motor side) - {sub}"))

    # --- interaction force with the safe band
    fig, ax = _figure(1, len(runs), width=4.6 * len(runs), height=3.0, sharey=True)
    for c, r in enumerate(runs):
        a = ax[0][c]
        fh = np.linalg.norm(r.tr("f_h_n")[:, :2], axis=1)
        fe = np.linalg.norm(r.c("f_ext_hat_n")[:, :2], axis=1)
        a.axhspan(0, f_safe, color="#d8ecd8", zorder=0, label=f"safe band |f| <= {f_safe:g} N")
        a.plot(r.t, fh, color=TRUTH_COLOR, lw=1.0, label="|f_h| true", zorder=3)
        src = "sensor" if _reads_sensor(r.name) else "estimate"
        a.plot(r.t, fe, color=color_of(r.name), lw=0.7, alpha=0.8, label=f"|f_ext| used ({src})", zorder=2)
        above = float(np.mean(fh[r.window] > f_safe)) * 100
        _finish(a, "N" if c == 0 else None, t_label)
        _title(a, f"{label_of(r.name)}: peak {np.max(fh[r.window]):.2f} N, {above:.2f} % above")
    files.append(_save(fig, out / "force.png", f"Interaction force and the safe band - {sub}"))
    return files


# ------------------------------------------------------------------------------ stability


def stability_poses(profile: Profile, database=None) -> list[tuple[float, ...]]:
    """The start pose and two opposite corners of the calibrated box (the handshake's workspace)."""
    q0 = tuple(profile.arm.start_pose_rad)
    if database is None:
        return [q0]
    lo, hi = database.q_min, database.q_max
    return [q0, tuple(lo), tuple(hi)]


def _reads_sensor(name: str) -> bool:
    from mrm_hil.control.registry import spec

    return spec(name).estimation.force_sensor


def _analysed(controllers: Sequence[str]) -> list[str]:
    """The controllers whose joint loops and intention loop stability_markdown analyses: the
    method's interaction laws (the registry's entries with a law that takes the intention)."""
    from mrm_hil.control.registry import spec

    out = []
    for name in controllers:
        law = spec(name).paper_law()
        if law is not None and law.intention:
            out.append(name)
    return out


def stability_markdown(profile: Profile, database, controllers: Sequence[str] | None = None) -> str:
    """Joint-loop eigenvalue analysis of each controller's linear part (mrm_hil.control.stability):
    the linearized joint (rotor, drive spring with structural damping, link, gravity stiffness)
    sampled at the profile's period with the protocol's one period of transport delay, the
    velocity filters the runtime uses; nominal stiffness and +-10 %; plus the intention loop."""
    from dataclasses import replace

    from mrm_hil.control.controllers import VelocitySource
    from mrm_hil.control.stability import intention_loop_margins, stability_report
    from mrm_hil.control.controllers import ProposedGains
    from mrm_hil.control.paper import build_core, resolve_gains
    from mrm_hil.control.registry import spec

    controllers = _analysed(controllers if controllers is not None else _default_controllers())
    if not controllers:
        from mrm_hil.errors import ConfigError

        raise ConfigError("stability analysis: none of these controllers is one of the method's interaction laws")
    laws = {name: spec(name).paper_law() for name in controllers}

    dt = profile.period_ns * 1e-9
    poses = stability_poses(profile, database)
    damping = profile.emulator.structural_damping_nm_s_per_rad
    link_b = profile.arm.link_viscous_nm_s_per_rad
    lines = [
        f"Joint loops of profile {profile.name}: every joint at {len(poses)} poses "
        f"({'; '.join('(' + ', '.join(f'{v:+.3f}' for v in q) + ')' for q in poses)} rad), "
        f"T = {dt * 1e3:g} ms, one period of delay, structural damping {damping:g} N·m·s/rad. "
        "rho: spectral radius of the closed loop (stable < 1), worst over joints and poses.",
        "",
        "| controller (variant) | rho nominal | rho k x0.9 | rho k x1.1 | min gain margin | min phase margin, deg | stable |",
        "|---|---|---|---|---|---|---|",
    ]
    variants = []
    for name in controllers:
        variants.append((name, name, None))
        if laws[name].gains is ProposedGains:  # the proposed law's variants
            g, _ = resolve_gains(profile, name, laws[name])
            variants.append((name, "proposed, paper's link-side velocity in s", replace(g, velocity_source=VelocitySource.LINK)))
            variants.append((name, "proposed, kappa = 1 (tau_f_hat feed-forward only)", replace(g, kappa=1.0)))
    for name, label, gains in variants:
        core = build_core(name, laws[name], profile, database, gains=gains)
        rep = stability_report(core, poses, stiffness_factors=(0.9, 1.0, 1.1), delay_periods=(1,), dt_s=dt,
                               margins=True, structural_damping_nms_per_rad=damping, link_viscous_nms_per_rad=link_b)
        gm = min(a.gain_margin_upper for a in rep.nominal)
        pm = min(a.phase_margin_deg for a in rep.nominal)
        lines.append(
            f"| {label} | {rep.spectral_radius_nominal:.5f} | {rep.spectral_radius_at(0.9):.5f} | "
            f"{rep.spectral_radius_at(1.1):.5f} | x{gm:.2f} | {pm:.1f} | {'yes' if rep.stable else 'NO'} |"
        )
    # intention loop (the same estimator for every controller)
    name = controllers[0]
    core = build_core(name, laws[name], profile, database)
    est = core.reference.estimator
    ip = core.intention_params
    a_eff = est.effective_admittance()
    h = profile.human
    from mrm_hil.control.stability import loop_cases, tracking_response

    _, plant, law = loop_cases(core, [tuple(profile.arm.start_pose_rad)], structural_damping_nms_per_rad=damping)[0]
    # position loop: the closed joint loop's tracking response (it contains the reference filter)
    il = intention_loop_margins(a_eff, h.stiffness_n_per_m, h.damping_ns_per_m, ip.force_cutoff_hz,
                                ip.reference_omega_rad_s, position_loop=lambda f: tracking_response(plant, law, f),
                                include_reference_filter=False, delay_s=dt, leak_per_s=ip.leak_per_s)
    lines += [
        "",
        f"Intention loop (alpha = {ip.alpha_m_per_n_s:g}, alpha_eff = alpha·sum(H²) = {a_eff:.3f} m/(N·s) at l = 0, "
        f"human G_H = {h.stiffness_n_per_m:g} N/m, C_H = {h.damping_ns_per_m:g} N·s/m, force low-pass "
        f"{ip.force_cutoff_hz:g} Hz, reference filter {ip.reference_omega_rad_s:g} rad/s, leak {ip.leak_per_s:g} 1/s, "
        f"position loop: {name}'s joint-1 tracking response at the start pose, {dt * 1e3:g} ms delay): "
        f"rate {il.rate_rad_s:.1f} rad/s (cap G_H/C_H = {il.cap_rad_s:.1f}), crossover {il.crossover_rad_s:.1f} rad/s, "
        f"phase margin {il.phase_margin_deg:.1f} deg, gain margin x{il.gain_margin:.2f}.",
    ]
    return "\n".join(lines)
