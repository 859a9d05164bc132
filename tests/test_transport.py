"""Transport: bus addressing, error-frame decoding and bus state, a full transmit queue, udp_multicast
filters and echo (loopback only, group 239.74.163.40, a free port per test: the udp_port fixture)."""

from __future__ import annotations

import errno
import socket
import time

import can
import pytest
from _waits import free_udp_port, wait_until

from mrm_hil.errors import BusError
from mrm_hil.drivers.mrmcan.host import host_receive_ids, module_receive_ids
from mrm_hil.io.transport import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
    UDP_DEFAULT_PORT,
    BusState,
    Transport,
    decode_error_frame,
    default_channel,
    parse_bus_spec,
    parse_udp_channel,
)

GROUP = "239.74.163.40"
clock = time.monotonic_ns


# ------------------------------------------------------------------------------ addressing
def test_bus_spec_and_udp_channels():
    assert parse_bus_spec("udp_multicast") == ("udp_multicast", None)
    assert parse_bus_spec("socketcan:can0") == ("socketcan", "can0")
    assert parse_bus_spec("udp_multicast:239.1.2.3:47000") == ("udp_multicast", "239.1.2.3:47000")
    with pytest.raises(BusError):
        parse_bus_spec(":x")
    from can.interfaces.udp_multicast import UdpMulticastBus

    default_group = UdpMulticastBus.DEFAULT_GROUP_IPv4  # IPv6 multicast does not work over loopback
    assert parse_udp_channel("mrm2") == (default_group, UDP_DEFAULT_PORT)  # a profile's symbolic name
    assert parse_udp_channel("239.1.2.3") == ("239.1.2.3", UDP_DEFAULT_PORT)
    assert parse_udp_channel("239.1.2.3:47001") == ("239.1.2.3", 47001)
    assert parse_udp_channel("[ff15::7]:47002") == ("ff15::7", 47002)
    assert parse_udp_channel("ff15::7") == ("ff15::7", UDP_DEFAULT_PORT)
    assert parse_udp_channel(":47003") == (default_group, 47003)
    for bad in ("239.1.2.3:x", "239.1.2.3:70000", "[ff15::7:47002"):
        with pytest.raises(BusError):
            parse_udp_channel(bad)
    assert default_channel("udp_multicast", "239.1.2.3:47001") == "239.1.2.3:47001"
    assert default_channel("socketcan", "vcan0") == "vcan0"


def test_receive_ids_of_a_profile(mrm2):
    host = host_receive_ids(mrm2)
    modules = module_receive_ids(mrm2)
    assert modules == [0x080, 0x201, 0x202, 0x700]
    # the answers, and the frames only a host sends (a second sender of them is stopped for)
    assert host == [0x101, 0x102, 0x281, 0x282, 0x301, 0x302, 0x1A0] + modules


# ---------------------------------------------------------------------------- error frames
def test_error_frames_decode_to_bus_states():
    busoff = decode_error_frame(CAN_ERR_BUSOFF, bytes(8))
    assert busoff.state is BusState.bus_off and busoff.fatal and "bus-off" in busoff.describe()
    passive = decode_error_frame(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0]))
    assert passive.state is BusState.error_passive and not passive.fatal
    assert "tx-passive" in passive.describe()
    warning = decode_error_frame(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_RX_WARNING]))  # short data is padded
    assert warning.state is BusState.error_warning
    active = decode_error_frame(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_ACTIVE]))
    assert active.state is BusState.error_active
    assert decode_error_frame(CAN_ERR_RESTARTED, bytes(8)).state is BusState.error_active
    counted = decode_error_frame(CAN_ERR_CNT | CAN_ERR_PROT, bytes([0, 0, 0, 0, 0, 0, 130, 5]))
    assert (counted.tx_error_count, counted.rx_error_count, counted.state) == (130, 5, BusState.error_passive)
    assert "TEC 130 REC 5" in counted.describe()
    assert decode_error_frame(CAN_ERR_PROT, bytes(8)).state is None  # a protocol error alone: no state
    assert BusState.bus_off.severity > BusState.error_passive.severity > BusState.error_warning.severity


