"""What a profile tells the MIT driver ([bus.options] with bus.protocol = "mit"): the actuator model's
field ranges, the id the actuators reply on, each joint's CiA 406 link encoder and how the brakes
are driven. Checked when the profile is loaded (a mistake is the profile's, exit 2)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mrm_hil.errors import ProtocolError

from .codec import MAX_ID, MIN_ID, MitRanges


class MitOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    reply_id: Annotated[int, Field(ge=1, le=0x7FF)] = Field(
        0x7F0, description="the id the actuators are set to reply on (their \"master id\"); not 0x000, CANopen's "
        "NMT id, on a bus with the CANopen link encoders")
    encoder_node_ids: list[Annotated[int, Field(ge=1, le=0x7E)]] = Field(
        description="per joint, in joint order: the CANopen node id of its CiA 406 absolute link encoder (an MIT "
        "actuator has no load-side encoder)")
    encoder_heartbeat_ms: Annotated[int, Field(ge=10, le=1000)] = Field(
        100, description="the encoders' producer heartbeat the host sets and consumes")
    brake: Literal["with-motor-mode"] = Field(
        "with-motor-mode", description="how each joint's brake is driven: \"with-motor-mode\", the actuator's own "
        "brake, released in motor mode and engaged out of it (so engaging it also takes the torque off)")
    position_min_rad: float = MitRanges.position_min_rad
    position_max_rad: float = MitRanges.position_max_rad
    velocity_min_rad_s: float = MitRanges.velocity_min_rad_s
    velocity_max_rad_s: float = MitRanges.velocity_max_rad_s
    kp_min_nm_per_rad: float = MitRanges.kp_min_nm_per_rad
    kp_max_nm_per_rad: float = MitRanges.kp_max_nm_per_rad
    kd_min_nm_s_per_rad: float = MitRanges.kd_min_nm_s_per_rad
    kd_max_nm_s_per_rad: float = MitRanges.kd_max_nm_s_per_rad
    torque_min_nm: float = MitRanges.torque_min_nm
    torque_max_nm: float = MitRanges.torque_max_nm

    @property
    def ranges(self) -> MitRanges:
        return MitRanges(**{name: getattr(self, name) for pair in MitRanges.pairs() for name in pair})


def options_of(profile) -> MitOptions:
    """The profile's MIT options, checked against its joints (ProtocolError: one line, what is wrong)."""
    try:
        options = MitOptions.model_validate(profile.bus.options)
        ranges = options.ranges
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "options"
        raise ProtocolError(f"bus.options.{where}: {first['msg']}") from None
    except ValueError as e:
        raise ProtocolError(f"bus.options: {e}") from None
    n = len(profile.joints)
    if len(options.encoder_node_ids) != n:
        raise ProtocolError(f"bus.options.encoder_node_ids: {len(options.encoder_node_ids)} given, one per joint "
                            f"({n}) needed")
    for j in profile.joints:
        if not MIN_ID <= j.node_id <= MAX_ID:
            raise ProtocolError(f"joint {j.name}: actuator id {j.node_id} is outside {MIN_ID}..{MAX_ID}")
        # the command's torque is the output's: the joint's limit, link side, must be on the wire
        most = j.torque_limit_nm * j.gear_ratio
        if not (ranges.torque_min_nm <= -most and most <= ranges.torque_max_nm):
            raise ProtocolError(f"joint {j.name}: torque limit {j.torque_limit_nm:g} N·m x gear ratio {j.gear_ratio:g} "
                                f"= {most:g} N·m at the output is outside the actuator's torque range "
                                f"[{ranges.torque_min_nm:g}, {ranges.torque_max_nm:g}] N·m")
    return options
