#!/usr/bin/env python3
"""Sweep speed: N lock-step sessions (mrm2, proposed, seeds 0..N-1, D s each) serial in-process against
the same on a local Ray instance, in one run; Ray's start-up and the per-task overhead (a task's
wall time on Ray less the same session's in-process) reported apart.

    python benchmarks/bench_sweep.py [--sessions 16] [--duration 5] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=16)
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--profile", default="mrm2")
    parser.add_argument("--controller", default="proposed")
    args = parser.parse_args(argv)

    from mrm_hil.tools.bench import python_reference_us
    from mrm_hil.tools.sweep import run_sweep
    from mrm_hil.tools.sweep_spec import sessions, validate_spec

    spec = validate_spec({"profiles": [args.profile], "controllers": [args.controller], "seeds": f"0-{args.sessions - 1}",
                          "duration_s": args.duration}, "bench")
    planned = sessions(spec, code_version="bench")
    with tempfile.TemporaryDirectory() as tmp:
        serial = run_sweep(planned, Path(tmp) / "serial.parquet", use_ray=False)
        ray = run_sweep(planned, Path(tmp) / "ray.parquet", use_ray=True, workers=args.workers)
    by_key = {r["key"]: r["wall_s"] for r in serial.rows}
    overhead = [r["wall_s"] - by_key[r["key"]] for r in ray.rows if r.get("wall_s") is not None]
    report = {
        "benchmark": "sweep", "sessions": args.sessions, "duration_s": args.duration, "workers": args.workers,
        "serial_wall_s": serial.wall_s, "ray_wall_s": ray.wall_s, "ray_start_s": ray.engine_start_s,
        "ratio_ray_to_serial": ray.wall_s / serial.wall_s,
        "ratio_without_ray_start": (ray.wall_s - ray.engine_start_s) / serial.wall_s,
        "task_wall_on_ray_minus_in_process_median_s": statistics.median(overhead) if overhead else None,
        "failed": serial.failed + ray.failed, "python_reference_us": python_reference_us(),
    }
    print(json.dumps(report))
    print(f"{args.sessions} sessions of {args.duration:g} s: serial {serial.wall_s:.1f} s, Ray {ray.wall_s:.1f} s "
          f"({report['ratio_ray_to_serial']:.2f} of serial; its start {ray.engine_start_s:.1f} s, without it "
          f"{report['ratio_without_ray_start']:.2f}); a task on Ray {report['task_wall_on_ray_minus_in_process_median_s']:+.2f} s "
          "against the same in-process (median)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
