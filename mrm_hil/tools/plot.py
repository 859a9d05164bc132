"""Figures of a session log (PNG), drawn headless with matplotlib's Agg canvas (no display,
no pyplot, no global backend change).

plot_session(log) draws the set a user of the method looks at (one file each, one quantity per
panel, the session's profile/controller/seed in every title):

    position.png        joint angle q vs the intention/reference q_hat (and the true q)
    tracking_error.png  e_q = q - q_hat per joint, mrad, with its RMS over the running window
    torque.png          joint torque estimate tau_f_hat vs the true tau_f (/truth)
    force.png           interaction force |f| and its components with the safe band F_safe:
                        the true human force f_h (/truth) and the estimate f_ext_hat
    control_torque.png  motor torque command tau_cmd with the module's torque limit
    hand_path.png       the hand in the arm's plane: true z and intention z_Hd, estimated z_Hd_hat,
                        and the hand from the measured q (nominal kinematics)
    timing.png          wake lateness and compute time histograms, overruns over time

Time is session time in s; the running phase is shaded. A field that is all NaN (e.g. the PD
controller logs no torque estimate) is left out with a note in the panel and in the result's
notes, never drawn as an empty line; a figure with nothing to draw is not written.

plot_fields(log, ["q_rad", "/truth.f_h_n[1]", ...]) draws any numeric fields over time, one panel
each (message paths as in Foxglove: [/topic.]field[[index]]; the topic defaults to /cycle). Only
numbers and booleans are drawn: a text or bytes field named with --field is refused (ConfigError
naming it: export it instead); with only --topic, such fields are left out with a note.

Errors: LogError for an unreadable log; ConfigError for an unknown topic or field, or a field
that is not a number.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mrm_hil.errors import ConfigError, LogError
from mrm_hil.log import TOPIC_CYCLE, TOPIC_TRUTH, open_log
from mrm_hil.log.reader import LogFile
from mrm_hil.tools.metrics import sample_times_ns
from mrm_hil.outputs import output_folder

__all__ = [
    "PlotResult", "plot_session", "plot_fields", "default_out_dir", "parse_field_path", "FIGURES", "path_window",
    "set_equal_window",
]

_MAX_LEVELS = 32  # an integer field with at most this many distinct values is drawn as dots
_NOT_NUMERIC = ("string", "bytes")  # field kinds plot_fields refuses: it draws numbers over time
FIGURES = ("position", "tracking_error", "torque", "force", "control_torque", "hand_path", "timing")
MAX_POINTS = 20_000  # per line; longer series are drawn as their min/max envelope
DPI = 110
_RUN_COLOR = "#eeeeee"
_SAFE_COLOR = "#d8ecd8"
_C = {  # one colour per role, the same in every figure
    "measured": "#1f77b4",
    "reference": "#ff7f0e",
    "truth": "#444444",
    "estimate": "#d62728",
    "limit": "#9467bd",
    "extra": "#2ca02c",
}


@dataclass
class PlotResult:
    out_dir: Path
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0


def default_out_dir(log_path: str | os.PathLike[str]) -> Path:
    """logs/run.mcap -> logs/run-plots/"""
    p = Path(log_path)
    return p.with_name(p.stem + "-plots")


# ------------------------------------------------------------------------------- loading


class _Session:
    """What the figures need from a log, read once."""

    def __init__(self, log: LogFile, truth_log: LogFile | None) -> None:
        self.log = log
        meta = log.session
        self.meta = meta
        try:
            self.profile: dict[str, Any] = json.loads(meta.get("profile", "{}"))
        except ValueError:
            self.profile = {}
        counts = log.topic_counts
        if not counts.get(TOPIC_CYCLE):
            raise LogError(f"{log.path}: no /cycle records; nothing to plot")
        self.cyc = log.columns(TOPIC_CYCLE)
        self.units = log.units.get(TOPIC_CYCLE, {})
        self.t = np.asarray(self.cyc["t_ns"], dtype=np.int64) * 1e-9
        self.t_sample = sample_times_ns(self.cyc) * 1e-9  # what to join /truth on
        self.truth: dict[str, Any] | None = None
        self.notes: list[str] = []
        if truth_log is None and TOPIC_TRUTH in log.topics and not counts.get(TOPIC_TRUTH):
            bad = log.end.get("log.bad_records", "0")
            self.notes.append(
                f"{log.path.name} declares /truth but holds no /truth record"
                + (f" (the log writer rejected {bad} bad records: see /events kind log_bad_record)" if bad != "0" else "")
            )
        src = truth_log if truth_log is not None else (log if counts.get(TOPIC_TRUTH) else None)
        if src is not None and src.topic_counts.get(TOPIC_TRUTH):
            self.truth = src.columns(TOPIC_TRUTH)
            self.tt = np.asarray(self.truth["t_ns"], dtype=np.int64) * 1e-9
        states = np.asarray(self.cyc["state"], dtype=object)
        running = np.nonzero(states == "running")[0]
        self.run_span = (self.t[running[0]], self.t[running[-1]]) if running.size else None
        self.running = states == "running"
        self.n = int(np.asarray(self.cyc["q_rad"]).shape[1]) if "q_rad" in self.cyc else 0
        joints = self.profile.get("joints", [])
        self.joint_names = [j.get("name", f"joint {i}") for i, j in enumerate(joints)][: self.n] or [
            f"joint {i}" for i in range(self.n)
        ]
        self.period_s = float(meta.get("period_ns", "1000000")) * 1e-9

    @property
    def title(self) -> str:
        m = self.meta
        mode = "lock-step" if m.get("lockstep") == "true" else "real time"
        return (
            f"{m.get('profile_name', '?')} · controller {m.get('controller', '?')} · seed {m.get('seed', '?')}"
            f" · {mode} · {self.log.path.name}"
        )

    def cycle(self, name: str) -> np.ndarray | None:
        v = self.cyc.get(name)
        return None if v is None else np.asarray(v, dtype=float)

    def truth_field(self, name: str) -> np.ndarray | None:
        if self.truth is None or name not in self.truth:
            return None
        return np.asarray(self.truth[name], dtype=float)


def _all_nan(a: np.ndarray | None) -> bool:
    return a is None or a.size == 0 or bool(np.all(np.isnan(a)))


# ------------------------------------------------------------------------------ drawing


def _figure(n_panels: int, height_per_panel: float = 2.3, width: float = 10.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, 0.9 + height_per_panel * n_panels), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_panels, 1, sharex=True, squeeze=False)[:, 0]
    return fig, list(axes)


def _reduce(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most ~max_points points: the min and max of each bucket (peaks survive)."""
    n = len(y)
    if n <= max_points:
        return t, y
    buckets = max_points // 2
    size = n // buckets
    m = buckets * size
    yb = y[:m].reshape(buckets, size)
    tb = t[:m].reshape(buckets, size)
    with np.errstate(all="ignore"):
        finite = np.where(np.isnan(yb), np.inf, yb)
        lo_i = np.argmin(finite, axis=1)
        hi_i = np.argmax(np.where(np.isnan(yb), -np.inf, yb), axis=1)
    rows = np.arange(buckets)
    first = np.minimum(lo_i, hi_i)
    second = np.maximum(lo_i, hi_i)
    tt = np.column_stack([tb[rows, first], tb[rows, second]]).ravel()
    yy = np.column_stack([yb[rows, first], yb[rows, second]]).ravel()
    return np.concatenate([tt, t[m:]]), np.concatenate([yy, y[m:]])


