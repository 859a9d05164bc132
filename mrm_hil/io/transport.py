"""The only code in mrm-hil that touches python-can.

A Transport owns one python-can bus. It sends raw (id, data) frames and hands back what arrived,
stamped with the session clock (python-can's virtual bus stamps with time.time(), which would
make lock-step logs depend on the wall clock). Library errors become BusError.

Interfaces and what the Transport does for each:

- ``virtual``: in-process (tests, lock-step, the in-process emulator). ZeroCopyVirtualBus by default.
- ``udp_multicast``: across processes (``mrm-hil emulate`` in another process on this machine).
  The channel is a multicast group with an optional port: ``239.74.163.2``, ``239.74.163.2:43200``,
  ``[ff15::1234]:43200`` or a bare IPv6 group; a symbolic name (a profile's ``channel = "mrm2"``)
  means python-can's default IPv4 group, 239.74.163.2. The bus stays on this machine
  (LoopbackUdpMulticastBus: bound to the group, joined on loopback only, TTL 0; IPv4 groups only,
  Linux carries no IPv6 multicast over loopback). A host elsewhere is reached only when the channel
  says so, ``239.74.163.2:43200@lan``: python-can's own socket (bound to 0.0.0.0, the group joined
  on the default interface, TTL 1), and ``Transport.warnings`` says that any host on the LAN can
  then send frames to the arm. Multicast loops every datagram back to the sender, and
  python-can cannot turn that off (``receive_own_messages`` is "unsupported" there, i.e. always on):
  the Transport filters the profile's receive ids itself and drops the echo of its own sends. (Not
  python-can's software filter: ``recv(timeout=0)`` returns None after discarding one frame that
  fails it, so draining the socket stopped at our own looped-back command with the answers behind it.)
  Sessions on one machine are kept apart by the group and the port; on ``@lan`` by the *port* only
  (there Linux delivers a group joined by any socket to every socket bound to the port,
  IP_MULTICAST_ALL).
- ``socketcan`` (the production path; vcan0/can0): kernel receive filters for the profile's ids
  (CAN_RAW_FILTER; error frames pass by their own mask, CAN_RAW_ERR_FILTER, which python-can
  opens), error frames decoded into ``bus_state`` (error-active / warning / passive / bus-off),
  and a full transmit queue (ENOBUFS, or python-can's "Transmit buffer full") retried for at most
  ``send_retry_s`` before it becomes a BusError. The bitrate of a SocketCAN device is the
  system's business (``ip link set can0 type can bitrate 1000000``); mrm-hil never runs ip link.
- any other python-can interface (pcan, kvaser, ixxat, ...): opened with the profile's bitrate;
  filters are passed as python-can can_filters (the driver decides hardware or software).
"""

from __future__ import annotations

import errno
import ipaddress
import queue
import socket
import sys
import time
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Callable, NamedTuple

import can
from can import BusABC, CanProtocol
from can.interfaces.udp_multicast.bus import SO_TIMESTAMPNS, GeneralPurposeUdpMulticastBus, UdpMulticastBus
from can.interfaces.udp_multicast.utils import is_msgpack_installed
from can.interfaces.virtual import VirtualBus

from mrm_hil.errors import BusError

UDP_DEFAULT_PORT = 43113  # python-can's UdpMulticastBus default
UDP_SCOPES = ("loopback", "lan")  # a udp_multicast channel's "@scope"; loopback unless it says lan
UDP_LAN_WARNING = "udp_multicast open to the LAN: any host on it can send frames to the arm"
DEFAULT_SEND_RETRY_S = 0.0005  # how long a full transmit queue may stay full before BusError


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
        self.send_batch([msg])

    def send_batch(self, msgs: list[can.Message]) -> None:
        """send() of several frames in order, with one lock and one wake-up per receiver (what
        Queue.put does, for the whole batch; the in-process queues are unbounded)."""
        self._check_if_open()
        for msg in msgs:
            msg.channel = self.channel_id
            msg.is_rx = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            if bus_queue.maxsize > 0:  # a bounded receiver (not ours): frame by frame
                for msg in msgs:
                    try:
                        bus_queue.put_nowait(msg)
                    except queue.Full:
                        raise can.CanOperationError("virtual bus: a receiver's queue is full") from None
                continue
            with bus_queue.mutex:  # not_empty's lock (its Python-level __enter__ costs ~0.2 us)
                bus_queue.queue.extend(msgs)
                bus_queue.unfinished_tasks += len(msgs)
                bus_queue.not_empty.notify()


