"""Every pydantic model of mrm-hil, and the loader that turns a profile file into one frozen object.

A profile is a TOML file (stdlib tomllib, no extra dependency) describing the bus, the control
rate, every joint module, the arm, the emulator's truth, the human, safety limits and controller
gains. Unknown keys, NaN/inf and out-of-range values are rejected with a one-line ConfigError that
names the field.

Controller names (control.controller, the keys of [controllers.NAME]): this module is below the
controllers in the layers and imports none of them, so it checks only a name's form
(:func:`controller_name_problem`: a registered name or a MODULE:ATTR path). Whether the controller
registry knows the name is checked where the profile meets it:
:func:`mrm_hil.control.registry.load_profile` (the CLI's loader: load_profile here, then the
registry's check) and the registry's ``build`` (every session that builds its controller).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import operator
import os
import re
import tomllib
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

from pydantic import (BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, ValidationInfo, field_validator,
                      model_validator)

from mrm_hil.protocol.registry import DEFAULT_PROTOCOL
from mrm_hil.errors import ConfigError, ProtocolError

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


#: Node ids a profile may give (joints and the force sensor): 1..127, the node ids of CAN
#: protocols with 7-bit node numbers in their ids (CANopen, the reference protocol). What a
#: protocol refuses within this range (its schedule's limits, a node id it cannot carry, a joint
#: and the sensor on one number) is checked at load time by the protocol itself
#: (Profile._protocol_takes_the_nodes).
NODE_ID_MIN = 1
NODE_ID_MAX = 0x7F


@functools.cache
def _installed_protocols() -> tuple[str, ...]:
    # one scan of the entry points per process (~6 ms each): profiles are validated often
    from mrm_hil.protocol.registry import available_protocols

    return tuple(available_protocols())


@functools.cache
def _protocol(name: str):
    from mrm_hil.protocol.registry import load_protocol

    return load_protocol(name)


class BusConfig(_Model):
    """The CAN bus the host and the modules talk on, and the protocol they speak."""

    interface: str = Field("virtual", description="python-can interface: virtual (in-process, the emulator's "
                           "default), udp_multicast (between processes or hosts), socketcan, pcan, ... "
                           "(`run --bus` overrides it)")
    # udp_multicast stays on loopback unless "@lan" asks for more: a LAN is shared with other hosts
    channel: str = Field("mrm-hil", description="python-can channel, e.g. can0 for socketcan. On udp_multicast "
                         "GROUP[:PORT] or a symbolic name meaning the default group; kept on this machine (loopback) "
                         "unless it ends in \"@lan\", which opens the bus to every host on the LAN")
    bitrate_bps: Annotated[int, Field(ge=10_000, le=1_000_000)] = Field(
        1_000_000, description="bus bit rate; sets the worst-case bus load (`mrm-hil busload`: refused above 100 %)")
    protocol: str = Field(DEFAULT_PROTOCOL, description="joint-module protocol: the name of an installed protocol (the "
                          "entry-point group mrm_hil.protocols; mrmcan ships with mrm-hil); an unknown name is refused "
                          "when the profile is loaded")
    receive_window_s: Annotated[float, Field(gt=0, le=0.01)] = Field(
        0.0007, description="real time: how long after a TORQUE_CMD the host waits for its answers when some have "
        "not arrived by the next period (normally they arrived while the loop slept)")
    # Polling halves the udp_multicast round trip on an idle 2-vCPU VM (410 -> 171 us, `mrm-hil
    # bench` floor) but on a loaded one the polling host starves the emulator process of CPU
    # (feedback lost in 17 % of cycles instead of 2.5 %, 15 s PD sessions): off unless asked for.
    busy_poll: bool = Field(False, description="wait for frames by polling (no sleep in the kernel) on buses "
                            "shared with other processes (a dedicated core); never on the in-process virtual bus")
    options: dict[str, Any] = Field({}, description="the protocol's own settings ([bus.options]): what its "
                                    "PROTOCOL.md lists (mit: the actuator model's ranges, the reply id, the link "
                                    "encoders' node ids); checked by the protocol when the profile is loaded")

    @field_validator("channel")
    @classmethod
    def _udp_scope_known(cls, channel: str, info) -> str:
        if info.data.get("interface") == "udp_multicast" and "@" in channel:
            scope = channel.rpartition("@")[2].strip().lower()
            if scope not in ("loopback", "lan"):  # transport.UDP_SCOPES
                raise ValueError(f"udp_multicast scope {scope!r} is neither loopback nor lan")
        return channel

    @field_validator("protocol")
    @classmethod
    def _protocol_installed(cls, name: str) -> str:
        # `run` would fail opening it (exit 3) after the profile passed `profile check`: a name
        # nobody installed is the profile's mistake, refused with it (exit 2)
        known = _installed_protocols()
        if ":" in name:  # MODULE:ATTR, a protocol not packaged (yet): it must load
            try:
                _protocol(name)
            except ProtocolError as e:
                raise ValueError(str(e)) from None
        elif name not in known:
            raise ValueError(f"unknown protocol {name!r}; installed protocols: {', '.join(known) or 'none'}")
        return name


#: A registered controller's name (the registry's table, an installed plugin's entry point): lower
#: case letters, digits, "_" and "-", starting with a letter.
CONTROLLER_NAME = re.compile(r"[a-z][a-z0-9_-]{0,63}")
#: A plugin's MODULE:ATTR path given as a controller's name (pkg.mod:MyController).
CONTROLLER_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


def controller_name_problem(name) -> str | None:
    """What is wrong with the form of a controller's name, None when it has the form of one
    (whether the registry knows it is mrm_hil.control.registry's check)."""
    if not isinstance(name, str) or not (CONTROLLER_NAME.fullmatch(name) or CONTROLLER_PATH.fullmatch(name)):
        return ("not a controller name: a registered name is 1 to 64 lower-case letters, digits, '_' or '-' "
                "starting with a letter; a plugin's is MODULE:ATTR")
    return None


class ControlConfig(_Model):
    """The control loop: its rate, the controller a session runs, and how the loop waits."""

    rate_hz: Annotated[float, Field(ge=10, le=4000)] = Field(
        1000.0, description="control rate: one TORQUE_CMD and one answer per joint every period (`--rate` overrides it)")
    controller: str = Field(
        "proposed", description="controller a session runs unless `--controller` says otherwise: a name the "
        "controller registry knows (the built-in ones are listed under [controllers.NAME] below), an installed "
        "plugin's (entry-point group mrm_hil.controllers) or a plugin's MODULE:ATTR; gains in [controllers.NAME]",
        json_schema_extra={"allowed": "controller registry"})
    duration_s: Annotated[float, Field(gt=0, le=MAX_DURATION_S)] = Field(
        10.0, description="run time of a session after enabling, at most a week (`--duration` overrides it)")
    spin_window_s: Annotated[float, Field(ge=0, le=0.005)] = Field(
        0.0002, description="real time: the loop sleeps until this long before each deadline, then spins; a window "
        "of a period or more never sleeps (docs/TARGETS.md \"Busy wait\"; `--spin-window` overrides it)")
    resync_gap_s: Annotated[float, Field(ge=0, le=10)] = Field(
        0.02, description="a loop blackout (skipped periods or feedback lost from any joint) longer than this makes "
        "the controller continue from the measured state instead of pulling back to where its reference stopped "
        "(Controller.resync); 0: never")

    @field_validator("controller")
    @classmethod
    def _controller_named(cls, name: str) -> str:
        # the form only (see the module docstring): the registry checks that it knows the name
        problem = controller_name_problem(name)
        if problem:
            raise ValueError(problem)
        return name


class Plane(str, Enum):
    vertical = "vertical"
    horizontal = "horizontal"


class ArmConfig(_Model):
    """The planar arm's geometry and masses (the controller's nominal model and the emulator's truth)."""

    plane: Plane = Field(Plane.vertical, description="plane the arm moves in: vertical (gravity 9.81 m/s² in the "
                         "plane) or horizontal (no gravity load)")
    link_length_m: tuple[PositiveFloat, ...] = Field(description="length of each link, base first: 1 to 3 links, "
                                                     "one joint each")
    link_mass_kg: tuple[PositiveFloat, ...] = Field(description="mass of each link (one value per link)")
    tip_mass_kg: tuple[NonNegativeFloat, ...] | None = Field(
        None, description="point mass at the end of each link (one value per link); absent: none")
    start_pose_rad: tuple[float, ...] = Field(description="joint angles the arm rests at on power-up and a session "
                                              "starts from (one per joint), within each joint's position limits")
    link_viscous_nm_s_per_rad: NonNegativeFloat = Field(
        0.05, description="link-side viscous damping of every joint (bearings), the emulator's truth and the model's")
    urdf: str | None = Field(
        None, description="the arm's URDF: a shipped one's name (mrm2, mrm3) or a path ending in .urdf, relative to "
        "the profile file that names it: the chain from base_link to "
        "tip_link through each joint's urdf_joint, checked when the profile is loaded (one line naming the file and "
        "the element); `profile check` prints its chain, masses and gravity torques at the start pose beside the "
        "planar model's. The host and the emulator still use the planar model of the fields above")
    base_link: str = Field("base_link", description="the URDF link the arm stands on (its frame is the base frame)")
    tip_link: str = Field("tip", description="the URDF link at the hand (the task-space point, the force sensor)")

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
    """Harmonic-drive compliance law of METHOD.md section 2 (nominal values): link-side torsion
    arctan(c_f tau_f) / (c_f k_f0) of the flexspline plus (1 - exp(-c_w |tau_w|)) / (gamma c_w k_w0) of
    the wave generator (tau_w = tau_f / gamma, motor side)."""

    k_f0_nm_per_rad: PositiveFloat = Field(1.9e4, description="flexspline stiffness at zero torque (link side)")
    c_f_per_nm: PositiveFloat = Field(0.027, description="flexspline shape c_f, per N·m of link-side torque (METHOD.md eq. 9)")
    k_w0_nm_per_rad: PositiveFloat = Field(20.0, description="wave-generator stiffness at zero torque (motor side)")
    c_w_per_nm: PositiveFloat = Field(4.0, description="wave-generator shape c_w, per N·m of motor-side torque (eq. 11)")


class FrictionConfig(_Model):
    """Motor-side Stribeck friction (eq. 19) in the link-referred velocity v = theta_m_d/gamma:
    f = b v + (f_c + f_s exp(-f_tau v²)) sgn(v), nominal values (the controller's model)."""

    viscous_nm_s_per_rad: NonNegativeFloat = Field(0.01, description="viscous coefficient b (motor-side torque per "
                                                   "link-referred velocity)")
    coulomb_nm: NonNegativeFloat = Field(0.02, description="Coulomb friction f_c (motor side)")
    stribeck_nm: NonNegativeFloat = Field(0.008, description="Stribeck excess f_s at rest over Coulomb (motor side)")
    stribeck_s2_per_rad2: NonNegativeFloat = Field(400.0, description="Stribeck decay f_tau (in exp(-f_tau v²))")


class JointConfig(_Model):
    """One joint module: drive, encoders, limits and its firmware's timeouts (one [[joints]] table per link,
    base first)."""

    name: str = Field(description="the joint's name in messages and logs; with `extends`, a [[joints]] table of "
                      "the child overrides the parent's joint of this name")
    node_id: Annotated[int, Field(ge=NODE_ID_MIN, le=NODE_ID_MAX)] = Field(
        description="the module's node id on the bus, unique among the joints (mrmcan: FEEDBACK 0x100 + node, "
        "TORQUE_CMD group (node - 1) // 4)")
    gear_ratio: Annotated[float, Field(ge=1)] = Field(100.0, description="harmonic-drive reduction gamma (motor "
                                                      "turns per link turn; dimensionless)")
    motor_inertia_kg_m2: PositiveFloat = Field(2.5e-5, description="rotor inertia (motor side)")
    motor_encoder_counts_per_rev: Annotated[int, Field(ge=64, le=1 << 22)] = Field(
        16384, description="motor encoder resolution, per motor revolution")
    link_encoder_bits: Annotated[int, Field(ge=10, le=20)] = Field(
        19, description="absolute link encoder resolution: 2**bits counts per link revolution")
    link_encoder_zero_count: Annotated[int, Field(ge=0)] = Field(
        0, description="link encoder count at link angle 0 (its mounting offset), below 2**link_encoder_bits")
    torque_limit_nm: PositiveFloat = Field(
        0.4, description="motor-side torque limit the module clamps to (link side: times gear_ratio); at most what "
        "the protocol's command carries (mrmcan: 1.0235 N·m)")
    position_min_rad: float = Field(-math.pi, description="lowest link angle the host's supervision allows")
    position_max_rad: float = Field(math.pi, description="highest link angle the host's supervision allows "
                                    "(above position_min_rad)")
    speed_limit_rad_s: PositiveFloat = Field(3.0, description="link speed above which the host's supervision "
                                             "makes a controlled stop")
    # the module's is the backstop when the host does not act (category 0 stop)
    module_speed_limit_rad_s: PositiveFloat = Field(
        4.5, description="module firmware, link side: the drive's own speed limit, at least speed_limit_rad_s so that "
        "the host's supervision (a controlled stop) acts first; above it the module brakes, turns the torque off and "
        "faults OVERSPEED")
    command_timeout_s: Annotated[float, Field(gt=0, le=1.0)] = Field(
        0.02, description="module firmware: an enabled module without a TORQUE_CMD for this long brakes and faults; "
        "at least two control periods")
    # At least 2 heartbeat periods, so that one lost heartbeat frame is no fault; at most 1 s, as
    # long as a third party could keep an enabled module going with torque commands after its
    # host is gone. 0.3 s = 3 periods.
    heartbeat_timeout_s: Annotated[float, Field(ge=0.2, le=1.0)] = Field(
        0.3, description="module firmware: ENABLE needs a HOST_HEARTBEAT (sent every 100 ms) at most this old, and an "
        "enabled module faults (HOST_LOST) when the last one gets older")
    # so that a torque meant for a moving arm does not keep accelerating it after the host went quiet
    silence_damping_after_s: Annotated[float, Field(gt=0, le=1.0)] = Field(
        0.003, description="module firmware: after this long without a command (lost frames, a stalled host) the "
        "module adds link-side viscous damping to the last torque until commands return or the timeout trips")
    silence_damping_nm_s_per_rad: NonNegativeFloat = Field(
        10.0, description="module firmware: that damping, link side (0: none)")
    urdf_joint: str | None = Field(None, description="the joint's name in arm.urdf; absent: its name")
    drive: DriveConfig = Field(DriveConfig(), description="the drive's compliance law: [joints.drive]")
    friction: FrictionConfig = Field(FrictionConfig(), description="the motor's friction: [joints.friction]")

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
    """The six-axis force/torque sensor at the hand, as the hardware has it: a node on the bus,
    answering each cycle in the bus protocol's framing (mrmcan: FT_FEEDBACK; CiA 402: the node's
    TPDO1 with fx, fy in 0.01 N). Profiles written before this table gave present and node_id under
    [emulator.force_sensor]; they are read there still, as if given here."""

    present: bool = Field(True, description="the arm has the sensor (drc and dismc use its force; it is logged "
                          "for every controller)")
    node_id: Annotated[int, Field(ge=NODE_ID_MIN, le=NODE_ID_MAX)] = Field(
        0x20, description="the sensor's node id (mrmcan: FT_FEEDBACK 0x180 + node; CiA 402: TPDO1 0x180 + node); "
        "over mrmcan it may equal a joint's, whose frames use other ids")


#: the sensor's keys that once were under [emulator.force_sensor] (read there still, moved)
_SENSOR_HARDWARE_KEYS = ("present", "node_id")


class EmulatedForceSensorConfig(_Model):
    """How the emulated force sensor measures: the human's force plus bias and noise, delayed."""

    noise_n: NonNegativeFloat = Field(0.1, description="emulated: standard deviation of the white noise on each force axis")
    bias_drift_n: NonNegativeFloat = Field(0.2, description="emulated: amplitude of the slow sinusoidal bias drift on "
                                           "each force axis")
    bias_period_s: PositiveFloat = Field(20.0, description="emulated: period of that bias drift")
    delay_cycles: Annotated[int, Field(ge=0, le=10)] = Field(
        1, description="emulated: the force a frame carries is this many control periods old")


class EmulatorConfig(_Model):
    """The emulated modules' truth: how they deviate from the nominal values above."""

    seed: int = Field(7, ge=0, description="seeds the drive's and friction's deviations from nominal (not --seed, "
                      "which seeds the human and the noise: a calibration stays valid across session seeds)")
    drive_deviation_rel: Annotated[float, Field(ge=0, le=0.5)] = Field(
        0.10, description="each true drive parameter is nominal x (1 + d), d uniform in +-this (a fraction)")
    friction_deviation_rel: Annotated[float, Field(ge=0, le=0.5)] = Field(
        0.20, description="the same for the viscous, Coulomb and Stribeck friction (a fraction)")
    structural_damping_nm_s_per_rad: NonNegativeFloat = Field(
        1.0, description="damping of the drive's torsion rate (link side)")
    hysteresis_nm: NonNegativeFloat = Field(0.3, description="the drive's Dahl hysteresis torque bound H (link side)")
    hysteresis_slope_nm_per_rad: PositiveFloat = Field(
        1.0e4, description="rate constant sigma of the Dahl hysteresis (its torque per torsion near zero)")
    kinematic_error_rad: NonNegativeFloat = Field(
        0.0, description="amplitude of the drive's kinematic error at twice the wave-generator angle (link side; "
        "excites the drive resonance at some rotor speeds)")
    substep_s: Annotated[float, Field(gt=0, le=0.0005)] = Field(
        0.0002, description="integration step of the emulated plant (RK4 sub-steps within each control period)")
    brake_engage_s: Annotated[float, Field(ge=0, le=0.2)] = Field(
        0.015, description="delay from the BRAKE_ENGAGE command to the brake holding")
    brake_release_s: Annotated[float, Field(ge=0, le=0.2)] = Field(
        0.015, description="delay from the BRAKE_RELEASE command to the brake letting go")
    brake_holding_torque_nm: PositiveFloat = Field(1.0, description="the brake's holding torque on the motor shaft "
                                                   "(motor side; it slips above)")
    force_sensor: EmulatedForceSensorConfig = Field(EmulatedForceSensorConfig(), description="how the emulated force "
                                                    "sensor measures: [emulator.force_sensor]")
    faults: tuple[str, ...] = Field((), description="fault specs as for --fault, e.g. 'drop-feedback:at=2,joint=1' "
                                    "(added to those of --fault)")

    @field_validator("faults")
    @classmethod
    def _faults_parse(cls, faults: tuple[str, ...]) -> tuple[str, ...]:
        from mrm_hil.fault_specs import parse_fault

        for text in faults:
            try:
                parse_fault(text)
            except ConfigError as e:
                raise ValueError(str(e).replace("--fault ", "")) from None
        return faults


class HumanConfig(_Model):
    """The emulated human (METHOD.md section 3): a limb impedance at the hand pulled towards a hidden,
    slowly drifting handshake intention. Seeded by --seed."""

    present: bool = Field(True, description="a human holds the hand (`--no-human` overrides it)")
    stiffness_n_per_m: PositiveFloat = Field(300.0, description="the limb's stiffness G_H at the hand")
    damping_ns_per_m: NonNegativeFloat = Field(12.0, description="the limb's damping C_H at the hand")
    impedance_variation_rel: Annotated[float, Field(ge=0, le=0.5)] = Field(
        0.2, description="slow variation of G_H and C_H around their values (a fraction)")
    amplitude_m: Annotated[float, Field(ge=0, le=0.2)] = Field(0.05, description="handshake amplitude of the intention")
    frequency_hz: Annotated[float, Field(gt=0, le=5)] = Field(1.0, description="handshake frequency")
    ramp_in_s: NonNegativeFloat = Field(1.0, description="the intention ramps in over this long (smoothly from the "
                                        "start pose)")
    tilt_max_rad: NonNegativeFloat = Field(0.3, description="the handshake's direction is tilted from vertical by a "
                                           "seeded angle of up to about this")
    drift_rel: Annotated[float, Field(ge=0, le=0.5)] = Field(0.1, description="slow drift of the amplitude (a fraction)")


class ForceReaction(str, Enum):
    stop = "stop"
    compliant_hold = "compliant_hold"


class SafetyConfig(_Model):
    """The host's supervision: what ends a session with a controlled stop (exit 4) or a safe hold."""

    feedback_loss_limit: Annotated[int, Field(ge=0, le=1000)] = Field(
        3, description="control cycles in a row without a valid FEEDBACK from a joint before a controlled stop")
    crc_error_limit: Annotated[int, Field(ge=0, le=1000)] = Field(
        5, description="corrupted frames (bad CRC) of a joint, counted over the session, before a controlled stop")
    encoder_jump_limit: Annotated[int, Field(ge=0, le=1000)] = Field(
        2, description="implausible encoder samples in a row (a step faster than 4x the speed limit) before a "
        "controlled stop; below it the sample is dropped")
    overrun_limit: Annotated[int, Field(ge=1, le=10000)] = Field(
        10, description="consecutive control cycles with skipped periods before a safe hold; twice as many: a "
        "controlled stop")
    discovery_timeout_s: PositiveFloat = Field(0.5, description="every module and the sensor must answer within "
                                               "this long after the session starts, else it refuses to enable")
    ack_timeout_s: Annotated[float, Field(gt=0, le=5)] = Field(
        0.1, description="wait for each CONTROL_ACK (homing, enabling, braking) before the phase fails")
    force_safe_n: PositiveFloat = Field(7.5, description="interaction force the controllers keep below (F_safe; "
                                        "the default of the gains' f_safe_n); time above it is reported")
    force_hard_limit_n: PositiveFloat = Field(40.0, description="interaction force above which force_reaction "
                                              "acts (above force_safe_n)")
    force_reaction: ForceReaction = Field(ForceReaction.stop, description="above force_hard_limit_n: stop (a "
                                          "controlled stop, exit 4) or compliant_hold (hold, exit 0)")
    stop_ramp_s: PositiveFloat = Field(0.2, description="a controlled stop holds the arm at most this long before "
                                       "the brakes engage (sooner once it is at rest)")
    stuck_torsion_margin: Annotated[float, Field(gt=1)] = Field(
        3.0, description="the encoders may disagree by up to this times the torsion of the torque limit before a "
        "stuck or slipped encoder is declared (a factor)")
    torque_mismatch_limit_nm: PositiveFloat = Field(
        20.0, description="the drive torque the torsion shows may differ this much from the motor's (link side, "
        "low-passed over 20 ms) for torque_mismatch_cycles before a stuck or slipped encoder is declared")
    torque_mismatch_cycles: Annotated[int, Field(ge=1, le=1000)] = Field(
        10, description="control cycles in a row above torque_mismatch_limit_nm before a stuck or slipped encoder "
        "is declared (a controlled stop)")

    @model_validator(mode="after")
    def _force_band(self) -> "SafetyConfig":
        # the safe band ends below the hard limit: above it the supervision would stop before the
        # controller's force reaction could ever act
        if not self.force_safe_n < self.force_hard_limit_n:
            raise ValueError(f"force_safe_n: {self.force_safe_n} N must be below force_hard_limit_n "
                             f"({self.force_hard_limit_n} N)")
        return self


#: What `extends` means (Profile.extends's description and docs/PROFILE.md).
EXTENDS_RULES = (
    "a profile to start from: a shipped profile's name (mrm2) or a path relative to this file "
    "(base.toml, ../x.toml). That file is read as raw data (it need not be a whole profile, and may "
    "extend another) and this file's keys are merged over it: tables key by key, nested tables too; "
    "arrays replace the parent's whole, except [[joints]]: each [[joints]] table here names a joint of "
    "the parent (name = ...) and is merged over that joint, key by key; the other joints stay as they "
    "are, in the parent's order; a name the parent has no joint of is refused (to change the number of "
    "joints, write the profile without extends). name and description are this file's (not inherited).")


class Profile(_Model):
    """The top level of a profile file."""

    _folder: str | None = PrivateAttr(None)  # (see folder)
    _path_folders: dict = PrivateAttr(default_factory=dict)  # PATH_KEYS -> the folder its value is relative to

    name: str = Field(description="the profile's name: 1 to 64 letters, digits, '.', '_' or '-', starting with a "
                      "letter or digit (it makes the log and calibration file names)")
    description: str = Field("", description="one line for people: what the profile is for")
    # consumed by load_profile before validation; excluded from the dump, so from both hashes: a
    # profile that extends another hashes the same as the same values written out in full
    extends: str | None = Field(None, exclude=True, description=EXTENDS_RULES)
    bus: BusConfig = Field(BusConfig(), description="the CAN bus and its protocol")
    control: ControlConfig = Field(ControlConfig(), description="the control loop and the controller it runs")
    arm: ArmConfig = Field(description="the arm's geometry, masses and start pose")
    joints: tuple[JointConfig, ...] = Field(description="the joint modules: one [[joints]] table per link, base first")
    force_sensor: ForceSensorConfig = Field(ForceSensorConfig(), description="the force/torque sensor at the hand "
                                            "on the bus: [force_sensor]")
    emulator: EmulatorConfig = Field(EmulatorConfig(), description="the emulated modules' truth and force sensor")
    human: HumanConfig = Field(HumanConfig(), description="the emulated human")
    safety: SafetyConfig = Field(SafetyConfig(), description="the host's supervision limits")
    controllers: dict[str, dict[str, float]] = Field(
        default_factory=dict, description="gains of the controllers: a [controllers.NAME] table gives those of the "
        "controller NAME over its defaults (booleans as 0/1); `mrm-hil profile check` prints every controller's "
        "gains in use")
    calibration_path: str | None = Field(
        None, description="where the calibration table of this profile is read and written; {name} and {plant_hash} "
        "are substituted, a relative path is relative to the working directory; absent: "
        "<folder>/<name>-<plant_hash>.npz, the folder being $MRM_HIL_CALIBRATION_DIR or else the user's cache "
        "folder (~/.cache/mrm-hil/calibration on Linux), whatever folder a command runs from")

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
    def _controllers_named(cls, tables: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
        # the form only: whether the registry knows each name is checked where the profile meets
        # it (mrm_hil.control.registry.check_profile; this module imports no controller)
        for name in tables:
            problem = controller_name_problem(name)
            if problem:
                raise ValueError(f"{name or repr(name)}: {problem}")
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
    def _remember_folders(self, info: ValidationInfo) -> "Profile":
        # where the files it names are (file_path): the validators below read them
        context = info.context or {}
        self._folder = context.get("folder")
        self._path_folders = context.get("path_folders", {})
        return self

    @model_validator(mode="after")
    def _urdf_is_the_arm(self) -> "Profile":
        if self.arm.urdf is not None:
            from mrm_hil.urdf_chain import UrdfError, read_urdf_chain

            try:
                read_urdf_chain(self.urdf_path, self.urdf_joint_names, self.arm.base_link, self.arm.tip_link)
            except UrdfError as e:
                raise ValueError(f"arm.urdf: {e}") from None
        return self

    @property
    def urdf_path(self) -> Path | None:
        """arm.urdf as a path: a shipped URDF's, or the one named (see file_path); None without one."""
        from mrm_hil.urdf_chain import is_shipped_name, shipped_urdf

        urdf = self.arm.urdf
        if urdf is None:
            return None
        return shipped_urdf(urdf) if is_shipped_name(urdf) else self.file_path(("arm", "urdf"), urdf)

    @property
    def urdf_joint_names(self) -> list[str]:
        """Each joint's name in the URDF, in joint order."""
        return [j.urdf_joint or j.name for j in self.joints]

    @model_validator(mode="after")
    def _protocol_takes_the_joints(self) -> "Profile":
        # what the protocol's bus schedule refuses (run's bus-load check) is the profile's error
        # too, and so is a torque limit its command cannot carry; a plugin that fails to import
        # stays a ProtocolError (exit 3), as in run
        protocol, ids = _protocol(self.bus.protocol), [j.node_id for j in self.joints]
        try:
            protocol.check_profile(self)
        except ProtocolError as e:
            raise ValueError(f"protocol {self.bus.protocol}: {e}") from None
        try:
            protocol.profile_frames(self)
        except ProtocolError as e:
            raise ValueError(f"joints: protocol {self.bus.protocol} refuses node ids {ids}: {e}") from None
        most = protocol.max_motor_torque_nm()
        for i, j in enumerate(self.joints):
            if most is not None and j.torque_limit_nm > most:
                raise ValueError(f"joints[{i}].torque_limit_nm = {j.torque_limit_nm:g} N·m ({j.name}): protocol "
                                 f"{self.bus.protocol} carries motor torques up to {most:g} N·m")
        return self

    @model_validator(mode="after")
    def _faults_name_joints(self) -> "Profile":
        # EmulatorConfig parses each spec; which joints exist only the profile knows
        from mrm_hil.fault_specs import check_faults, parse_fault

        try:
            check_faults(tuple(parse_fault(text) for text in self.emulator.faults), self.n_joints)
        except ConfigError as e:
            raise ValueError(f"emulator.faults: {str(e).replace('--fault ', '')}") from None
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
        # the URDF's names and path: the plant is still the planar fields' (arm.urdf's description),
        # and a name is not physics
        supervision += ("urdf_joint",)
        part["arm"] = {k: v for k, v in data["arm"].items() if k not in ("urdf", "base_link", "tip_link")}
        part["joints"] = [{k: v for k, v in j.items() if k not in supervision} for j in data["joints"]]
        part["emulator"] = {k: v for k, v in data["emulator"].items() if k != "faults"}
        return hashlib.sha256(json.dumps(part, sort_keys=True).encode()).hexdigest()[:16]

    def file_path(self, key: tuple[str, ...], value: str) -> Path:
        """A path the profile gives at key (one of PATH_KEYS), absolute: relative to the folder of
        the profile file that gives it (a parent's for an inherited one), else to the working
        directory."""
        path = Path(value).expanduser()
        folder = self._path_folders.get(key, self._folder)
        return path if path.is_absolute() or folder is None else Path(folder) / path

    @property
    def folder(self) -> Path | None:
        """The folder of the file this profile was loaded from: where relative paths in it (a
        protocol's description file) start; None for a profile built in memory (they start from
        the working directory)."""
        return None if self._folder is None else Path(self._folder)

    def with_overrides(self, **changes) -> "Profile":
        """A validated copy with nested changes, e.g. with_overrides(bus={"interface": "udp_multicast"})."""
        data = self.model_dump(mode="json")
        _deep_update(data, changes)
        return _validate(data, f"profile {self.name} (overridden)", self._folder, self._path_folders)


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
    """The validated profile of a file or a shipped profile's name, its `extends` chain resolved."""
    label, raw = resolve_profile_path(name_or_path)
    origin = _origin(label, name_or_path)
    folders: dict = {}
    data = _resolve_extends(label, _parse(label, raw), origin, (), folders)
    return _validate(data, f"profile {label}", str(origin[1]), folders)


#: Profiles one `extends` chain may pass through, the first included.
MAX_EXTENDS_DEPTH = 8


def _parse(label: str, raw: bytes) -> dict:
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
    return _sensor_hardware_moved(data, f"profile {label}")  # each file by itself, before an extends merges it


def _origin(label: str, name_or_path) -> tuple[str, object]:
    """(identity of the file for cycle detection, the folder its relative `extends` start from)."""
    path = Path(name_or_path)
    if label == str(name_or_path) and (path.suffix in (".toml", ".json") or path.exists() or "/" in label) \
            and path.is_file():
        return os.path.realpath(path), path.parent
    folder = resources.files("mrm_hil.profiles")
    return os.path.realpath(str(folder / f"{name_or_path}.toml")), folder


#: keys whose value is a file's path, relative to the folder of the profile file that gives it (a
#: child inherits its parent's with the parent's folder)
PATH_KEYS = (("arm", "urdf"), ("bus", "options", "eds"))


def _given_paths(data: dict, folder, folders: dict) -> None:
    """Record the folder of each PATH_KEYS value this file's data gives."""
    for key in PATH_KEYS:
        node = data
        for part in key:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, str):
            folders[key] = str(folder)


def _resolve_extends(label: str, data: dict, origin: tuple[str, object], chain: tuple[tuple[str, str], ...],
                     folders: dict | None = None) -> dict:
    """The raw data of `label` merged over what its `extends` names (recursively); folders gets the
    folder each of its PATH_KEYS values is relative to."""
    folders = {} if folders is None else folders
    chain = chain + ((origin[0], label),)
    if "extends" not in data:
        _given_paths(data, origin[1], folders)
        return data
    spec = data["extends"]
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"profile {label}: extends: must be a shipped profile's name or a path relative to "
                          f"this file, got {spec!r}")
    parent_label, raw, parent_origin = _locate_parent(spec, label, origin[1])
    names = [text for _, text in chain]
    if parent_origin[0] in (key for key, _ in chain):
        raise ConfigError(f"profile {names[0]}: extends makes a cycle: {' -> '.join(names + [parent_label])}")
    if len(chain) >= MAX_EXTENDS_DEPTH:
        raise ConfigError(f"profile {names[0]}: extends chain longer than {MAX_EXTENDS_DEPTH} profiles: "
                          f"{' -> '.join(names + [parent_label])}")
    parent = _resolve_extends(parent_label, _parse(parent_label, raw), parent_origin, chain, folders)
    _given_paths(data, origin[1], folders)  # (the child's own override its parent's)
    merged = _merge_profile(parent, data, label, parent_label)
    merged["extends"] = spec
    return merged


