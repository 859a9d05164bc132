"""Shared fixtures: shipped profiles, a lock-step session runner, and a virtual-bus leak check."""

from __future__ import annotations

import itertools

import pytest

from mrm_hil.config import load_profile

_channels = itertools.count()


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


@pytest.fixture(autouse=True)
def no_leaked_virtual_channels():
    """Every virtual bus a test opens must be shut down by the end of the test."""
    from can.interfaces import virtual

    before = set(virtual.channels)
    yield
    leaked = {name: queues for name, queues in virtual.channels.items() if name not in before and queues}
    assert not leaked, f"virtual CAN channels left open: {sorted(leaked)}"