class _StampedMessage(can.Message):
    """A Message that carries when it was sent (in-process virtual bus only, where sending and
    arrival are the same instant): the sender's session time and clock (a receiver on the same
    clock, e.g. the runtime and its in-process emulator, takes the time as it is: exact, also in
    lock-step) and CLOCK_MONOTONIC (a receiver on another clock subtracts how long the frame
    waited). A copying bus (python-can's own VirtualBus deep-copies) drops the stamp; the
    receiver then uses its read time."""

    __slots__ = ("session_ns", "clock_key", "mono_ns")

    def __init__(self, arbitration_id: int, data: bytes, session_ns: int, clock_key: object, mono_ns: int):
        # what can.Message.__init__ sets for a classic standard-id data frame, positionally
        # (0.4 vs 0.66 us a frame; tests/test_transport.py compares every slot with python-can's
        # own construction, so a python-can that adds one fails there, not on a bus)
        self.timestamp = 0.0
        self.arbitration_id = arbitration_id
        self.is_extended_id = False
        self.is_remote_frame = False
        self.is_error_frame = False
        self.channel = None
        self.is_fd = False
        self.is_rx = True
        self.bitrate_switch = False
        self.error_state_indicator = False
        self.data = bytearray(data)
        self.dlc = len(self.data)
        self.session_ns = session_ns
        self.clock_key = clock_key
        self.mono_ns = mono_ns


# --------------------------------------------------------------------- udp_multicast, loopback
_LOOPBACK_V4 = "127.0.0.1"
# linux/in.h; Python's socket module does not name it. 1 (the default): a socket bound to the port
# also receives a group that *any* socket on the machine joined, on any interface; 0: only its own
# memberships (here: the group on loopback) count. (BSD and macOS behave as 0 always.)
_IP_MULTICAST_ALL = 49


class LoopbackUdpMulticastBus(UdpMulticastBus):
    """python-can's udp_multicast bus with its socket kept on this machine.

    python-can binds its socket to 0.0.0.0 (a unicast datagram to the port from any host is a
    frame, error frames included), joins the group on the default interface (so LAN multicast to the
    group is a frame too) and sends with TTL 1 (our frames reach the LAN). It does that inside
    GeneralPurposeUdpMulticastBus._create_socket, and a bind or a join cannot be taken back on the
    open socket: configuring python-can's bus afterwards would leave it bound to 0.0.0.0 and would
    already have joined on the LAN interface. So this subclass makes the socket itself
    (_LoopbackGroupSocket._create_socket, the one hook python-can has) and keeps the rest of
    python-can: the datagram format (msgpack), receive with kernel timestamps, send, shutdown.

    IPv4 groups only: Linux carries no IPv6 multicast over loopback (no ff00::/8 route on lo,
    ENETUNREACH; with one added, in a private network namespace, nothing was delivered either).
    """

    def __init__(self, channel: str, port: int = UDP_DEFAULT_PORT, fd: bool = True, **kwargs):
        # UdpMulticastBus.__init__ without its own socket (which would bind and join before we
        # could stop it); the two attributes are what the rest of UdpMulticastBus uses
        is_msgpack_installed()
        BusABC.__init__(self, channel, **kwargs)
        self._multicast = _LoopbackGroupSocket(channel, port)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20

    @property
    def udp_socket(self) -> socket.socket:
        """The socket, for inspection (tests read its options back)."""
        return self._multicast._socket


