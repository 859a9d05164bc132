"""One session of a sweep, as a task: a lock-step session of the given profile, controller and
seed, its log in a temporary folder (or kept), its metrics (METHOD.md section 7, mrm_hil/tools/
metrics.py) flattened into one row with the outcome. A session that faults or raises is a row with
its reason, never an exception: a sweep goes on."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
import traceback
from pathlib import Path

def row_head(task: dict) -> dict:
    """What every row of a task says before its outcome: its key, what it ran, its varied values."""
    row = {"key": task["key"], "profile": task["profile_name"], "controller": task["controller"], "seed": task["seed"],
           "code_version": task["code_version"], "profile_hash": task["profile"].hash}
    row.update({f"vary.{path}": value for path, value in task["varied"]})
    return row


def flatten_metrics(metrics: dict, keep: list[str] | None) -> dict:
    """Scalars as they are, a per-joint list as name_1, name_2, ... (a CSV and a heatmap read them)."""
    out = {}
    for name, value in metrics.items():
        if keep is not None and name not in keep:
            continue
        if isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                out[f"{name}_{i + 1}"] = None if v is None else float(v)
        elif isinstance(value, (int, float)) or value is None:
            out[name] = None if value is None else float(value)
    return out


def run_session(task: dict) -> dict:
    """task: key, profile (a Profile), profile_name, varied ((path, value), ...), controller, seed,
    duration_s, calibration (a TorqueDatabase or None), keep_logs (folder or None), keep ("all" or
    "failed"), metrics (names or None), code_version. Returns the row."""
    from mrm_hil.host.session import Session, SessionOptions
    from mrm_hil.tools.metrics import inspect_log

    row = dict(row_head(task), worker_pid=os.getpid())
    profile = task["profile"].with_overrides(bus={"interface": "virtual", "channel": f"sweep-{task['key']}"})
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mrm-sweep-") as tmp:
        log = Path(tmp) / f"{task['key']}.mcap"
        try:
            result = Session(profile, SessionOptions(controller=task["controller"], duration_s=task["duration_s"],
                                                     lockstep=True, seed=task["seed"], log_path=log,
                                                     calibration=task["calibration"])).run()
            metrics = inspect_log(log).get("metrics", {})
            row.update(outcome="ok" if result.exit_code == 0 else "stopped", exit_code=result.exit_code,
                       reason=result.reason, simulated_s=result.cycles * profile.period_ns * 1e-9)
            row.update(flatten_metrics(metrics, task["metrics"]))
        except Exception as e:  # noqa: BLE001 - a row with its reason: the sweep goes on
            row.update(outcome="error", exit_code=None, reason=f"{type(e).__name__}: {e}", simulated_s=None)
            row["traceback"] = traceback.format_exc(limit=5)
        row["wall_s"] = time.perf_counter() - t0
        keep = task.get("keep_logs")
        if keep is not None and log.exists() and (task.get("keep", "all") == "all" or row["outcome"] != "ok"):
            Path(keep).mkdir(parents=True, exist_ok=True)
            shutil.move(str(log), str(Path(keep) / f"{Path(task['profile_name']).stem}-{task['controller']}-s{task['seed']}-"
                                                   f"{task['key']}.mcap"))
    return row
