"""Shared fixtures: shipped profiles, a virtual-bus channel and a udp_multicast port of the test's
own, a virtual-bus leak check, and hypothesis without deadlines."""

from __future__ import annotations

import itertools
import os

import pytest
from hypothesis import settings

from mrm_hil.config import load_profile

_channels = itertools.count()

# No example may fail for taking long: this VM stalls for 10-300 ms at random, and an example's
# first call of a compiled function loads it from numba's cache. Tests assert outcomes, not time.
settings.register_profile("mrm-hil", deadline=None)
settings.load_profile("mrm-hil")


def pytest_collection_modifyitems(config, items):
    """On pytest-xdist workers, the slow tests first (in their order): on two workers the longest
    ones (the wheel, the processes over udp) then no longer come last, alone on one worker while
    the other idles. A plain run keeps the files' order."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """The numba kernels compiled (or found cached) before any test: on a cold cache the first
    CLI command of a run would compile them and say so on stderr, inside whichever test came first
    (tests that assert one line on stderr). Each xdist worker checks once; warm, it costs nothing."""
    from mrm_hil.cli.prepare import prepare

    prepare()


@pytest.fixture(scope="session", autouse=True)
def shipped_tables(compiled_kernels):
    """The torque tables of the shipped plants (mrm2, whose plant mrm2-vm shares, and mrm3) in the
    calibration folder before any test: a Session never calibrates by itself, and a fresh machine
    has none. Made by the code under test, once: the xdist workers take turns under a file lock,
    so the second finds the first's tables."""
    import fcntl

    from mrm_hil.calibration import ensure_calibration
    from mrm_hil.control.tables import calibration_dir

    folder = calibration_dir()
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".tests.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for name in ("mrm2", "mrm3"):
            ensure_calibration(load_profile(name), emulated=True)


@pytest.fixture
def mrm2():
    return load_profile("mrm2")


@pytest.fixture
def mrm3():
    return load_profile("mrm3")


@pytest.fixture
def channel():
    """A virtual-bus channel name no other test uses (tests must not hear each other)."""
    return f"test-{next(_channels)}"


@pytest.fixture
def udp_port():
    """A UDP port no other test (no other xdist worker, no other pytest run here) is using: the
    kernel's choice of a free one (tests/_waits.py free_udp_port)."""
    from _waits import free_udp_port

    return free_udp_port()


@pytest.fixture(autouse=True)
def no_leaked_virtual_channels():
    """Every virtual bus a test opens must be shut down by the end of the test."""
    from can.interfaces import virtual

    before = set(virtual.channels)
    yield
    leaked = {name: queues for name, queues in virtual.channels.items() if name not in before and queues}
    assert not leaked, f"virtual CAN channels left open: {sorted(leaked)}"