class _LoopbackGroupSocket(GeneralPurposeUdpMulticastBus):
    def __init__(self, group: str, port: int):
        super().__init__(group, port, hop_limit=0)

    def _create_socket(self, address_family: socket.AddressFamily) -> socket.socket:
        if address_family != socket.AF_INET:
            raise can.CanInitializationError(f"{self.group}: only IPv4 groups can be kept on loopback")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # the host and its emulator processes share group and port
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            try:  # the kernel's receive time, as on python-can's own socket (Transport relies on it)
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.timestamp_nanosecond = True
            except OSError:
                self.timestamp_nanosecond = False  # not on macOS; python-can then stamps on read
            # TTL 0: the kernel never puts the datagram on a device ("must not go beyond the host");
            # the copy looped back to this machine's members is the only one delivered
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            # sends leave by loopback (from 127.0.0.1) should the TTL ever be raised
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(_LOOPBACK_V4))
            if sys.platform.startswith("linux"):
                sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)  # another socket's join opens nothing
            # bound to the group, not 0.0.0.0: a unicast datagram to the port (at 127.0.0.1 or a LAN
            # address) finds no socket and is refused (ICMP port unreachable)
            sock.bind((self.group, self.port))
            # joined on loopback only: multicast to the group arriving on a LAN interface is dropped
            # by IP there (no membership on that interface)
            mreq = socket.inet_aton(self.group) + socket.inet_aton(_LOOPBACK_V4)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        except OSError as e:
            sock.close()
            raise can.CanInitializationError(f"cannot open {self.group}:{self.port} on loopback: {e}") from e
        return sock


def check_loopback_group(group: str) -> None:
    """BusError unless `group` is an IPv4 multicast group (what LoopbackUdpMulticastBus can keep)."""
    try:
        address = ipaddress.ip_address(group)
    except ValueError:
        raise BusError(f"udp_multicast group {group!r} is not an IP address") from None
    if address.version == 6:
        raise BusError(
            f"udp_multicast group {group} is IPv6: Linux carries no IPv6 multicast over loopback; use an "
            f"IPv4 group (e.g. {UdpMulticastBus.DEFAULT_GROUP_IPv4}), or add @lan to open the bus to the LAN"
        )
    if not address.is_multicast:
        raise BusError(f"udp_multicast group {group} is not a multicast address (224.0.0.0/4)")


# ------------------------------------------------------------------------------ error frames
# linux/can/error.h: the error class is in the can_id (python-can: arbitration_id of an error
# frame), details in the data bytes.
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200  # TX/RX error counters in data[6]/data[7]
# data[1] when CAN_ERR_CRTL
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

_CLASS_NAMES = (
    (CAN_ERR_TX_TIMEOUT, "tx-timeout"),
    (CAN_ERR_LOSTARB, "lost-arbitration"),
    (CAN_ERR_CRTL, "controller"),
    (CAN_ERR_PROT, "protocol-violation"),
    (CAN_ERR_TRX, "transceiver"),
    (CAN_ERR_ACK, "no-ack"),
    (CAN_ERR_BUSOFF, "bus-off"),
    (CAN_ERR_BUSERROR, "bus-error"),
    (CAN_ERR_RESTARTED, "restarted"),
    (CAN_ERR_CNT, "error-counters"),
)
_CRTL_NAMES = (
    (CAN_ERR_CRTL_RX_OVERFLOW, "rx-overflow"),
    (CAN_ERR_CRTL_TX_OVERFLOW, "tx-overflow"),
    (CAN_ERR_CRTL_RX_WARNING, "rx-warning"),
    (CAN_ERR_CRTL_TX_WARNING, "tx-warning"),
    (CAN_ERR_CRTL_RX_PASSIVE, "rx-passive"),
    (CAN_ERR_CRTL_TX_PASSIVE, "tx-passive"),
    (CAN_ERR_CRTL_ACTIVE, "back-to-error-active"),
)


class BusState(str, Enum):
    """ISO 11898 fault confinement state of this node's controller, as the error frames tell it."""

    error_active = "error-active"
    error_warning = "error-warning"  # an error counter >= 96: still active, but degrading
    error_passive = "error-passive"  # an error counter >= 128: may not signal errors actively
    bus_off = "bus-off"  # TEC > 255: the controller has left the bus

    @property
    def severity(self) -> int:
        return _SEVERITY[self]


