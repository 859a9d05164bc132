"""The sweep command of the mrm-hil CLI: many lock-step sessions over seeds, controllers and varied
profile fields, on Ray or in this process (mrm_hil/tools/sweep.py, tools/sweep_spec.py)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import List, Optional

import typer

__all__ = ["register"]


def _value(text: str):
    """A --vary value as TOML reads it (1, 2.5, true, "text"), else the text."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_vary(items: list[str]) -> dict:
    """--vary PATH=V1,V2,... (a list) or PATH=START:STOP:COUNT[:log] (a range)."""
    from mrm_hil.errors import ConfigError

    out = {}
    for item in items:
        path, sep, values = item.partition("=")
        if not sep or not path.strip() or not values.strip():
            raise ConfigError(f"--vary {item!r}: expected PATH=V1,V2,... or PATH=START:STOP:COUNT[:log]")
        values = values.strip()
        out[path.strip()] = values if ":" in values and "," not in values else [_value(v.strip()) for v in values.split(",")]
    return out


def register(app: typer.Typer) -> None:
    from mrm_hil.cli.app import handles_errors

    @app.command()
    @handles_errors
    def sweep(
        spec_file: Optional[Path] = typer.Argument(None, metavar="[SPEC]", help="A sweep SPEC (TOML); flags override its fields."),
        profile: Optional[List[str]] = typer.Option(None, "--profile", "-p", help="Base profile (repeat for several)."),
        vary: Optional[List[str]] = typer.Option(None, "--vary", help="PATH=V1,V2,... or PATH=START:STOP:COUNT[:log] (repeat)."),
        seeds: Optional[str] = typer.Option(None, "--seeds", help="Seeds: N-M or N,M,..."),
        controller: Optional[str] = typer.Option(None, "--controller", "-c", help="Comma-separated controllers."),
        duration: Optional[float] = typer.Option(None, "--duration", "-d", help="Seconds per session."),
        sample: Optional[str] = typer.Option(None, "--sample", help="grid | random | lhs."),
        samples: Optional[int] = typer.Option(None, "--samples", help="random / lhs: points drawn."),
        out: Path = typer.Option(Path("sweep.parquet"), "--out", "-o", help="The results table (Parquet); a rerun resumes it."),
        csv: Optional[Path] = typer.Option(None, "--csv", help="Also write the table as CSV here."),
        workers: Optional[int] = typer.Option(None, "--workers", help="Ray: CPUs of the local instance (default: the cores)."),
        no_ray: bool = typer.Option(False, "--no-ray", help="In this process, one session at a time (with --workers 1)."),
        address: Optional[str] = typer.Option(None, "--address", help="An existing Ray cluster: auto, HOST:PORT or ray://..."),
        keep_logs: Optional[Path] = typer.Option(None, "--keep-logs", help="Keep each session's MCAP log in this folder."),
        failed_logs_only: bool = typer.Option(False, "--failed-logs-only", help="With --keep-logs: only of sessions that did not end ok."),
        figures: Optional[Path] = typer.Option(None, "--figures", help="Folder of the figures (default: OUT's name + -figures)."),
        dry_run: bool = typer.Option(False, "--dry-run", help="Say how many sessions and about how long; run nothing."),
        json_out: bool = typer.Option(False, "--json", help="The summary as one JSON line on stdout."),
    ) -> None:
        """Many lock-step sessions over seeds, controllers and varied profile fields (grid, random or
        Latin hypercube), each one Ray task (local by default, --address for a cluster; --no-ray
        --workers 1 in this process), their rows in one Parquet table that a rerun of the same SPEC
        resumes; a summary per controller at the end."""
        from mrm_hil import __version__
        from mrm_hil.cli.progress import progress, say
        from mrm_hil.errors import ConfigError
        from mrm_hil.tools.sweep import check_engine, estimate_s, render_summary, run_sweep, summary
        from mrm_hil.tools.sweep_spec import load_spec, sessions, validate_spec

        data, folder = {}, None
        if spec_file is not None:
            spec, folder = load_spec(spec_file)
            data = spec.model_dump(exclude_unset=True)
        if profile:
            data["profiles"] = list(profile)
        if vary:
            data["vary"] = {**data.get("vary", {}), **parse_vary(vary)}
        if seeds is not None:
            data["seeds"] = seeds if "-" in seeds else [int(s) for s in seeds.split(",") if s.strip().isdigit()] or seeds
        if controller is not None:
            data["controllers"] = [c.strip() for c in controller.split(",") if c.strip()]
        for key, value in (("duration_s", duration), ("sample", sample), ("samples", samples)):
            if value is not None:
                data[key] = value
        if "profiles" not in data:
            raise ConfigError("sweep: give a SPEC or --profile")
        spec = validate_spec(data, "sweep")
        use_ray = not no_ray
        check_engine(use_ray, workers)
        planned = sessions(spec, folder, __version__)
        estimate = estimate_s(planned)
        say(f"sweep: {len(planned)} sessions ({len(spec.profiles)} profile(s) x {len(planned) // max(1, len(spec.profiles) * len(spec.controllers) * len(spec.seeds))} "
            f"point(s) x {len(spec.controllers)} controller(s) x {len(spec.seeds)} seed(s)), about "
            + (f"{estimate:.0f} s" if estimate < 120 else f"{estimate / 60:.1f} min") + " if run one after another")
        if dry_run:
            if json_out:
                typer.echo(json.dumps({"sessions": len(planned), "estimate_serial_s": estimate}))
            return
        failed = [0]
        with progress("sweep", len(planned), unit="sessions") as update:
            def on_row(row, done, total):
                failed[0] += row["outcome"] in ("error", "failed")
                update(done, description=f"sweep: {done}/{total} done, {failed[0]} failed")

            result = run_sweep(planned, out, csv_path=csv, workers=workers, use_ray=use_ray, address=address,
                               keep_logs=keep_logs, keep="failed" if failed_logs_only else "all", metrics=spec.metrics,
                               code_version=__version__, say=say, on_row=on_row)
        entries = summary(result.rows)
        typer.echo(render_summary(entries), err=True)
        if result.rows:
            from mrm_hil.tools.sweep_figures import write_sweep_figures

            folder = figures if figures is not None else out.with_name(out.stem + "-figures")
            result.files += write_sweep_figures(result.rows, folder, planned[0].profile.safety.force_safe_n)
        say(f"sweep: {result.ran} ran, {result.skipped} already done, {result.failed} failed, in {result.wall_s:.1f} s "
            f"({result.engine}{f', its start {result.engine_start_s:.1f} s' if result.engine_start_s else ''}); "
            f"results: {', '.join(str(f) for f in result.files) or 'none'}")
        if json_out:
            typer.echo(json.dumps({"sessions": len(planned), "ran": result.ran, "skipped": result.skipped,
                                   "failed": result.failed, "wall_s": result.wall_s, "engine": result.engine,
                                   "engine_start_s": result.engine_start_s, "files": [str(f) for f in result.files],
                                   "summary": entries}, default=str))
        if result.interrupted:
            raise KeyboardInterrupt
