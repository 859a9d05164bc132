"""Every pydantic model of mrm-hil, and the loader that turns a profile file into one frozen object.

A profile is a TOML file (stdlib tomllib, no extra dependency) describing the bus, the control
rate, every joint module, the arm, the emulator's truth, the human, safety limits and controller
gains. Unknown keys, NaN/inf and out-of-range values are rejected with a one-line ConfigError that
names the field.
"""

from __future__ import annotations

import hashlib
import json
import math
import operator
import re
import tomllib
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from mrm_hil.errors import ConfigError

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


#: The longest session (run, emulate, experiment, bench): a week. Beyond any session the runtime is
#: for (its log alone would be ~100 GB at 1 kHz), far below what its time arithmetic holds (int64
#: ns: 292 years; the emulator's waiting human starts at 1e9 s, emulator/arm.py).
MAX_DURATION_S = 7 * 24 * 3600.0


def check_duration(value, option: str) -> float:
    """A run time in s, finite, > 0 and at most MAX_DURATION_S; ConfigError naming the option."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= MAX_DURATION_S:
        raise ConfigError(f"{option} {value}: must be > 0 and at most {MAX_DURATION_S:g} s (a week)")
    return float(value)


def check_seed(value, option: str) -> int:
    """A seed: a whole number >= 0 (numpy seeds its generators from non-negative integers only)."""
    try:
        seed = operator.index(value)
    except TypeError:
        seed = None
    if seed is None or isinstance(value, bool) or seed < 0:
        raise ConfigError(f"{option} {value}: must be a whole number >= 0")
    return seed


class BusConfig(_Model):
    interface: str = Field("virtual", description="python-can interface: virtual, udp_multicast, socketcan, pcan, ...")
    # udp_multicast: GROUP[:PORT], a symbolic name meaning the default group; kept on this machine
    # (loopback) unless it ends in "@lan", which opens the bus to every host on the LAN
    channel: str = "mrm-hil"
    bitrate_bps: Annotated[int, Field(ge=10_000, le=1_000_000)] = 1_000_000
    protocol: str = "mrmcan"
    receive_window_s: Annotated[float, Field(gt=0, le=0.01)] = 0.0007
    # Polling halves the udp_multicast round trip on an idle 2-vCPU VM (410 -> 171 us, `mrm-hil
    # bench` floor) but on a loaded one the polling host starves the emulator process of CPU
    # (feedback lost in 17 % of cycles instead of 2.5 %, 15 s PD sessions): off unless asked for.
    busy_poll: bool = Field(False, description="wait for frames by polling (no sleep in the kernel) on buses "
                            "shared with other processes (a dedicated core); never on the in-process virtual bus")

    @field_validator("channel")
    @classmethod
    def _udp_scope_known(cls, channel: str, info) -> str:
        if info.data.get("interface") == "udp_multicast" and "@" in channel:
            scope = channel.rpartition("@")[2].strip().lower()
            if scope not in ("loopback", "lan"):  # transport.UDP_SCOPES
                raise ValueError(f"udp_multicast scope {scope!r} is neither loopback nor lan")
        return channel


class ControlConfig(_Model):
    rate_hz: Annotated[float, Field(ge=10, le=4000)] = 1000.0
    controller: Literal["proposed", "drc", "dismc", "pd"] = "proposed"
    duration_s: Annotated[float, Field(gt=0, le=MAX_DURATION_S)] = 10.0
    spin_window_s: Annotated[float, Field(ge=0, le=0.005)] = 0.0002
    # a loop blackout (skipped periods or feedback lost from any joint) longer than this makes the
    # controller continue from the measured state instead of pulling back to where its reference
    # stopped (Controller.resync); 0 never
    resync_gap_s: Annotated[float, Field(ge=0, le=10)] = 0.02


class Plane(str, Enum):
    vertical = "vertical"
    horizontal = "horizontal"


class ArmConfig(_Model):
    plane: Plane = Plane.vertical
    link_length_m: tuple[PositiveFloat, ...]
    link_mass_kg: tuple[PositiveFloat, ...]
    tip_mass_kg: tuple[NonNegativeFloat, ...] | None = None
    start_pose_rad: tuple[float, ...]
    link_viscous_nm_s_per_rad: NonNegativeFloat = 0.05

    @model_validator(mode="after")
    def _lengths_match(self) -> "ArmConfig":
        n = len(self.link_length_m)
        if not 1 <= n <= 3:
            raise ValueError(f"link_length_m: a planar arm has 1 to 3 links, got {n}")
        for name in ("link_mass_kg", "start_pose_rad"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name}: needs {n} values (one per link), got {len(getattr(self, name))}")
        if self.tip_mass_kg is not None and len(self.tip_mass_kg) != n:
            raise ValueError(f"tip_mass_kg: needs {n} values, got {len(self.tip_mass_kg)}")
        return self

    @property
    def n_joints(self) -> int:
        return len(self.link_length_m)

    @property
    def gravity_mps2(self) -> tuple[float, float]:
        return (0.0, -9.81) if self.plane is Plane.vertical else (0.0, 0.0)


class DriveConfig(_Model):
    """Harmonic-drive compliance law of METHOD.md section 2 (nominal values)."""

    k_f0_nm_per_rad: PositiveFloat = 1.9e4
    c_f_per_nm: PositiveFloat = 0.027
    k_w0_nm_per_rad: PositiveFloat = 20.0
    c_w_per_nm: PositiveFloat = 4.0


class FrictionConfig(_Model):
    """Motor-side Stribeck friction (eq. 19) in the link-referred velocity v = theta_m_d/gamma."""

    viscous_nm_s_per_rad: NonNegativeFloat = 0.01
    coulomb_nm: NonNegativeFloat = 0.02
    stribeck_nm: NonNegativeFloat = 0.008
    stribeck_s2_per_rad2: NonNegativeFloat = 400.0


class JointConfig(_Model):
    name: str
    node_id: Annotated[int, Field(ge=1, le=15)]
    gear_ratio: Annotated[float, Field(ge=1)] = 100.0
    motor_inertia_kg_m2: PositiveFloat = 2.5e-5
    motor_encoder_counts_per_rev: Annotated[int, Field(ge=64, le=1 << 22)] = 16384
    link_encoder_bits: Annotated[int, Field(ge=10, le=20)] = 19
    link_encoder_zero_count: Annotated[int, Field(ge=0)] = 0
    torque_limit_nm: Annotated[float, Field(gt=0, le=1.0)] = 0.4
    position_min_rad: float = -math.pi
    position_max_rad: float = math.pi
    speed_limit_rad_s: PositiveFloat = 3.0
    # module firmware, link side: a drive's own speed limit, above the host's speed_limit_rad_s so
    # that the host's supervision (a controlled stop) acts first; the module's is the backstop
    # when the host does not (category 0: brake, torque off, fault OVERSPEED)
    module_speed_limit_rad_s: PositiveFloat = 4.5
    command_timeout_s: Annotated[float, Field(gt=0, le=1.0)] = 0.02
    # module firmware: ENABLE needs a HOST_HEARTBEAT (100 ms period) at most this old, and an
    # ENABLED module faults (HOST_LOST) when the last one gets older. At least 2 periods, so that
    # one lost heartbeat frame is no fault; at most 1 s, as long as a third party could keep an
    # enabled module going with torque commands after its host is gone. 0.3 s = 3 periods.
    heartbeat_timeout_s: Annotated[float, Field(ge=0.2, le=1.0)] = 0.3
    # module firmware: after this long without a command (lost frames, a stalled host) the module
    # adds link-side viscous damping to the last torque until commands return or the timeout trips,
    # so that a torque meant for a moving arm does not keep accelerating it (0: no damping)
    silence_damping_after_s: Annotated[float, Field(gt=0, le=1.0)] = 0.003
    silence_damping_nm_s_per_rad: NonNegativeFloat = 10.0
    drive: DriveConfig = DriveConfig()
    friction: FrictionConfig = FrictionConfig()

    @model_validator(mode="after")
    def _check(self) -> "JointConfig":
        if self.position_min_rad >= self.position_max_rad:
            raise ValueError("position_min_rad must be below position_max_rad")
        if self.link_encoder_zero_count >= 1 << self.link_encoder_bits:
            raise ValueError(f"link_encoder_zero_count must be below 2**link_encoder_bits = {1 << self.link_encoder_bits}")
        if self.module_speed_limit_rad_s < self.speed_limit_rad_s:
            raise ValueError(f"module_speed_limit_rad_s ({self.module_speed_limit_rad_s}) must be at least "
                             f"speed_limit_rad_s ({self.speed_limit_rad_s}): the host's supervision acts first")
        return self


class ForceSensorConfig(_Model):
    present: bool = True
    node_id: Annotated[int, Field(ge=1, le=0x7F)] = 0x20
    noise_n: NonNegativeFloat = 0.1
    bias_drift_n: NonNegativeFloat = 0.2
    bias_period_s: PositiveFloat = 20.0
    delay_cycles: Annotated[int, Field(ge=0, le=10)] = 1


class EmulatorConfig(_Model):
    """The emulated modules' truth: how they deviate from the nominal values above."""

    seed: int = Field(7, ge=0, description="seeds the drive's deviations from nominal (not --seed)")
    drive_deviation_rel: Annotated[float, Field(ge=0, le=0.5)] = 0.10
    friction_deviation_rel: Annotated[float, Field(ge=0, le=0.5)] = 0.20
    structural_damping_nm_s_per_rad: NonNegativeFloat = 1.0
    hysteresis_nm: NonNegativeFloat = 0.3
    hysteresis_slope_nm_per_rad: PositiveFloat = 1.0e4
    kinematic_error_rad: NonNegativeFloat = 0.0
    substep_s: Annotated[float, Field(gt=0, le=0.0005)] = 0.0002
    brake_engage_s: Annotated[float, Field(ge=0, le=0.2)] = 0.015
    brake_release_s: Annotated[float, Field(ge=0, le=0.2)] = 0.015
    brake_holding_torque_nm: PositiveFloat = 1.0
    force_sensor: ForceSensorConfig = ForceSensorConfig()
    faults: tuple[str, ...] = Field((), description="fault specs as for --fault, e.g. 'drop-feedback:at=2,joint=1'")

    @field_validator("faults")
    @classmethod
    def _faults_parse(cls, faults: tuple[str, ...]) -> tuple[str, ...]:
        from mrm_hil.emulator.faults import parse_fault

        for text in faults:
            try:
                parse_fault(text)
            except ConfigError as e:
                raise ValueError(str(e).replace("--fault ", "")) from None
        return faults


