"""The mrm-hil command line: thin typer commands over the package.

Every command maps the project's errors to a one-line message on stderr and the exit codes of
README's "Exit codes" (2 arguments/profile, 3 bus/driver, 4 safety stop, 5 log); --debug shows tracebacks.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path
from typing import List, Optional

import typer

from mrm_hil.errors import ConfigError, MrmHilError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Hardware-in-the-loop runtime for modular robot manipulators on CAN (emulated arm included).",
    pretty_exceptions_enable=False,
)
profile_app = typer.Typer(no_args_is_help=True, help="Validate and show profiles.")
app.add_typer(profile_app, name="profile")

_DEBUG = {"on": False}


def _fail(message: str, code: int) -> None:
    typer.echo(f"mrm-hil: error: {message}", err=True)
    raise typer.Exit(code)


def handles_errors(fn):
    """One-line errors with the project's exit codes instead of tracebacks."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except MrmHilError as e:
            if _DEBUG["on"]:
                raise
            _fail(str(e), e.exit_code)
        except KeyboardInterrupt:
            _fail("interrupted", 130)

    return wrapper


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks of errors.")) -> None:
    _DEBUG["on"] = debug


def _default_log_path(profile_name: str, controller: str) -> Path:
    """logs/<profile>-<controller>-<time>.mcap, with -2, -3, ... when a run of the same second
    has it already (a log is never overwritten; an explicit --log that exists is refused)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = Path("logs") / f"{profile_name}-{controller}-{stamp}.mcap"
    n = 1
    while path.exists():
        n += 1
        path = Path("logs") / f"{profile_name}-{controller}-{stamp}-{n}.mcap"
    return path


@app.command()
@handles_errors
def run(
    profile: str = typer.Argument(..., help="Profile path or shipped name (mrm2, mrm3)."),
    controller: Optional[str] = typer.Option(None, "--controller", "-c", help="proposed | drc | dismc | pd"),
    duration: Optional[float] = typer.Option(None, "--duration", "-d", help="Run time in s (after enabling)."),
    rate: Optional[float] = typer.Option(None, "--rate", help="Control rate in Hz (default: the profile's control.rate_hz)."),
    spin_window: Optional[float] = typer.Option(
        None, "--spin-window", help="Seconds the loop spins before each deadline instead of sleeping (default: the "
        "profile's control.spin_window_s; >= the period: it never sleeps, see README 'Busy wait').",
    ),
    lockstep: bool = typer.Option(False, "--lockstep/--realtime", help="Deterministic lock-step or real time."),
    bus: Optional[str] = typer.Option(None, "--bus", help="INTERFACE[:CHANNEL], e.g. udp_multicast or socketcan:can0."),
    emulate: Optional[bool] = typer.Option(None, "--emulate/--no-emulate", help="Start the in-process emulator."),
    fault: List[str] = typer.Option([], "--fault", help="KIND[:key=value,...] (repeatable)."),
    log: Optional[Path] = typer.Option(None, "--log", help="MCAP log path (default logs/<profile>-<controller>-<time>.mcap)."),
    seed: int = typer.Option(0, "--seed", help="Seeds the human, the noise and fault timing."),
    no_human: bool = typer.Option(False, "--no-human", help="Run the emulated arm without the human."),
    live: Optional[bool] = typer.Option(
        None, "--live/--no-live", help="Live status while running (default: when stdout is a terminal and not --json)."
    ),
    fifo: Optional[int] = typer.Option(None, "--fifo", min=1, max=99, help="SCHED_FIFO priority."),
    mlock: bool = typer.Option(False, "--mlock", help="mlockall the process."),
    cpu: Optional[int] = typer.Option(None, "--cpu", min=0, help="Pin to this CPU."),
    timer_slack: bool = typer.Option(False, "--timer-slack", help="Timer slack 1 ns."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
) -> None:
    """Run a session: discover, home, enable, run the controller, controlled stop; log to MCAP."""
    from mrm_hil.config import check_duration, check_seed, load_profile
    from mrm_hil.emulator.faults import parse_fault
    from mrm_hil.outputs import output_folder
    from mrm_hil.realtime import RealtimeOptions
    from mrm_hil.runtime import Session, SessionOptions

    prof = load_profile(profile)
    if rate is not None:
        prof = prof.with_overrides(control={"rate_hz": rate})
    if spin_window is not None:
        prof = prof.with_overrides(control={"spin_window_s": spin_window})
    if controller is not None and controller not in ("proposed", "drc", "dismc", "pd"):
        raise ConfigError(f"--controller {controller!r}: choose proposed, drc, dismc or pd")
    # Session() checks these too; here they come before the log's folder is made
    if duration is not None:
        check_duration(duration, "--duration")
    check_seed(seed, "--seed")
    faults = tuple(parse_fault(f) for f in fault)
    name = controller or prof.control.controller
    log_path = log or _default_log_path(prof.name, name)
    output_folder(log_path.parent, f"log {log_path}")
    if live is None:
        live = sys.stdout.isatty() and not json_out
    options = SessionOptions(
        controller=name,
        duration_s=duration,
        lockstep=lockstep,
        bus=bus,
        emulate=emulate,
        faults=faults,
        log_path=log_path,
        seed=seed,
        human=False if no_human else None,
        live_status=live,
        realtime=RealtimeOptions(fifo_priority=fifo, lock_memory=mlock, cpu=cpu, timer_slack_1ns=timer_slack),
    )
    from mrm_hil.live import live_status

    title = f"{prof.name} / {name} / {bus or prof.bus.interface}"
    with live_status(live, title, stream="stderr" if json_out else "stdout") as live_display:
        result = Session(prof, options, status_sink=live_display.sink if live_display else None).run()
    from mrm_hil.summary import session_summary

    summary = session_summary(result)
    if json_out:
        typer.echo(json.dumps(summary))
    else:
        from mrm_hil.summary import print_summary

        print_summary(summary)
    if result.exit_code != 0:
        _fail(result.reason, result.exit_code)


@app.command()
@handles_errors
def inspect(
    log: Path = typer.Argument(..., help="An mrm-hil MCAP log."),
    json_out: bool = typer.Option(False, "--json", help="One JSON object instead of a table."),
    truth: Optional[Path] = typer.Option(None, "--truth", help="The /truth file of a separate `mrm-hil emulate`."),
) -> None:
    """Summarize a session log: topics, time span, gaps, timing, faults, final state, METHOD.md 7 metrics."""
    from mrm_hil.metrics import inspect_log

    report = inspect_log(log, truth)
    if json_out:
        typer.echo(json.dumps(report, allow_nan=False, default=str))
        return
    from mrm_hil.summary import print_inspect

    print_inspect(report)


@app.command()
@handles_errors
def busload(profile: str = typer.Argument(..., help="Profile path or shipped name.")) -> None:
    """Worst-case CAN bus load of a profile's cycle, every frame counted."""
    from mrm_hil.busload import profile_busload, render_busload

    typer.echo(render_busload(profile_busload(profile)))


