"""A sweep's SPEC (TOML, validated like a profile) and the sessions it makes.

    profiles = ["mrm2"]                # base profiles, shipped names or paths (relative to the SPEC)
    controllers = ["proposed", "drc"]
    seeds = "0-9"                       # or a list [0, 3, 7]
    duration_s = 5.0                    # per session (absent: each profile's control.duration_s)
    sample = "grid"                     # grid (every combination) | random | lhs (Latin hypercube)
    samples = 20                        # random / lhs: how many points of the varied fields
    metrics = ["force_rms_n", "force_above_safe_share"]   # what the table keeps (absent: all)

    [vary]                              # dotted profile paths
    "human.stiffness_n_per_m" = [100, 300, 600]            # a list (grid)
    "emulator.drive_deviation_rel" = "0:0.2:5"             # start:stop:count, linear ...
    "human.damping_ns_per_m" = "5:40:4:log"                # ... or log-spaced
    "joints.1.drive.k_f0_nm_per_rad" = {uniform = [1.5e4, 2.3e4]}   # random/lhs: a distribution

A grid is the product of the lists and ranges; random and lhs draw `samples` points from each
field's range or distribution (a list is then sampled among its values). Every session is a
(profile, its varied values, controller, seed): each session's profile is validated before any
runs, so a field path that does not exist, a value of the wrong type or out of its range, an empty
range refuse the SPEC (ConfigError, exit 2, naming the field).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from mrm_hil.config import Profile, load_profile
from mrm_hil.errors import ConfigError

SEEDS_RANGE = "N-M (inclusive) or a list of integers"


class SweepSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    profiles: list[str] = Field(min_length=1, description="base profiles: shipped names or paths (relative to the SPEC)")
    controllers: list[str] = Field(["proposed"], min_length=1, description="controllers, each session once per one")
    seeds: list[int] | str = Field([0], description=f"session seeds: {SEEDS_RANGE}")
    duration_s: float | None = Field(None, gt=0, le=3600, description="seconds per session (absent: the profile's)")
    sample: Literal["grid", "random", "lhs"] = Field("grid", description="how the varied fields combine")
    samples: int | None = Field(None, ge=1, le=100_000, description="random / lhs: points drawn")
    sample_seed: int = Field(0, ge=0, description="random / lhs: the draw's seed")
    vary: dict[str, Any] = Field({}, description="dotted profile path -> list | range | distribution")
    metrics: list[str] | None = Field(None, description="metrics the table keeps (absent: every one)")

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, seeds):
        return parse_seeds(seeds)


def parse_seeds(seeds) -> list[int]:
    if isinstance(seeds, str):
        low, sep, high = seeds.partition("-")
        if not sep or not low.strip().isdigit() or not high.strip().isdigit() or int(low) > int(high):
            raise ValueError(f"{seeds!r}: {SEEDS_RANGE}")
        return list(range(int(low), int(high) + 1))
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"{seeds!r}: {SEEDS_RANGE} (non-negative)")
    return list(seeds)


@dataclass(frozen=True)
class Session:
    """One session of a sweep: what it runs, and the key a rerun of the same SPEC finds it by."""

    profile_name: str
    profile: Profile
    varied: tuple[tuple[str, Any], ...]  # (dotted path, value) in the SPEC's order
    controller: str
    seed: int
    duration_s: float
    key: str


def _range(field: str, text: str) -> list[float]:
    parts = text.split(":")
    try:
        start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
    except (IndexError, ValueError):
        raise ConfigError(f"vary.{field}: {text!r}: a range is start:stop:count[:log]") from None
    kind = parts[3] if len(parts) > 3 else "lin"
    if count < 1 or kind not in ("lin", "log") or len(parts) > 4:
        raise ConfigError(f"vary.{field}: {text!r}: a range is start:stop:count[:log], count >= 1")
    if kind == "log":
        if start <= 0 or stop <= 0:
            raise ConfigError(f"vary.{field}: {text!r}: a log range needs positive ends")
        return [float(v) for v in np.geomspace(start, stop, count)]
    return [float(v) for v in np.linspace(start, stop, count)]


def _values(field: str, spec) -> list:
    """The grid values of one varied field."""
    if isinstance(spec, list):
        if not spec:
            raise ConfigError(f"vary.{field}: an empty list")
        return list(spec)
    if isinstance(spec, str):
        return _range(field, spec)
    raise ConfigError(f"vary.{field}: a grid takes a list or a start:stop:count range, got {spec!r}")


def _draw(field: str, spec, u: np.ndarray) -> list:
    """`len(u)` values of a field from uniform [0, 1) numbers u (random or stratified)."""
    if isinstance(spec, list):
        if not spec:
            raise ConfigError(f"vary.{field}: an empty list")
        return [spec[min(int(x * len(spec)), len(spec) - 1)] for x in u]
    if isinstance(spec, str):
        values = _range(field, spec)
        low, high = min(values), max(values)
        log = spec.endswith(":log")
        return [float(math.exp(math.log(low) + x * (math.log(high) - math.log(low)))) if log else float(low + x * (high - low))
                for x in u]
    if isinstance(spec, dict) and len(spec) == 1:
        (kind, bounds), = spec.items()
        if kind in ("uniform", "loguniform") and isinstance(bounds, list) and len(bounds) == 2:
            low, high = float(bounds[0]), float(bounds[1])
            if not low < high or (kind == "loguniform" and low <= 0):
                raise ConfigError(f"vary.{field}: {kind} [{low:g}, {high:g}]: an empty or non-positive range")
            if kind == "uniform":
                return [float(low + x * (high - low)) for x in u]
            return [float(math.exp(math.log(low) + x * (math.log(high) - math.log(low)))) for x in u]
        if kind == "normal" and isinstance(bounds, list) and len(bounds) == 2 and float(bounds[1]) > 0:
            from statistics import NormalDist

            dist = NormalDist(float(bounds[0]), float(bounds[1]))
            return [float(dist.inv_cdf(min(max(x, 1e-12), 1 - 1e-12))) for x in u]
    raise ConfigError(f"vary.{field}: {spec!r}: a list, a start:stop:count range, or one of "
                      "{uniform = [low, high]}, {loguniform = [low, high]}, {normal = [mean, sd]}")


def points(spec: SweepSpec) -> list[tuple[tuple[str, Any], ...]]:
    """The varied fields' combinations the SPEC asks for (one empty one without `vary`)."""
    fields = list(spec.vary)
    if not fields:
        return [()]
    if spec.sample == "grid":
        if spec.samples is not None:
            raise ConfigError("samples: a grid takes every combination; samples is for random or lhs")
        return [tuple(zip(fields, combo)) for combo in itertools.product(*(_values(f, spec.vary[f]) for f in fields))]
    if spec.samples is None:
        raise ConfigError(f"samples: {spec.sample} needs how many points to draw")
    rng = np.random.default_rng(spec.sample_seed)
    columns = []
    for f in fields:
        if spec.sample == "lhs":  # one point in each of `samples` strata, strata shuffled per field
            u = (rng.permutation(spec.samples) + rng.random(spec.samples)) / spec.samples
        else:
            u = rng.random(spec.samples)
        columns.append(_draw(f, spec.vary[f], u))
    return [tuple(zip(fields, row)) for row in zip(*columns)]