def _line(ax, t, y, **kw) -> None:
    tt, yy = _reduce(np.asarray(t), np.asarray(y, dtype=float))
    ax.plot(tt, yy, **kw)


def _unit_text(unit: str) -> str:
    return unit.replace("N*m", "N·m").replace("*", "·")


def _decorate(s: _Session, ax, ylabel: str, note: str | None = None, shade: bool = True) -> None:
    if shade and s.run_span is not None:
        ax.axvspan(s.run_span[0], s.run_span[1], color=_RUN_COLOR, zorder=0, label="running phase")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.margins(x=0)
    if note:  # above the panel, right-aligned (the legend is left-aligned): never over the data
        ax.set_title(note, loc="right", fontsize=8, color="#8a5a00", pad=3)
    _legend_above(ax)


def _legend_above(ax) -> None:
    """The legend in one row above the panel: it never hides data."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), fontsize=8, frameon=False, ncols=min(4, len(handles)),
                  borderaxespad=0.1, handlelength=1.8, columnspacing=1.2)


def _save(fig, s: _Session, heading: str, out: Path, result: PlotResult) -> None:
    fig.suptitle(f"{heading}\n{s.title}", fontsize=10)
    try:
        fig.savefig(out)
    except OSError as e:
        raise LogError(f"cannot write {out}: {e.strerror or e}") from e
    result.files.append(out)


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


# ------------------------------------------------------------------------------ figures


def _fig_position(s: _Session, out: Path, r: PlotResult) -> None:
    q, qh = s.cycle("q_rad"), s.cycle("q_hat_rad")
    qt = s.truth_field("q_rad")
    fig, axes = _figure(s.n)
    for i, ax in enumerate(axes):
        _line(ax, s.t, q[:, i], color=_C["measured"], lw=1.1, label="q measured")
        note = None
        if not _all_nan(qh[:, i] if qh is not None else None):
            _line(ax, s.t, qh[:, i], color=_C["reference"], lw=1.1, ls="--", label="q_hat (intention / reference)")
        else:
            note = "q_hat_rad not logged or all NaN: no reference drawn"
        if qt is not None:
            _line(ax, s.tt, qt[:, i], color=_C["truth"], lw=0.8, alpha=0.7, label="q true (/truth)")
        _decorate(s, ax, f"{s.joint_names[i]}\nangle (rad)", note)
    axes[-1].set_xlabel("session time (s)")
    _save(fig, s, "Joint position vs intention", out, r)


def _fig_tracking(s: _Session, out: Path, r: PlotResult) -> None:
    q, qh = s.cycle("q_rad"), s.cycle("q_hat_rad")
    if _all_nan(qh):
        r.notes.append("tracking_error.png skipped: q_hat_rad is not logged or all NaN")
        return
    e = (q - qh) * 1e3
    fig, axes = _figure(s.n)
    for i, ax in enumerate(axes):
        rms = _rms(e[s.running, i]) if s.running.any() else _rms(e[:, i])
        _line(ax, s.t, e[:, i], color=_C["measured"], lw=1.0, label=f"q - q_hat (RMS running {rms:.3g} mrad)")
        ax.axhline(0.0, color="k", lw=0.6)
        _decorate(s, ax, f"{s.joint_names[i]}\nerror (mrad)")
    axes[-1].set_xlabel("session time (s)")
    _save(fig, s, "Joint tracking error e_q = q - q_hat", out, r)


def _estimate_and_truth(s: _Session, r: PlotResult, png: str, estimate: str, truth: str, what: str):
    """A figure's estimate (a /cycle field) and its truth (a /truth field), whether each has data,
    and the notes when one is missing: (estimate, truth, has_estimate, has_truth)."""
    est, tru = s.cycle(estimate), s.truth_field(truth)
    has_est, has_tru = not _all_nan(est), not _all_nan(tru)
    if not has_est and not has_tru:
        r.notes.append(f"{png} skipped: {estimate} is all NaN (or absent) and there is no /truth {truth}")
    elif not has_est:
        r.notes.append(f"{png}: {estimate} is all NaN (controller {s.meta.get('controller', '?')} has no {what} estimate); truth only")
    return est, tru, has_est, has_tru


def _fig_torque(s: _Session, out: Path, r: PlotResult) -> None:
    est, tru, has_est, has_tru = _estimate_and_truth(s, r, "torque.png", "tau_f_hat_nm", "tau_f_nm", "torque")
    if not has_est and not has_tru:
        return
    if not has_tru:
        r.notes.append("torque.png: no /truth tau_f_nm (not an emulated session); estimate only")
    fig, axes = _figure(s.n)
    for i, ax in enumerate(axes):
        notes = []
        if has_est and not _all_nan(est[:, i]):
            label = "tau_f_hat estimate"
            if has_tru:
                err = est[:, i] - tru[_join(s.t_sample, s.tt), i]
                window = s.running if s.running.any() else np.ones(len(err), dtype=bool)
                label += f" (RMS error {_rms(err[window]):.3g} N·m while running)"
            _line(ax, s.t, est[:, i], color=_C["estimate"], lw=0.9, alpha=0.85, label=label)
        else:
            notes.append(f"tau_f_hat_nm all NaN: {s.meta.get('controller', '?')} logs no torque estimate")
        if has_tru:  # drawn over the estimate: the reference stays visible
            _line(ax, s.tt, tru[:, i], color=_C["truth"], lw=1.3, label="tau_f true (/truth)", zorder=3)
        else:
            notes.append("no /truth: true torque not available")
        _decorate(s, ax, f"{s.joint_names[i]}\ntorque (N·m, link side)", "; ".join(notes) or None)
    axes[-1].set_xlabel("session time (s)")
    _save(fig, s, "Joint torque tau_f: estimate vs truth", out, r)


def _fig_force(s: _Session, out: Path, r: PlotResult) -> None:
    est, tru, has_est, has_tru = _estimate_and_truth(s, r, "force.png", "f_ext_hat_n", "f_h_n", "force")
    if not has_est and not has_tru:
        return
    f_safe = float(s.profile.get("safety", {}).get("force_safe_n", 7.5))
    names = ("x", "y")
    fig, axes = _figure(3)
    norm_ax = axes[0]
    note_est = None if has_est else f"f_ext_hat_n all NaN: {s.meta.get('controller', '?')} logs no force estimate"
    note_tru = None if has_tru else "no /truth: true human force not available"
    note = "; ".join(n for n in (note_tru, note_est) if n) or None
    norm_ax.axhspan(0.0, f_safe, color=_SAFE_COLOR, zorder=0.5, label=f"safe band |f| <= {f_safe:g} N")
    if has_tru:
        fn = np.linalg.norm(tru[:, :2], axis=1)
        share = float(np.mean(fn[_truth_running(s)] > f_safe)) if _truth_running(s).any() else float(np.mean(fn > f_safe))
        _line(norm_ax, s.tt, fn, color=_C["truth"], lw=1.1, label=f"|f_h| true ({share:.0%} of running above F_safe)")
    if has_est:
        _line(norm_ax, s.t, np.linalg.norm(est[:, :2], axis=1), color=_C["estimate"], lw=1.0, ls="--", label="|f_ext_hat| estimate")
    norm_ax.set_ylim(bottom=0.0)
    _decorate(s, norm_ax, "|f| (N)", note)
    for k, ax in enumerate(axes[1:]):
        if has_tru:
            _line(ax, s.tt, tru[:, k], color=_C["truth"], lw=1.1, label=f"f_h,{names[k]} true")
        if has_est:
            _line(ax, s.t, est[:, k], color=_C["estimate"], lw=1.0, ls="--", label=f"f_ext_hat,{names[k]} estimate")
        ax.axhline(0.0, color="k", lw=0.5)
        _decorate(s, ax, f"f_{names[k]} (N)")
    axes[-1].set_xlabel("session time (s)")
    _save(fig, s, "Interaction force at the hand (base frame); the safe band bounds its magnitude", out, r)


def _join(t: np.ndarray, tt: np.ndarray) -> np.ndarray:
    """Index of the latest truth sample at or before each cycle time (equal stamps in lock-step)."""
    return np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 1)


def _truth_running(s: _Session) -> np.ndarray:
    if s.run_span is None:
        return np.zeros(len(s.tt), dtype=bool)
    return (s.tt >= s.run_span[0]) & (s.tt <= s.run_span[1])


def _fig_control(s: _Session, out: Path, r: PlotResult) -> None:
    u = s.cycle("tau_cmd_nm")
    joints = s.profile.get("joints", [])
    fig, axes = _figure(s.n)
    for i, ax in enumerate(axes):
        _line(ax, s.t, u[:, i], color=_C["measured"], lw=1.0, label="tau_cmd (sent)")
        lim = joints[i].get("torque_limit_nm") if i < len(joints) else None
        if lim:
            span = float(np.nanmax(np.abs(u[:, i]))) if not _all_nan(u[:, i]) else 0.0
            if span > 0.25 * lim:  # draw the limit when the command comes near it
                for sign in (1, -1):
                    ax.axhline(sign * lim, color=_C["limit"], lw=0.9, ls=":", label="torque limit" if sign > 0 else None)
            else:
                ax.plot([], [], color=_C["limit"], lw=0.9, ls=":", label=f"torque limit ±{lim:g} N·m (off scale)")
        ax.axhline(0.0, color="k", lw=0.5)
        _decorate(s, ax, f"{s.joint_names[i]}\nmotor torque (N·m)")
    axes[-1].set_xlabel("session time (s)")
    _save(fig, s, "Control torque tau_cmd (motor side)", out, r)


def _fk_xy(s: _Session) -> np.ndarray | None:
    lengths = s.profile.get("arm", {}).get("link_length_m")
    q = s.cycle("q_rad")
    if not lengths or q is None or len(lengths) != q.shape[1]:
        return None
    a = np.cumsum(q, axis=1)
    x = np.sum(np.asarray(lengths) * np.cos(a), axis=1)
    y = np.sum(np.asarray(lengths) * np.sin(a), axis=1)
    return np.column_stack([x, y])


def path_window(paths: Sequence[tuple[np.ndarray, np.ndarray]], *, pad: float = 0.08, min_span: float = 20.0,
                max_ratio: float = 2.5) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1) of a window around 2-D paths ((x, y) arrays, one unit, e.g. mm) to draw
    at equal aspect: their bounding box padded by pad of its longer side, each side at least
    min_span, and the narrow side widened (about the path's centre) to at least 1/max_ratio of
    the long one, so that a nearly straight path shows its width instead of a line along an edge
    of a panel as tall as it is wide."""
    xs = np.concatenate([np.asarray(x, dtype=float).ravel() for x, _ in paths]) if paths else np.zeros(1)
    ys = np.concatenate([np.asarray(y, dtype=float).ravel() for _, y in paths]) if paths else np.zeros(1)
    ok = np.isfinite(xs) & np.isfinite(ys)
    if not ok.any():
        xs = ys = np.zeros(1)
    else:
        xs, ys = xs[ok], ys[ok]
    x_lo, x_hi, y_lo, y_hi = float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())
    w, h = x_hi - x_lo, y_hi - y_lo
    margin = pad * max(w, h)
    w, h = max(w + 2 * margin, min_span), max(h + 2 * margin, min_span)
    w, h = max(w, h / max_ratio), max(h, w / max_ratio)
    cx, cy = (x_lo + x_hi) / 2, (y_lo + y_hi) / 2
    return cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2


