"""The project's exception tree: one root, one branch per place a failure comes from.

The CLI maps each branch to an exit code (see mrm_hil.cli); library code raises, never exits.
"""


class MrmHilError(Exception):
    """Root of every error mrm-hil raises on purpose."""

    exit_code = 1


class ConfigError(MrmHilError):
    """A profile, an option or a CLI argument is wrong (missing field, bad type, out of range)."""

    exit_code = 2


class ProtocolError(MrmHilError):
    """A frame cannot be encoded or decoded: wrong length, unknown id, bad checksum, bad value."""

    exit_code = 3


class BusError(MrmHilError):
    """The CAN bus cannot be opened, went bus-off, or refused a frame."""

    exit_code = 3


class ModuleMissingError(BusError):
    """A joint module the profile names never answered on the bus, or what answers at its node
    is not it (a wrong device type, a bring-up step it refuses)."""


class SafetyStop(MrmHilError):
    """A supervised fault ended the session with a controlled stop."""

    exit_code = 4


class LogError(MrmHilError):
    """A log cannot be written, or a file given to read is not a readable mrm-hil MCAP log."""

    exit_code = 5