def test_error_frames_received_set_bus_state_until_a_restart(channel):
    host = Transport("virtual", channel, 1_000_000, clock)
    other = can.Bus(interface="virtual", channel=channel)
    try:
        def error(cls, data=bytes(8)):
            other.send(can.Message(arbitration_id=cls, data=data, is_error_frame=True, is_extended_id=False))
            return host.receive(1.0)

        f = error(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0]))
        assert f.is_error_frame and f.error.state is BusState.error_passive
        assert host.bus_state is BusState.error_passive
        f = error(CAN_ERR_BUSOFF)
        assert f.error.fatal and host.bus_state is BusState.bus_off
        error(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_RX_WARNING, 0, 0, 0, 0, 0, 0]))
        assert host.bus_state is BusState.bus_off  # only a restart leaves bus-off
        error(CAN_ERR_RESTARTED)
        assert host.bus_state is BusState.error_active
        assert host.stats()["error_frames"] == 4
        other.send(can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False))
        ok = host.receive(1.0)
        assert not ok.is_error_frame and ok.error is None
    finally:
        other.shutdown()
        host.close()


# ------------------------------------------------------------------------- transmit queue
class _FullQueueBus:
    """A bus whose transmit queue is full for the first `full` sends (then accepts)."""

    def __init__(self, real, full: int, error: Exception | None = None):
        self.real, self.full, self.error, self.calls = real, full, error, 0

    def send(self, msg, timeout=None):
        self.calls += 1
        if self.calls <= self.full:
            raise self.error or can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        self.real.send(msg)

    def recv(self, timeout=None):
        return self.real.recv(timeout)

    def shutdown(self):
        self.real.shutdown()


def test_a_full_transmit_queue_is_retried_then_a_bus_error(channel):
    t = Transport("virtual", channel, 1_000_000, clock, send_retry_s=0.05)
    peer = Transport("virtual", channel, 1_000_000, clock)
    try:
        t.bus = _FullQueueBus(t.bus, full=3)
        t.send(0x080, bytes(8))  # full three times, then out
        assert t.tx_queue_full == 3 and t.sent_frames == 1
        assert peer.receive(1.0).arbitration_id == 0x080
        t.bus = _FullQueueBus(t.bus.real, full=10**9)  # never drains (no node acknowledges)
        t0 = time.monotonic()
        with pytest.raises(BusError, match="ENOBUFS"):
            t.send(0x080, bytes(8))
        assert time.monotonic() - t0 < 60.0  # it gives up after its retry window (not a deadline: not for ever)
        # python-can's own "Transmit buffer full" (socket not writable) is the same condition
        t.bus = _FullQueueBus(t.bus.real, full=1, error=can.CanOperationError("Transmit buffer full"))
        t.send(0x080, bytes(8))
        # anything else fails at once, named
        t.bus = _FullQueueBus(t.bus.real, full=1, error=can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN))
        with pytest.raises(BusError, match="Network is down"):
            t.send(0x080, bytes(8))
    finally:
        t.bus = getattr(t.bus, "real", t.bus)
        t.close()
        peer.close()


# --------------------------------------------------------------------------- udp_multicast
def test_udp_multicast_filters_and_drops_its_own_echo(udp_port):
    ch = f"{GROUP}:{udp_port}"
    host = Transport("udp_multicast", ch, 1_000_000, clock, receive_ids=[0x101, 0x102])
    node = Transport("udp_multicast", ch, 1_000_000, clock, receive_ids=[0x080])
    bare = Transport("udp_multicast", ch, 1_000_000, clock)  # no filter: sees all but its own sends
    elsewhere = Transport("udp_multicast", f"{GROUP}:{free_udp_port()}", 1_000_000, clock)  # another port: hears nothing
    try:
        host.send(0x080, b"\x01" * 8)
        f = node.receive(2.0)
        assert f is not None and f.arbitration_id == 0x080 and f.data == b"\x01" * 8
        assert host.receive(0.05) is None  # its own command is not in its filter
        node.send(0x101, b"\x02" * 8)
        node.send(0x555, b"\x03" * 8)  # not for the host
        f = host.receive(2.0)
        assert f.arbitration_id == 0x101 and host.receive(0.05) is None
        bare.send(0x123, b"\x04")
        seen = []
        # the others' frames, unfiltered; python-can loops our own datagram back, the Transport drops it
        wait_until(lambda: seen.extend(fr.arbitration_id for fr in bare.drain()) or (
            {0x080, 0x101, 0x555} <= set(seen) and bare.echo_dropped == 1), "bare's frames and its echo")
        assert sorted(seen) == [0x080, 0x101, 0x555]
        assert bare.receive(0.05) is None and bare.echo_dropped == 1
        assert elsewhere.receive(0.05) is None and elsewhere.drain() == []
    finally:
        for t in (host, node, bare, elsewhere):
            t.close()