def _locate_parent(spec: str, child_label: str, folder) -> tuple[str, bytes, tuple[str, object]]:
    """(label, bytes, origin) of the profile `spec` names: a path (it ends in .toml or .json or
    has a "/") relative to the extending file's folder, else a shipped profile's name."""
    if Path(spec).suffix in (".toml", ".json") or "/" in spec:
        path = Path(spec).expanduser()
        target = path if path.is_absolute() else folder / spec
        if not target.is_file():
            raise ConfigError(f"profile {child_label}: extends {spec!r}: no such file {target}")
        return str(target), target.read_bytes(), (os.path.realpath(str(target)), Path(str(target)).parent)
    shipped = resources.files("mrm_hil.profiles")
    resource = shipped / f"{spec}.toml"
    if not resource.is_file():
        raise ConfigError(f"profile {child_label}: extends {spec!r}: not a shipped profile (shipped: "
                          f"{', '.join(shipped_profiles())}; a file's path ends in .toml)")
    return spec, resource.read_bytes(), (os.path.realpath(str(resource)), shipped)


def _merge_profile(parent: dict, child: dict, label: str, parent_label: str) -> dict:
    """The child's keys over the parent's (see EXTENDS_RULES); name and description are the child's."""
    merged = {k: v for k, v in parent.items() if k not in ("name", "description", "extends")}
    for key, value in child.items():
        if key == "extends":
            continue
        if key == "joints" and isinstance(merged.get("joints"), list):
            merged[key] = _merge_joints(merged["joints"], value, label, parent_label)
        else:
            merged[key] = _merge_value(merged.get(key), value)
    return merged


