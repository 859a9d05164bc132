"""Live status of a running session, drawn off the control path; and the end-of-run summary.

Session calls its status_sink every `status_every` cycles (100: 10 Hz at 1 kHz) from the control
thread. Drawing a rich table costs ~1.5 ms of Python (measured here), and a drawing thread would
hold the GIL for that long while the control thread waits to wake: an overrun four times a second.
So the sink only serializes the status (one JSON line, ~10-20 us) and writes it, non-blocking, to
a pipe; a small renderer process (rich.live) draws it. A full pipe drops the update (counted),
never blocks; a dead renderer turns the display off, never the session. The renderer ignores
SIGINT/SIGTERM (Ctrl-C reaches the whole process group): it draws until the session closes the
pipe, then leaves the last frame on screen.

    with LiveStatus(title="mrm2 / proposed / virtual") as live:
        result = Session(profile, options, status_sink=live.sink).run()

`live_status(enabled, ...)` gives the same context with `.sink` None when disabled.
print_run_summary(summary) is a fuller end-of-run table than summary.print_summary (timing from
the log, grouped sections, no duplicated rows).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from typing import IO, Iterator

__all__ = ["LiveStatus", "live_status", "format_status", "print_run_summary", "run_summary"]


class LiveStatus:
    def __init__(self, title: str = "mrm-hil", *, stream: str = "stdout", refresh_hz: float = 4.0,
                 python: str | None = None):
        if stream not in ("stdout", "stderr"):
            raise ValueError("stream must be 'stdout' or 'stderr'")
        self.title = title
        self.stream = stream
        self.refresh_hz = refresh_hz
        self._python = python or sys.executable
        self._proc: subprocess.Popen | None = None
        self._fd: int | None = None
        self.updates = 0
        self.dropped_updates = 0
        self.error: str | None = None

    # the control thread's side ----------------------------------------------------------
    def sink(self, status: dict) -> None:
        """Session's status_sink: serialize and hand over; never blocks, never raises."""
        fd = self._fd
        if fd is None:
            return
        try:
            line = json.dumps(status, separators=(",", ":"), default=_jsonable)
            os.write(fd, line.encode() + b"\n")
            self.updates += 1
        except BlockingIOError:
            self.dropped_updates += 1
        except (OSError, TypeError, ValueError) as e:
            self.error = f"live status off: {e}"
            self._close_fd()

    # lifecycle ---------------------------------------------------------------------------
    def start(self) -> "LiveStatus":
        out = sys.stdout if self.stream == "stdout" else sys.stderr
        try:
            out.flush()
            self._proc = subprocess.Popen(
                [self._python, "-c", "from mrm_hil.cli.live import _renderer_main; _renderer_main()",
                 self.title, str(self.refresh_hz)],
                stdin=subprocess.PIPE, stdout=out.fileno(), stderr=subprocess.DEVNULL, close_fds=True,
            )
            self._fd = self._proc.stdin.fileno()
            os.set_blocking(self._fd, False)
        except (OSError, ValueError) as e:  # no fileno (captured output), no interpreter, ...
            self.error = f"live status off: {e}"
            self._proc = None
            self._fd = None
        return self

    def stop(self, timeout_s: float = 3.0) -> None:
        self._close_fd()
        if self._proc is not None:
            try:
                self._proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc = None

    def _close_fd(self) -> None:
        if self._proc is not None and self._proc.stdin is not None:
            try:
                self._proc.stdin.close()
            except OSError:
                pass
        self._fd = None

    def __enter__(self) -> "LiveStatus":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


@contextlib.contextmanager
def live_status(enabled: bool, title: str = "mrm-hil", *, stream: str = "stdout") -> Iterator[LiveStatus | None]:
    """A LiveStatus when enabled, else None (pass `.sink if live else None` to the Session)."""
    if not enabled:
        yield None
        return
    live = LiveStatus(title, stream=stream)
    with live:
        yield live


def _jsonable(value):
    if hasattr(value, "value"):  # enums
        return value.value
    if isinstance(value, (set, tuple)):
        return list(value)
    return str(value)


# ------------------------------------------------------------------------- the renderer
def format_status(status: dict, rate_hz: float | None, late_max_us: float | None) -> dict[str, str]:
    """The cells of the live table (pure; the renderer and tests use it)."""
    force = status.get("force_n")
    lost = status.get("feedback_lost") or []
    return {
        "state": str(status.get("state", "?")),
        "cycles": str(status.get("cycles", "")),
        "Hz": "-" if rate_hz is None else f"{rate_hz:.0f}",
        "late us": _us(status.get("wake_lateness_us")),
        # the runtime's worst lateness since its last status when it sends one, else the worst of the snapshots
        "max late": _us(status["wake_lateness_max_us"]) if status.get("wake_lateness_max_us") is not None
        else ("-" if late_max_us is None else _us(late_max_us)),
        "compute us": _us(status.get("compute_us")),
        "overruns": str(status.get("overruns", "")),
        "force N": "-" if force is None else f"{force:.2f}",
        "fb lost": ",".join(str(x) for x in lost) or "-",
    }