def _apply(base: Profile, varied: tuple[tuple[str, Any], ...]) -> Profile:
    data = base.model_dump(mode="json")
    for path, value in varied:
        node = data
        parts = path.split(".")
        for part in parts[:-1]:
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise ConfigError(f"vary.{path}: {part!r} is not an index of the list (0..{len(node) - 1})")
                node = node[int(part)]
            elif isinstance(node, dict) and part in node and isinstance(node[part], (dict, list)):
                node = node[part]
            else:
                raise ConfigError(f"vary.{path}: the profile has no table {part!r} there")
        last = parts[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise ConfigError(f"vary.{path}: {last!r} is not an index of the list (0..{len(node) - 1})")
            node[int(last)] = value
        elif isinstance(node, dict) and last in node:
            node[last] = value
        else:
            raise ConfigError(f"vary.{path}: the profile has no field {last!r} there")
    try:
        return base.with_overrides(**data)
    except ConfigError as e:
        raise ConfigError(f"vary: {'; '.join(f'{p} = {v!r}' for p, v in varied)}: {e}") from None


def load_spec(path: str | Path) -> tuple[SweepSpec, Path]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sweep SPEC {path}: no such file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"sweep SPEC {path}: not valid TOML: {e}") from None
    return validate_spec(data, f"sweep SPEC {path}"), path.parent


def validate_spec(data: dict, label: str) -> SweepSpec:
    try:
        return SweepSpec.model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(top level)"
        raise ConfigError(f"{label}: {where}: {first['msg'].removeprefix('Value error, ')}") from None


def sessions(spec: SweepSpec, folder: Path | None = None, code_version: str = "") -> list[Session]:
    """Every session of the SPEC, each profile validated (ConfigError naming the field), in a fixed
    order: profile, point, controller, seed."""
    from mrm_hil.control.registry import spec as controller_spec

    for name in spec.controllers:
        controller_spec(name)  # an unknown controller: ConfigError
    out = []
    for name in spec.profiles:
        target = folder / name if folder is not None and (name.endswith((".toml", ".json")) or "/" in name) else name
        base = load_profile(target)
        for point in points(spec):
            profile = _apply(base, point)
            duration = spec.duration_s if spec.duration_s is not None else profile.control.duration_s
            for controller in spec.controllers:
                for seed in spec.seeds:
                    key = session_key(profile, point, controller, seed, duration, code_version)
                    out.append(Session(name, profile, point, controller, seed, duration, key))
    return out


def session_key(profile: Profile, varied, controller: str, seed: int, duration_s: float, code_version: str) -> str:
    """The content hash a rerun finds a finished session by: the profile's hash (the varied values
    applied), the varied values, controller, seed, duration and code version."""
    text = json.dumps([profile.hash, [list(v) for v in varied], controller, seed, duration_s, code_version],
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]