def _merge_value(base, value):
    if isinstance(value, dict) and isinstance(base, dict):
        out = dict(base)
        for key, v in value.items():
            out[key] = _merge_value(base.get(key), v)
        return out
    return value  # a scalar, or an array: replaces the parent's whole


def _merge_joints(parent: list, child, label: str, parent_label: str) -> list:
    """Each child [[joints]] table over the parent's joint of its name; the parent's order."""
    theirs = [j.get("name") if isinstance(j, dict) else None for j in parent]
    if not isinstance(child, list):
        raise ConfigError(f"profile {label}: joints: must be an array of [[joints]] tables, got {type(child).__name__}")
    overrides: dict[str, dict] = {}
    for i, table in enumerate(child):
        name = table.get("name") if isinstance(table, dict) else None
        if not isinstance(name, str):
            raise ConfigError(f"profile {label}: joints.{i}.name: with extends, each [[joints]] table names the "
                              f"joint of {parent_label} it overrides (its joints: {', '.join(map(str, theirs))})")
        if name not in theirs:
            raise ConfigError(f"profile {label}: joints.{i}.name: {name!r} is not a joint of {parent_label} (its "
                              f"joints: {', '.join(map(str, theirs))}); with extends, [[joints]] tables override the "
                              "parent's joints by name")
        if name in overrides:
            raise ConfigError(f"profile {label}: joints.{i}.name: joint {name!r} is overridden twice")
        overrides[name] = table
    return [_merge_value(j, overrides[n]) if n in overrides else j for j, n in zip(parent, theirs)]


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