def _us(value) -> str:
    if value is None:
        return "-"
    return f"{value:.0f}" if value >= 100 else f"{value:.1f}"


def _renderer_main() -> None:
    """The renderer process: JSON status lines on stdin -> a rich.live table on stdout."""
    import select
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from rich.console import Console
    from rich.live import Live
    from rich.table import Table

    title = sys.argv[1] if len(sys.argv) > 1 else "mrm-hil"
    refresh_s = 1.0 / float(sys.argv[2]) if len(sys.argv) > 2 else 0.25
    console = Console()
    fd = sys.stdin.fileno()
    buf = b""
    last: dict | None = None
    history: list[tuple[float, int, float]] = []  # (monotonic s, cycles, lateness us) for rate / max

    def render() -> Table:
        table = Table(title=title, expand=False)
        rate = late_max = None
        if len(history) >= 2:
            (t0, c0, _), (t1, c1, _) = history[0], history[-1]
            rate = (c1 - c0) / (t1 - t0) if t1 > t0 else None
            late_max = max(x for _, _, x in history)
        cells = format_status(last or {}, rate, late_max) if last else {"state": "starting"}
        for name in cells:
            table.add_column(name, justify="right" if name not in ("state",) else "left")
        table.add_row(*cells.values())
        return table

    with Live(render(), console=console, auto_refresh=False, transient=False) as live:
        next_draw = 0.0
        eof = False
        while not eof:
            ready = select.select([fd], [], [], refresh_s)[0]
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    eof = True
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    try:
                        last = json.loads(line)
                    except ValueError:
                        continue
                    now = time.monotonic()
                    history.append((now, int(last.get("cycles", 0)), float(last.get("wake_lateness_us") or 0.0)))
                    while history and history[0][0] < now - 1.0:
                        history.pop(0)
            now = time.monotonic()
            if now >= next_draw or eof:
                live.update(render(), refresh=True)
                next_draw = now + refresh_s


# ------------------------------------------------------------------------- the summary
def run_summary(summary: dict, report: dict | None = None) -> dict:
    """summary.session_summary(result) plus timing from the log's inspect report (if given)."""
    out = dict(summary)
    if report:
        for key in ("wake_lateness_us", "compute_us", "gap_count", "duration_s", "topics"):
            if key in report:
                out[key] = report[key]
    return out


def print_run_summary(summary: dict, file: IO[str] | None = None) -> None:
    """The end-of-run table: outcome, loop timing, bus and safety counters, log, metrics."""
    from rich.console import Console
    from rich.table import Table

    stats = summary.get("stats", {})
    table = Table(title="mrm-hil session", show_header=False)
    table.add_column("", style="bold")
    table.add_column("", overflow="fold")  # paths whole (wrapped), never cut with an ellipsis

    def section(name: str) -> None:
        table.add_row(f"[dim]{name}[/dim]", "")

    section("outcome")
    table.add_row("state", f"{summary.get('state')} (exit {summary.get('exit_code')})")
    if summary.get("reason"):
        table.add_row("reason", str(summary["reason"]))
    section("loop")
    table.add_row("cycles", str(summary.get("cycles")))
    table.add_row("skipped periods", str(summary.get("skipped_periods")))
    for key, label in (("wake_lateness_us", "wake lateness us"), ("compute_us", "compute us")):
        if key in summary:
            value = summary[key]
            table.add_row(label, ", ".join(f"{k} {v:.1f}" for k, v in value.items()) if isinstance(value, dict) else str(value))
    section("bus and safety")
    for key in ("feedback_lost", "frames_rejected", "crc_errors", "implausible_samples", "torque_saturated_cycles",
                "nonfinite_outputs", "max_estimated_force_n"):
        if key in stats:
            table.add_row(key.replace("_", " "), format_value(stats[key]))
    section("log")
    table.add_row("path", str(summary.get("log")))
    table.add_row("dropped records", str(summary.get("dropped_records")))
    if summary.get("calibration"):
        table.add_row("calibration table", str(summary["calibration"]))
    metrics = summary.get("metrics") or {}
    if metrics:
        section("metrics")
        for key, value in metrics.items():
            table.add_row(key, format_value(value))
    Console(file=file).print(table)


def format_value(value) -> str:
    """A figure as the summaries print it: floats to 4 significant digits, lists joined."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return ", ".join(format_value(v) for v in value)
    return str(value)

