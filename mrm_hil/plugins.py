"""Plug-ins found through entry-point groups (protocols: mrm_hil.protocols; controllers:
mrm_hil.controllers): the one rule for finding one by name, loaded on demand, never at import."""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points

__all__ = ["AmbiguousEntryPoint", "names", "find_entry_point"]


class AmbiguousEntryPoint(LookupError):
    """Two different targets are registered under one name; ``targets`` lists them (sorted)."""

    def __init__(self, targets: list[str]):
        super().__init__(", ".join(targets))
        self.targets = targets


def names(group: str) -> list[str]:
    """The names registered in the group, sorted."""
    return sorted({ep.name for ep in entry_points(group=group)})


def find_entry_point(group: str, name: str) -> EntryPoint | None:
    """The entry point registered as `name` in `group`, None when none is. The same target
    registered twice (an editable install beside stale metadata) is one; two different targets
    raise AmbiguousEntryPoint, for the caller to name in its one-line error."""
    matches = entry_points(group=group).select(name=name)
    targets = sorted({ep.value for ep in matches})
    if not targets:
        return None
    if len(targets) > 1:
        raise AmbiguousEntryPoint(targets)
    return next(ep for ep in matches if ep.value == targets[0])