_SEVERITY = {BusState.error_active: 0, BusState.error_warning: 1, BusState.error_passive: 2, BusState.bus_off: 3}


@dataclass(frozen=True, slots=True)
class CanErrorInfo:
    """A decoded error frame (SocketCAN convention, which python-can keeps)."""

    error_class: int  # CAN_ERR_* bits of the can_id
    controller: int  # data[1] (CAN_ERR_CRTL_* bits) when CAN_ERR_CRTL, else 0
    tx_error_count: int | None  # data[6] when CAN_ERR_CNT
    rx_error_count: int | None  # data[7] when CAN_ERR_CNT
    state: BusState | None  # the state this frame reports, None if it reports none

    @property
    def is_bus_off(self) -> bool:
        return self.state is BusState.bus_off

    @property
    def fatal(self) -> bool:
        """Bus-off: the controller left the bus; nothing more can be sent or trusted."""
        return self.is_bus_off

    def describe(self) -> str:
        parts = [name for bit, name in _CLASS_NAMES if self.error_class & bit]
        crtl = [name for bit, name in _CRTL_NAMES if self.controller & bit]
        text = "CAN error frame: " + (", ".join(parts) or f"class 0x{self.error_class:03X}")
        if crtl:
            text += f" ({', '.join(crtl)})"
        if self.tx_error_count is not None:
            text += f", TEC {self.tx_error_count} REC {self.rx_error_count}"
        if self.state is not None:
            text += f" -> {self.state.value}"
        return text


def decode_error_frame(error_class: int, data: bytes) -> CanErrorInfo:
    """Decode an error frame: `error_class` is python-can's arbitration_id of the error frame."""
    data = bytes(data) + bytes(max(0, 8 - len(data)))
    controller = data[1] if error_class & CAN_ERR_CRTL else 0
    tec = rec = None
    if error_class & CAN_ERR_CNT:
        tec, rec = data[6], data[7]
    state: BusState | None = None
    if error_class & CAN_ERR_BUSOFF:
        state = BusState.bus_off
    elif controller & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
        state = BusState.error_passive
    elif controller & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
        state = BusState.error_warning
    elif controller & CAN_ERR_CRTL_ACTIVE or error_class & CAN_ERR_RESTARTED:
        state = BusState.error_active
    elif tec is not None:
        worst = max(tec, rec or 0)
        state = BusState.error_passive if worst >= 128 else BusState.error_warning if worst >= 96 else BusState.error_active
    return CanErrorInfo(error_class, controller, tec, rec, state)


class RawFrame(NamedTuple):
    """A frame as it crossed the bus, with the session time at which this side saw it.
    (A NamedTuple: several are made every cycle, and a frozen dataclass costs 3x as much.)"""

    timestamp_ns: int
    arbitration_id: int
    data: bytes
    is_rx: bool
    is_error_frame: bool = False
    is_extended: bool = False
    error: CanErrorInfo | None = None  # decoded, for error frames


# ---------------------------------------------------------------------------- bus addressing
def parse_bus_spec(spec: str) -> tuple[str, str | None]:
    """'INTERFACE[:CHANNEL]' -> (interface, channel or None)."""
    interface, _, channel = spec.partition(":")
    if not interface:
        raise BusError(f"--bus {spec!r}: expected INTERFACE[:CHANNEL], e.g. udp_multicast or socketcan:can0")
    return interface, channel or None


def default_channel(interface: str, channel: str) -> str:
    # udp_multicast channels are multicast group addresses; a profile's symbolic channel name
    # (e.g. "mrm2") means "the default group" there.
    if interface == "udp_multicast":
        group, port = parse_udp_channel(channel)
        text = group if port == UDP_DEFAULT_PORT else _format_udp(group, port)
        return text + "@lan" if udp_scope(channel) == "lan" else text
    return channel


