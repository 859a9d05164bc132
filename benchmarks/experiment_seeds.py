"""The comparison experiment over several seeds: mean [min, max] of each metric per controller.

    python benchmarks/experiment_seeds.py [PROFILE] [--seeds 0-4] [--out DIR]

Runs `mrm-hil experiment`'s sessions (mrm_hil.tools.experiment.run_experiment, no figures) once per
seed into DIR/seed-N, with the profile's calibration table, and prints the Markdown table of
docs/EXPERIMENT.md ("The same over five seeds"). PROFILE may be a file that extends a shipped
one, e.g. a faster human (docs/EXPERIMENT.md, the top of the handshake range).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from mrm_hil.config import load_profile
from mrm_hil.control.registry import interaction_names
from mrm_hil.tools.experiment import run_experiment

CONTROLLERS = interaction_names()  # the registry's interaction controllers: proposed, drc, dismc
#: (column, metric, scale, per joint)
COLUMNS = (
    ("force RMS, N", "force_rms_n", 1.0, False),
    ("force peak, N", "force_peak_n", 1.0, False),
    ("above F_safe, %", "force_above_safe_share", 100.0, False),
    ("intention RMS, mm", "intention_rms_mm", 1.0, False),
    ("tracking RMS, mrad (j1 / j2)", "tracking_rms_rad", 1e3, True),
    ("torque est. RMS, N·m (j1 / j2)", "torque_est_rms_nm", 1.0, True),
    ("chattering, mN·m/cycle (j1 / j2)", "chattering_index_nm", 1e3, True),
)


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-", 1)
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def _cell(values: list[float], digits: int) -> str:
    return f"{statistics.fmean(values):.{digits}f} [{min(values):.{digits}f}, {max(values):.{digits}f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("profile", nargs="?", default="mrm2")
    parser.add_argument("--seeds", default="0-4", help="A range 0-4 or a list 0,2,5.")
    parser.add_argument("--out", type=Path, default=None, help="Folder of the runs (default: a temporary one).")
    args = parser.parse_args()
    profile = load_profile(args.profile)
    out = args.out or Path(tempfile.mkdtemp(prefix="experiment-seeds-"))
    runs = {name: [] for name in CONTROLLERS}
    for seed in _seeds(args.seeds):
        result = run_experiment(profile, out / f"seed-{seed}", seed=seed, controllers=CONTROLLERS, figures=False)
        for name in CONTROLLERS:
            runs[name].append(result.metrics[name])
        print(f"seed {seed}: " + ", ".join(f"{n} exit {result.metrics[n]['exit_code']}" for n in CONTROLLERS), flush=True)
    print()
    print("| controller | " + " | ".join(c for c, _, _, _ in COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    for name in CONTROLLERS:
        cells = []
        for _, key, scale, per_joint in COLUMNS:
            digits = 3 if per_joint and scale == 1.0 else 2
            if per_joint:
                joints = len(runs[name][0][key])
                cells.append(" / ".join(_cell([m[key][j] * scale for m in runs[name]], digits) for j in range(joints)))
            else:
                cells.append(_cell([m[key] * scale for m in runs[name]], digits))
        print(f"| {name} | " + " | ".join(cells) + " |")
    print(f"\nruns in {out}")


if __name__ == "__main__":
    main()
