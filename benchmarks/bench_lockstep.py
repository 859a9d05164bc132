"""Lock-step speed (2 and 3 joints) and the bus I/O floor, one JSON line each. Run by hand:

    python benchmarks/bench_lockstep.py [--controller pd|proposed|drc|dismc]
"""

import argparse
import json

from mrm_hil.tools.bench import bus_floor, lockstep_speed

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller", default="proposed")
    ap.add_argument("--duration", type=float, default=3.0)
    args = ap.parse_args()
    for zero_copy in (False, True):
        print(json.dumps(bus_floor(3, zero_copy=zero_copy)))
    for name in ("mrm2", "mrm3"):
        for log in (False, True):
            print(json.dumps(lockstep_speed(name, args.controller, args.duration, log=log)))
