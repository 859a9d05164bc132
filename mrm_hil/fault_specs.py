"""Fault specifications (the grammar of `--fault KIND[:key=value,...]` and of a profile's emulator.faults list),
shared by the CLI, the profile and the emulator, which applies them (emulator/arm.py).

Keys: at (s, session time the fault starts), joint (1-based), count (frames or cycles), duration
(s), rate (frames per second, babble), code (module fault code), size (encoder jump, rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from mrm_hil.errors import ConfigError
from mrm_hil.protocol.types import DriveFault as FaultCode


class FaultKind(str, Enum):
    drop_feedback = "drop-feedback"
    drop_command = "drop-command"
    delay = "delay"
    duplicate = "duplicate"
    reorder = "reorder"
    corrupt = "corrupt"
    stuck_encoder = "stuck-encoder"
    encoder_jump = "encoder-jump"
    silence = "silence"
    never_appear = "never-appear"
    module_fault = "module-fault"
    babble = "babble"
    drop_status = "drop-status"


_KEYS = {"at": float, "joint": int, "count": int, "duration": float, "rate": float, "code": int, "size": float}
# what a module can report (the project's drive fault codes), NONE being no fault
_INJECTABLE_CODES = tuple(c for c in FaultCode if c is not FaultCode.NONE)


@dataclass(frozen=True)
class FaultSpec:
    kind: FaultKind
    at_s: float = 0.5
    joint: int = 1
    count: int = 1
    duration_s: float | None = None
    rate_hz: float = 20_000.0
    code: int = 16
    size_rad: float = 0.2
    text: str = field(default="", compare=False)

    def active(self, t_s: float) -> bool:
        if t_s < self.at_s:
            return False
        return self.duration_s is None or t_s < self.at_s + self.duration_s


def parse_fault(text: str) -> FaultSpec:
    kind_text, _, rest = text.partition(":")
    try:
        kind = FaultKind(kind_text.strip())
    except ValueError:
        known = ", ".join(k.value for k in FaultKind)
        raise ConfigError(f"--fault {text!r}: unknown kind {kind_text!r} (known: {known})") from None
    values: dict = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, raw = item.partition("=")
        if not eq or key not in _KEYS:
            raise ConfigError(f"--fault {text!r}: bad item {item!r} (keys: {', '.join(_KEYS)})")
        try:
            value = _KEYS[key](raw)
        except ValueError:
            raise ConfigError(f"--fault {text!r}: {key} must be a {_KEYS[key].__name__}, got {raw!r}") from None
        # inf would never end (duration), babble an infinite flood (rate) or jump an encoder by
        # an infinite angle (size): every time and size is a finite number
        if key in ("at", "duration", "rate", "size") and not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"--fault {text!r}: {key} must be a finite number >= 0, got {raw!r}")
        if key in ("joint", "count") and value < 1:
            raise ConfigError(f"--fault {text!r}: {key} must be >= 1, got {raw!r}")
        if key == "code" and value not in _INJECTABLE_CODES:
            known = ", ".join(f"{c.value} ({c.name})" for c in _INJECTABLE_CODES)
            raise ConfigError(f"--fault {text!r}: code must be a module fault code of the protocol: {known}; got {raw!r}")
        values[{"at": "at_s", "duration": "duration_s", "rate": "rate_hz", "size": "size_rad"}.get(key, key)] = value
    if kind is FaultKind.never_appear:
        values.setdefault("at_s", 0.0)
    return FaultSpec(kind=kind, text=text, **values)


def check_faults(faults: tuple[FaultSpec, ...], n_joints: int) -> None:
    for f in faults:
        if f.joint > n_joints:
            raise ConfigError(f"--fault {f.text!r}: joint {f.joint} does not exist (the profile has {n_joints})")
