"""The only code in mrm-hil that touches python-can.

A Transport owns one python-can bus. It sends raw (id, data) frames and hands back what arrived,
stamped with the session clock (python-can's virtual bus stamps with time.time(), which would
make lock-step logs depend on the wall clock). Library errors become BusError.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass
from typing import Callable

import queue

import can
from can.interfaces.virtual import VirtualBus

from mrm_hil.errors import BusError


class ZeroCopyVirtualBus(VirtualBus):
    """python-can's virtual bus without the deep copy of every frame for every receiver.

    VirtualBus.send deep-copies each Message per receiver (~10-15 us a frame on these VMs, most
    of a lock-step cycle's bus cost) to protect receivers from a sender that mutates the object
    afterwards. Transport builds a fresh Message for every send and never touches it again, and
    receivers only read, so one shared object is safe. It joins the same channel registry, so a
    plain `can.Bus(interface="virtual")` on the channel still sees every frame (and copies its own
    sends as usual). Timestamps are left to the session clock (RawFrame), not time.time().
    """

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        msg.channel = self.channel_id
        msg.is_rx = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            try:
                bus_queue.put_nowait(msg)
            except queue.Full:
                raise can.CanOperationError("virtual bus: a receiver's queue is full") from None


@dataclass(frozen=True, slots=True)
class RawFrame:
    """A frame as it crossed the bus, with the session time at which this side saw it."""

    timestamp_ns: int
    arbitration_id: int
    data: bytes
    is_rx: bool
    is_error_frame: bool = False
    is_extended: bool = False


def parse_bus_spec(spec: str) -> tuple[str, str | None]:
    """'INTERFACE[:CHANNEL]' -> (interface, channel or None)."""
    interface, _, channel = spec.partition(":")
    if not interface:
        raise BusError(f"--bus {spec!r}: expected INTERFACE[:CHANNEL], e.g. udp_multicast or socketcan:can0")
    return interface, channel or None


def default_channel(interface: str, channel: str) -> str:
    # udp_multicast channels are multicast group addresses; a profile's symbolic channel name
    # (e.g. "mrm2") means "the default group" there.
    if interface == "udp_multicast" and not _looks_like_address(channel):
        return can.interfaces.udp_multicast.UdpMulticastBus.DEFAULT_GROUP_IPv6
    return channel


def _looks_like_address(channel: str) -> bool:
    return ":" in channel or channel.replace(".", "").isdigit()


class Transport:
    """One python-can bus. `now_ns` is the session clock used to stamp frames."""

    def __init__(
        self,
        interface: str,
        channel: str,
        bitrate_bps: int,
        now_ns: Callable[[], int],
        receive_ids: list[int] | None = None,
        receive_own_messages: bool = False,
        zero_copy: bool = True,
    ):
        self.interface = interface
        self.channel = default_channel(interface, channel)
        self._now_ns = now_ns
        kwargs: dict = {"interface": interface, "channel": self.channel, "receive_own_messages": receive_own_messages}
        if interface == "socketcan":
            # Hardware filters for the profile's ids keep other traffic out of the socket queue;
            # error frames are asked for so that bus-off and error-passive are seen.
            kwargs["can_filters"] = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in receive_ids or []]
        elif interface not in ("virtual", "udp_multicast"):
            kwargs["bitrate"] = bitrate_bps
        try:
            if interface == "virtual" and zero_copy:
                self.bus = ZeroCopyVirtualBus(channel=self.channel, receive_own_messages=receive_own_messages)
            else:
                self.bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as e:
            raise BusError(f"cannot open CAN bus {interface}:{self.channel}: {e}") from e
        self.sent_frames = 0
        self.received_frames = 0
        self._closed = False

    def send(self, arbitration_id: int, data: bytes) -> RawFrame:
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, check=False)
        try:
            self.bus.send(msg)
        except can.CanOperationError as e:
            if getattr(e, "error_code", None) == errno.ENOBUFS:
                raise BusError(f"CAN transmit queue full on {self.interface}:{self.channel} (ENOBUFS)") from e
            raise BusError(f"CAN send failed on {self.interface}:{self.channel}: {e}") from e
        except (can.CanError, OSError) as e:
            raise BusError(f"CAN send failed on {self.interface}:{self.channel}: {e}") from e
        self.sent_frames += 1
        return RawFrame(self._now_ns(), arbitration_id, bytes(data), False)

    def receive(self, timeout_s: float) -> RawFrame | None:
        """One frame, or None when nothing arrives within timeout_s (0 polls)."""
        try:
            msg = self.bus.recv(timeout=timeout_s)
        except (can.CanError, OSError) as e:
            raise BusError(f"CAN receive failed on {self.interface}:{self.channel}: {e}") from e
        if msg is None:
            return None
        self.received_frames += 1
        return RawFrame(
            self._now_ns(), msg.arbitration_id, bytes(msg.data), True, bool(msg.is_error_frame), bool(msg.is_extended_id)
        )

    def drain(self) -> list[RawFrame]:
        """Everything already waiting, without blocking."""
        frames = []
        while (frame := self.receive(0.0)) is not None:
            frames.append(frame)
        return frames

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.bus.shutdown()
            except (can.CanError, OSError):
                pass

    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