def test_opening_a_bus_that_cannot_open_is_a_bus_error():
    with pytest.raises(BusError, match="no-such-interface"):
        Transport("no-such-interface", "x", 1_000_000, clock)


def _af_can_available() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (AttributeError, OSError):
        return False


@pytest.mark.skipif(_af_can_available(), reason="this kernel has AF_CAN: tests/test_socketcan.py covers SocketCAN")
def test_socketcan_without_kernel_can_is_a_bus_error_that_says_why():
    with pytest.raises(BusError, match="AF_CAN"):
        Transport("socketcan", "vcan0", 1_000_000, clock)


# ------------------------------------------------------------------------ arrival times
class _Clock:
    def __init__(self, origin_ns: int = 0):
        self.origin = origin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns() - self.origin


def test_frames_keep_their_arrival_time_when_read_late(channel):
    """A frame that waited in a queue (this process stalled) is stamped when it arrived, so the
    runtime can tell it from an answer to its latest command."""
    shared, other = _Clock(), _Clock(origin_ns=time.monotonic_ns() - 5_000_000_000)  # another session clock
    host = Transport("virtual", channel, 1_000_000, shared.now_ns)
    node = Transport("virtual", channel, 1_000_000, shared.now_ns)  # e.g. the in-process emulator
    foreign = Transport("virtual", channel, 1_000_000, other.now_ns)  # e.g. an Emulator on its own clock
    try:
        sent = node.send(0x101, bytes(8))
        time.sleep(0.05)
        f = host.receive(0.1)
        assert f.timestamp_ns == sent.timestamp_ns  # same clock: exactly the send time
        before = other.now_ns()
        node.send(0x102, bytes(8))
        time.sleep(0.05)
        g = foreign.drain()  # on another clock: its own now, less the >= 50 ms the frame waited
        read = other.now_ns()
        assert len(g) == 2 and before <= g[-1].timestamp_ns <= read - 50_000_000
    finally:
        for t in (host, node, foreign):
            t.close()
    ch = f"{GROUP}:{free_udp_port()}"  # udp_multicast: the kernel's receive timestamp
    a = Transport("udp_multicast", ch, 1_000_000, shared.now_ns, receive_ids=[0x101])
    b = Transport("udp_multicast", ch, 1_000_000, shared.now_ns, receive_ids=[0x080])
    try:
        # the kernel turns receive timestamping on a moment after the first socket asks (a deferred
        # static key): until then a datagram is stamped when read. Warm up first.
        for _ in range(50):
            b.send(0x101, bytes(8))
            if a.receive(0.5) is None:
                continue
            time.sleep(0.02)
            b.send(0x101, bytes(8))
            time.sleep(0.05)  # the probe waits >= 50 ms in the socket: stamped on arrival, it shows
            probe = a.receive(0.5)
            if probe is not None and probe.timestamp_ns < shared.now_ns() - 40_000_000:
                break
        sent = b.send(0x101, bytes(8))  # stamped before it left; loopback delivers it within sendto
        time.sleep(0.1)
        f = a.receive(1.0)
        read = shared.now_ns()
        assert f is not None and sent.timestamp_ns <= f.timestamp_ns <= read - 90_000_000  # arrived long before read
    finally:
        a.close()
        b.close()


def test_stamped_message_is_the_message_python_can_builds(channel):
    # _StampedMessage sets can.Message's slots itself (faster): every slot python-can defines must
    # hold what python-can's own constructor puts there, and a plain virtual bus on the channel
    # must receive the frame as any other
    from mrm_hil.io.transport import _StampedMessage

    data = bytes(range(8))
    ours = _StampedMessage(0x123, data, 5, "clock", 6)
    theirs = can.Message(arbitration_id=0x123, data=data, is_extended_id=False, check=True)
    slots = [slot for cls in type(theirs).__mro__ for slot in getattr(cls, "__slots__", ()) if slot != "__weakref__"]
    assert len(slots) >= 12
    for slot in slots:
        assert getattr(ours, slot) == getattr(theirs, slot), slot
    assert ours.equals(theirs, timestamp_delta=None)
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        with Transport("virtual", channel, 1_000_000, lambda: 42) as t:
            t.send(0x123, data)
        got = listener.recv(1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == data and not got.is_extended_id
    finally:
        listener.shutdown()
