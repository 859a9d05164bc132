"""Plug-ins found through entry-point groups (protocols: mrm_hil.protocols; controllers:
mrm_hil.controllers): the one rule for finding one by name, loaded on demand, never at import."""

from __future__ import annotations

import sys
from importlib.metadata import EntryPoint, EntryPoints, entry_points

__all__ = ["AmbiguousEntryPoint", "names", "find_entry_point"]


class AmbiguousEntryPoint(LookupError):
    """Two different targets are registered under one name; ``targets`` lists them (sorted)."""

    def __init__(self, targets: list[str]):
        super().__init__(", ".join(targets))
        self.targets = targets


# Reading every installed distribution's metadata costs ~10 ms a group; a session looks up its
# protocol and its controller, a sweep runs hundreds of sessions. What is installed is read once
# per sys.path (a plug-in put on sys.path later is found; one installed into a folder already on
# it while the process runs is not), and per entry_points function (tests replace it).
_GROUPS: dict[tuple, EntryPoints] = {}


def _registered(group: str) -> EntryPoints:
    key = (group, tuple(sys.path), entry_points)
    found = _GROUPS.get(key)
    if found is None:
        found = _GROUPS[key] = entry_points(group=group)
    return found


def names(group: str) -> list[str]:
    """The names registered in the group, sorted."""
    return sorted({ep.name for ep in _registered(group)})


def find_entry_point(group: str, name: str) -> EntryPoint | None:
    """The entry point registered as `name` in `group`, None when none is. The same target
    registered twice (an editable install beside stale metadata) is one; two different targets
    raise AmbiguousEntryPoint, for the caller to name in its one-line error."""
    matches = _registered(group).select(name=name)
    targets = sorted({ep.value for ep in matches})
    if not targets:
        return None
    if len(targets) > 1:
        raise AmbiguousEntryPoint(targets)
    return next(ep for ep in matches if ep.value == targets[0])
