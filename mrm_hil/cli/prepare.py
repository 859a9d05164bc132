"""What the CLI does before a loop starts, with progress instead of a silent wait: the compiled
kernels (once per install; mrm_hil/kernels.py says where they are cached) and the torque table
of the controllers that need one (the registry's needs_table)."""

from __future__ import annotations

import os
import time
from pathlib import Path

from mrm_hil import kernels
from mrm_hil.cli.progress import progress, say

_PREPARED = {"done": False}


def _warm() -> bool:
    """The kernels are compiled in this process or cached from an earlier one (then: no more checks)."""
    if not _PREPARED["done"] and kernels.kernels_cached():
        _PREPARED["done"] = True
    return _PREPARED["done"]


def prepare() -> float:
    """Compile every kernel now if the cache is cold; returns the seconds it took (0.0 if warm).

    Once per process; a failure to write the marker only means that the next run compiles again."""
    if _warm():
        return 0.0
    t0 = time.perf_counter()
    _compile_all()
    elapsed = time.perf_counter() - t0
    _PREPARED["done"] = True
    marker = kernels.marker_path()
    try:
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(f"compiled in {elapsed:.1f} s\n")
    except OSError:
        pass
    return elapsed


def prepare_kernels() -> None:
    """prepare(), saying what happens and where the cache lives when it compiles (the CLI)."""
    if _warm():
        return
    where = kernels.kernel_cache_dir() or "numba's default folder"
    with progress(f"compiling the numba kernels: once per install, about 20 s (cache: {where})",
                  done="kernels compiled", say_always=True):
        prepare()


def _compile_all() -> None:
    # Running the code is the one way to compile every kernel with the argument types the
    # session uses: a 50 ms lock-step PD session of the shipped mrm2 (emulator, host measurement,
    # CRC, human) without a log, one RBF axis (its constructor takes a step) and a torque-table
    # lookup of 2 and of 3 joints (the shipped arms).
    from mrm_hil.config import load_profile
    from mrm_hil.control.intention import RBFAxis
    from mrm_hil.control.torque_table import TorqueDatabase
    from mrm_hil.host.session import Session, SessionOptions

    profile = load_profile("mrm2").with_overrides(bus={"channel": f"mrm-hil-kernels-{os.getpid()}"})
    Session(profile, SessionOptions(controller="pd", lockstep=True, duration_s=0.05, live_status=False)).run()
    RBFAxis((0.0, 1.0), 0.5, (1.0, 1.0, 1.0), 1.0)
    for n in (2, 3):
        table = [[0.0] * 2**n] * n
        TorqueDatabase((0.0,) * n, (1.0,) * n, (2,) * n, table, table).lookup((0.5,) * n, (0.0,) * n)


def prepare_session(prof, controller: str, emulated: bool) -> Path | None:
    """What a session needs before its loop may start, with progress instead of a silent wait:
    the compiled kernels (once per install) and, for the model-based controllers, the torque
    table (calibrated here on an emulated arm when there is none; a Session never calibrates).
    Returns the table's path (None for a controller that needs none: pd)."""
    from mrm_hil.control.registry import check

    entry = check(controller, prof)  # what the session would refuse, before a calibration
    prepare_kernels()
    if not entry.needs_table:
        return None
    from mrm_hil.calibration import ensure_calibration
    from mrm_hil.control.tables import calibration_path, find_table

    found = find_table(prof)
    if found is not None:
        return found
    with progress(f"calibrating {prof.name} (once per plant)", total=1.0, done="calibrated") as update:
        ensure_calibration(prof, emulated=emulated, progress=say,
                           on_step=lambda t, total, what: update(min(t / total, 1.0), f"calibrating {prof.name}: {what}"))
    return calibration_path(prof)
