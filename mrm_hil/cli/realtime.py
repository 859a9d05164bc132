"""CLI commands of the real-time path: `mrm-hil emulate` and `mrm-hil bench`.

register(app) adds them to the main typer app (cli.py calls it once).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer


def register(app: typer.Typer) -> None:
    from mrm_hil.cli.app import PROFILE_HELP, _fail, handles_errors
    from mrm_hil.control.registry import help_text

    @app.command()
    @handles_errors
    def emulate(
        profile: str = typer.Argument(..., help=PROFILE_HELP),
        bus: Optional[str] = typer.Option(
            None, "--bus", help="INTERFACE[:CHANNEL]: udp_multicast[:GROUP[:PORT]], socketcan:vcan0, ... (default: the profile's)."
        ),
        fault: List[str] = typer.Option([], "--fault", help="KIND[:key=value,...] (repeatable); at= counts from the host session's start."),
        truth: Optional[Path] = typer.Option(None, "--truth", help="Write ground truth (/truth, /events) to this MCAP file."),
        seed: int = typer.Option(0, "--seed", help="Seeds the human, the sensor noise and fault timing."),
        duration: Optional[float] = typer.Option(None, "--duration", "-d", help="Stop after S seconds (default: until Ctrl-C)."),
        rate: Optional[float] = typer.Option(None, "--rate", help="Control rate in Hz the modules expect (as the host's --rate)."),
        no_human: bool = typer.Option(False, "--no-human", help="No human at the hand."),
        timer_slack: bool = typer.Option(False, "--timer-slack", help="Timer slack 1 ns."),
        cpu: Optional[int] = typer.Option(None, "--cpu", min=0, help="Pin to this CPU."),
        fifo: Optional[int] = typer.Option(None, "--fifo", min=1, max=99, help="SCHED_FIFO priority."),
        json_out: bool = typer.Option(False, "--json", help="Print the end summary as one JSON object on stdout."),
    ) -> None:
        """The emulated modules of PROFILE as their own process on a CAN bus, until Ctrl-C.

        They run in real time until stopped (Ctrl-C / SIGTERM: clean stop, exit 0). `mrm-hil run PROFILE --bus ...` drives it."""
        from mrm_hil.config import load_profile
        from mrm_hil.emulator.process import EmulateOptions, Emulator, describe_result
        from mrm_hil.fault_specs import parse_fault
        from mrm_hil.errors import ConfigError
        from mrm_hil.io.realtime import RealtimeOptions
        from mrm_hil.io.transport import parse_bus_spec

        prof = load_profile(profile)
        if rate is not None:
            prof = prof.with_overrides(control={"rate_hz": rate})
        faults = tuple(parse_fault(f) for f in fault)
        interface = parse_bus_spec(bus)[0] if bus else prof.bus.interface
        if interface == "virtual":
            # python-can's virtual bus lives inside one process: an emulator process on it would run
            # alone until stopped, unreachable by any host (Emulator() itself serves in-process tests)
            shown = f"--bus {bus}" if bus else f"the profile's bus (virtual:{prof.bus.channel})"
            raise ConfigError(f"{shown}: an in-process virtual bus no other process can reach; give --bus, "
                              "e.g. --bus udp_multicast or --bus socketcan:vcan0")
        options = EmulateOptions(
            bus=bus,
            faults=faults,
            truth_path=truth,
            seed=seed,
            duration_s=duration,
            human=False if no_human else None,
            realtime=RealtimeOptions(fifo_priority=fifo, cpu=cpu, timer_slack_1ns=timer_slack),
        )
        from mrm_hil.cli.prepare import prepare_kernels

        prepare_kernels()  # before the modules answer: no real-time cycle compiles
        result = Emulator(prof, options).run()
        if json_out:
            typer.echo(json.dumps(result.as_dict()))
        typer.echo(describe_result(result), err=True)
        if result.exit_code != 0:
            _fail(result.reason, result.exit_code)

    @app.command()
    @handles_errors
    def bench(
        duration: float = typer.Option(4.0, "--duration", "-d", help="Seconds of each real-time session."),
        buses: str = typer.Option("virtual,udp_multicast", "--buses", help="Comma-separated: virtual, udp_multicast."),
        controller: str = typer.Option("proposed", "--controller", "-c", help=f"Controller of the sessions: {help_text()}"),
        lockstep_s: Optional[float] = typer.Option(None, "--lockstep-s", help="Simulated seconds of each lock-step run (0: skip; default 3, with --lockstep 5)."),
        lockstep_profiles: str = typer.Option("mrm2,mrm3", "--lockstep-profiles", help="Comma-separated profiles of the lock-step runs, side by side (e.g. mrm2,mrm2-cia402: a protocol against mrmcan)."),
        session_profile: str = typer.Option("mrm2-vm", "--session-profile", help="Profile of the real-time sessions (its protocol's host work per cycle)."),
        wake_cycles: int = typer.Option(3000, "--wake-cycles", help="Periods of each wake-lateness method."),
        soak: float = typer.Option(0.0, "--soak", help="Also run a SOAK-second udp_multicast session against an emulator process (e.g. 60)."),
        soak_profile: str = typer.Option("mrm2-vm", "--soak-profile", help="Profile of the soak session."),
        soak_controller: Optional[str] = typer.Option(None, "--soak-controller", help="Controller of the soak (default: --controller)."),
        soak_rate: Optional[float] = typer.Option(None, "--soak-rate", help="Control rate of the soak in Hz (default: the profile's)."),
        spin_window: Optional[float] = typer.Option(None, "--spin-window", help="Spin window of the sessions in s (default: the profile's; >= the period: never sleep)."),
        port: int = typer.Option(47610, "--port", help="First UDP port the benchmark uses (loopback multicast)."),
        out: Optional[Path] = typer.Option(None, "--out", help="Also append the JSON line to this file."),
        lockstep: Optional[str] = typer.Option(None, "--lockstep", help="Only where a lock-step cycle's time goes: "
                                               "comma-separated profiles, one sampled session each (--lockstep-s "
                                               "simulated seconds, 5 if not given), a table per run."),
    ) -> None:
        """The timing benchmark: one JSON line on stdout, a table on stderr.

        Measures the real-time path: wake lateness (sleep-then-spin vs plain sleep), compute
        per cycle against the bus I/O floor, logging cost, lock-step speed (2 and 3 joints), for
        the virtual and udp_multicast buses; with --soak, a long session against an emulator
        process (records lost, stalls). One JSON line on stdout, a table on stderr. With
        --lockstep PROFILE: only a sampling profile of a lock-step session of each profile (the
        parts of the cycle: host measurement, estimator and controller, codec, bus, emulator plant,
        the log's hand-over, the writer process's own CPU), with the pure-Python reference figure."""
        from mrm_hil.tools.bench import render_report, run_benchmark
        from mrm_hil.errors import LogError
        from mrm_hil.outputs import output_folder

        names = tuple(b.strip() for b in buses.split(",") if b.strip())
        if out is not None:  # before minutes of benchmark whose line would have nowhere to go
            if out.is_dir():
                raise LogError(f"--out {out}: is a folder; give the file to append the JSON line to")
            output_folder(out.parent, f"--out {out}")
        from mrm_hil.cli.prepare import prepare_kernels

        prepare_kernels()  # a cold cache's compile time is not the benchmark's
        if lockstep is not None:
            from mrm_hil.config import load_profile
            from mrm_hil.control.registry import spec
            from mrm_hil.errors import ConfigError
            from mrm_hil.tools.cycle_profile import profile_lockstep, render_profile

            profiles = [p.strip() for p in lockstep.split(",") if p.strip()]
            if not profiles:
                raise ConfigError("--lockstep: give at least one profile")
            if lockstep_s is not None and not lockstep_s > 0:
                raise ConfigError(f"--lockstep-s: {lockstep_s:g}: a sampled run needs some simulated time (> 0)")
            for name in profiles:
                load_profile(name)  # a bad name before minutes of runs (exit 2)
            spec(controller)  # an unknown controller, likewise
            seconds = 5.0 if lockstep_s is None else lockstep_s
            reports = [profile_lockstep(name, controller, seconds) for name in profiles]
            line = json.dumps({"benchmark": "mrm-hil bench --lockstep", "runs": reports}, allow_nan=False, default=str)
            typer.echo(line)
            if out is not None:
                try:
                    with open(out, "a") as f:
                        f.write(line + "\n")
                except OSError as e:
                    raise LogError(f"cannot write --out {out}: {e.strerror or e}") from None
            for report in reports:
                typer.echo(render_profile(report), err=True)
            return
        report = run_benchmark(
            duration_s=duration, buses=names, controller=controller, lockstep_s=3.0 if lockstep_s is None else lockstep_s,
            lockstep_profiles=tuple(p.strip() for p in lockstep_profiles.split(",") if p.strip()), session_profile=session_profile,
            wake_cycles=wake_cycles, soak_s=soak, soak_profile=soak_profile, port=port, soak_controller=soak_controller,
            soak_rate_hz=soak_rate, spin_window_s=spin_window, progress=lambda line: print(f"bench: {line}", file=sys.stderr, flush=True),
        )
        line = json.dumps(report, allow_nan=False, default=str)
        typer.echo(line)
        if out is not None:
            try:
                with open(out, "a") as f:
                    f.write(line + "\n")
            except OSError as e:  # the line is on stdout already: nothing is lost
                raise LogError(f"cannot write --out {out}: {e.strerror or e}") from None
        typer.echo(render_report(report), err=True)