@profile_app.command("check")
@handles_errors
def profile_check(profile: str = typer.Argument(..., help="Profile path or shipped name.")) -> None:
    """Validate a profile and print it resolved (every default filled in) with its hash."""
    from mrm_hil.config import load_profile

    prof = load_profile(profile)
    _check_gains(prof)
    typer.echo(json.dumps(prof.model_dump(mode="json"), indent=2))
    typer.echo(f"profile {prof.name}: valid, {prof.n_joints} joints, hash {prof.hash}, plant hash {prof.plant_hash}")


def _check_gains(prof) -> None:
    """Refuse every [controllers.NAME] table that `run --controller NAME` would refuse, by the
    check run makes (the names are the model's; keys and values are the controller's)."""
    from mrm_hil.control import make_controller
    from mrm_hil.paper import resolve_gains

    for name in prof.controllers:
        if name == "pd":
            make_controller("pd", prof)  # run's pd is control.JointPdController, with its own two gains
        else:
            resolve_gains(prof, name)


from mrm_hil.cli_realtime import register as _register_rt; _register_rt(app)


from mrm_hil.cli_logs import register; register(app)


from mrm_hil.cli_method import register as _register_method; _register_method(app)
# typer >= 0.2x vendors its own copy of click (and no longer installs click): catch typer's
# exceptions, and a standalone click's too where one is installed and used.
try:
    import click as _click

    _EXITS = tuple({_click.exceptions.Exit, typer.Exit})
    _ABORTS = tuple({_click.exceptions.Abort, typer.Abort})
except ImportError:
    _EXITS = (typer.Exit,)
    _ABORTS = (typer.Abort,)


def main() -> None:
    """Console entry point: usage errors exit 2 with one line, project errors with their codes."""
    try:
        rc = app(standalone_mode=False)  # non-standalone: returns typer.Exit's code, raises the rest
    except _EXITS as e:
        sys.exit(e.exit_code)
    except _ABORTS:
        typer.echo("mrm-hil: aborted", err=True)
        sys.exit(130)
    except MrmHilError as e:
        typer.echo(f"mrm-hil: error: {e}", err=True)
        sys.exit(e.exit_code)
    except Exception as e:  # click's or typer's vendored click's ClickException / UsageError
        if not (hasattr(e, "format_message") and hasattr(e, "exit_code")):
            raise
        usage = any(c.__name__ == "UsageError" for c in type(e).__mro__)
        ctx = getattr(e, "ctx", None)
        sub = ctx.command_path.split(" ", 1)[1] if usage and ctx and " " in ctx.command_path else ""
        hint = f" (see: mrm-hil {sub + ' ' if sub else ''}--help)" if usage else ""
        typer.echo(f"mrm-hil: error: {e.format_message()}{hint}", err=True)
        sys.exit(2 if usage else e.exit_code)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
