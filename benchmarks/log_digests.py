"""Digests of lock-step session logs over fixed scenarios, to show that a speed change changed
nothing: run it on two code trees and compare the JSON files. Run by hand:

    python benchmarks/log_digests.py after.json
    PYTHONPATH=/path/to/old/checkout python benchmarks/log_digests.py before.json
    python benchmarks/log_digests.py --compare before.json after.json

Each scenario is a 2 s lock-step session (seed 5): mrm2 and mrm3 with PD and the proposed
controller, and mrm2/proposed under every fault class that changes the frames (lost, delayed,
reordered, duplicated and corrupted answers, a lost command, a silent or faulted module, encoder
faults, a babbling node, a module that never appears). For each: exit code, reason, stats, and
per topic (/can, /cycle without its wall-clock fields, /truth, /events) the record count and a
SHA-1 of the records' reprs.
"""

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

AT_S = 1.2
FAULTS = [
    f"drop-feedback:at={AT_S},joint=1,count=1", f"drop-feedback:at={AT_S},joint=1,count=10",
    f"drop-command:at={AT_S},joint=2,count=40", f"delay:at={AT_S},joint=1,count=3",
    f"duplicate:at={AT_S},joint=2,count=5", f"reorder:at={AT_S},joint=1,count=2",
    f"corrupt:at={AT_S},joint=1,count=1", f"corrupt:at={AT_S},joint=1,count=20", f"silence:at={AT_S},joint=2",
    f"module-fault:at={AT_S},joint=2,code=4", f"stuck-encoder:at={AT_S},joint=1", f"encoder-jump:at={AT_S},joint=2",
    f"babble:at={AT_S},duration=0.3", "never-appear:joint=2",
]
SCENARIOS = [(p, c, ()) for p in ("mrm2", "mrm3") for c in ("pd", "proposed")] + [("mrm2", "proposed", (f,)) for f in FAULTS]
WALL_CLOCK_FIELDS = {"wake_lateness_ns", "compute_ns"}


def digests() -> dict:
    from mrm_hil.config import load_profile
    from mrm_hil.emulator.faults import parse_fault
    from mrm_hil.log import topics
    from mrm_hil.log.reader import open_log
    from mrm_hil.runtime import Session, SessionOptions

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, controller, faults in SCENARIOS:
            key = f"{name}/{controller}/{'+'.join(faults)}"
            path = Path(tmp) / f"run{len(out)}.mcap"  # a log is never overwritten: one path a scenario
            profile = load_profile(name).with_overrides(bus={"channel": "log-digests"})
            result = Session(profile, SessionOptions(controller=controller, duration_s=2.0, lockstep=True, log_path=path,
                                                     seed=5, faults=tuple(parse_fault(f) for f in faults))).run()
            log = open_log(path)
            entry = {"exit": result.exit_code, "reason": result.reason,
                     "stats": {k: v for k, v in result.stats.items() if k != "loop_wall_s"}}
            for topic in (topics.TOPIC_CAN, topics.TOPIC_CYCLE, topics.TOPIC_TRUTH, topics.TOPIC_EVENTS):
                records = [repr({k: v for k, v in m.items() if k not in WALL_CLOCK_FIELDS}) for m in log.messages(topic)]
                entry[topic] = [len(records), hashlib.sha1("\n".join(records).encode()).hexdigest()]
            out[key] = entry
            print(f"{key}: exit {result.exit_code}, {entry[topics.TOPIC_CYCLE][0]} cycles", file=sys.stderr)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("out", nargs="?", help="JSON file to write")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two JSON files (exit 1 if they differ)")
    args = ap.parse_args()
    if args.compare:
        a, b = (json.loads(Path(f).read_text()) for f in args.compare)
        differ = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
        for key in differ:
            print(f"differs: {key}")
        print(f"{len(a.keys() | b.keys())} scenarios, {len(differ)} differ")
        sys.exit(1 if differ else 0)
    if not args.out:
        ap.error("give the JSON file to write, or --compare A B")
    Path(args.out).write_text(json.dumps(digests(), indent=1, default=str))
