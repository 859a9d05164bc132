"""`mrm-hil sweep` (mrm_hil/tools/sweep.py, sweep_spec.py, sweep_run.py): a SPEC refused naming its
field before anything runs; grids, random draws and Latin hypercubes of the asked size; a sweep
that resumes only what is missing; the same rows on Ray as in this process; and a Ray worker
killed mid-task retried, every row present."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from mrm_hil.errors import ConfigError
from mrm_hil.tools.sweep import read_rows, run_sweep, summary, write_rows
from mrm_hil.tools.sweep_spec import points, sessions, validate_spec


def _spec(**fields):
    return validate_spec({"profiles": ["mrm2"], "controllers": ["pd"], "duration_s": 0.4, **fields}, "test SPEC")


@pytest.mark.parametrize("fields, must_name", [
    ({"vary": {"human.nope": [1, 2]}}, "vary.human.nope: the profile has no field 'nope' there"),
    ({"vary": {"humans.stiffness_n_per_m": [1]}}, "vary.humans.stiffness_n_per_m: the profile has no table 'humans'"),
    ({"vary": {"human.stiffness_n_per_m": ["stiff"]}}, "human.stiffness_n_per_m"),
    ({"vary": {"human.stiffness_n_per_m": [-5.0]}}, "human.stiffness_n_per_m"),
    ({"vary": {"human.stiffness_n_per_m": "100:300:0"}}, "vary.human.stiffness_n_per_m: '100:300:0': a range is"),
    ({"vary": {"human.stiffness_n_per_m": []}}, "vary.human.stiffness_n_per_m: an empty list"),
    ({"vary": {"joints.5.gear_ratio": [50.0]}}, "vary.joints.5.gear_ratio: '5' is not an index of the list (0..1)"),
    ({"seeds": "9-3"}, "seeds: '9-3': N-M (inclusive)"),
    ({"controllers": ["nope"]}, "controller 'nope'"),
    ({"sample": "random", "vary": {"human.stiffness_n_per_m": "100:300:3"}}, "samples: random needs how many"),
    ({"samples": 4, "vary": {"human.stiffness_n_per_m": [1, 2]}}, "samples: a grid takes every combination"),
    ({"profiles": ["no-such"]}, "profile no-such"),
    ({"colour": "red"}, "colour: Extra inputs are not permitted"),
])
def test_a_bad_spec_is_refused_naming_the_field_before_anything_runs(fields, must_name):
    with pytest.raises(ConfigError) as info:
        sessions(_spec(**fields) if "colour" not in fields and "seeds" not in fields else
                 validate_spec({"profiles": ["mrm2"], **fields}, "test SPEC"))
    assert must_name in str(info.value) and "\n" not in str(info.value), str(info.value)
    assert info.value.exit_code == 2


def test_grids_random_draws_and_latin_hypercubes_have_the_asked_size_and_spread():
    grid = points(_spec(vary={"human.stiffness_n_per_m": [100, 300, 600], "emulator.drive_deviation_rel": "0:0.2:5"}))
    assert len(grid) == 15 and len(set(grid)) == 15
    log = points(_spec(vary={"human.damping_ns_per_m": "5:40:4:log"}))
    assert [round(v, 6) for (_, v), in log] == [round(v, 6) for v in np.geomspace(5, 40, 4)]
    lhs = points(_spec(sample="lhs", samples=10, vary={"human.stiffness_n_per_m": {"uniform": [100.0, 600.0]}}))
    values = sorted(v for (_, v), in lhs)
    # one point in each tenth of the range (the hypercube's strata)
    assert [int((v - 100.0) / 50.0) for v in values] == list(range(10))
    random = points(_spec(sample="random", samples=7, vary={"human.stiffness_n_per_m": {"loguniform": [100.0, 600.0]}}))
    assert len(random) == 7 and all(100.0 <= v <= 600.0 for (_, v), in random)
    planned = sessions(_spec(seeds="0-2", controllers=["pd", "proposed"], vary={"human.stiffness_n_per_m": [100, 300]}))
    assert len(planned) == 2 * 2 * 3 and len({s.key for s in planned}) == 12


def test_a_rerun_runs_only_the_missing_rows(tmp_path):
    planned = sessions(_spec(seeds="0-1", vary={"human.stiffness_n_per_m": [200, 400]}), code_version="t")
    out = tmp_path / "s.parquet"
    first = run_sweep(planned, out, use_ray=False)
    assert (first.ran, first.skipped, first.failed) == (4, 0, 0)
    assert {r["outcome"] for r in first.rows} == {"ok"} and all(r["force_rms_n"] > 0 for r in first.rows)
    # as if interrupted after three: the table lost a row
    rows = read_rows(out)
    write_rows(rows[:3], out)
    again = run_sweep(planned, out, use_ray=False)
    assert (again.ran, again.skipped) == (1, 3)
    assert sorted(r["key"] for r in read_rows(out)) == sorted(s.key for s in planned)
    entries = summary(read_rows(out))
    assert entries[0]["sessions"] == 4 and entries[0]["errors_or_failed"] == 0


def test_a_session_that_raises_is_a_row_with_its_reason(tmp_path, monkeypatch):
    planned = sessions(_spec(seeds="0-1"), code_version="t")

    class Broken:
        def __init__(self, *args, **kwargs):
            raise RuntimeError("the emulator could not be built")

    monkeypatch.setattr("mrm_hil.host.session.Session", Broken)
    result = run_sweep(planned, tmp_path / "s.parquet", use_ray=False)
    assert result.failed == 2 and {r["outcome"] for r in result.rows} == {"error"}
    assert all(r["reason"] == "RuntimeError: the emulator could not be built" for r in result.rows)
    assert all(r["key"] == s.key and r["seed"] == s.seed for r, s in zip(result.rows, planned))


def _ray_task_pids() -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                title = (entry / "cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                continue
            if b"ray::run_session" in title:
                pids.append(int(entry.name))
    return pids


@pytest.fixture
def ray_cluster():
    """A real local Ray cluster on loopback only (`ray start --head`; Ray's loopback switch, its
    temp folder short: a unix socket's path has at most 107 bytes), stopped after the test."""
    import shutil
    import tempfile

    from _waits import free_udp_port

    port = free_udp_port()
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0")
    ray_cli = [sys.executable, "-m", "ray.scripts.scripts"]
    started = subprocess.run(ray_cli + ["start", "--head", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                                        f"--temp-dir={temp}"], capture_output=True, text=True, env=env, timeout=120)
    assert started.returncode == 0, started.stderr[-2000:]
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run(ray_cli + ["stop", "--force"], capture_output=True, env=env, timeout=120)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.slow
def test_rows_on_ray_are_the_rows_in_process_and_a_killed_worker_is_retried(tmp_path, ray_cluster):
    # (one cluster for both: Ray's start is most of either's time)
    # a table-free and a table-using controller: the table goes through Ray's object store
    planned = sessions(_spec(seeds=[0], controllers=["pd", "proposed"], duration_s=0.3), code_version="t")
    here = run_sweep(planned, tmp_path / "here.parquet", use_ray=False)
    there = run_sweep(planned, tmp_path / "ray.parquet", use_ray=True, address=ray_cluster)
    assert there.engine == "ray" and there.ran == 2

    def comparable(rows):
        return {r["key"]: {k: v for k, v in r.items() if k not in ("wall_s", "worker_pid")} for r in rows}

    assert comparable(here.rows) == comparable(there.rows)
    assert {r["worker_pid"] for r in there.rows} != {os.getpid()}
    # the default: a local instance of the sweep's own (not the cluster running beside it)
    local = run_sweep(planned[:1], tmp_path / "local.parquet", use_ray=True, workers=1)
    assert local.engine_start_s > 0 and comparable(local.rows) == {planned[0].key: comparable(here.rows)[planned[0].key]}
    _a_worker_killed_mid_task_is_retried(tmp_path, ray_cluster)


def _a_worker_killed_mid_task_is_retried(tmp_path, ray_cluster):
    # 1.5 s sessions so that one is surely running when the watcher looks
    planned = sessions(_spec(seeds="0-2", duration_s=1.5), code_version="t")
    killed = []

    def kill_one():
        while not killed and not done.is_set():
            pids = _ray_task_pids()
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            done.wait(0.05)

    done = threading.Event()
    watcher = threading.Thread(target=kill_one, daemon=True)
    watcher.start()
    try:
        result = run_sweep(planned, tmp_path / "killed.parquet", use_ray=True, address=ray_cluster)
    finally:
        done.set()
        watcher.join()
    assert killed, "no Ray task process was seen running"
    rows = read_rows(tmp_path / "killed.parquet")
    assert sorted(r["key"] for r in rows) == sorted(s.key for s in planned)  # every row, none twice
    # the killed task ran again on another worker (Ray's one retry), or is recorded failed
    assert all(r["outcome"] == "ok" or (r["outcome"] == "failed" and r["reason"]) for r in rows)
    assert killed[0] not in {r["worker_pid"] for r in rows}
    assert result.ran == 3


def test_the_figures_are_a_distribution_per_controller_and_a_heatmap_over_two_varied_fields(tmp_path):
    from mrm_hil.tools.sweep_figures import write_sweep_figures

    rows = [{"key": f"{c}{a}{b}", "controller": c, "outcome": "ok", "vary.human.stiffness_n_per_m": a,
             "vary.human.damping_ns_per_m": b, "force_rms_n": a / 100 + b / 10, "force_peak_n": 2.0 * a / 100,
             "force_above_safe_share": 0.0} for c in ("pd", "proposed") for a in (150, 450) for b in (6, 20)]
    files = write_sweep_figures(rows, tmp_path / "fig", force_safe_n=7.5)
    assert [f.name for f in files] == ["distributions.png", "heatmap_force_rms_n.png"]
    assert all(f.stat().st_size > 10_000 for f in files)
    # one varied field: no heatmap
    one = [{k: v for k, v in r.items() if k != "vary.human.damping_ns_per_m"} for r in rows]
    assert [f.name for f in write_sweep_figures(one, tmp_path / "one")] == ["distributions.png"]
