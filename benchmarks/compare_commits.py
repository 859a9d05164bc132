"""Lock-step speed of this checkout side by side with another commit, in the same minutes.

    python benchmarks/compare_commits.py BASE_REV [--cases mrm2:pd mrm2:proposed mrm3:proposed]
                                                  [--rounds 5] [--duration 3] [--no-log]

BASE_REV is exported (git archive) into a temporary folder and imported from there (its drivers/
linked in as mrm_hil.drivers, as an install maps it); this checkout runs as installed. Each round
runs every case once in each tree, alternating which goes first, in a fresh process each
(`mrm_hil.tools.bench.lockstep_speed`, one repeat: a full lock-step session with its log, against
the simulated time it covers). Prints one JSON line per case: the medians of both, their ratio
(this checkout / base; above 1 is faster) and every round's figures, so that a busy machine shows.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_RUN = """
import json, sys
if sys.argv[5] == "exported":  # the installed checkout must not fill in what the export lacks
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in getattr(f, "__module__", "").lower()]
try:
    from mrm_hil.tools.bench import lockstep_speed
except ImportError:  # before the layers (issue 16, step 2) it was mrm_hil/bench.py
    from mrm_hil.bench import lockstep_speed
r = lockstep_speed(sys.argv[1], sys.argv[2], float(sys.argv[3]), repeats=1, log=sys.argv[4] == "log")
print(json.dumps(r))
"""


def _export(rev: str, into: Path) -> Path:
    tree = into / rev
    tree.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    if (tree / "drivers").is_dir() and not (tree / "mrm_hil" / "drivers").exists():
        (tree / "mrm_hil" / "drivers").symlink_to(tree / "drivers", target_is_directory=True)
    if (tree / "profiles").is_dir() and not (tree / "mrm_hil" / "profiles").exists():
        (tree / "mrm_hil" / "profiles").symlink_to(tree / "profiles", target_is_directory=True)
    return tree


def _speed(tree: Path | None, profile: str, controller: str, duration_s: float, log: bool) -> dict:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    done = subprocess.run([sys.executable, "-c", _RUN, profile, controller, str(duration_s), "log" if log else "nolog",
                           "exported" if tree is not None else "installed"],
                          env=env, capture_output=True, text=True, cwd=tree or ROOT, timeout=900)
    if done.returncode != 0:
        raise SystemExit(f"{'base' if tree else 'this checkout'} {profile} {controller}: {done.stderr[-1500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base")
    ap.add_argument("--cases", nargs="+", default=["mrm2:pd", "mrm2:proposed", "mrm3:proposed"])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--no-log", action="store_true")
    args = ap.parse_args()
    log = not args.no_log
    with tempfile.TemporaryDirectory() as tmp:
        base = _export(args.base, Path(tmp))
        for case in args.cases:
            profile, controller = case.split(":")
            for tree in (base, None):  # warm both numba caches and calibration tables first
                _speed(tree, profile, controller, 0.5, log)
            figures = {"base": [], "head": []}
            for r in range(args.rounds):
                order = [("base", base), ("head", None)]
                for name, tree in order if r % 2 == 0 else order[::-1]:
                    figures[name].append(_speed(tree, profile, controller, args.duration, log)["speedup_median"])
            b, h = statistics.median(figures["base"]), statistics.median(figures["head"])
            print(json.dumps({"case": case, "log": log, "base_rev": args.base, "base_x_realtime": round(b, 2),
                              "head_x_realtime": round(h, 2), "ratio_head_over_base": round(h / b, 3),
                              "rounds": {k: [round(v, 2) for v in vs] for k, vs in figures.items()}}), flush=True)


if __name__ == "__main__":
    main()
