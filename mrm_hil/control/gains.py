"""Every controller's gains in use for a profile, and where each comes from (the profile, a
default, another profile field): what `profile check` prints and docs/PROFILE.md lists."""

from __future__ import annotations

from dataclasses import dataclass

from mrm_hil.config import Profile


@dataclass(frozen=True)
class Gain:
    key: str
    value: float | int | bool | None  # None: decided by the session (estimator_tare)
    source: str  # "profile", "default" or the profile field it follows (safety.force_safe_n)
    part: str  # where it goes: the core's gains dataclass, IntentionParams, the adapter, run's pd


def controller_gains(profile: Profile) -> dict[str, list[Gain]]:
    """Every controller's gains for `profile`, as `run --controller NAME` resolves them (and
    refuses them: the ConfigError of run for a bad [controllers.NAME] table)."""
    from mrm_hil.control.factory import CONTROLLERS, make_controller, pd_gains
    from mrm_hil.control.paper import GAIN_CLASSES, adapter_options, gain_keys, resolve_gains

    out: dict[str, list[Gain]] = {}
    for name in CONTROLLERS:
        table = profile.controllers.get(name, {})
        if name == "pd":  # run's pd is control.JointPdController, with its own two gains
            make_controller("pd", profile)  # its checks of the values
            out[name] = [Gain(key, value, "profile" if key in table else "default", "JointPdController")
                         for key, value in pd_gains(profile).items()]
            continue
        gains, intention = resolve_gains(profile, name)
        parts = {"gains": (gains, GAIN_CLASSES[name].__name__), "intention": (intention, "IntentionParams")}
        rows = []
        for where in ("gains", "intention", "adapter"):
            for key, kind in gain_keys(name).items():
                if kind != where:
                    continue
                if where == "adapter":
                    value = adapter_options(profile, name)[key]  # None: automatic (decided by the session)
                    part = "adapter"
                else:
                    obj, part = parts[where]
                    value = getattr(obj, key)
                if key in table:
                    source = "profile"
                elif key == "f_safe_n":
                    source = "safety.force_safe_n"
                else:
                    source = "default"
                rows.append(Gain(key, value, source, part))
        out[name] = rows
    return out


def gains_table(gains: list[Gain]) -> dict[str, float | int]:
    """The gains as a [controllers.NAME] table would give them (switches as 0/1)."""
    return {g.key: int(g.value) if isinstance(g.value, bool) else g.value for g in gains if g.value is not None}
