"""Human-readable summaries: the end-of-session table and `inspect`'s report."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from mrm_hil.cli.live import format_value as _fmt
from mrm_hil.cli.live import print_run_summary


def session_summary(result) -> dict:
    from mrm_hil.tools.metrics import inspect_log

    summary = {
        "state": result.state.value,
        "exit_code": result.exit_code,
        "reason": result.reason,
        "cycles": result.cycles,
        "skipped_periods": result.skipped_periods,
        "dropped_records": result.dropped_records,
        "log": str(result.log_path) if result.log_path else None,
        "stats": result.stats,
    }
    if result.log_path is not None and result.log_path.exists():
        try:
            report = inspect_log(result.log_path)
            summary["metrics"] = report.get("metrics", {})
            for key in ("wake_lateness_us", "compute_us", "gap_count", "duration_s"):
                if key in report:
                    summary[key] = report[key]
        except Exception as e:  # a summary must not hide the session's own outcome
            summary["metrics_error"] = str(e)
    return summary


def print_summary(summary: dict) -> None:
    """The end-of-run table, grouped: outcome, loop timing, bus and safety, log, metrics."""
    print_run_summary(summary)


def print_inspect(report: dict) -> None:
    console = Console()
    table = Table(title=f"log {report['log']}", show_header=False)
    for key in ("finished", "producer_lost", "damage", "profile", "controller", "seed", "lockstep", "software_version",
                "bus", "injected_faults", "calibration_attached", "cycles", "duration_s", "overruns", "gap_count",
                "dropped_records", "bad_records", "final_state", "reason", "exit_code"):
        if key in report:
            table.add_row(key, _fmt(report[key]))
    spans = report.get("topic_time_span_s", {})
    for topic, count in report.get("topics", {}).items():
        span = spans.get(topic)
        table.add_row(f"topic {topic}", f"{count} records" + (f", {span[0]:.3f}-{span[1]:.3f} s" if span else ""))
    for key in ("wake_lateness_us", "compute_us", "lateness_histogram_us", "measured_busload"):
        value = report.get(key)
        if isinstance(value, dict):
            table.add_row(key, ", ".join(f"{k} {_fmt(v)}" for k, v in value.items()))
        elif value is not None:
            table.add_row(key, str(value))
    for key, value in report.get("metrics", {}).items():
        table.add_row(key, _fmt(value))
    console.print(table)
    for gap in report.get("gaps", [])[:10]:
        console.print(f"gap: {gap['missing']} period(s) missing from index {gap['first_missing_period']}")
    for fault in report.get("faults", []):
        console.print(f"{fault['t_s']:9.3f} s  {fault['kind']:<8} {fault['source']}: {fault['message']}")
