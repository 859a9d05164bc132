"""The method commands of the mrm-hil CLI: calibrate and experiment.

cli.py attaches them with ``from mrm_hil.cli.method import register as _register_method;
_register_method(app)``. Errors map as for every command (mrm_hil.cli.handles_errors): one line
on stderr, exit 2 for a bad profile or argument (ConfigError), 3 bus, 4 when the calibration
session stops on a safety reaction, 5 log.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add the calibrate and experiment commands to the mrm-hil typer app."""
    from mrm_hil.cli.app import PROFILE_HELP, handles_errors
    from mrm_hil.control.registry import interaction_names

    @app.command()
    @handles_errors
    def calibrate(
        profile: str = typer.Argument(..., help=PROFILE_HELP),
        out: Optional[Path] = typer.Option(
            None, "--out", "-o",
            help="Table file (default: the profile's calibration_path, else "
            "$MRM_HIL_CALIBRATION_DIR or ~/.cache/mrm-hil/calibration, as <profile>-<plant_hash>.npz).",
        ),
        bus: Optional[str] = typer.Option(None, "--bus", help="INTERFACE[:CHANNEL] (default: the profile's bus)."),
        log: Optional[Path] = typer.Option(None, "--log", help="Also keep the calibration session's MCAP log here."),
        json_out: bool = typer.Option(False, "--json", help="Print the calibration report as one JSON object."),
    ) -> None:
        """Drive stiffness and the torque table of an arm, from a lock-step sweep without a human.

        Static holds identify each drive's stiffness (against the
        gravity torque), a slow sweep of the handshake workspace records the torque table
        tau_db(q, sgn q_d). Lock-step over the same protocol, homing and emulator as every session."""
        from mrm_hil.calibration import CalibrationStopped, calibration_path, run_calibration, save_calibration
        from mrm_hil.control.registry import load_profile
        from mrm_hil.errors import ConfigError

        prof = load_profile(profile)
        if bus is None and prof.bus.interface != "virtual":
            typer.echo(f"mrm-hil: calibrating the arm on {prof.bus.interface}:{prof.bus.channel}: it will move", err=True)
        path = out or calibration_path(prof)
        if log is not None:
            from mrm_hil.outputs import output_folder

            output_folder(log.parent, f"log {log}")
        progress = (lambda m: typer.echo(f"mrm-hil: {m}", err=True)) if json_out else (lambda m: typer.echo(m))
        from mrm_hil.cli.prepare import prepare_kernels
        from mrm_hil.cli.progress import progress as progress_bar

        prepare_kernels()
        try:
            with progress_bar(f"calibrating {prof.name}", total=1.0) as update:
                result = run_calibration(
                    prof, progress=progress, log_path=log, bus=bus,
                    on_step=lambda t, total, what: update(min(t / total, 1.0), f"calibrating {prof.name}: {what}"),
                )
        except CalibrationStopped as e:  # a requested stop: exit 0, one line, nothing written
            typer.echo(f"mrm-hil: {e}", err=True)
            return
        except ValueError as e:  # the fit's own checks
            raise ConfigError(f"calibration of {prof.name}: {e}") from e
        save_calibration(result.database, path)
        if json_out:
            typer.echo(json.dumps({"table": str(path), **result.info}, default=str))
            return
        for line in result.report_lines():
            typer.echo(line)
        typer.echo(f"table written to {path} (plant hash {prof.plant_hash}); `mrm-hil run {profile}` uses it")

    @app.command()
    @handles_errors
    def experiment(
        profile: str = typer.Argument(..., help=PROFILE_HELP),
        out: Path = typer.Option(Path("experiment"), "--out", "-o", help="Output folder (table, figures, logs)."),
        seed: int = typer.Option(0, "--seed", help="Seed of the human (the same for every controller)."),
        duration: Optional[float] = typer.Option(None, "--duration", "-d", help="Run time per controller in s (default: the profile's)."),
        controller: List[str] = typer.Option(
            [], "--controller", "-c",
            help=f"Only these controllers (repeatable; default {', '.join(interaction_names())}; any registered name or MODULE:ATTR)."
        ),
        recalibrate: bool = typer.Option(False, "--recalibrate", help="Calibrate again even if a table exists."),
        bus: Optional[str] = typer.Option(None, "--bus", help="INTERFACE[:CHANNEL] of the emulated sessions (default: the profile's)."),
    ) -> None:
        """The comparison experiment: proposed vs DRC vs DISMC on the same handshake.

        Calibrates if needed, runs the same emulated handshake (same seed, same human) in
        lock-step with each controller, writes the table (Markdown and CSV) and the figures (PNG)."""
        from mrm_hil.config import check_duration, check_seed
        from mrm_hil.control.registry import check, load_profile
        from mrm_hil.tools.experiment import run_experiment

        prof = load_profile(profile)
        # the sessions check these too, but only after a calibration that may take a minute
        if duration is not None:
            check_duration(duration, "--duration")
        check_seed(seed, "--seed")
        names = tuple(controller) or interaction_names()
        for name in names:  # before a calibration that may take a minute: unknown, a table or arm it refuses
            check(name, prof, f"--controller {name!r}")
        from mrm_hil.cli.prepare import prepare_kernels
        from mrm_hil.cli.progress import progress as progress_bar

        prepare_kernels()
        with progress_bar(f"experiment on {prof.name}: {', '.join(names)}", total=1.0) as update:
            result = run_experiment(
                prof, out, seed=seed, duration_s=duration, controllers=names, recalibrate=recalibrate,
                progress=lambda m: typer.echo(m), bus=bus,
                on_step=lambda done, total, what: update(min(done / total, 1.0), f"experiment: {what}"),
            )
        typer.echo("")
        typer.echo(result.markdown_table())
        typer.echo(f"\nwritten: {', '.join(str(p) for p in result.files)}")
        if result.failed:
            from mrm_hil.errors import SafetyStop

            raise SafetyStop("; ".join(result.failed))
