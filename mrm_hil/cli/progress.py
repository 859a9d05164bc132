"""Progress of the CLI's long waits (compiling kernels, calibrating, experiment sessions, export).

On a terminal: a rich progress line on stderr (spinner, bar, elapsed and remaining time), gone
when the wait ends. Anywhere else (a pipe, a file, CI, a test): nothing, or for a wait nothing
else reports (compiling) its first and last line, so logs stay short and errors stay one line.
stdout is left to the command's output.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TextIO


def is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def say(message: str) -> None:
    """One line on stderr, as every mrm-hil message: ``mrm-hil: <message>``."""
    sys.stderr.write(f"mrm-hil: {message}\n")
    sys.stderr.flush()


#: update(completed, description=None, total=None): how far the wait is, in the unit of its total.
Update = Callable[..., None]


@contextmanager
def progress(description: str, total: float | None = None, *, done: str | None = None, say_always: bool = False,
             show_after_s: float = 0.0, redirect_stdout: bool | None = None, unit: str = "",
             stream: TextIO | None = None) -> Iterator[Update]:
    """A progress display for one wait of ``total`` units (None: unknown, a spinner only).

    Off a terminal nothing is shown unless ``say_always`` (for a wait nothing else reports: then
    the description is said when it starts and ``done`` with its wall time when it ends). On a
    terminal the bar appears once the wait has taken ``show_after_s`` (a quick one shows
    nothing). Lines printed to stdout meanwhile go above the bar when stdout is the same terminal
    (``redirect_stdout``: None decides so); an export to stdout passes False, its bytes untouched.
    ``stream``: the display's stream (stderr; tests give their own)."""
    out = stream if stream is not None else sys.stderr
    live = is_terminal(out)
    t0 = time.perf_counter()
    state: dict[str, Any] = {"bar": None, "task": None, "total": None}
    if not live and say_always:
        say(description)

    def start(completed: float, total_now: float | None, text: str) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        columns = [SpinnerColumn(), TextColumn("{task.description}")]
        if total_now is not None:
            columns += [BarColumn(), TextColumn("{task.percentage:>3.0f}%")]
            if unit:
                columns.append(TextColumn(f"{{task.completed:.0f}}/{{task.total:.0f}} {unit}"))
            columns += [TextColumn("eta"), TimeRemainingColumn()]
        columns.append(TimeElapsedColumn())
        redirect = is_terminal(sys.stdout) if redirect_stdout is None else redirect_stdout
        bar = Progress(*columns, console=Console(file=out), transient=True, redirect_stdout=redirect,
                       redirect_stderr=stream is None)
        bar.start()
        state["bar"], state["task"], state["total"] = bar, bar.add_task(_plain(text), total=total_now, completed=completed), total_now

    current = {"text": description, "total": total}

    def update(completed: float, description: str | None = None, total: float | None = None) -> None:
        if description is not None:
            current["text"] = description
        if total is not None:
            current["total"] = total
        if not live:
            return
        if state["bar"] is not None and state["total"] is None and current["total"] is not None:
            state["bar"].stop()  # a total known only now: the bar's columns need it from the start
            state["bar"] = None
        if state["bar"] is None:
            if time.perf_counter() - t0 < show_after_s:
                return
            start(completed, current["total"], current["text"])
        state["bar"].update(state["task"], completed=completed, total=current["total"],
                            description=_plain(current["text"]))

    if live and show_after_s <= 0:
        start(0, total, description)
    try:
        yield update
    finally:
        if state["bar"] is not None:
            state["bar"].stop()
    if done is not None and (state["bar"] is not None or say_always):
        say(f"{done} in {time.perf_counter() - t0:.1f} s")


def _plain(text: str) -> str:
    # rich reads [..] as markup: a profile path or an option text in brackets must show as typed
    from rich.markup import escape

    return escape(text)