class HumanConfig(_Model):
    present: bool = True
    stiffness_n_per_m: PositiveFloat = 300.0
    damping_ns_per_m: NonNegativeFloat = 12.0
    impedance_variation_rel: Annotated[float, Field(ge=0, le=0.5)] = 0.2
    amplitude_m: Annotated[float, Field(ge=0, le=0.2)] = 0.05
    frequency_hz: Annotated[float, Field(gt=0, le=5)] = 1.0
    ramp_in_s: NonNegativeFloat = 1.0
    tilt_max_rad: NonNegativeFloat = 0.3
    drift_rel: Annotated[float, Field(ge=0, le=0.5)] = 0.1


class ForceReaction(str, Enum):
    stop = "stop"
    compliant_hold = "compliant_hold"


class SafetyConfig(_Model):
    feedback_loss_limit: Annotated[int, Field(ge=0, le=1000)] = 3
    crc_error_limit: Annotated[int, Field(ge=0, le=1000)] = 5
    encoder_jump_limit: Annotated[int, Field(ge=0, le=1000)] = 2
    overrun_limit: Annotated[int, Field(ge=1, le=10000)] = 10
    discovery_timeout_s: PositiveFloat = 0.5
    ack_timeout_s: Annotated[float, Field(gt=0, le=5)] = 0.1
    force_safe_n: PositiveFloat = 7.5
    force_hard_limit_n: PositiveFloat = 40.0
    force_reaction: ForceReaction = ForceReaction.stop
    stop_ramp_s: PositiveFloat = 0.2
    stuck_torsion_margin: Annotated[float, Field(gt=1)] = 3.0
    torque_mismatch_limit_nm: PositiveFloat = 20.0
    torque_mismatch_cycles: Annotated[int, Field(ge=1, le=1000)] = 10

    @model_validator(mode="after")
    def _force_band(self) -> "SafetyConfig":
        # the safe band ends below the hard limit: above it the supervision would stop before the
        # controller's force reaction could ever act
        if not self.force_safe_n < self.force_hard_limit_n:
            raise ValueError(f"force_safe_n: {self.force_safe_n} N must be below force_hard_limit_n "
                             f"({self.force_hard_limit_n} N)")
        return self