def set_equal_window(ax, window: tuple[float, float, float, float]) -> None:
    """The window at equal aspect: the axes box takes the window's shape (the limits stay)."""
    ax.set_xlim(window[0], window[1])
    ax.set_ylim(window[2], window[3])
    ax.set_aspect("equal", adjustable="box")


def _fig_hand(s: _Session, out: Path, r: PlotResult) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    z, zhd, zhat = s.truth_field("z_m"), s.truth_field("z_hd_m"), s.cycle("z_hd_hat_m")
    zfk = _fk_xy(s)
    series = []
    if not _all_nan(z):
        series.append((z, s.tt, "hand z true (/truth)", "#999999", "-", 3.0))
    if zfk is not None:
        series.append((zfk, s.t, "hand from measured q\n(nominal kinematics)", _C["measured"], "-", 1.1))
    if not _all_nan(zhd):
        series.append((zhd, s.tt, "intention z_Hd true (/truth)", _C["extra"], "-", 1.1))
    if not _all_nan(zhat):
        series.append((zhat, s.t, "intention estimate z_Hd_hat", _C["estimate"], "--", 1.1))
    else:
        r.notes.append(f"hand_path.png: z_hd_hat_m is all NaN (controller {s.meta.get('controller', '?')} has no intention estimate)")
    if not series:
        r.notes.append("hand_path.png skipped: no hand or intention positions in the log")
        return
    paths = []
    for xy, t, label, color, ls, lw in series:
        if t is s.t and s.running.any():
            xy = xy[s.running]
        elif s.run_span is not None:
            m = (t >= s.run_span[0]) & (t <= s.run_span[1])
            xy = xy[m] if m.any() else xy
        paths.append((xy[:, 0] * 1e3, xy[:, 1] * 1e3))
    window = path_window(paths)
    ratio = (window[3] - window[2]) / (window[1] - window[0])  # height / width, within 1/2.5..2.5
    box_h = 6.0 if ratio >= 1 else 6.0 * ratio
    box_w = box_h / ratio
    fig = Figure(figsize=(max(box_w + 3.4, 6.8), box_h + 1.6), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for (xs, ys), (_xy, _t, label, color, ls, lw) in zip(paths, series):
        rx, ry = _reduce(xs, ys)
        ax.plot(rx, ry, color=color, ls=ls, lw=lw, label=label)
        ax.plot(xs[0], ys[0], "o", color=color, ms=5)
        ax.plot(xs[-1], ys[-1], "s", color=color, ms=5)
    set_equal_window(ax, window)
    ax.set_xlabel("x (mm, base frame)")
    ax.set_ylabel("y (mm, base frame)")
    ax.grid(True, alpha=0.3)
    note = "running phase only\no start, □ end; equal scale in x and y"
    if _all_nan(zhat):
        note += f"\nz_hd_hat_m all NaN: {s.meta.get('controller', '?')}\nlogs no intention estimate"
    fig.legend(loc="outside right center", fontsize=8, frameon=False, title=note, title_fontsize=8,
               alignment="left")
    _save(fig, s, "Hand path in the arm's plane", out, r)


def _fig_timing(s: _Session, out: Path, r: PlotResult) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lat = np.asarray(s.cyc["wake_lateness_ns"], dtype=float) * 1e-3
    comp = np.asarray(s.cyc["compute_ns"], dtype=float) * 1e-3
    over = np.asarray(s.cyc["overruns"], dtype=float)
    k = np.asarray(s.cyc["period_index"], dtype=np.int64)
    period_us = s.period_s * 1e6
    lockstep = s.meta.get("lockstep") == "true"
    show_lateness = not lockstep and bool(np.any(lat))
    heights = [3, 3, 1.6] if show_lateness else [3, 1.6]
    fig = Figure(figsize=(10.0, 1.0 + 1.9 * sum(heights) / 1.6 * 0.55 + 1.0), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(len(heights), 1, gridspec_kw={"height_ratios": heights}))
    if show_lateness:
        ax_lat = axes.pop(0)
        _hist(ax_lat, lat, period_us)
        ax_lat.set_xlabel("wake lateness (µs): wake-up time minus the period's deadline")
        ax_lat.set_title(f"Wake lateness: {_stats_text(lat)}{_below_text(lat)}", fontsize=9, loc="left")
    ax_comp, ax_over = axes
    _hist(ax_comp, comp, period_us)
    ax_comp.set_xlabel("compute time per cycle (µs): wake-up to command sent (lock-step: and answered)")
    title = f"Compute time: {_stats_text(comp)}{_below_text(comp)}"
    if lockstep:
        title += "\n(real CPU time, also in lock-step; a lock-step log has no wall-clock wake lateness, so none is drawn)"
    elif not show_lateness:
        title += "\n(wake lateness is 0 in every cycle)"
    ax_comp.set_title(title, fontsize=9, loc="left")
    gaps = int(np.sum(np.diff(k) != 1)) if k.size > 1 else 0
    total = int(over[-1]) if over.size else 0
    ax_over.step(s.t, over, where="post", color=_C["estimate"], lw=1.4)
    top = max(1.0, float(over.max()) * 1.15) if over.size else 1.0
    ax_over.set_ylim(-0.05 * top, top)
    if total == 0:
        ax_over.text(0.5, 0.55, "no overruns: every period executed", transform=ax_over.transAxes, ha="center",
                     va="center", fontsize=9, color="#2a662a")
    ax_over.set_xlabel("session time (s)")
    ax_over.set_ylabel("skipped\nperiods")
    ax_over.set_title(f"Overruns (cumulative skipped periods): {total} in {gaps} gaps", fontsize=9, loc="left")
    ax_over.grid(True, alpha=0.3)
    ax_over.margins(x=0)
    _save(fig, s, "Loop timing", out, r)


def _hist(ax, values: np.ndarray, period_us: float) -> None:
    """Histogram on log-spaced bins (timing has long tails); values <= the first edge go to
    the first bin and are counted in the label."""
    v = values[np.isfinite(values)]
    if not v.size:
        return
    positive = v[v > 0]
    lo = max(float(positive.min()) if positive.size else 0.1, 0.1)
    hi = max(float(v.max()), lo * 10, period_us * 1.2)
    bins = np.logspace(math.log10(lo), math.log10(hi), 90)
    ax.hist(np.clip(v, bins[0], bins[-1]), bins=bins, color=_C["measured"], alpha=0.85)
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import LogFormatter

    # plain numbers (200, 300, 1000), not 2×10²: a time in µs reads at a glance
    ax.xaxis.set_major_formatter(LogFormatter())
    ax.xaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False, minor_thresholds=(1, 0.4)))
    ax.set_ylabel("cycles")
    ax.grid(True, which="both", alpha=0.25)
    ax.axvline(period_us, color=_C["limit"], ls=":", lw=1.2)
    ax.text(period_us, 0.97, f" period {period_us:g} µs", transform=ax.get_xaxis_transform(), color=_C["limit"],
            fontsize=8, va="top", ha="left")



