"""The compiled (numba) kernels: where their cache lives, and compiling them before a loop starts.

The emulator's plant and modules, the host's measurement step, the CRC and the intention's RBF
step are numba functions with ``cache=True``. The first process that runs them compiles them
(about 15-20 s on a 2-core machine) and writes machine code to a cache; every later process loads
it in milliseconds. Without a say of ours numba keeps that cache in ``__pycache__`` next to the
sources, which fails for a read-only site-packages (it then falls back to a folder of its own).
So mrm-hil names one folder, the user's cache directory (platformdirs), unless NUMBA_CACHE_DIR is
set: it works for editable, wheel and read-only installs alike and is the folder the CLI names.

Numba reads NUMBA_CACHE_DIR once, when it is first imported: :func:`use_kernel_cache` must run
before that (mrm_hil/__init__.py calls it); if numba was imported earlier its own choice stands.

:func:`prepare` is what the CLI calls before a session, an emulator or a calibration starts: on a
cold cache it compiles every kernel up front (a short lock-step session of the shipped profile and
one RBF step), saying once what happens and where the cache lives, so that a first run shows
progress instead of a silent "starting", and no real-time loop ever compiles in its first cycles.
A marker file keyed by the kernels' sources and the numba and Python versions says the cache is
warm; a warm cache costs nothing here (the kernels load lazily as before).
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from pathlib import Path

#: Environment variable numba reads for its cache folder (numba.core.config).
NUMBA_CACHE_ENV = "NUMBA_CACHE_DIR"

#: Modules holding @njit(cache=True) kernels, relative to the package (their sources key the marker).
KERNEL_MODULES = (
    "compiled_crc.py",
    "core/feedback_cycle.py",
    "core/intention.py",
    "emulator/cycle.py",
    "emulator/human.py",
    "emulator/plant.py",
)


def user_cache_dir() -> Path:
    """mrm-hil's folder in the user's cache directory (~/.cache/mrm-hil on Linux)."""
    import platformdirs

    return Path(platformdirs.user_cache_dir("mrm-hil", appauthor=False))


def use_kernel_cache() -> None:
    """Point numba's cache at <user cache>/numba unless NUMBA_CACHE_DIR is set or numba is loaded."""
    if NUMBA_CACHE_ENV in os.environ or "numba" in sys.modules:
        return
    os.environ[NUMBA_CACHE_ENV] = str(user_cache_dir() / "numba")


def kernel_cache_dir() -> Path | None:
    """Where the compiled kernels are cached; None when numba chose (it was imported first)."""
    value = os.environ.get(NUMBA_CACHE_ENV)
    return Path(value) if value else None


def _sources_key() -> str:
    import numba

    digest = hashlib.sha256(f"{numba.__version__} {sys.version_info[:3]}".encode())
    package = Path(__file__).resolve().parent
    for name in KERNEL_MODULES:
        digest.update((package / name).read_bytes())
    return digest.hexdigest()[:16]


def _marker() -> Path:
    folder = kernel_cache_dir() or user_cache_dir() / "numba"
    return folder / f"mrm-hil-kernels-{_sources_key()}.ready"


def kernels_cached() -> bool:
    """True when this install's kernels were compiled into the cache before."""
    return _marker().is_file()


_PREPARED = {"done": False}


def prepare() -> float:
    """Compile every kernel now if the cache is cold; returns the seconds it took (0.0 if warm).

    Once per process; a failure to write the marker only means that the next run compiles again."""
    if _PREPARED["done"] or kernels_cached():
        _PREPARED["done"] = True
        return 0.0
    t0 = time.perf_counter()
    _compile_all()
    elapsed = time.perf_counter() - t0
    _PREPARED["done"] = True
    marker = _marker()
    try:
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(f"compiled in {elapsed:.1f} s\n")
    except OSError:
        pass
    return elapsed


def prepare_with_progress() -> None:
    """prepare(), saying what happens and where the cache lives when it compiles (the CLI)."""
    if _PREPARED["done"] or kernels_cached():
        _PREPARED["done"] = True
        return
    from mrm_hil.progress import progress

    where = kernel_cache_dir() or "numba's default folder"
    with progress(f"compiling the numba kernels: once per install, about 20 s (cache: {where})",
                  done="kernels compiled", say_always=True):
        prepare()


def _compile_all() -> None:
    # Running the code is the one way to compile every kernel with the argument types the
    # session uses: a 50 ms lock-step PD session of the shipped mrm2 (emulator, host measurement,
    # CRC, human) without a log, and one RBF axis (its constructor takes a step).
    from mrm_hil.config import load_profile
    from mrm_hil.core.intention import RBFAxis
    from mrm_hil.runtime import Session, SessionOptions

    profile = load_profile("mrm2").with_overrides(bus={"channel": f"mrm-hil-kernels-{os.getpid()}"})
    Session(profile, SessionOptions(controller="pd", lockstep=True, duration_s=0.05, live_status=False)).run()
    RBFAxis((0.0, 1.0), 0.5, (1.0, 1.0, 1.0), 1.0)
