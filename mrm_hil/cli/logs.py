"""The log commands of the mrm-hil CLI: plot, export, replay.

cli.py attaches them with ``from mrm_hil.cli.logs import register; register(app)``. Errors are
mapped as for every command (mrm_hil.cli.handles_errors): a one-line message on stderr, exit 2
for arguments (ConfigError), 5 for an unreadable log (LogError). ``replay`` exits 1 when the
replayed session departs from the log (mrm_hil.tools.replay.EXIT_DIFFERS).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add the plot, export and replay commands to the mrm-hil typer app."""
    from mrm_hil.cli.app import handles_errors

    @app.command()
    @handles_errors
    def plot(
        log: Path = typer.Argument(..., help="An mrm-hil MCAP log."),
        out: Optional[Path] = typer.Option(None, "--out", "-o", help="Folder for the PNG files (default <log>-plots/ next to the log)."),
        topic: Optional[str] = typer.Option(None, "--topic", help="Plot the numeric fields of this topic over time (/cycle, /truth, /can); text and bytes fields are left out with a note."),
        field: List[str] = typer.Option([], "--field", "-f", help="Numeric field to plot over time (repeatable): FIELD, FIELD[INDEX] or /TOPIC.FIELD[INDEX], e.g. q_rad, tau_cmd_nm[0], /truth.f_h_n. A text or bytes field (state, /can.data) is refused: export it instead."),
        truth: Optional[Path] = typer.Option(None, "--truth", help="Truth log of a separate emulator process (its /truth)."),
        figure: List[str] = typer.Option([], "--figure", help="Only these standard figures (repeatable): position, tracking_error, torque, force, control_torque, hand_path, timing."),
    ) -> None:
        """PNG figures of a session, or of chosen fields.

        The figures: position vs intention, tracking error, torque vs estimate, force
        with the safe band, control torque, hand path (equal scale in x and y), loop timing. With
        --topic/--field: numeric field(s) over time. Drawn headless (no display needed)."""
        from mrm_hil.tools.plot import FIGURES, plot_fields, plot_session

        if field or topic:
            if figure or truth:
                from mrm_hil.errors import ConfigError

                raise ConfigError("--figure and --truth apply to the standard figures, not to --topic/--field")
            result = plot_fields(log, field, out, topic=topic)
        else:
            result = plot_session(log, out, truth_path=truth, figures=tuple(figure) or FIGURES)
        for path in result.files:
            typer.echo(f"wrote {path}")
        for note in result.notes:
            typer.echo(f"note: {note}")
        typer.echo(f"{len(result.files)} figure(s) in {result.out_dir} ({result.elapsed_s:.1f} s)")

    @app.command()
    @handles_errors
    def export(
        log: Path = typer.Argument(..., help="An mrm-hil MCAP log."),
        format: str = typer.Option(..., "--format", "-F", help="csv (/cycle or --topic) | candump | asc | blf (/can)."),
        out: Optional[str] = typer.Option(None, "--out", "-o", help="Output file (default next to the log: .csv/.log/.asc/.blf); - for stdout (csv, candump)."),
        topic: Optional[str] = typer.Option(None, "--topic", help="CSV: the topic to export (default /cycle)."),
        direction: str = typer.Option("both", "--direction", help="CAN formats: both | rx | tx frames."),
        channel: Optional[str] = typer.Option(None, "--channel", help="candump: interface name (default the logged bus channel); asc/blf: channel number (default 1)."),
        time_base: str = typer.Option("session", "--time", help="session (s since the session start) | wall (adds the logged wall-clock start; real-time logs)."),
        units_row: bool = typer.Option(False, "--units-row/--no-units-row", help="CSV: add a second header row with the units (rad, N*m). Off by default: the column names already carry them (q_rad, tau_cmd_nm), and one header row is what pandas.read_csv and spreadsheets expect."),
    ) -> None:
        """Export a log: /cycle (or --topic) as CSV, /can as a candump log, Vector ASC or BLF.

        CSV: one header row (names with their units: q_rad[0], tau_cmd_nm[1], t_ns), then one
        row per record (numbers, bools as 1/0; a text field such as state stays text). An export
        that takes more than a second shows a progress bar on stderr when stderr is a terminal."""
        from mrm_hil.tools.export import STDOUT, export_log
        from mrm_hil.cli.progress import progress

        # the bar never redirects stdout: it may be the export itself (--out -)
        with progress(f"export {log.name}", show_after_s=1.0, redirect_stdout=False, unit="records") as update:
            result = export_log(
                log, format, out, topic=topic, units_row=units_row, direction=direction, channel=channel,
                time_base=time_base, progress=lambda done, total: update(done, total=total),
            )
        if result.path != STDOUT:
            what = "rows" if result.format == "csv" else "frames"
            typer.echo(
                f"wrote {result.path}: {result.rows} {what} of {result.topic} as {result.format}"
                f" ({result.elapsed_s:.2f} s, {result.rate_per_s:,.0f} {what}/s)"
            )
        if result.log_damage is not None:  # on stderr: standard output may be the export itself
            typer.echo(
                f"mrm-hil: warning: {log} is not a finished log, the export holds what it reads: {result.log_damage}",
                err=True,
            )

    @app.command()
    @handles_errors
    def replay(
        log: Path = typer.Argument(..., help="An mrm-hil MCAP log."),
        set_: List[str] = typer.Option([], "--set", help="What-if: override a profile value, KEY.PATH=VALUE (repeatable), e.g. controllers.pd.stiffness_nm_per_rad=300."),
        json_out: bool = typer.Option(False, "--json", help="One JSON object instead of the table."),
    ) -> None:
        """Re-run a log's feedback through the host and compare every cycle with the log.

        Feeds the logged feedback frames back through the runtime (decoding, supervision, estimator,
        controller) and compare every recomputed /cycle record and sent frame with the log.
        Exit 0: identical (a lock-step log replays bit for bit); 1: the replay differs (the first
        differing cycle and field are reported); 2: bad --set, or a logged controller the registry
        cannot rebuild (an injected one, a plugin not importable here); 5: unreadable log."""
        from mrm_hil.cli.prepare import prepare_kernels
        from mrm_hil.tools.replay import render_report, replay_log

        prepare_kernels()
        report = replay_log(log, set_)
        if json_out:
            typer.echo(json.dumps(report.to_dict(), allow_nan=False))
        else:
            typer.echo(render_report(report))
        if not report.identical:
            typer.echo(f"mrm-hil: {report.one_line()}", err=True)
            raise typer.Exit(report.exit_code)