def _sensor_hardware_moved(data: dict, label: str) -> dict:
    """present and node_id describe the hardware ([force_sensor]); profiles written before give
    them under [emulator.force_sensor], read there as if given in [force_sensor]."""
    emulator = data.get("emulator")
    emulated = emulator.get("force_sensor") if isinstance(emulator, dict) else None
    if not isinstance(emulated, dict) or not any(k in emulated for k in _SENSOR_HARDWARE_KEYS):
        return data
    emulated = dict(emulated)
    hardware = data.get("force_sensor")
    hardware = dict(hardware) if isinstance(hardware, dict) else {}
    for key in _SENSOR_HARDWARE_KEYS:
        if key in emulated:
            value = emulated.pop(key)
            if key in hardware and hardware[key] != value:
                raise ConfigError(f"{label}: force_sensor.{key}: given as {hardware[key]!r} and as {value!r} under "
                                  "[emulator.force_sensor], its old place; give it once, in [force_sensor]")
            hardware[key] = value
    return {**data, "emulator": {**emulator, "force_sensor": emulated}, "force_sensor": hardware}


def _validate(data: dict, label: str, folder: str | None = None, path_folders: dict | None = None) -> Profile:
    # Validated as JSON in strict mode: a profile's values are typed (TOML, JSON), so a bool or a
    # string where a number belongs is a mistake, never converted (node_id = true would be node 1,
    # gear_ratio = "100" a silent 100.0); a whole number is still a valid float, as in JSON.
    data = _sensor_hardware_moved(data, label)
    try:
        text = json.dumps(data, default=_plain)
    except (TypeError, ValueError, RecursionError) as e:
        raise ConfigError(f"{label}: (top level): not plain data: {e}") from None
    try:
        return Profile.model_validate_json(text, strict=True,
                                           context={"folder": folder, "path_folders": dict(path_folders or {})})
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
