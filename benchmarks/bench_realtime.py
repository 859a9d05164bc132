"""The real-time path's benchmark (the same as `mrm-hil bench`), for reruns on a quiet machine:

    python benchmarks/bench_realtime.py                      # ~1 min: wake, sessions, floors, lock-step
    python benchmarks/bench_realtime.py --soak 60            # + a 60 s udp_multicast session (records, stalls)
    python benchmarks/bench_realtime.py --out bench.jsonl    # append the JSON line to a file

One JSON line on stdout, a readable table on stderr. Nothing is asserted: on a 2-vCPU VM shared
with other work the tails (p99, max) describe the host; read the medians and the same-run ratios.
"""

from __future__ import annotations

import argparse
import json
import sys

from mrm_hil.tools.bench import render_report, run_benchmark

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=4.0, help="seconds of each real-time session")
    ap.add_argument("--buses", default="virtual,udp_multicast")
    ap.add_argument("--controller", default="proposed")
    ap.add_argument("--lockstep-s", type=float, default=3.0)
    ap.add_argument("--wake-cycles", type=int, default=3000)
    ap.add_argument("--soak", type=float, default=0.0)
    ap.add_argument("--soak-profile", default="mrm2-vm")
    ap.add_argument("--soak-controller")
    ap.add_argument("--port", type=int, default=47610)
    ap.add_argument("--out")
    a = ap.parse_args()
    report = run_benchmark(
        duration_s=a.duration, buses=tuple(b for b in a.buses.split(",") if b), controller=a.controller,
        lockstep_s=a.lockstep_s, wake_cycles=a.wake_cycles, soak_s=a.soak, soak_profile=a.soak_profile, port=a.port,
        soak_controller=a.soak_controller,
        progress=lambda line: print(f"bench: {line}", file=sys.stderr, flush=True),
    )
    line = json.dumps(report, allow_nan=False, default=str)
    print(line)
    if a.out:
        with open(a.out, "a") as f:
            f.write(line + "\n")
    print(render_report(report), file=sys.stderr)
