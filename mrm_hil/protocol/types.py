"""What every protocol means by a drive's state, in the host's and the emulator's terms.

A protocol's frames carry these in their own encoding (mrmcan: its status byte and codes; CiA 402:
its statusword, EMCY codes and NMT states); the host, the supervisor and the emulated modules work
only with the values below. The numbers are this project's own (the reference protocol happens to
put them on the wire unchanged); a protocol maps its encoding to them and back.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag


class DriveFlag(IntFlag):
    """What a drive reports about itself with every measurement."""

    ENABLED = 1 << 0  # torque may be applied
    BRAKE_ENGAGED = 1 << 1  # the holding brake holds (as measured, not as asked)
    FAULT = 1 << 2  # the drive is in its fault state
    HOMED = 1 << 3  # the motor counter was set to the host's home value
    COMMAND_TIMEOUT = 1 << 4  # the drive stopped for want of torque commands
    TORQUE_LIMITED = 1 << 5  # the last command was above the drive's torque limit (clamped)


#: running or holding: every drive enabled and homed, no brake, fault or timeout
RUN_FLAGS_MASK = int(DriveFlag.ENABLED | DriveFlag.BRAKE_ENGAGED | DriveFlag.FAULT | DriveFlag.HOMED
                     | DriveFlag.COMMAND_TIMEOUT)
RUN_FLAGS = int(DriveFlag.ENABLED | DriveFlag.HOMED)


class DriveState(IntEnum):
    """A drive's state machine, reduced to what the host acts on."""

    BOOT = 0
    DISABLED = 1  # powered, brake engaged, no torque
    ENABLED = 2
    FAULT = 3  # brake engaged, no torque, until a fault reset is accepted


class Request(IntEnum):
    """The bring-up and stop steps the host asks of a drive, each answered by the drive."""

    ENABLE = 1
    DISABLE = 2
    FAULT_RESET = 3
    BRAKE_ENGAGE = 4
    BRAKE_RELEASE = 5
    SET_HOME = 6  # argument: the motor counter's value at this instant (a 32-bit count)
    PING = 7  # discovery: the drive answers with its protocol version


class RequestResult(IntEnum):
    OK = 0
    REJECTED_STATE = 1  # not possible in the drive's present state
    UNKNOWN_REQUEST = 2


class DriveFault(IntEnum):
    """Why a drive went to FAULT (a protocol may report codes of its own besides these)."""

    NONE = 0
    COMMAND_TIMEOUT = 1
    BAD_COMMAND_FRAMES = 2  # the drive's limit of unreadable command frames was reached
    ENCODER = 3
    OVER_CURRENT = 4
    OVER_TEMPERATURE = 5
    HOST_LOST = 6  # the host's heartbeat stopped while ENABLED
    OVERSPEED = 7  # the link turned faster than the drive's own speed limit
    FOREIGN_COMMAND = 8  # a torque command only a second sender can have sent
    INTERNAL = 16


def fault_name(code: int) -> str:
    """The name of a fault code ("unknown" for a code this project does not know)."""
    try:
        return DriveFault(code).name
    except ValueError:
        return "unknown"


def signed32(value: int) -> int:
    """A 32-bit two's complement value (a drive's counter read as unsigned) as a signed int."""
    value &= 0xFFFF_FFFF
    return value - (1 << 32) if value & 0x8000_0000 else value