def split_udp_scope(channel: str | None) -> tuple[str, str]:
    """A udp_multicast channel -> (the channel without its scope, scope): "...@lan" opens the bus to
    the LAN; no suffix (or "@loopback") keeps it on this machine."""
    text = (channel or "").strip()
    head, sep, scope = text.rpartition("@")
    if not sep:
        return text, "loopback"
    scope = scope.strip().lower()
    if scope not in UDP_SCOPES:
        raise BusError(f"udp_multicast channel {channel!r}: scope {scope!r} is neither loopback nor lan")
    return head.strip(), scope


def udp_scope(channel: str | None) -> str:
    """The scope of a udp_multicast channel: "lan" if it asks to reach other hosts, else "loopback"."""
    return split_udp_scope(channel)[1]


def parse_udp_channel(channel: str | None) -> tuple[str, int]:
    """A udp_multicast channel -> (group, port); its scope, if any, is split_udp_scope's. Symbolic
    names mean python-can's default IPv4 group (IPv6 multicast does not work over loopback)."""
    default_group = UdpMulticastBus.DEFAULT_GROUP_IPv4
    text, _ = split_udp_scope(channel)
    port = UDP_DEFAULT_PORT
    if text.startswith("["):  # [IPv6]:port
        group, sep, rest = text[1:].partition("]")
        if not sep:
            raise BusError(f"udp_multicast channel {channel!r}: missing ']' after the IPv6 group")
        text = group
        if rest:
            port = _port(rest.lstrip(":"), channel)
    elif text.count(":") == 1:  # IPv4:port or :port
        text, _, p = text.partition(":")
        port = _port(p, channel)
    if not text or not _looks_like_address(text):
        text = default_group
    return text, port


