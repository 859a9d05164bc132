"""The host side of a protocol: what a session asks of the drives and what it learns from them.

A session never builds or reads a frame. Each cycle it hands the link the torque commands and gets
frames to send (`command_frames`, then `request_frames` and `heartbeat_frames`); it hands the link
the frames that arrived and gets typed events back (`absorb`), in the order the frames came. The
encoders' arithmetic (unwrapping, homing, radians) is the host's own (host/measurement.py), one
implementation for every protocol: a link reports raw counts and says how wide its motor field is.

A link may add a compiled decoder of an ordinary running cycle (`steady_decode`): every joint's
answer exactly once, all readable and current. It writes the samples into an array and the host's
compiled measurement step takes them from there; any other cycle goes through `absorb`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mrm_hil.protocol.types import DriveState, Request, RequestResult

#: (arbitration id, data) of one frame to send
OutFrame = tuple[int, bytes]

#: columns of the samples array steady_decode fills, one row per joint
SAMPLE_COLUMNS = ("motor_count", "link_count", "flags", "arrival_ns")


@dataclass(frozen=True, slots=True)
class Sample:
    """A joint's answer to the last command: its two encoders and its flags."""

    joint: int
    motor_count: int  # the low motor_count_bits of the drive's motor counter
    link_count: int  # the absolute single-turn link encoder count
    flags: int  # DriveFlag bits
    arrival_ns: int


@dataclass(frozen=True, slots=True)
class Rejected:
    """An answer of a joint that is not the one to the last command (stale, reordered, or the same
    frame twice): counted, the last value held."""

    joint: int


@dataclass(frozen=True, slots=True)
class Corrupt:
    """An unreadable frame of a joint (its checksum, its layout). measurement: it was the frame
    that carries the joint's sample, whose last value is then held."""

    joint: int
    measurement: bool


@dataclass(frozen=True, slots=True)
class Foreign:
    """A frame only a second sender can have sent (a second host, a spoofer, a replay)."""

    text: str


@dataclass(frozen=True, slots=True)
class Force:
    """The force sensor's reading for the last command, in N (task-space x, y)."""

    fx_n: float
    fy_n: float


@dataclass(frozen=True, slots=True)
class Answered:
    """A drive's answer to a request of this host."""

    joint: int
    ticket: int  # as request() returned it
    request: int  # a Request (or the raw value of one this project does not know)
    result: RequestResult
    value: int  # PING: the protocol version; SET_HOME: the motor counter's value latched


@dataclass(frozen=True, slots=True)
class ModuleStatus:
    """A drive's state report (on change and periodically)."""

    joint: int
    state: DriveState
    flags: int  # DriveFlag bits
    fault_code: int  # a DriveFault value, or a protocol's own code


@dataclass(frozen=True, slots=True)
class BusErrorFrame:
    """A CAN error frame as the bus reported it (the session judges it: bus-off, error-passive,
    a warning), in its place among the protocol's events."""

    frame: object  # io.transport.RawFrame, its .error the decoded error


@dataclass(frozen=True, slots=True)
class DriveLost:
    """A drive the protocol has lost after its bring-up: its own liveness signal stopped (a
    CANopen heartbeat), or it left the communication state the cycle needs (NMT stopped). text
    says which, for the stop's reason."""

    joint: int
    text: str


Event = Sample | Rejected | Corrupt | Foreign | Force | Answered | ModuleStatus | BusErrorFrame | DriveLost


class HostLink(ABC):
    """One session's side of a protocol, for one profile (its joints, in profile order)."""

    #: width in bits of the motor count a Sample carries (the host unwraps it)
    motor_count_bits: int = 32

    @property
    @abstractmethod
    def receive_ids(self) -> list[int]:
        """The arbitration ids the host listens to: every answer of the drives, and the ids only a
        host sends (one that arrives comes from a second sender)."""

    @property
    def answers_per_cycle(self) -> int:
        """Frames that answer one command (a real-time cycle waits for them up to its window)."""
        return len(self.profile.joints) + (1 if self.profile.force_sensor.present else 0)

    def __init__(self, profile):
        self.profile = profile

    @abstractmethod
    def command_frames(self, torque_nm: Sequence[float], enable: Sequence[bool]) -> list[OutFrame]:
        """The frames of one cycle's command (motor-side torques, one per joint, and whether each
        may act). The first of them is the cycle's time reference: the drives sample on it."""

    @abstractmethod
    def request(self, joint: int, request: Request, argument: int = 0) -> int:
        """Queue a request to one drive; returns its ticket (the Answered event names it)."""

    @abstractmethod
    def request_frames(self) -> list[OutFrame]:
        """The frames of the requests queued since the last call."""

    @abstractmethod
    def heartbeat_frames(self, t_ns: int) -> list[OutFrame]:
        """The host's periodic frames due at session time t_ns (its heartbeat, a SYNC of its own)."""

    @abstractmethod
    def is_current_answer(self, arbitration_id: int, data: bytes, arrival_ns: int, command_ns: int) -> bool:
        """Whether a frame answers the last command (sent at command_ns)."""

    @abstractmethod
    def absorb(self, frames: Sequence, command_ns: int) -> list[Event]:
        """The events of one cycle's frames (RawFrame: arbitration_id, data, timestamp_ns,
        is_error_frame), in their order; an error frame is a BusErrorFrame event in its place."""

    def fault_name(self, code: int) -> str:
        from mrm_hil.protocol.types import fault_name

        return fault_name(code)

    def steady_decode(self, frames: Sequence, command_ns: int, samples: np.ndarray, force: np.ndarray) -> int:
        """An ordinary running cycle, decoded into samples[joint] (SAMPLE_COLUMNS) and force
        (fx, fy); returns 1 if the sensor's reading was fresh, 0 if not, -1 (nothing written)
        for any other cycle. This default has no compiled decoder: every cycle is absorbed."""
        return -1
