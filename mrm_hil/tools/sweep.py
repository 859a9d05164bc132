"""`mrm-hil sweep`: many lock-step sessions over seeds, controllers and varied profile fields, each one
task on Ray (or in this process, `--no-ray`, through the same task function), their rows in one
table (Parquet; CSV on request) that a rerun of the same SPEC resumes.

The driver makes each distinct plant's calibration table once, before any task, and hands it to
the tasks (a Ray object in the object store, shared by every task of that plant). Rows are written
as they come (the table is rewritten every few seconds and at the end), so a Ctrl-C keeps what
finished; a rerun skips every row whose key (tools/sweep_spec.py session_key) the table has. A task
that raises is a row with its reason (tools/sweep_run.py); a worker process that dies is retried
once by Ray, then recorded as failed.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mrm_hil.errors import ConfigError, LogError
from mrm_hil.tools.sweep_run import row_head, run_session

WRITE_EVERY_S = 5.0


@dataclass
class SweepResult:
    rows: list[dict]
    ran: int
    skipped: int
    failed: int
    wall_s: float
    engine: str
    engine_start_s: float = 0.0
    files: list[Path] = field(default_factory=list)
    interrupted: bool = False


def read_rows(path: Path) -> list[dict]:
    """The rows of an existing results table (none if there is no file)."""
    if not path.exists():
        return []
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path).to_pylist()
    except Exception as e:  # noqa: BLE001 - pyarrow's own errors
        raise LogError(f"sweep results {path}: not a table this command can read ({type(e).__name__}: {e}); "
                       "give another --out") from None


def write_rows(rows: list[dict], path: Path, csv_path: Path | None = None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows])
    tmp = path.with_suffix(path.suffix + ".part")
    pq.write_table(table, tmp)
    os.replace(tmp, path)  # a reader never sees half a table
    if csv_path is not None:
        import pyarrow.csv as pcsv

        pcsv.write_csv(table, csv_path)


def _tables(sessions, say) -> dict[str, object]:
    """plant hash -> the calibration table of that plant (made now if missing), for the sessions
    whose controller needs one."""
    from mrm_hil.calibration import ensure_calibration
    from mrm_hil.control.registry import spec

    tables: dict[str, object] = {}
    for s in sessions:
        if spec(s.controller).needs_table and s.profile.plant_hash not in tables:
            tables[s.profile.plant_hash] = ensure_calibration(s.profile, emulated=True, progress=say)
    return tables


def estimate_s(sessions, per_session_overhead_s: float = 0.3, speedup: float = 4.0) -> float:
    """A rough serial wall time: each session's simulated time at a typical lock-step speed (4x real
    time with its log, docs/TARGETS.md) plus its set-up."""
    return sum(s.duration_s / speedup + per_session_overhead_s for s in sessions)


def run_sweep(sessions, out_path: Path, *, csv_path: Path | None = None, workers: int | None = None,
              use_ray: bool = True, address: str | None = None, keep_logs: Path | None = None, keep: str = "all",
              metrics: list[str] | None = None, code_version: str = "", say: Callable[[str], None] = lambda m: None,
              on_row: Callable[[dict, int, int], None] = lambda row, done, total: None) -> SweepResult:
    t0 = time.perf_counter()
    out_path = Path(out_path)
    if out_path.exists() and out_path.is_dir():
        raise LogError(f"--out {out_path}: is a folder; give the results file (.parquet)")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    rows = read_rows(out_path)
    done = {r["key"] for r in rows if r.get("outcome") in ("ok", "stopped")}  # errors and failures run again
    rows = [r for r in rows if r["key"] in done]
    todo = [s for s in sessions if s.key not in done]
    skipped = len(sessions) - len(todo)
    if skipped:
        say(f"{skipped} of {len(sessions)} sessions are in {out_path} already: running the other {len(todo)}")
    tables = _tables(todo, say)
    tasks = [{"key": s.key, "profile": s.profile, "profile_name": s.profile_name, "varied": s.varied,
              "controller": s.controller, "seed": s.seed, "duration_s": s.duration_s,
              "calibration": tables.get(s.profile.plant_hash), "keep_logs": None if keep_logs is None else str(keep_logs),
              "keep": keep, "metrics": metrics, "code_version": code_version} for s in todo]
    result = SweepResult(rows, 0, skipped, 0, 0.0, "ray" if use_ray else "in-process")
    last_write = [time.perf_counter()]

    def take(row: dict) -> None:
        rows.append(row)
        result.ran += 1
        result.failed += row["outcome"] in ("error", "failed")
        on_row(row, result.ran, len(tasks))
        if time.perf_counter() - last_write[0] >= WRITE_EVERY_S:
            write_rows(rows, out_path)
            last_write[0] = time.perf_counter()

    try:
        if not use_ray:
            for task in tasks:
                take(run_session(task))
        elif tasks:
            result.engine_start_s = _run_on_ray(tasks, take, workers, address, tables, say)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        if rows:
            write_rows(rows, out_path, csv_path)
            result.files = [out_path] + ([csv_path] if csv_path is not None else [])
        result.wall_s = time.perf_counter() - t0
    return result


def _run_on_ray(tasks, take, workers, address, tables, say) -> float:
    """The tasks on Ray (a local instance of `workers` CPUs, or the cluster at `address`); returns
    Ray's start-up time. Each calibration table goes into the object store once."""
    if address is None or address.split(":")[0] in ("127.0.0.1", "localhost"):
        # a local instance listens on loopback only, as the project's buses do unless asked, and a
        # driver of a cluster on this machine's loopback must see itself there: Ray's own switch
        # (its servers otherwise bind every interface), read when Ray is first imported
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    t0 = time.perf_counter()
    started_here = not ray.is_initialized()
    if started_here:
        kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address is None:
            # "local": a new instance of this sweep's own, never one found running on the machine
            ray.init(address="local", num_cpus=workers or os.cpu_count(), _node_ip_address="127.0.0.1", **kwargs)
        else:
            ray.init(address=address, **kwargs)
    start_s = time.perf_counter() - t0
    say(f"ray: {'started' if address is None else 'connected to ' + address} in {start_s:.1f} s")
    try:
        refs = {plant: ray.put(db) for plant, db in tables.items()}
        plain = ray.remote(max_retries=1, num_cpus=1)(run_session)
        with_table = ray.remote(max_retries=1, num_cpus=1)(_run_with_table)
        pending = {}
        for task in tasks:
            plant = task["profile"].plant_hash
            shared = dict(task, calibration=None)
            ref = plain.remote(shared) if plant not in refs else with_table.remote(shared, refs[plant])
            pending[ref] = task
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                task = pending.pop(ref)
                try:
                    take(ray.get(ref))
                except ray.exceptions.RayError as e:  # the worker died twice, or the task was cancelled
                    take(_failed_row(task, f"{type(e).__name__}: {' '.join(str(e).split())[:300]}"))
    except KeyboardInterrupt:
        for ref in list(pending):
            ray.cancel(ref, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()
    return start_s


def _failed_row(task: dict, reason: str) -> dict:
    return dict(row_head(task), outcome="failed", exit_code=None, reason=reason, wall_s=None, simulated_s=None,
                worker_pid=None)


def _run_with_table(task: dict, table) -> dict:
    """A task whose plant's table Ray hands over as an argument (an object reference given as an
    argument arrives as its value, fetched from the object store once per worker that needs it)."""
    return run_session(dict(task, calibration=table))


# ---------------------------------------------------------------------------------- summary
def _percentile(values: list[float], q: float) -> float:
    values = sorted(values)
    k = (len(values) - 1) * q
    low, high = math.floor(k), math.ceil(k)
    return values[low] + (values[high] - values[low]) * (k - low)


SUMMARY_METRICS = ("force_rms_n", "force_peak_n", "force_above_safe_share", "intention_rms_mm")


def summary(rows: list[dict], force_safe_n: float | None = None) -> list[dict]:
    """Per controller: sessions, faults, how many left the band, and median, 5th and 95th
    percentile of the headline metrics."""
    out = []
    for controller in sorted({r["controller"] for r in rows}):
        mine = [r for r in rows if r["controller"] == controller]
        entry = {"controller": controller, "sessions": len(mine),
                 "stopped_on_a_fault": sum(1 for r in mine if r.get("outcome") == "stopped"),
                 "errors_or_failed": sum(1 for r in mine if r.get("outcome") in ("error", "failed")),
                 "left_the_band": sum(1 for r in mine if (r.get("force_above_safe_share") or 0) > 0)}
        for name in SUMMARY_METRICS:
            values = [r[name] for r in mine if isinstance(r.get(name), (int, float)) and r[name] == r[name]]
            if values:
                entry[name] = {"median": statistics.median(values), "p5": _percentile(values, 0.05),
                               "p95": _percentile(values, 0.95)}
        out.append(entry)
    return out


def render_summary(entries: list[dict]) -> str:
    lines = [f"{'controller':<14} {'sessions':>8} {'faults':>7} {'errors':>7} {'left band':>9}  "
             + "  ".join(f"{m} median [p5, p95]" for m in SUMMARY_METRICS)]
    for e in entries:
        cells = []
        for m in SUMMARY_METRICS:
            v = e.get(m)
            cells.append("-" if v is None else f"{v['median']:.3g} [{v['p5']:.3g}, {v['p95']:.3g}]")
        lines.append(f"{e['controller']:<14} {e['sessions']:>8} {e['stopped_on_a_fault']:>7} {e['errors_or_failed']:>7} "
                     f"{e['left_the_band']:>9}  " + "  ".join(cells))
    return "\n".join(lines)


def check_engine(use_ray: bool, workers: int | None) -> None:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise ConfigError("the sweep's table needs pyarrow: pip install 'mrm-hil[sweep]'") from None
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers {workers}: at least 1")
    if not use_ray and workers not in (None, 1):
        raise ConfigError(f"--workers {workers} with --no-ray: in-process runs one session at a time (--workers 1)")
    if use_ray:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ConfigError("Ray is not installed: pip install 'mrm-hil[sweep]', or --no-ray --workers 1") from None