class Profile(_Model):
    name: str
    description: str = ""
    bus: BusConfig = BusConfig()
    control: ControlConfig = ControlConfig()
    arm: ArmConfig
    joints: tuple[JointConfig, ...]
    emulator: EmulatorConfig = EmulatorConfig()
    human: HumanConfig = HumanConfig()
    safety: SafetyConfig = SafetyConfig()
    controllers: dict[str, dict[str, float]] = Field(default_factory=dict)
    calibration_path: str | None = None

    @field_validator("name")
    @classmethod
    def _name_is_a_file_name(cls, name: str) -> str:
        # the name makes file names (logs/<name>-..., calibration/<name>-<hash>.npz): a "/" or
        # "../" would put them elsewhere, a leading "-" or "." makes an option or a hidden file
        if not _PROFILE_NAME.fullmatch(name):
            raise ValueError(f"{name!r}: use 1 to 64 letters, digits, '.', '_' or '-', starting with a letter "
                             "or digit (the name makes the log and calibration file names)")
        return name

    @field_validator("controllers")
    @classmethod
    def _controllers_known(cls, tables: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
        known = ControlConfig.model_fields["controller"].annotation.__args__
        for name in tables:
            if name not in known:
                raise ValueError(f"{name}: unknown controller (known: {', '.join(known)})")
        return tables

    @model_validator(mode="after")
    def _joints_match(self) -> "Profile":
        if len(self.joints) != self.arm.n_joints:
            raise ValueError(f"joints: the arm has {self.arm.n_joints} links but {len(self.joints)} joints are listed")
        ids = [j.node_id for j in self.joints]
        if len(set(ids)) != len(ids):
            raise ValueError(f"joints: node_id values must be unique, got {ids}")
        for j, q0 in zip(self.joints, self.arm.start_pose_rad):
            if not j.position_min_rad <= q0 <= j.position_max_rad:
                raise ValueError(f"arm.start_pose_rad: {q0} is outside joint {j.name}'s position limits")
        # a module expects a command every period: a timeout shorter than two periods trips
        # between two ordinary commands (10 Hz and the 20 ms of a 1 kHz drive: every cycle)
        period_s = 1.0 / self.control.rate_hz
        for j in self.joints:
            if j.command_timeout_s < 2 * period_s:
                raise ValueError(f"joints: {j.name}.command_timeout_s = {j.command_timeout_s} s is shorter than two "
                                 f"control periods ({2 * period_s:g} s at {self.control.rate_hz:g} Hz)")
        return self

    @model_validator(mode="after")
    def _faults_name_joints(self) -> "Profile":
        # EmulatorConfig parses each spec; which joints exist only the profile knows
        from mrm_hil.emulator.faults import check_faults, parse_fault

        try:
            check_faults(tuple(parse_fault(text) for text in self.emulator.faults), self.n_joints)
        except ConfigError as e:
            raise ValueError(f"emulator.faults: {str(e).replace('--fault ', '')}") from None
        return self

    @model_validator(mode="after")
    def _emulated_arm_integrates(self) -> "Profile":
        # a plant that cannot start (a drive overloaded at rest) or whose sub-steps diverge (NaN
        # within milliseconds, reported by the session as a bus fault) is the profile's error
        from mrm_hil.emulator.plant import profile_plant_problem

        problem = profile_plant_problem(self)
        if problem:
            raise ValueError(problem)
        return self

    @property
    def n_joints(self) -> int:
        return self.arm.n_joints

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.control.rate_hz))

    def canonical_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    @property
    def hash(self) -> str:
        """Content hash of the whole resolved profile (logged with every session)."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()[:16]

    @property
    def plant_hash(self) -> str:
        """Hash of what a calibration depends on: arm, joints and the emulator's truth.

        Human, safety and gains are left out so that tuning a controller keeps the table valid.
        """
        data = self.model_dump(mode="json")
        part = {k: data[k] for k in ("arm", "emulator")}
        # supervision settings of a joint (timeouts, limits) do not change what a calibration measured
        supervision = ("command_timeout_s", "position_min_rad", "position_max_rad", "speed_limit_rad_s",
                       "silence_damping_after_s", "silence_damping_nm_s_per_rad", "module_speed_limit_rad_s",
                       "heartbeat_timeout_s")
        part["joints"] = [{k: v for k, v in j.items() if k not in supervision} for j in data["joints"]]
        part["emulator"] = {k: v for k, v in data["emulator"].items() if k != "faults"}
        return hashlib.sha256(json.dumps(part, sort_keys=True).encode()).hexdigest()[:16]

    def with_overrides(self, **changes) -> "Profile":
        """A validated copy with nested changes, e.g. with_overrides(bus={"interface": "udp_multicast"})."""
        data = self.model_dump(mode="json")
        _deep_update(data, changes)
        return _validate(data, f"profile {self.name} (overridden)")


_PROFILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def _deep_update(base: dict, changes: dict) -> None:
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _deep_update(base[key], value)
        else:
            base[key] = value


def shipped_profiles() -> list[str]:
    folder = resources.files("mrm_hil.profiles")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def resolve_profile_path(name_or_path: str | Path) -> tuple[str, bytes]:
    """Return (a label for messages, the file's bytes) for a path or a shipped profile's name."""
    path = Path(name_or_path)
    if path.suffix in (".toml", ".json") or path.exists() or "/" in str(name_or_path):
        if not path.is_file():
            raise ConfigError(f"profile {name_or_path}: no such file")
        return str(path), path.read_bytes()
    resource = resources.files("mrm_hil.profiles") / f"{name_or_path}.toml"
    if not resource.is_file():
        raise ConfigError(
            f"profile {name_or_path}: not a file and not a shipped profile (shipped: {', '.join(shipped_profiles())})"
        )
    return str(name_or_path), resource.read_bytes()


def load_profile(name_or_path: str | Path) -> Profile:
    label, raw = resolve_profile_path(name_or_path)
    try:
        if label.endswith(".json"):  # what `profile check --json` or a test writes
            data = json.loads(raw.decode("utf-8"))
        else:
            data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, ValueError) as e:
        raise ConfigError(f"profile {label}: not valid {'JSON' if label.endswith('.json') else 'TOML'}: {e}") from e
    except RecursionError:  # the parsers recurse per nesting level
        raise ConfigError(f"profile {label}: nested deeper than the parser can read "
                          f"(a profile is at most {MAX_PROFILE_DEPTH} levels deep)") from None
    if not isinstance(data, dict):
        raise ConfigError(f"profile {label}: (top level): must be a table of keys, got {type(data).__name__}")
    _reject_non_finite(data, label, "", 0)
    return _validate(data, f"profile {label}")


#: Levels of tables and arrays in a profile: joints -> [i] -> drive -> key is 4; more is a mistake
#: (and a free-form table nested thousands deep would exhaust the recursion of the checks below).
MAX_PROFILE_DEPTH = 6


def _reject_non_finite(value, label: str, where: str, depth: int) -> None:
    # TOML allows nan and inf literals; pydantic's allow_inf_nan catches most, but a NaN inside a
    # free-form gains table would otherwise slip through.
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{'profile ' + label}: {where.lstrip('.')}: must be a finite number, got {value}")
    if isinstance(value, (dict, list)) and depth >= MAX_PROFILE_DEPTH:
        raise ConfigError(f"profile {label}: {where.lstrip('.')}: nested deeper than any profile field "
                          f"(at most {MAX_PROFILE_DEPTH} levels)")
    if isinstance(value, dict):
        for k, v in value.items():
            _reject_non_finite(v, label, f"{where}.{k}", depth + 1)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _reject_non_finite(v, label, f"{where}.{i}", depth + 1)


def _validate(data: dict, label: str) -> Profile:
    # Validated as JSON in strict mode: a profile's values are typed (TOML, JSON), so a bool or a
    # string where a number belongs is a mistake, never converted (node_id = true would be node 1,
    # gear_ratio = "100" a silent 100.0); a whole number is still a valid float, as in JSON.
    try:
        text = json.dumps(data, default=_plain)
    except (TypeError, ValueError, RecursionError) as e:
        raise ConfigError(f"{label}: (top level): not plain data: {e}") from None
    try:
        return Profile.model_validate_json(text, strict=True)
    except ValidationError as e:
        first = e.errors()[0]
        loc = [str(p) for p in first["loc"]]
        message = first["msg"]
        if first["type"] == "value_error":
            # a validator's own message, which starts with the field it is about below loc
            message = message.removeprefix("Value error, ")
            head, sep, rest = message.partition(": ")
            if sep and _FIELD_PATH.fullmatch(head):
                loc, message = loc + [head], rest
        where = ".".join(loc) or "(top level)"
        if first["type"] == "extra_forbidden":
            message = "unknown key"
        elif first["type"] == "missing":
            message = "missing field"
        got = first.get("input")
        # a validator's message names the value itself
        quiet = first["type"] in ("missing", "extra_forbidden", "value_error") or isinstance(got, dict)
        got_text = "" if quiet else f" (got {got!r})"
        more = f" [+{e.error_count() - 1} more]" if e.error_count() > 1 else ""
        raise ConfigError(f"{label}: {where}: {message}{got_text}{more}") from e


_FIELD_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*")


def _plain(value):
    """json.dumps default for what with_overrides may be handed besides plain JSON values."""
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and hasattr(value, "dtype"):  # a numpy scalar
        return value.item()
    raise TypeError(f"{type(value).__name__} is not a profile value")
