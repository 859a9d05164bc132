"""Lock-step speed (2 and 3 joints) and the bus I/O floor, one JSON line each. Run by hand:

    python benchmarks/bench_lockstep.py [--controller pd|proposed|drc|dismc] [--profiles mrm2,mrm3]

--profiles names the profiles side by side in one run, e.g. mrm2,mrm2-cia402 for the CiA 402 drives
against mrmcan (the same arm and plant behind each protocol).
"""

import argparse
import json

from mrm_hil.tools.bench import bus_floor, lockstep_speed

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller", default="proposed")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--profiles", default="mrm2,mrm3", help="comma-separated profile names")
    ap.add_argument("--no-floor", action="store_true", help="skip the bus I/O floor")
    args = ap.parse_args()
    for zero_copy in () if args.no_floor else (False, True):
        print(json.dumps(bus_floor(3, zero_copy=zero_copy)))
    for name in args.profiles.split(","):
        for log in (False, True):
            print(json.dumps(lockstep_speed(name, args.controller, args.duration, log=log)))
