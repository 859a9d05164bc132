"""Joint-module protocol drivers, found through the entry-point group "mrm_hil.protocols"."""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

from mrm_hil.errors import ProtocolError

ENTRY_POINT_GROUP = "mrm_hil.protocols"


def available_protocols() -> list[str]:
    """Names registered in the entry-point group, sorted."""
    return sorted({ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)})


def load_protocol(name: str) -> Any:
    """The protocol object registered under `name`
    ("mrmcan" -> mrm_hil.drivers.mrmcan.PROTOCOL).

    Raises ProtocolError for a name nobody registered (listing the known ones), for a plugin
    that fails to import (the original error is chained, never swallowed), and for two
    different plugins registered under one name.
    """
    matches = entry_points(group=ENTRY_POINT_GROUP).select(name=name)
    # The same distribution can appear twice (e.g. an editable install plus stale metadata);
    # the same target is harmless, two different targets are ambiguous.
    targets = sorted({ep.value for ep in matches})
    if not targets:
        known = ", ".join(available_protocols()) or "none"
        raise ProtocolError(f"unknown protocol {name!r}; known protocols: {known}")
    if len(targets) > 1:
        raise ProtocolError(f"protocol {name!r} is registered more than once: {', '.join(targets)}")
    entry_point = next(ep for ep in matches if ep.value == targets[0])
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
