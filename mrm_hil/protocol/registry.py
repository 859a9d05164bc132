"""Finding a protocol by the name a profile gives (`bus.protocol`): an installed plug-in of the
entry-point group "mrm_hil.protocols" (mrmcan ships with mrm-hil), or a MODULE:ATTR path to a
protocol object (a lab's own protocol before it is packaged, a test's)."""

from __future__ import annotations

import importlib

import mrm_hil.plugins as plugins  # the one rule for finding a plug-in by name
from mrm_hil.errors import ProtocolError

ENTRY_POINT_GROUP = "mrm_hil.protocols"
DEFAULT_PROTOCOL = "mrmcan"


def available_protocols() -> list[str]:
    """Names registered in the entry-point group, sorted."""
    return plugins.names(ENTRY_POINT_GROUP)


def load_protocol(name: str):
    """The protocol object registered under `name` ("mrmcan" -> mrm_hil.drivers.mrmcan:PROTOCOL), or
    the object a MODULE:ATTR path names.

    Raises ProtocolError for a name nobody registered (listing the known ones), for a plugin
    that fails to import (the original error is chained, never swallowed), for two different
    plugins registered under one name, and for an object that is not a protocol of that name.
    """
    if ":" in name:
        module_name, _, attr = name.partition(":")
        try:
            protocol = importlib.import_module(module_name)
            for part in attr.split("."):
                protocol = getattr(protocol, part)
        except Exception as e:
            raise ProtocolError(f"protocol {name!r} failed to load: {type(e).__name__}: {e}") from e
        where, expected = name, getattr(protocol, "name", None)
    else:
        try:
            entry_point = plugins.find_entry_point(ENTRY_POINT_GROUP, name)
        except plugins.AmbiguousEntryPoint as e:
            raise ProtocolError(f"protocol {name!r} is registered more than once: {', '.join(e.targets)}") from None
        if entry_point is None:
            known = ", ".join(available_protocols()) or "none"
            raise ProtocolError(f"unknown protocol {name!r}; known protocols: {known}; or MODULE:ATTR")
        try:
            protocol = entry_point.load()
        except Exception as e:
            raise ProtocolError(
                f"protocol {name!r} ({entry_point.value}) failed to load: {type(e).__name__}: {e}"
            ) from e
        where, expected = f"{name!r} ({entry_point.value})", name
    if protocol is None or getattr(protocol, "name", None) != expected or not callable(getattr(protocol, "host_link", None)):
        raise ProtocolError(f"protocol {where} is not a protocol object named {expected!r}: {protocol!r}")
    return protocol
