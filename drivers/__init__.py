"""Joint-module protocol drivers, found through the entry-point group "mrm_hil.protocols"."""

from __future__ import annotations

from typing import Any

import mrm_hil.plugins as plugins  # the one rule for finding a plug-in by name
from mrm_hil.errors import ProtocolError

ENTRY_POINT_GROUP = "mrm_hil.protocols"


def available_protocols() -> list[str]:
    """Names registered in the entry-point group, sorted."""
    return plugins.names(ENTRY_POINT_GROUP)


def load_protocol(name: str) -> Any:
    """The protocol object registered under `name`
    ("mrmcan" -> mrm_hil.drivers.mrmcan.PROTOCOL).

    Raises ProtocolError for a name nobody registered (listing the known ones), for a plugin
    that fails to import (the original error is chained, never swallowed), and for two
    different plugins registered under one name.
    """
    try:
        entry_point = plugins.find_entry_point(ENTRY_POINT_GROUP, name)
    except plugins.AmbiguousEntryPoint as e:
        raise ProtocolError(f"protocol {name!r} is registered more than once: {', '.join(e.targets)}") from None
    if entry_point is None:
        known = ", ".join(available_protocols()) or "none"
        raise ProtocolError(f"unknown protocol {name!r}; known protocols: {known}")
    try:
        protocol = entry_point.load()
    except Exception as e:
        raise ProtocolError(
            f"protocol {name!r} ({entry_point.value}) failed to load: {type(e).__name__}: {e}"
        ) from e
    if protocol is None or getattr(protocol, "name", None) != name:
        raise ProtocolError(
            f"protocol {name!r} ({entry_point.value}) is not a protocol object named {name!r}: "
            f"{protocol!r}"
        )
    return protocol
