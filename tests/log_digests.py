"""Digests of lock-step session logs over fixed scenarios: the proof that a refactoring changed
nothing. tests/test_log_digests.py compares every scenario with tests/data/log_digests.json;
that file is rewritten only on purpose (explain the change in the commit):

    python tests/log_digests.py --refresh                 # rewrite tests/data/log_digests.json
    python tests/log_digests.py OUT.json                  # the digests of the tree on the path
    PYTHONPATH=/path/to/old/checkout python tests/log_digests.py before.json
    python tests/log_digests.py --compare before.json after.json

Each scenario is a 2 s lock-step session (seed 5): mrm2 and mrm3 with PD and the proposed
controller, and mrm2/proposed under every fault class that changes the frames (lost, delayed,
reordered, duplicated and corrupted answers, a lost command, a silent or faulted module, encoder
faults, a babbling node, a module that never appears). For each: exit code, reason, stats
(without loop_wall_s), and per topic (/can, /cycle without its wall-clock fields, /truth,
/events) the record count and a SHA-1 of the records' reprs. JSON: scenario key -> entry (the
format of the former benchmarks/log_digests.py, so its files still compare).

Nothing outside the code enters a digest: the proposed controller's calibration tables are made
by the code under test in a fresh folder (MRM_HIL_CALIBRATION_DIR; a table in the user's cache
may come from older code; :func:`fresh_calibration`), and each scenario logs to a temporary folder.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import sys
import tempfile
from pathlib import Path

STORED = Path(__file__).resolve().parent / "data" / "log_digests.json"
DURATION_S = 2.0
SEED = 5
CHANNEL = "log-digests"  # the former script's channel (kept: the digests compare with its files)
AT_S = 1.2
FAULTS = [
    f"drop-feedback:at={AT_S},joint=1,count=1", f"drop-feedback:at={AT_S},joint=1,count=10",
    f"drop-command:at={AT_S},joint=2,count=40", f"delay:at={AT_S},joint=1,count=3",
    f"duplicate:at={AT_S},joint=2,count=5", f"reorder:at={AT_S},joint=1,count=2",
    f"corrupt:at={AT_S},joint=1,count=1", f"corrupt:at={AT_S},joint=1,count=20", f"silence:at={AT_S},joint=2",
    f"module-fault:at={AT_S},joint=2,code=4", f"stuck-encoder:at={AT_S},joint=1", f"encoder-jump:at={AT_S},joint=2",
    f"babble:at={AT_S},duration=0.3", "never-appear:joint=2",
]
_SPECS = [(p, c, ()) for p in ("mrm2", "mrm3") for c in ("pd", "proposed")] + [("mrm2", "proposed", (f,)) for f in FAULTS]
#: scenario key ("profile/controller/fault+fault") -> (profile, controller, fault specs), in run order
SCENARIOS: dict[str, tuple[str, str, tuple[str, ...]]] = {f"{p}/{c}/{'+'.join(f)}": (p, c, f) for p, c, f in _SPECS}
WALL_CLOCK_FIELDS = {"wake_lateness_ns", "compute_ns"}  # of /cycle
WALL_CLOCK_STATS = {"loop_wall_s"}
TOPICS = ("/can", "/cycle", "/truth", "/events")  # mrm_hil.log.topics TOPIC_CAN, _CYCLE, _TRUTH, _EVENTS
REFRESH_HINT = "if the change is intended, explain it in the commit and refresh with `python tests/log_digests.py --refresh`"


@contextlib.contextmanager
def fresh_calibration(folder: Path | None = None):
    """MRM_HIL_CALIBRATION_DIR set to a fresh folder (a new temporary one, removed afterwards, or
    the empty ``folder`` given) and automatic calibration allowed, for the block: the first
    proposed scenario of each profile calibrates the emulated arm there with the code under test.
    The variables are restored afterwards."""
    saved = {k: os.environ.get(k) for k in ("MRM_HIL_CALIBRATION_DIR", "MRM_HIL_AUTO_CALIBRATE")}
    with contextlib.ExitStack() as stack:
        if folder is None:
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="log-digests-calibration-")))
        os.environ["MRM_HIL_CALIBRATION_DIR"] = str(folder)
        os.environ["MRM_HIL_AUTO_CALIBRATE"] = "1"
        try:
            yield Path(folder)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def _normal(value):
    """As the value reads back from the JSON file (tuples as lists, unknown types as str)."""
    return json.loads(json.dumps(value, default=str))


def digest(key: str) -> dict:
    """The digest entry of one scenario (a key of SCENARIOS), as stored in the JSON file. Needs
    MRM_HIL_CALIBRATION_DIR (:func:`fresh_calibration`): a table from the user's cache would make
    the digest depend on whichever code wrote it."""
    from mrm_hil.config import load_profile
    from mrm_hil.fault_specs import parse_fault
    from mrm_hil.log.reader import open_log
    from mrm_hil.host.session import Session, SessionOptions

    if not os.environ.get("MRM_HIL_CALIBRATION_DIR"):
        raise RuntimeError("digest() needs MRM_HIL_CALIBRATION_DIR set to a fresh folder (log_digests.fresh_calibration())")
    name, controller, faults = SCENARIOS[key]
    with tempfile.TemporaryDirectory(prefix="log-digests-") as tmp:
        path = Path(tmp) / "run.mcap"
        profile = load_profile(name).with_overrides(bus={"channel": CHANNEL})
        if controller != "pd":  # the table, made in the fresh folder by the code under test
            from mrm_hil.calibration import ensure_calibration

            ensure_calibration(profile, emulated=True)
        result = Session(profile, SessionOptions(controller=controller, duration_s=DURATION_S, lockstep=True,
                                                 log_path=path, seed=SEED,
                                                 faults=tuple(parse_fault(f) for f in faults))).run()
        log = open_log(path)
        entry = {"exit": result.exit_code, "reason": result.reason,
                 "stats": {k: v for k, v in result.stats.items() if k not in WALL_CLOCK_STATS}}
        for topic in TOPICS:
            records = [repr({k: v for k, v in m.items() if k not in WALL_CLOCK_FIELDS}) for m in log.messages(topic)]
            entry[topic] = [len(records), hashlib.sha1("\n".join(records).encode()).hexdigest()]
    return _normal(entry)


def digests(keys=None, progress=True) -> dict:
    """key -> digest over the scenarios (all by default), in a fresh calibration folder."""
    out = {}
    with fresh_calibration():
        for key in keys or SCENARIOS:
            out[key] = digest(key)
            if progress:
                print(f"{key}: exit {out[key]['exit']}, {out[key]['/cycle'][0]} cycles", file=sys.stderr)
    return out


def _same(a, b) -> bool:
    """Equal, a NaN matching a NaN (a stat may be NaN, and NaN != NaN)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def differences(expected: dict | None, actual: dict | None) -> list[str]:
    """What differs between two entries of one scenario, one line each ([] if nothing)."""
    if expected is None or actual is None:
        return ["missing in the " + ("first (stored)" if expected is None else "second (current)") + " file"]
    out = []
    for part in ("exit", "reason"):
        if not _same(expected.get(part), actual.get(part)):
            out.append(f"{part}: {expected.get(part)!r} -> {actual.get(part)!r}")
    es, acs = expected.get("stats", {}), actual.get("stats", {})
    changed = sorted(k for k in es.keys() | acs.keys() if k not in es or k not in acs or not _same(es[k], acs[k]))
    if changed:
        out.append("stats: " + ", ".join(f"{k} {es.get(k, '(absent)')!r} -> {acs.get(k, '(absent)')!r}" for k in changed))
    for topic in sorted((expected.keys() | actual.keys()) - {"exit", "reason", "stats"}):
        e, a = expected.get(topic), actual.get(topic)
        if e is None or a is None or len(e) != 2 or len(a) != 2:
            if not _same(e, a):
                out.append(f"{topic}: {e!r} -> {a!r}")
            continue
        if e[0] != a[0]:
            out.append(f"{topic}: record count {e[0]} -> {a[0]}")
        elif e[1] != a[1]:
            out.append(f"{topic}: same {e[0]} records, hash {e[1][:12]} -> {a[1][:12]}")
    return out


def write(path: Path, data: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=1, default=str) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="?", help="JSON file to write the current tree's digests to")
    ap.add_argument("--refresh", action="store_true", help=f"rewrite {STORED.relative_to(STORED.parents[2])} (all scenarios)")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two JSON files (exit 1 if they differ)")
    args = ap.parse_args(argv)
    if sum(map(bool, (args.out, args.refresh, args.compare))) != 1:
        ap.error("give one of: OUT.json, --refresh, --compare A B")
    if args.compare:
        a, b = (json.loads(Path(f).read_text()) for f in args.compare)
        differ = [k for k in list(a) + [k for k in b if k not in a] if not _same(a.get(k), b.get(k))]
        for key in differ:
            print(f"differs: {key}: " + "; ".join(differences(a.get(key), b.get(key))))
        print(f"{len(a.keys() | b.keys())} scenarios, {len(differ)} differ")
        return 1 if differ else 0
    write(STORED if args.refresh else Path(args.out), digests())
    return 0


if __name__ == "__main__":
    sys.exit(main())