def _port(text: str, channel: str | None) -> int:
    try:
        port = int(text)
    except ValueError:
        raise BusError(f"udp_multicast channel {channel!r}: port {text!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise BusError(f"udp_multicast channel {channel!r}: port {port} out of range 1..65535")
    return port


def _format_udp(group: str, port: int) -> str:
    return f"[{group}]:{port}" if ":" in group else f"{group}:{port}"


def _looks_like_address(channel: str) -> bool:
    return ":" in channel or channel.replace(".", "").isdigit()


_ECHO_TTL_NS = 1_000_000_000  # an own frame not looped back within 1 s is forgotten
_MAX_BUS_TIMESTAMP_AGE_NS = 10_000_000_000  # older (or from the future): a clock step, use the read time
_KERNEL_TIMESTAMPS = ("socketcan", "udp_multicast")  # interfaces whose Message.timestamp is the kernel's


class Transport:
    """One python-can bus. `now_ns` is the session clock used to stamp frames.

    receive_ids: the 11-bit ids this side wants (None: everything). Kernel filters on SocketCAN,
    python-can's software filters on udp_multicast (there they also drop our own looped-back
    frames) and other interfaces; ignored on the in-process virtual bus, where nobody else talks.
    Received frames are stamped with their arrival time: the kernel's receive timestamp on
    socketcan and udp_multicast (moved onto the session clock), the sender's session time on the
    in-process virtual bus (both sides share the clock), else the time receive() returned them
    (bus_timestamps=False/True overrides the kernel part). So a frame that waited in a queue while
    this process stalled keeps the time it arrived: "older than my command" is decidable.
    warnings: lines the opener must show on start (the runtime as /events warnings, `mrm-hil
    emulate` on stderr): a udp_multicast channel ending in @lan is open to the LAN.
    """

    def __init__(
        self,
        interface: str,
        channel: str,
        bitrate_bps: int,
        now_ns: Callable[[], int],
        receive_ids: list[int] | None = None,
        receive_own_messages: bool = False,
        zero_copy: bool = True,
        *,
        send_retry_s: float = DEFAULT_SEND_RETRY_S,
        bus_timestamps: bool | None = None,
        busy_poll: bool | None = None,
    ):
        self.interface = interface
        self.channel = default_channel(interface, channel)
        self._now_ns = now_ns
        self.receive_ids = None if receive_ids is None else sorted(set(receive_ids))
        self.send_retry_s = send_retry_s
        # Waiting by polling: a sleeping receiver on this VM wakes ~60 us after its datagram
        # arrives (a cross-CPU wake-up), several times a cycle; polling a udp_multicast round trip of
        # one command and three answers took 35 us instead of 159 us (raw sockets, same machine).
        # Never on the in-process virtual bus: a polling thread would hold the GIL its peer needs.
        self.busy_poll = interface != "virtual" if busy_poll is None else bool(busy_poll)
        # RawFrame.timestamp_ns of a received frame: its arrival (kernel timestamp) where the interface
        # has one (None: socketcan, udp_multicast), else the time receive() returned it (virtual:
        # lock-step logs must not depend on the wall clock)
        self._bus_timestamps = interface in _KERNEL_TIMESTAMPS if bus_timestamps is None else bool(bus_timestamps)
        self._stamp_sends = interface == "virtual"  # in-process: frames carry their send time across
        self._clock_key = getattr(now_ns, "__self__", now_ns)  # the clock object behind a bound now_ns
        self.bus_state = BusState.error_active
        self.last_error: CanErrorInfo | None = None
        self.sent_frames = 0
        self.received_frames = 0
        self.error_frames = 0
        self.tx_queue_full = 0  # sends that found the transmit queue full (ENOBUFS) and retried
        self.echo_dropped = 0  # our own frames looped back by udp_multicast, dropped
        # what whoever opened this bus should say on start (a udp_multicast bus open to the LAN)
        self.warnings: list[str] = []
        self._closed = False
        filters = None
        if self.receive_ids is not None:
            filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.receive_ids]
        kwargs: dict = {"interface": interface, "channel": self.channel, "receive_own_messages": receive_own_messages}
        # udp_multicast always loops our sends back; we drop them ourselves (see _receive_udp)
        self._echo: deque | None = None
        self._echo_ids: frozenset[int] = frozenset()
        self._accept: frozenset[int] | None = None  # ids filtered here (udp_multicast), None: all
        loopback_group: tuple[str, int] | None = None  # udp_multicast kept on this machine
        if interface == "udp_multicast":
            group, port = parse_udp_channel(channel)
            if udp_scope(channel) == "lan":  # asked for: python-can's own socket, as it opens it
                kwargs = {"interface": interface, "channel": group, "port": port}
                self.warnings.append(UDP_LAN_WARNING)
            else:
                check_loopback_group(group)
                loopback_group = (group, port)
            self._accept = None if self.receive_ids is None else frozenset(self.receive_ids)
            if not receive_own_messages:
                self._echo = deque()
                # only frames that pass our own filter can come back to us
                self._echo_ids = frozenset(self.receive_ids) if self.receive_ids is not None else frozenset(range(0x800))
        elif interface == "socketcan":
            kwargs["can_filters"] = filters  # kernel CAN_RAW_FILTER; error frames pass by their mask
        elif interface != "virtual":
            kwargs["bitrate"] = bitrate_bps
            if filters is not None:
                kwargs["can_filters"] = filters
        self._zero_copy_virtual = False
        try:
            if interface == "virtual" and zero_copy:
                self.bus = ZeroCopyVirtualBus(channel=self.channel, receive_own_messages=receive_own_messages)
                self._zero_copy_virtual = True
            elif loopback_group is not None:
                self.bus = LoopbackUdpMulticastBus(*loopback_group)
            else:
                self.bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError, TypeError) as e:
            raise BusError(f"cannot open CAN bus {interface}:{self.channel}: {_why(e)}") from e

    # ------------------------------------------------------------------------------- send
    def send(self, arbitration_id: int, data: bytes) -> RawFrame:
        """Send one frame; returns it as sent, stamped with the session time it left."""
        return RawFrame(self._put(arbitration_id, data), arbitration_id, bytes(data), False)

    def send_all(self, frames) -> None:
        """Send (arbitration_id, data) pairs in order (a sender that keeps no record of them)."""
        if self._zero_copy_virtual:
            # in-process: one stamp (nothing passes between them) and one lock per receiver
            sent_ns = self._now_ns()
            mono_ns = time.monotonic_ns()
            msgs = [self._stamped(arbitration_id, data, sent_ns, mono_ns) for arbitration_id, data in frames]
            try:
                self.bus.send_batch(msgs)
            except can.CanError as e:
                raise BusError(f"CAN send failed on {self.interface}:{self.channel}: {_why(e)}") from e
            self.sent_frames += len(msgs)
            return
        put = self._put
        for arbitration_id, data in frames:
            put(arbitration_id, data)

    def _put(self, arbitration_id: int, data: bytes) -> int:
        # stamped before it leaves: nothing can answer it earlier than this (the runtime relies on it)
        sent_ns = self._now_ns()
        if self._stamp_sends:
            msg = self._stamped(arbitration_id, data, sent_ns, time.monotonic_ns())
        else:
            msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, check=False)
        retry_until: int | None = None
        while True:
            try:
                self.bus.send(msg)
                break
            except can.CanOperationError as e:
                if not _queue_full(e):
                    raise BusError(f"CAN send failed on {self.interface}:{self.channel}: {_why(e)}") from e
                # A full transmit queue: frames are leaving slower than they come (or not at all: no
                # node acknowledges, the controller is bus-off). Wait a little, then give up.
                self.tx_queue_full += 1
                now = time.monotonic_ns()
                if retry_until is None:
                    retry_until = now + int(self.send_retry_s * 1e9)
                if now >= retry_until:
                    raise BusError(
                        f"CAN transmit queue full on {self.interface}:{self.channel} (ENOBUFS) for "
                        f"{self.send_retry_s * 1e3:g} ms: no node acknowledges, or the bus is off "
                        f"(state {self.bus_state.value})"
                    ) from e
                time.sleep(20e-6)
            except (can.CanError, OSError) as e:
                raise BusError(f"CAN send failed on {self.interface}:{self.channel}: {_why(e)}") from e
        self.sent_frames += 1
        if self._echo is not None and arbitration_id in self._echo_ids:
            now = time.monotonic_ns()
            self._echo.append((arbitration_id, bytes(data), now + _ECHO_TTL_NS))
        return sent_ns

    def _stamped(self, arbitration_id: int, data: bytes, sent_ns: int, mono_ns: int) -> _StampedMessage:
        return _StampedMessage(arbitration_id, data, sent_ns, self._clock_key, mono_ns)

    # ---------------------------------------------------------------------------- receive
    def receive(self, timeout_s: float, poll: bool | None = None) -> RawFrame | None:
        """One frame, or None when nothing arrives within timeout_s (0 polls once). poll: wait by
        polling instead of sleeping in the kernel (default: self.busy_poll)."""
        if timeout_s > 0 and (self.busy_poll if poll is None else poll):
            end = time.monotonic_ns() + int(timeout_s * 1e9)
            while True:
                frame = self._receive_dropping_echo(0.0) if self._echo else self._receive_one(0.0)
                if frame is not None or time.monotonic_ns() >= end:
                    return frame
        if self._echo:
            return self._receive_dropping_echo(timeout_s)
        return self._receive_one(timeout_s)

    def _receive_one(self, timeout_s: float) -> RawFrame | None:
        accept = self._accept
        end_ns = None
        while True:
            try:
                msg = self.bus.recv(timeout=timeout_s)
            except (can.CanError, OSError) as e:
                raise BusError(f"CAN receive failed on {self.interface}:{self.channel}: {_why(e)}") from e
            if msg is None:
                return None
            if accept is None or msg.is_error_frame or msg.arbitration_id in accept:
                self.received_frames += 1
                return self._frame_from(msg)
            if timeout_s > 0:  # not ours: wait on for the rest of the timeout
                now = time.monotonic_ns()
                end_ns = now + int(timeout_s * 1e9) if end_ns is None else end_ns
                timeout_s = max(0.0, (end_ns - now) * 1e-9)

    def _frame_from(self, msg: can.Message) -> RawFrame:
        error = None
        if msg.is_error_frame:
            error = self._on_error_frame(msg)
        stamped = getattr(msg, "session_ns", None)
        if stamped is not None and msg.clock_key is self._clock_key:
            t = stamped  # an in-process sender on our clock: its send time is the arrival here
        elif stamped is not None:  # an in-process sender on another clock: now, less the wait
            t = self._now_ns() - max(0, time.monotonic_ns() - msg.mono_ns)
        else:
            t = self._now_ns()
        if stamped is None and self._bus_timestamps and msg.timestamp:
            # the kernel's receive time (SO_TIMESTAMPNS, wall clock) moved onto the session clock: a
            # frame that waited in the socket while this process was stalled keeps its arrival time
            waited = time.time_ns() - int(msg.timestamp * 1e9)
            if 0 < waited < _MAX_BUS_TIMESTAMP_AGE_NS:
                t -= waited
        return RawFrame(
            t, msg.arbitration_id, bytes(msg.data), True, bool(msg.is_error_frame), bool(msg.is_extended_id), error,
        )

    def _receive_dropping_echo(self, timeout_s: float) -> RawFrame | None:
        end = time.monotonic_ns() + int(max(0.0, timeout_s) * 1e9)
        while True:
            frame = self._receive_one(max(0.0, (end - time.monotonic_ns()) * 1e-9))
            if frame is None or not self._is_echo(frame):
                return frame

    def _is_echo(self, frame: RawFrame) -> bool:
        echo = self._echo
        now = time.monotonic_ns()
        while echo and echo[0][2] < now:  # never looped back (lost datagram): forget it
            echo.popleft()
        for n, (aid, data, _) in enumerate(echo):
            if aid == frame.arbitration_id and data == frame.data and not frame.is_error_frame:
                del echo[n]
                self.echo_dropped += 1
                self.received_frames -= 1
                return True
        return False

    def _on_error_frame(self, msg: can.Message) -> CanErrorInfo:
        self.error_frames += 1
        info = decode_error_frame(msg.arbitration_id, bytes(msg.data))
        self.last_error = info
        if info.state is not None:
            if self.bus_state is BusState.bus_off and info.state is not BusState.error_active:
                pass  # only a restart (error-active again) leaves bus-off
            else:
                self.bus_state = info.state
        return info

    def drain(self) -> list[RawFrame]:
        """Everything already waiting, without blocking."""
        if self._zero_copy_virtual and not self._echo:
            return self._drain_zero_copy()
        frames = []
        while (frame := self.receive(0.0)) is not None:
            frames.append(frame)
        return frames

    def _drain_zero_copy(self) -> list[RawFrame]:
        # One lock for everything waiting instead of a BusABC.recv + queue.get per frame (~4 us
        # each, six a lock-step cycle). The in-process queue is unbounded, so nobody waits on
        # not_full; frames keep their sender's session stamp as in _receive_one.
        q = self.bus.queue
        with q.mutex:
            if not q.queue:
                return []
            msgs = list(q.queue)
            q.queue.clear()
        frames = []
        for msg in msgs:
            if msg.is_error_frame or getattr(msg, "clock_key", None) is not self._clock_key:
                frames.append(self._frame_from(msg))
                continue
            frames.append(RawFrame(msg.session_ns, msg.arbitration_id, bytes(msg.data), True))
        self.received_frames += len(frames)
        return frames

    # ------------------------------------------------------------------------------ misc
    def stats(self) -> dict:
        return {
            "bus": f"{self.interface}:{self.channel}",
            "sent_frames": self.sent_frames,
            "received_frames": self.received_frames,
            "error_frames": self.error_frames,
            "tx_queue_full": self.tx_queue_full,
            "echo_dropped": self.echo_dropped,
            "bus_state": self.bus_state.value,
        }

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


def _queue_full(e: can.CanOperationError) -> bool:
    return getattr(e, "error_code", None) == errno.ENOBUFS or "Transmit buffer full" in str(e)


def _why(e: BaseException) -> str:
    text = str(e) or type(e).__name__
    cause = e.__cause__ or e.__context__
    if cause is not None and str(cause) and str(cause) not in text:
        text += f" ({cause})"
    if isinstance(e, OSError) and e.errno == errno.EAFNOSUPPORT or "Address family not supported" in text:
        text += "; this kernel has no CAN (AF_CAN) support: use udp_multicast here, socketcan on a machine with vcan/can0"
    return text
