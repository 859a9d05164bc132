"""The compiled (numba) kernels: where their cache lives, and compiling them before a loop starts.

The emulator's plant and modules, the host's measurement step and its per-sample rules, the CRC,
the torque table's lookup and the intention's RBF step are numba functions with ``cache=True``. The first process that runs them compiles them
(about 15-20 s on a 2-core machine) and writes machine code to a cache; every later process loads
it in milliseconds. Without a say of ours numba keeps that cache in ``__pycache__`` next to the
sources, which fails for a read-only site-packages (it then falls back to a folder of its own).
So mrm-hil names one folder, the user's cache directory (platformdirs), unless NUMBA_CACHE_DIR is
set: it works for editable, wheel and read-only installs alike and is the folder the CLI names.

Numba reads NUMBA_CACHE_DIR once, when it is first imported: :func:`use_kernel_cache` must run
before that (mrm_hil/__init__.py calls it); if numba was imported earlier its own choice stands.

mrm_hil/cli/prepare.py is what the CLI calls before a session, an emulator or a calibration starts:
on a cold cache it compiles every kernel up front (a short lock-step session of the shipped profile and
one RBF step), saying once what happens and where the cache lives, so that a first run shows
progress instead of a silent "starting", and no real-time loop ever compiles in its first cycles.
A marker file keyed by the kernels' sources and the numba and Python versions says the cache is
warm; a warm cache costs nothing here (the kernels load lazily as before).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from pathlib import Path

#: Environment variable numba reads for its cache folder (numba.core.config).
NUMBA_CACHE_ENV = "NUMBA_CACHE_DIR"

#: Modules holding @njit(cache=True) kernels (their sources key the marker, with those the default
#: protocol names: ProtocolDriver.kernel_modules).
KERNEL_MODULES = (
    "mrm_hil.host.feedback_cycle",
    "mrm_hil.host.sample_rules",
    "mrm_hil.control.torque_table",
    "mrm_hil.control.intention",
    "mrm_hil.emulator.cycle",
    "mrm_hil.emulator.human",
    "mrm_hil.emulator.plant",
    "mrm_hil.emulator.plant_kernels",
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
    from mrm_hil.protocol.registry import DEFAULT_PROTOCOL, load_protocol

    for name in KERNEL_MODULES + tuple(getattr(load_protocol(DEFAULT_PROTOCOL), "kernel_modules", ())):
        spec = importlib.util.find_spec(name)  # the source file, without importing (numba) the module
        digest.update(Path(spec.origin).read_bytes())
    return digest.hexdigest()[:16]


def marker_path() -> Path:
    folder = kernel_cache_dir() or user_cache_dir() / "numba"
    return folder / f"mrm-hil-kernels-{_sources_key()}.ready"


def kernels_cached() -> bool:
    """True when this install's kernels were compiled into the cache before."""
    return marker_path().is_file()
