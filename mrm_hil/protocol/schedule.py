"""The bus arithmetic of classic CAN every protocol shares: a schedule's frames, their lengths in
bits and the worst-case load they put on a bus at a control rate.

Frame lengths follow Linux include/linux/can/length.h: classic CAN, 11-bit id, 8 data bytes is
111 bits without bit stuffing and 135 bits in the worst stuffing case, both counting the 3-bit
intermission.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from mrm_hil.errors import ProtocolError

# Field sizes in bits (classic CAN), as counted in Linux include/linux/can/length.h.
_HEADER_BITS_STANDARD = 19  # SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4
_HEADER_BITS_EXTENDED = 39  # SOF 1, id 11, SRR 1, IDE 1, id extension 18, RTR 1, r1 1, r0 1, DLC 4
_CRC_FIELD_BITS = 16  # CRC-15 and its delimiter
_FOOTER_BITS = 9  # ACK slot 1, ACK delimiter 1, end of frame 7
_INTERMISSION_BITS = 3
_MAX_CLASSIC_DLC = 8


class Direction(StrEnum):
    HOST_TO_MODULE = "host->module"
    MODULE_TO_HOST = "module->host"


@dataclass(frozen=True, slots=True)
class FrameSpec:
    """One frame of the schedule: either sent every cycle (frames_per_cycle) or on its own
    clock (rate_hz); exactly one of the two is set."""

    name: str  # as in the protocol's description file (mrmcan.dbc: TORQUE_CMD_G0, FEEDBACK_1, ...)
    arbitration_id: int
    dlc: int
    direction: Direction
    frames_per_cycle: int | None = None
    rate_hz: float | None = None
    extended: bool = False  # a 29-bit id


@dataclass(frozen=True, slots=True)
class BusLoadRow:
    frame: FrameSpec
    frames_per_cycle: float  # periodic frames: rate_hz / control rate (an average)
    worst_case_bits_per_frame: int
    worst_case_bits_per_cycle: float


@dataclass(frozen=True, slots=True)
class BusLoad:
    rows: tuple[BusLoadRow, ...]
    rate_hz: float  # control rate
    bitrate_bps: float
    frames_per_cycle: float
    worst_case_bits_per_cycle: float
    nominal_bits_per_cycle: float  # without bit stuffing: the best case
    load_fraction: float  # worst case: bits per cycle * rate / bitrate
    nominal_load_fraction: float

    @property
    def worst_case_busy_s(self) -> float:
        """Bus time the frames of one cycle take in the worst case."""
        return self.worst_case_bits_per_cycle / self.bitrate_bps


def frame_bits(dlc: int, extended: bool = False, stuffing: bool = True) -> int:
    """Length of one classic CAN data frame in bits, intermission included.

    With `stuffing`, the worst case: one stuff bit after every 4 bits of the stuffed part
    (start of frame to the end of the CRC sequence), the rule of length.h.
    """
    if not 0 <= dlc <= _MAX_CLASSIC_DLC:
        raise ProtocolError(f"classic CAN dlc must be 0..{_MAX_CLASSIC_DLC}, got {dlc}")
    header = _HEADER_BITS_EXTENDED if extended else _HEADER_BITS_STANDARD
    stuffed_part = header + 8 * dlc + _CRC_FIELD_BITS
    if stuffing:
        stuffed_part += (stuffed_part - 1) // 4
    return stuffed_part + _FOOTER_BITS + _INTERMISSION_BITS


def worst_case_bits(dlc: int, extended: bool = False) -> int:
    """Worst-case length of a classic CAN frame in bits (stuffing and intermission included):
    135 for 11-bit id and 8 bytes, 55 for 0 bytes."""
    return frame_bits(dlc, extended=extended, stuffing=True)


def busload_of_frames(frames: Sequence[FrameSpec], rate_hz: float, bitrate: float) -> BusLoad:
    """Worst-case bus load of a schedule's frames at control rate `rate_hz` and `bitrate` bit/s."""
    if not rate_hz > 0 or rate_hz == float("inf"):
        raise ProtocolError(f"control rate must be a positive finite number of Hz, got {rate_hz!r}")
    if not bitrate > 0 or bitrate == float("inf"):
        raise ProtocolError(f"bitrate must be a positive finite number of bit/s, got {bitrate!r}")
    rows = []
    frames_total = worst_total = nominal_total = 0.0
    for frame in frames:
        if frame.frames_per_cycle is not None:
            per_cycle = float(frame.frames_per_cycle)
        else:
            per_cycle = frame.rate_hz / rate_hz
        bits = worst_case_bits(frame.dlc, frame.extended)
        rows.append(BusLoadRow(frame, per_cycle, bits, bits * per_cycle))
        frames_total += per_cycle
        worst_total += bits * per_cycle
        nominal_total += frame_bits(frame.dlc, frame.extended, stuffing=False) * per_cycle
    return BusLoad(
        rows=tuple(rows),
        rate_hz=rate_hz,
        bitrate_bps=bitrate,
        frames_per_cycle=frames_total,
        worst_case_bits_per_cycle=worst_total,
        nominal_bits_per_cycle=nominal_total,
        load_fraction=worst_total * rate_hz / bitrate,
        nominal_load_fraction=nominal_total * rate_hz / bitrate,
    )


def highest_rate_hz(busload_at, limit_fraction: float, low_hz: float = 1.0, high_hz: float = 100_000.0) -> float:
    """The highest control rate whose worst-case load stays at or below limit_fraction, to 0.1 Hz:
    busload_at(rate_hz) -> BusLoad (a protocol's schedule at that rate). 0.0 if even low_hz is
    over the limit. The load grows with the rate (every cycle's frames; a protocol's own clocks
    stay), so the boundary is found by bisection."""
    if busload_at(low_hz).load_fraction > limit_fraction:
        return 0.0
    if busload_at(high_hz).load_fraction <= limit_fraction:
        return high_hz
    while high_hz - low_hz > 0.1:
        mid = 0.5 * (low_hz + high_hz)
        if busload_at(mid).load_fraction <= limit_fraction:
            low_hz = mid
        else:
            high_hz = mid
    return low_hz
