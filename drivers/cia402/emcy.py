"""EMCY error codes (CiA 301 / CiA 402) for the project's drive faults, both ways: what an emulated
drive sends for a fault and what the host names a received code as."""

from __future__ import annotations

from mrm_hil.protocol.types import DriveFault

EMCY_OF_FAULT = {
    DriveFault.COMMAND_TIMEOUT: 0x8250,  # RPDO timeout
    DriveFault.BAD_COMMAND_FRAMES: 0x8210,  # PDO not processed due to length error
    DriveFault.ENCODER: 0x7305,  # incremental sensor 1 fault
    DriveFault.OVER_CURRENT: 0x2310,  # continuous over-current
    DriveFault.OVER_TEMPERATURE: 0x4310,  # drive temperature
    DriveFault.HOST_LOST: 0x8130,  # life guard or heartbeat error
    DriveFault.OVERSPEED: 0x8400,  # velocity speed controller
    DriveFault.FOREIGN_COMMAND: 0x8200,  # protocol error
    DriveFault.INTERNAL: 0x6100,  # internal software
}
FAULT_OF_EMCY = {code: fault for fault, code in EMCY_OF_FAULT.items()}
GENERIC_ERROR = 0x1000


def emcy_code(fault_code: int) -> int:
    """The EMCY error code a drive sends for one of the project's fault codes."""
    try:
        return EMCY_OF_FAULT[DriveFault(fault_code)]
    except (ValueError, KeyError):
        return GENERIC_ERROR


def fault_of(emcy: int) -> int:
    """The project's fault code of an EMCY error code (its own value when there is none)."""
    fault = FAULT_OF_EMCY.get(emcy)
    return int(fault) if fault is not None else emcy


def fault_name(code: int) -> str:
    """A fault code's name: the project's, or the EMCY code in hex."""
    try:
        return DriveFault(code).name
    except ValueError:
        return f"EMCY 0x{code:04X}"
