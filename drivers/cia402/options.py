"""What a profile tells the CiA 402 driver ([bus.options] with bus.protocol = "cia402"): the drives'
EDS, read with python canopen when the profile is loaded and checked for every object the host's
bring-up and cycle use (a mistake is the profile's: exit 2, one line naming the file and the
object). The emulated drives are built from the same file."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mrm_hil.errors import ProtocolError

from .drive import DEFAULT_EDS


class Cia402Options(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    eds: str | None = Field(None, description="the drives' EDS (or DCF), relative to the profile's folder; absent: "
                            "the driver's own (drivers/cia402/mrm-hil-drive.eds)")


#: (index, sub-index, PDO-mappable, what it is): the objects the host uses
REQUIRED_OBJECTS = (
    (0x1000, 0, False, "device type"),
    (0x1006, 0, False, "communication cycle period"),
    (0x1016, 1, False, "consumer heartbeat time"),
    (0x1017, 0, False, "producer heartbeat time"),
    (0x1400, 1, False, "RPDO1 communication parameter"),
    (0x1600, 1, False, "RPDO1 mapping"),
    (0x1800, 1, False, "TPDO1 communication parameter"),
    (0x1A00, 1, False, "TPDO1 mapping"),
    (0x1801, 1, False, "TPDO2 communication parameter"),
    (0x1A01, 1, False, "TPDO2 mapping"),
    (0x6040, 0, True, "controlword"),
    (0x6041, 0, True, "statusword"),
    (0x6060, 0, False, "modes of operation"),
    (0x6064, 0, True, "position actual value"),
    (0x606C, 0, True, "velocity actual value"),
    (0x6071, 0, True, "target torque"),
    (0x6076, 0, False, "motor rated torque"),
    (0x6077, 0, True, "torque actual value"),
    (0x608F, 1, False, "position encoder resolution: increments"),
    (0x608F, 2, False, "position encoder resolution: motor revolutions"),
    (0x60E4, 1, True, "additional position actual value (the load-side encoder)"),
    (0x60FE, 1, False, "digital outputs (the brake)"),
)


def options_of(profile) -> Cia402Options:
    try:
        return Cia402Options.model_validate(profile.bus.options)
    except ValidationError as e:
        first = e.errors()[0]
        raise ProtocolError(f"bus.options.{'.'.join(str(p) for p in first['loc'])}: {first['msg']}") from None


def drive_eds(profile) -> Path:
    """The drives' EDS the profile names (relative to its folder), or the driver's own."""
    eds = options_of(profile).eds
    if eds is None:
        return DEFAULT_EDS
    return profile.file_path(("bus", "options", "eds"), eds)


def check_eds(path: Path) -> None:
    """ProtocolError, one line, if python canopen cannot read the file or it lacks an object the
    host uses (or cannot map one the PDOs carry)."""
    import canopen

    if not path.is_file():
        raise ProtocolError(f"bus.options.eds: {path}: no such file")
    try:
        od = canopen.import_od(str(path), 1)
    except Exception as e:  # noqa: BLE001 - the parser's own exceptions: configparser's, ValueError, KeyError
        text = " ".join(str(e).split()) or type(e).__name__
        raise ProtocolError(f"bus.options.eds: {path}: not an EDS python canopen can read: {text}") from None
    for index, sub, mappable, what in REQUIRED_OBJECTS:
        obj = od.get(index)
        if obj is not None and not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj.get(sub) if hasattr(obj, "get") else None
        elif obj is not None and sub != 0:
            obj = None
        if obj is None:
            raise ProtocolError(f"bus.options.eds: {path} has no 0x{index:04X}:{sub:02X} ({what}), which mrm-hil's "
                                "CiA 402 host uses")
        if mappable and not obj.pdo_mappable:
            raise ProtocolError(f"bus.options.eds: {path}: 0x{index:04X}:{sub:02X} ({what}) is not PDO-mappable; "
                                "mrm-hil's PDOs carry it")