def _stats_text(values: np.ndarray) -> str:
    v = values[np.isfinite(values)]
    if not v.size:
        return "no values"
    med, p99, mx = np.median(v), np.percentile(v, 99), v.max()
    return f"median {_us(med)} µs · p99 {_us(p99)} µs · max {_us(mx)} µs · {v.size} cycles"


def _us(v: float) -> str:
    """3 significant digits, never in e-notation (1490, not 1.49e+03)."""
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def _below_text(values: np.ndarray) -> str:
    v = values[np.isfinite(values)]
    positive = v[v > 0]
    lo = max(float(positive.min()) if positive.size else 0.1, 0.1)
    below = int(np.sum(v < lo))
    return f"; {below} cycles under {lo:.2g} µs are in the first bin" if below else ""


_DRAW = {
    "position": _fig_position,
    "tracking_error": _fig_tracking,
    "torque": _fig_torque,
    "force": _fig_force,
    "control_torque": _fig_control,
    "hand_path": _fig_hand,
    "timing": _fig_timing,
}


def plot_session(
    log_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    *,
    truth_path: str | os.PathLike[str] | None = None,
    figures: Sequence[str] = FIGURES,
) -> PlotResult:
    """Draw the session's standard figures (see the module doc) into out_dir (default
    <log>-plots/ next to the log). truth_path: a separate emulator's truth log (--truth)."""
    t0 = time.perf_counter()
    unknown = [f for f in figures if f not in _DRAW]
    if unknown:
        raise ConfigError(f"figure {unknown[0]!r}: choose from {', '.join(FIGURES)}")
    log = open_log(log_path)
    truth_log = open_log(truth_path) if truth_path is not None else None
    s = _Session(log, truth_log)
    out = Path(out_dir) if out_dir is not None else default_out_dir(log.path)
    result = PlotResult(out, notes=list(s.notes))
    if s.n == 0:
        raise LogError(f"{log.path}: /cycle has no q_rad; not an mrm-hil session log")
    output_folder(out, f"figures to {out}")
    for name in figures:
        _DRAW[name](s, out / f"{name}.png", result)
    result.elapsed_s = time.perf_counter() - t0
    return result


