"""The CiA 402 drive state machine, both sides: what a drive does with a controlword (the emulated
drive), what a statusword says and which controlword moves a drive toward a state (the host).

States and their statusword patterns, controlword commands and transitions follow CiA 402
(IEC 61800-7-201); the numbers in the comments are the standard's transition numbers.
"""

from __future__ import annotations

from enum import Enum
from functools import lru_cache


class State402(Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


S = State402
# statusword (mask, value) of each state
STATUSWORD_PATTERN = {
    S.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    S.SWITCH_ON_DISABLED: (0x4F, 0x40),
    S.READY_TO_SWITCH_ON: (0x6F, 0x21),
    S.SWITCHED_ON: (0x6F, 0x23),
    S.OPERATION_ENABLED: (0x6F, 0x27),
    S.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    S.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    S.FAULT: (0x4F, 0x08),
}
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # 1: not quick-stopping
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9  # the drive follows the controlword
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11  # the torque is limited (0x6072)
_VOLTAGE = {S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE}
_NOT_QUICK_STOPPING = {S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED}

# controlword commands (bits 7, 3, 2, 1, 0: fault reset, enable operation, quick stop, enable
# voltage, switch on); quick stop and enable voltage are active high here, as in the standard
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007  # also "disable operation" from operation enabled
CW_ENABLE_OPERATION = 0x000F  # also "switch on + enable operation"
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_FAULT_RESET = 0x0080  # its rising edge
CW_HALT = 0x0100


class Command(Enum):
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"


def command_of(controlword: int) -> Command | None:
    """The device-control command in a controlword (bit 7 aside: the fault reset is an edge)."""
    cw = controlword & 0x0F
    if not cw & 0x2:
        return Command.DISABLE_VOLTAGE  # x x 0 x
    if not cw & 0x4:
        return Command.QUICK_STOP  # x 0 1 x
    if cw & 0x7 == 0x6:
        return Command.SHUTDOWN  # x 1 1 0
    if cw & 0xF == 0x7:
        return Command.SWITCH_ON  # 0 1 1 1 (disable operation from operation enabled)
    if cw & 0xF == 0xF:
        return Command.ENABLE_OPERATION  # 1 1 1 1
    return None


# the drive's transitions on a command, per state (the standard's numbers)
_ON_COMMAND = {
    (S.SWITCH_ON_DISABLED, Command.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 2
    (S.READY_TO_SWITCH_ON, Command.SWITCH_ON): S.SWITCHED_ON,  # 3
    (S.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 3 + 4
    (S.SWITCHED_ON, Command.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 4
    (S.OPERATION_ENABLED, Command.SWITCH_ON): S.SWITCHED_ON,  # 5
    (S.SWITCHED_ON, Command.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 6
    (S.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 7
    (S.READY_TO_SWITCH_ON, Command.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 7
    (S.OPERATION_ENABLED, Command.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 8
    (S.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 9
    (S.SWITCHED_ON, Command.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 10
    (S.SWITCHED_ON, Command.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 10
    (S.OPERATION_ENABLED, Command.QUICK_STOP): S.QUICK_STOP_ACTIVE,  # 11
    (S.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 12
    (S.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 16 (quick stop option 5-8)
}


@lru_cache(maxsize=4096)  # pure: the emulated drive asks it at every SYNC, mostly with the same three values
def next_state(state: State402, controlword: int, previous_controlword: int) -> State402:
    """The drive's state after a controlword (the transitions a command or an edge makes; the
    automatic ones, 0, 1, 13 and 14, are the drive's own: see `after_power_on` and a fault)."""
    if state is S.FAULT:
        if controlword & CW_FAULT_RESET and not previous_controlword & CW_FAULT_RESET:
            return S.SWITCH_ON_DISABLED  # 15
        return state
    if state in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
        return state
    command = command_of(controlword)
    return _ON_COMMAND.get((state, command), state) if command is not None else state


def after_power_on() -> State402:
    """Transitions 0 and 1: a drive that has initialized waits in switch on disabled."""
    return S.SWITCH_ON_DISABLED


@lru_cache(maxsize=None)  # pure, on a few dozen values: the cyclic paths call it every cycle
def statusword(state: State402, *, warning: bool = False, target_reached: bool = False,
               internal_limit: bool = False) -> int:
    """A drive's statusword in `state` (remote always set: the drive follows the controlword)."""
    _, value = STATUSWORD_PATTERN[state]
    word = value | SW_REMOTE
    if state in _VOLTAGE:
        word |= SW_VOLTAGE_ENABLED
    if state in _NOT_QUICK_STOPPING or state is S.SWITCH_ON_DISABLED:
        word |= SW_QUICK_STOP
    if warning:
        word |= SW_WARNING
    if target_reached:
        word |= SW_TARGET_REACHED
    if internal_limit:
        word |= SW_INTERNAL_LIMIT
    return word


@lru_cache(maxsize=None)  # pure, on a 16-bit value
def state_of(statusword_value: int) -> State402 | None:
    """The state a statusword reports (None: no state's pattern matches)."""
    for state, (mask, value) in STATUSWORD_PATTERN.items():
        if statusword_value & mask == value:
            return state
    return None


# the host's way to operation enabled, and back to a safe state, one controlword at a time
_TOWARD_ENABLED = {
    S.SWITCH_ON_DISABLED: CW_SHUTDOWN,
    S.READY_TO_SWITCH_ON: CW_SWITCH_ON,
    S.SWITCHED_ON: CW_ENABLE_OPERATION,
    S.OPERATION_ENABLED: CW_ENABLE_OPERATION,
    S.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,
}


def controlword_toward_enabled(state: State402) -> int | None:
    """The controlword that moves a drive one transition toward operation enabled (None from a
    fault or a state the drive leaves by itself: a fault needs a reset, an edge, first)."""
    return _TOWARD_ENABLED.get(state)
