"""Every controller's gains in use for a profile, and where each comes from (the profile, a
default, another profile field): what `profile check` prints and docs/PROFILE.md lists. The rows
come from the controller registry (mrm_hil/control/registry.py: each entry's settings)."""

from __future__ import annotations

from mrm_hil.control.registry import Gain, controller_gains

__all__ = ["Gain", "controller_gains", "gains_table"]


def gains_table(gains: list[Gain]) -> dict[str, float | int]:
    """The gains as a [controllers.NAME] table would give them (switches as 0/1)."""
    return {g.key: int(g.value) if isinstance(g.value, bool) else g.value for g in gains if g.value is not None}