# -------------------------------------------------------------------------- any field(s)

_PATH = re.compile(r"^(?:(/[A-Za-z0-9_/]+)\.)?([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


def parse_field_path(text: str, default_topic: str = TOPIC_CYCLE) -> tuple[str, str, int | None]:
    """'q_rad' | 'q_rad[1]' | '/truth.f_h_n' | '/truth.f_h_n[1]' -> (topic, field, index)."""
    m = _PATH.match(text.strip())
    if not m:
        raise ConfigError(f"--field {text!r}: expected [/topic.]field[[index]], e.g. q_rad, tau_cmd_nm[0], /truth.f_h_n[1]")
    topic, name, index = m.group(1) or default_topic, m.group(2), m.group(3)
    return topic, name, None if index is None else int(index)


def plot_fields(
    log_path: str | os.PathLike[str],
    fields: Sequence[str] = (),
    out_dir: str | os.PathLike[str] | None = None,
    *,
    topic: str | None = None,
) -> PlotResult:
    """Draw numeric fields over session time, one panel per quantity (a repeated field gets one
    panel per element, a boolean a 0/1 step). With fields given: one file fields-<names>.png;
    with only a topic: one file per numeric field, <topic>-<field>.png (text and bytes fields are
    left out, with a note). ConfigError for a text or bytes field given in fields."""
    t0 = time.perf_counter()
    log = open_log(log_path)
    default_topic = topic or TOPIC_CYCLE
    if topic is not None and topic not in log.topics:
        raise ConfigError(f"--topic {topic}: not in {log.path} (topics: {', '.join(sorted(log.topics))})")
    specs = [parse_field_path(f, default_topic) for f in fields]
    one_file = bool(specs)
    skipped: list[str] = []
    if not specs:
        rt = log.record_type(default_topic)
        for f in rt.fields:
            if f.name in ("t_ns", "timestamp_ns"):
                continue
            if f.kind in _NOT_NUMERIC:
                skipped.append(f.name)
            else:
                specs.append((default_topic, f.name, None))
        if not specs:
            raise ConfigError(
                f"--topic {default_topic}: no numeric field to plot ({', '.join(skipped) or 'no field'}: text or bytes;"
                f" export them instead: mrm-hil export LOG --format csv --topic {default_topic})"
            )
    columns: dict[str, dict[str, Any]] = {}
    groups: list[list[tuple[str, Any, int | None]]] = []  # panels per field spec
    for tp, name, index in specs:
        if tp not in log.topics:
            raise ConfigError(f"--field {tp}.{name}: no topic {tp} in {log.path} (topics: {', '.join(sorted(log.topics))})")
        rt = log.record_type(tp)
        if name not in rt.field_names:
            raise ConfigError(f"--field {name!r}: {tp} has no such field (fields: {', '.join(rt.field_names)})")
        f = rt.field(name)
        if f.kind in _NOT_NUMERIC:
            what = "a bytes" if f.kind == "bytes" else "a text"
            raise ConfigError(
                f"--field {tp}.{name}: {what} field cannot be plotted, only numbers and booleans"
                f" (export it instead: mrm-hil export LOG --format csv --topic {tp})"
            )
        if index is not None and not f.repeated:
            raise ConfigError(f"--field {tp}.{name}[{index}]: {name} is not a repeated field")
        if tp not in columns:
            columns[tp] = log.columns(tp)
        width = _width(columns[tp][name]) if f.repeated else 0
        if index is not None and index >= max(width, f.size):
            raise ConfigError(f"--field {tp}.{name}[{index}]: index out of range (size {max(width, f.size)})")
        if f.repeated and index is None:
            groups.append([(tp, f, i) for i in range(width)] or [(tp, f, None)])
        else:
            groups.append([(tp, f, index)])
    result = PlotResult(Path(out_dir) if out_dir is not None else default_out_dir(log.path))
    if skipped:
        result.notes.append(f"{default_topic}: not plotted (text or bytes, not numbers): {', '.join(skipped)}")
    output_folder(result.out_dir, f"figures to {result.out_dir}")
    session = _FieldsSession(log)
    if one_file:
        panels = [p for g in groups for p in g]
        names = "-".join(_slug(tp, f.name, i) for tp, f, i in panels[:4])
        if len(panels) > 4:
            names += f"-and-{len(panels) - 4}-more"
        _draw_fields(session, columns, panels, result.out_dir / f"fields-{names}.png", result)
    else:
        for g in groups:
            tp, f, _ = g[0]
            _draw_fields(session, columns, g, result.out_dir / f"{_slug(tp, f.name, None)}.png", result)
    result.elapsed_s = time.perf_counter() - t0
    return result


def _width(col: Any) -> int:
    a = np.asarray(col)
    if a.ndim == 2:
        return int(a.shape[1])
    return max((len(v) for v in col), default=0)


def _slug(topic: str, name: str, index: int | None) -> str:
    text = f"{topic.strip('/')}_{name}" + (f"{index}" if index is not None else "")
    return re.sub(r"[^A-Za-z0-9_]+", "_", text)


def _draw_fields(session, columns, panels, out: Path, result: PlotResult) -> None:
    fig, axes = _figure(len(panels), height_per_panel=1.9)
    for ax, (tp, f, index) in zip(axes, panels):
        cols = columns[tp]
        tcol = cols.get("t_ns", cols.get("timestamp_ns", cols["log_time_ns"]))
        t = np.asarray(tcol, dtype=np.int64) * 1e-9
        label = f"{tp}.{f.name}" + (f"[{index}]" if index is not None else "")
        unit = f" ({_unit_text(f.unit)})" if f.unit else ""
        raw = cols[f.name]
        data = np.asarray(raw.tolist() if raw.dtype == object else raw, dtype=float)
        y = data[:, index] if index is not None else data
        note = None
        if _all_nan(y):
            note = f"{label} is all NaN: nothing to draw"
            result.notes.append(note)
        elif f.kind == "bool":  # a flag: 0/1 steps, labelled
            ax.step(t, y, where="post", color=_C["measured"], lw=1.1)
            ax.set_yticks([0, 1], ["false", "true"], fontsize=8)
            ax.set_ylim(-0.15, 1.15)
        elif f.kind in ("int64", "uint64", "uint32") and len(levels := np.unique(y[np.isfinite(y)])) <= _MAX_LEVELS:
            # few distinct integers (CAN ids, dlc, counters that rarely move): one dot per record,
            # not a line zig-zagging between interleaved values
            if f.name == "arbitration_id" and len(levels) <= 16:  # an identifier: one evenly spaced row each
                ax.plot(t, np.searchsorted(levels, y), ls="none", marker="|", ms=4, mew=0.6, color=_C["measured"])
                ax.set_yticks(range(len(levels)), [f"0x{int(v):03X}" for v in levels], fontsize=7)
                ax.set_ylim(-0.6, len(levels) - 0.4)
            else:
                ax.plot(t, y, ls="none", marker="|", ms=4, mew=0.6, color=_C["measured"])
                from matplotlib.ticker import MaxNLocator

                ax.yaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
        else:
            _line(ax, t, y, color=_C["measured"], lw=1.0)
        _decorate(session, ax, f"{label}{unit}", note, shade=False)
        ax.yaxis.label.set_size(9)
    axes[-1].set_xlabel("session time (s)")
    _save(fig, session, "Fields over time", out, result)


class _FieldsSession:
    """The title and (no) shading of a field plot: works on logs without /cycle too."""

    run_span = None

    def __init__(self, log: LogFile) -> None:
        self.log = log
        self.meta = log.session

    @property
    def title(self) -> str:
        m = self.meta
        if "profile_name" not in m:
            return f"{self.log.path.name} ({m.get('producer', 'no session metadata')})"
        mode = "lock-step" if m.get("lockstep") == "true" else "real time"
        return f"{m.get('profile_name')} · controller {m.get('controller', '?')} · seed {m.get('seed', '?')} · {mode} · {self.log.path.name}"
