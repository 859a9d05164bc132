"""The session commands of the mrm-hil CLI: run, inspect, busload, profile check."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import List, Optional

import typer

from mrm_hil.cli.app import PROFILE_HELP, _fail, app, handles_errors, profile_app
from mrm_hil.control.registry import help_text as _controller_help


def _default_log_path(profile_name: str, controller: str) -> Path:
    """logs/<profile>-<controller>-<time>.mcap, with -2, -3, ... when a run of the same second
    has it already (a log is never overwritten; an explicit --log that exists is refused)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    controller = controller.replace(":", "-")  # a plugin's MODULE:ATTR
    path = Path("logs") / f"{profile_name}-{controller}-{stamp}.mcap"
    n = 1
    while path.exists():
        n += 1
        path = Path("logs") / f"{profile_name}-{controller}-{stamp}-{n}.mcap"
    return path


@app.command()
@handles_errors
def run(
    profile: str = typer.Argument(..., help=PROFILE_HELP),
    controller: Optional[str] = typer.Option(None, "--controller", "-c", help=_controller_help()),
    duration: Optional[float] = typer.Option(None, "--duration", "-d", help="Run time in s (after enabling)."),
    rate: Optional[float] = typer.Option(None, "--rate", help="Control rate in Hz (default: the profile's control.rate_hz)."),
    spin_window: Optional[float] = typer.Option(
        None, "--spin-window", help="Seconds the loop spins before each deadline instead of sleeping (default: the "
        "profile's control.spin_window_s; >= the period: it never sleeps, see docs/TARGETS.md 'Busy wait').",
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
    from mrm_hil.config import check_duration, check_seed
    from mrm_hil.control.registry import load_profile, spec
    from mrm_hil.fault_specs import parse_fault
    from mrm_hil.outputs import output_folder
    from mrm_hil.io.realtime import RealtimeOptions
    from mrm_hil.host.session import Session, SessionOptions

    prof = load_profile(profile)
    if rate is not None:
        prof = prof.with_overrides(control={"rate_hz": rate})
    if spin_window is not None:
        prof = prof.with_overrides(control={"spin_window_s": spin_window})
    if controller is not None:
        spec(controller, f"--controller {controller!r}")  # unknown, or a plugin that fails to load: exit 2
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
    from mrm_hil.host.session import session_emulates

    from mrm_hil.cli.prepare import prepare_session

    table = prepare_session(prof, name, session_emulates(prof, options))
    from mrm_hil.cli.live import live_status

    title = f"{prof.name} / {name} / {bus or prof.bus.interface}"
    with live_status(live, title, stream="stderr" if json_out else "stdout") as live_display:
        result = Session(prof, options, status_sink=live_display.sink if live_display else None).run()
    from mrm_hil.cli.summary import session_summary

    summary = session_summary(result)
    summary["calibration"] = str(table) if table is not None else None
    if json_out:
        typer.echo(json.dumps(summary))
    else:
        from mrm_hil.cli.summary import print_summary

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
    """Summarize a session log: topics, time span, gaps, timing, faults, final state, the method's metrics."""
    from mrm_hil.tools.metrics import inspect_log

    report = inspect_log(log, truth)
    if json_out:
        typer.echo(json.dumps(report, allow_nan=False, default=str))
        return
    from mrm_hil.cli.summary import print_inspect

    print_inspect(report)


@app.command()
@handles_errors
def busload(profile: str = typer.Argument(..., help=PROFILE_HELP)) -> None:
    """Worst-case CAN bus load of a profile's cycle, every frame counted."""
    from mrm_hil.host.busload import profile_busload, render_busload

    typer.echo(render_busload(profile_busload(profile)))


@profile_app.command("check")
@handles_errors
def profile_check(profile: str = typer.Argument(..., help=PROFILE_HELP)) -> None:
    """Validate a profile as `run` would and print it resolved: every default filled in, the
    gains every controller runs with (in its controllers table), then the protocol and bus load,
    the controller in use, where each gain comes from, the calibration table, and its hash."""
    from mrm_hil import calibration as cal
    from mrm_hil.host.busload import busload_of, check_busload
    from mrm_hil.control.registry import load_profile, spec
    from mrm_hil.protocol.registry import load_protocol
    from mrm_hil.calibration import auto_calibration_allowed
    from mrm_hil.control.gains import gains_table

    from mrm_hil.emulator.integrity import check_plant

    prof = load_profile(profile)  # an unknown protocol or controller, a node id it cannot carry: ConfigError (exit 2)
    check_plant(prof, profile)  # the emulated arm must integrate (run refuses it when it emulates)
    protocol = load_protocol(prof.bus.protocol)  # a plugin that fails to load: ProtocolError (exit 3), as run
    warning = check_busload(prof)  # above 100 %: refused, as run refuses it
    gains = _check_gains(prof)
    data = prof.model_dump(mode="json")
    data["controllers"] = {name: gains_table(rows) for name, rows in gains.items()}
    typer.echo(json.dumps(data, indent=2))
    if prof.extends:
        typer.echo(f"extends: {prof.extends}")
    load = busload_of(prof).load_fraction
    typer.echo(f"protocol: {protocol.name} v{getattr(protocol, 'version', '?')}, worst-case bus load {load:.1%}"
               + (f" ({warning})" if warning else ""))
    if prof.urdf_path is not None:
        from mrm_hil.model.urdf_model import urdf_report

        for line in urdf_report(prof):
            typer.echo(line)
    name = prof.control.controller
    entry = spec(name)
    typer.echo(f"controller in use: {name} (control.controller; `run --controller` overrides it): {entry.description}")
    for controller, rows in gains.items():
        given = [g.key for g in rows if g.source == "profile"]
        follows = [f"{g.key} = {g.source}" for g in rows if g.source not in ("profile", "default")]
        automatic = [g.key for g in rows if g.value is None]
        rest = len(rows) - len(given) - len(follows) - len(automatic)
        parts = [f"from the profile: {', '.join(given) if given else 'none'}"] + follows
        parts += [f"{key} automatic" for key in automatic] + [f"defaults: {'the other ' if given or follows else 'all '}{rest}"]
        typer.echo(f"gains of {controller}: {'; '.join(parts)}")
    path, found = cal.calibration_path(prof), cal.find_table(prof)
    if found is not None:
        if entry.needs_table:
            cal.load_calibration(prof, found)  # a table run would refuse (another plant, unreadable)
        state = "exists" if found == path else f"missing; {found}, of the same plant, is used"
    elif not entry.needs_table:
        state = f"missing ({name} needs none)"
    elif auto_calibration_allowed(prof, None):
        state = f"missing: the first session on the emulated arm calibrates it (or `mrm-hil calibrate {prof.name}`)"
    else:
        state = f"missing: `mrm-hil run` refuses to start without it; run `mrm-hil calibrate {prof.name}` first"
    typer.echo(f"calibration table: {path} ({state})")
    typer.echo(f"profile {prof.name}: valid, {prof.n_joints} joints, hash {prof.hash}, plant hash {prof.plant_hash}")


def _check_gains(prof):
    """Every controller's gains as `run --controller NAME` resolves them (registry.controller_gains),
    refusing what run refuses: a bad [controllers.NAME] table, and the controller in use on an
    arm it cannot drive (the registry's check)."""
    from mrm_hil.control.registry import check, controller_gains

    gains = controller_gains(prof)  # the ConfigError of run for a table it refuses
    check(prof.control.controller, prof)
    return gains
