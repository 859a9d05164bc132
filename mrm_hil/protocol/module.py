"""The module side of a protocol, for the emulated drives: what a frame from the host asks, and
the frames a drive answers with, built from the drive's state in the project's terms.

The emulator (emulator/arm.py) owns every rule a drive follows (its state machine, its counter
rules, its timeouts); a ModuleLink only translates. Its batch methods (setpoints_into,
feedback_rows, status_rows) serve the emulator's steady path: the defaults below call the
single-frame methods, and a protocol may override them with compiled ones for speed.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from mrm_hil.protocol.host import OutFrame


@dataclass(frozen=True, slots=True)
class Setpoints:
    """A torque command: per joint it addresses, (motor-side torque N·m, enable)."""

    counter: int  # the command's sequence counter (modulus: ModuleLink.command_counter_modulus)
    key: int  # what an exact repetition of the frame repeats (a retransmission is no second sender); >= 0
    torque_nm: dict[int, tuple[float, bool]]


@dataclass(frozen=True, slots=True)
class DriveRequest:
    """A bring-up or stop step asked of one drive (request: a protocol.types.Request value, or an
    unknown raw value the drive must answer as such)."""

    joint: int
    request: int
    argument: int
    ticket: int


@dataclass(frozen=True, slots=True)
class HostAlive:
    """The host's heartbeat."""

    counter: int | None  # None: the protocol's heartbeat carries none (a CANopen one: the NMT state)


@dataclass(frozen=True, slots=True)
class Reply:
    """Frames the protocol answers with by itself, with no rule of the emulated drive involved (a
    CANopen drive's SDO and NMT answers); joint: whose they are (None: the bus's), for the fault
    layer's silent drives."""

    joint: int | None
    frames: tuple[OutFrame, ...]


ModuleInput = Setpoints | DriveRequest | HostAlive | Reply


class ModuleLink(ABC):
    """The emulated drives' side of a protocol, for one profile (its joints, in profile order)."""

    command_counter_modulus: int = 16
    status_counter_modulus: int = 256
    protocol_version: int = 1  # what a drive answers to PING

    def __init__(self, profile):
        self.profile = profile

    @property
    @abstractmethod
    def receive_ids(self) -> list[int]:
        """The ids the drives listen to."""

    @property
    @abstractmethod
    def heartbeat_ids(self) -> frozenset[int]:
        """The ids of the host's heartbeat (an emulator process tells host sessions apart by it)."""

    @property
    @abstractmethod
    def command_ids(self) -> frozenset[int]:
        """The ids of the host's torque commands."""

    @abstractmethod
    def decode(self, arbitration_id: int, data: bytes) -> ModuleInput | list[ModuleInput] | None:
        """What a frame asks of the drives (one input, or several in their order: a CANopen RPDO
        is a state change and a torque); None for a frame not meant for them (another drive's
        answer). ProtocolError for a frame of the protocol that cannot be read (a drive counts it)."""

    @abstractmethod
    def feedback(self, joint: int, motor_count: int, link_count: int, flags: int, counter: int) -> OutFrame:
        """A drive's measurement answering the command with `counter` (motor_count: its 32-bit
        motor counter; link_count: the absolute link encoder; flags: DriveFlag bits)."""

    @abstractmethod
    def answer(self, joint: int, request: int, result: int, value: int, ticket: int) -> OutFrame | None:
        """A drive's answer to a DriveRequest (result: a RequestResult); None: the protocol has no
        answer frame for it (a CiA 402 state change, which the statusword reports)."""

    @abstractmethod
    def status(self, joint: int, state: int, fault_code: int, flags: int, uptime_ms: int, counter: int) -> OutFrame:
        """A drive's state report (counter: the drive's own, modulus status_counter_modulus)."""

    @abstractmethod
    def force(self, fx_n: float, fy_n: float, counter: int) -> OutFrame | None:
        """The force sensor's reading answering the command with `counter` (ProtocolError if the
        force cannot be encoded); None: the sensor does not answer now (a CANopen one outside
        NMT operational)."""

    # ------------------------------------------------------------ steady path
    def warm_up(self) -> None:
        """Load compiled encoders before any session time runs (their first call costs ~10 ms
        from numba's cache); changes nothing."""

    def setpoints_into(self, arbitration_id: int, data: bytes, torque_nm: np.ndarray, enable: np.ndarray,
                       addressed: np.ndarray) -> tuple[int, int] | None:
        """A readable torque command written into per-joint arrays (addressed[i] = 1 for the
        joints it commands); returns (counter, key). None for any other frame, or one that
        cannot be read (the Python path then reads it)."""
        try:
            decoded = self.decode(arbitration_id, data)
        except Exception:  # noqa: BLE001 - unreadable: the Python path rejects and counts it
            return None
        if not isinstance(decoded, Setpoints):
            return None
        addressed[:] = 0
        for i, (tau, on) in decoded.torque_nm.items():
            torque_nm[i], enable[i], addressed[i] = tau, on, 1
        return decoded.counter, decoded.key

    def feedback_rows(self, rows: np.ndarray, count: int, counter: int) -> list[OutFrame]:
        """feedback() of rows[k] = (joint, motor count, link count, flags), k < count."""
        return [self.feedback(j, motor, link, flags, counter) for j, motor, link, flags in rows[:count, :4].tolist()]

    def status_rows(self, rows: np.ndarray, count: int) -> list[OutFrame]:
        """status() of rows[k] = (joint, state, fault code, flags, uptime ms, counter), k < count."""
        return [self.status(*row) for row in rows[:count].tolist()]
