"""udp_multicast stays on this machine unless asked otherwise (issue 13, item 9): the socket is bound
to the group and joined on loopback only, sends never leave the host, a unicast datagram to the
port is refused, and opening the bus to the LAN is an explicit choice that the session warns about.

Loopback only, group 239.74.163.42 and a free port per test (the udp_port fixture). Nothing here opens
a LAN-scope socket (it would join the group on the LAN interface): the @lan tests replace python-can's
bus with a virtual one and check what would have been opened.
"""

from __future__ import annotations

import socket
import struct
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from _waits import EVENT_TIMEOUT_S

from mrm_hil.config import load_profile
from mrm_hil.errors import BusError, ConfigError
from mrm_hil.io.transport import (
    UDP_LAN_WARNING,
    LoopbackUdpMulticastBus,
    Transport,
    default_channel,
    parse_udp_channel,
    split_udp_scope,
    udp_scope,
)

GROUP = "239.74.163.42"
LOOPBACK = "127.0.0.1"
IP_MULTICAST_ALL = 49  # linux/in.h
SO_TIMESTAMPNS = 35  # asm-generic/socket.h (python-can's constant)
clock = time.monotonic_ns
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux socket options and /proc/net/igmp")


def _datagram(arbitration_id: int, data: bytes, error: bool = False) -> bytes:
    """A frame as python-can's udp_multicast puts it on the wire (msgpack)."""
    msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, is_error_frame=error)
    return pack_message(msg)


def _loopback_sender() -> socket.socket:
    """A plain socket that sends multicast on loopback only (TTL 0: never onto a device)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    return s


def _igmp_devices(group: str) -> set[str]:
    """The interfaces on which this machine is a member of `group` (/proc/net/igmp)."""
    wanted = "%08X" % struct.unpack("<I", socket.inet_aton(group))[0]  # the kernel prints it little-endian
    devices, device = set(), None
    for line in Path("/proc/net/igmp").read_text().splitlines()[1:]:
        if not line.startswith("\t"):
            device = line.split()[1]
        elif line.split()[0] == wanted:
            devices.add(device)
    return devices


# ------------------------------------------------------------------------- the loopback socket
@linux_only
def test_the_socket_is_bound_to_the_group_and_joined_on_loopback_only(udp_port):
    port = udp_port
    # a group of this test's own (from its port): no other test, worker or run is a member of it
    group = f"239.75.{port >> 8}.{port & 0xFF}"
    with Transport("udp_multicast", f"{group}:{port}", 1_000_000, clock) as t:
        assert t.warnings == []
        assert isinstance(t.bus, LoopbackUdpMulticastBus)
        sock = t.bus.udp_socket
        # bound to the group, not 0.0.0.0: only datagrams addressed to the group reach it
        assert sock.getsockname() == (group, port)
        ip = socket.IPPROTO_IP
        assert sock.getsockopt(ip, socket.IP_MULTICAST_TTL) == 0  # never put on a device
        assert sock.getsockopt(ip, socket.IP_MULTICAST_LOOP) == 1  # the local copy is the session path
        assert socket.inet_ntoa(sock.getsockopt(ip, socket.IP_MULTICAST_IF, 4)) == LOOPBACK
        assert sock.getsockopt(ip, IP_MULTICAST_ALL) == 0  # another socket's membership opens nothing
        assert sock.getsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS) == 1  # kernel receive times, as before
        assert _igmp_devices(group) == {"lo"}
    assert _igmp_devices(group) == set()  # closed: the membership is gone


def test_a_datagram_to_the_group_from_another_loopback_socket_is_a_frame(udp_port):
    port = udp_port
    ch = f"{GROUP}:{port}"
    with Transport("udp_multicast", ch, 1_000_000, clock, receive_ids=[0x101]) as host, \
            Transport("udp_multicast", ch, 1_000_000, clock, receive_ids=[0x080]) as node:
        sender = _loopback_sender()
        try:
            sender.sendto(_datagram(0x101, b"\x01\x02"), (GROUP, port))
            frame = host.receive(1.0)
            assert frame is not None and frame.arbitration_id == 0x101 and frame.data == b"\x01\x02"
        finally:
            sender.close()
        # the session path: one Transport to another, kernel timestamps included
        node.send(0x101, b"\x03")
        frame = host.receive(1.0)
        assert frame is not None and frame.data == b"\x03" and frame.timestamp_ns <= clock()
        host.send(0x080, b"\x04")
        frame = node.receive(1.0)
        assert frame is not None and frame.arbitration_id == 0x080 and frame.data == b"\x04"


def test_a_unicast_datagram_to_the_port_is_refused(udp_port):
    """python-can's own socket is bound to 0.0.0.0 and takes unicast to the port as frames (error
    frames included). Bound to the group, no socket here takes 127.0.0.1:port: the kernel answers
    port unreachable, which a connected UDP sender sees as ECONNREFUSED on its next call."""
    port = udp_port
    with Transport("udp_multicast", f"{GROUP}:{port}", 1_000_000, clock) as t:
        u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        u.connect((LOOPBACK, port))
        try:
            u.send(_datagram(0x040, bytes(8), error=True))  # a bus-off error frame
            refused = False
            deadline = time.monotonic() + 10.0  # the kernel's answer is immediate; generous for a loaded machine
            while not refused and time.monotonic() < deadline:
                time.sleep(0.01)
                try:
                    u.send(_datagram(0x101, b"\x01"))
                except ConnectionRefusedError:
                    refused = True
            assert refused, "unicast to 127.0.0.1:port was not refused: another socket is bound to the port"
            assert t.receive(0.1) is None
            assert t.error_frames == 0 and t.bus_state.value == "error-active"
        finally:
            u.close()
    # the control: bound as python-can binds (0.0.0.0, no group joined, so nothing goes on the LAN)
    # a socket takes the same datagram
    wide = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        wide.bind(("", port))
        wide.settimeout(EVENT_TIMEOUT_S)
        u.sendto(_datagram(0x040, bytes(8), error=True), (LOOPBACK, port))
        assert wide.recv(4096) == _datagram(0x040, bytes(8), error=True)
    finally:
        wide.close()
        u.close()


def test_sessions_on_another_group_of_the_same_port_do_not_hear_each_other(udp_port):
    # bound to its group (and IP_MULTICAST_ALL off): the port alone no longer joins two sessions
    port = udp_port
    with Transport("udp_multicast", f"{GROUP}:{port}", 1_000_000, clock) as a, \
            Transport("udp_multicast", f"239.74.163.43:{port}", 1_000_000, clock) as b:
        a.send(0x101, b"\x01")
        assert b.receive(0.1) is None


# ------------------------------------------------------------------------ what is refused
def test_groups_that_cannot_be_kept_on_loopback_are_refused():
    # Linux routes no IPv6 multicast over lo (ENETUNREACH): an IPv6 group would need the LAN
    with pytest.raises(BusError, match="IPv6.*@lan"):
        Transport("udp_multicast", "[ff15::7]:47744", 1_000_000, clock)
    with pytest.raises(BusError, match="not a multicast address"):
        Transport("udp_multicast", f"{LOOPBACK}:47744", 1_000_000, clock)
    with pytest.raises(BusError, match="neither loopback nor lan"):
        Transport("udp_multicast", f"{GROUP}:47744@wan", 1_000_000, clock)


def test_scope_is_part_of_the_channel():
    assert split_udp_scope(f"{GROUP}:47000") == (f"{GROUP}:47000", "loopback")
    assert split_udp_scope(f"{GROUP}:47000@lan") == (f"{GROUP}:47000", "lan")
    assert split_udp_scope("[ff15::7]:47000@LAN") == ("[ff15::7]:47000", "lan")
    assert udp_scope("mrm2@loopback") == "loopback" and udp_scope(None) == "loopback"
    assert parse_udp_channel(f"{GROUP}:47000@lan") == (GROUP, 47000)
    assert parse_udp_channel("mrm2@lan") == ("239.74.163.2", 43113)  # symbolic: python-can's IPv4 group
    assert default_channel("udp_multicast", f"{GROUP}:47000@lan") == f"{GROUP}:47000@lan"
    assert default_channel("udp_multicast", f"{GROUP}:47000@loopback") == f"{GROUP}:47000"


def test_a_profile_with_an_unknown_scope_is_a_config_error():
    profile = load_profile("mrm2")
    lan = profile.with_overrides(bus={"interface": "udp_multicast", "channel": f"{GROUP}:47000@lan"})
    assert lan.bus.channel.endswith("@lan")
    with pytest.raises(ConfigError, match=r"bus\.channel.*neither loopback nor lan"):
        profile.with_overrides(bus={"interface": "udp_multicast", "channel": f"{GROUP}:47000@wan"})


# ----------------------------------------------------------------------- the LAN opt-in
class _RecordingBus:
    """can.Bus stand-in: records what python-can would have been asked to open (a LAN socket must
    not be opened here: it joins the group on the LAN interface), and gives a virtual bus instead."""

    def __init__(self):
        self.opened: list[dict] = []

    def __call__(self, **kwargs):
        self.opened.append(kwargs)
        return can.interfaces.virtual.VirtualBus(channel=f"udp-lan-test-{kwargs['port']}")


def test_the_lan_opt_in_opens_python_cans_socket_and_warns(monkeypatch):
    fake = _RecordingBus()
    monkeypatch.setattr(can, "Bus", fake)
    with Transport("udp_multicast", f"{GROUP}:47745@lan", 1_000_000, clock) as t:
        assert t.warnings == [UDP_LAN_WARNING]
        assert UDP_LAN_WARNING == "udp_multicast open to the LAN: any host on it can send frames to the arm"
        assert t.channel == f"{GROUP}:47745@lan" and t.stats()["bus"].endswith("@lan")
        assert not isinstance(t.bus, LoopbackUdpMulticastBus)
    assert fake.opened == [{"interface": "udp_multicast", "channel": GROUP, "port": 47745}]


def test_mrm_hil_emulate_says_the_lan_warning(monkeypatch):
    from mrm_hil.emulator.process import EmulateOptions, Emulator
    from mrm_hil.io.realtime import RealtimeOptions

    monkeypatch.setattr(can, "Bus", _RecordingBus())
    lines: list[str] = []
    options = EmulateOptions(bus=f"udp_multicast:{GROUP}:47746@lan", duration_s=0.05,
                             realtime=RealtimeOptions(gc_freeze=False))
    emulator = Emulator(load_profile("mrm2-vm"), options, log=lines.append)
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("r", emulator.run()), daemon=True)
    thread.start()
    thread.join(60)
    assert not thread.is_alive()
    assert f"warning: {UDP_LAN_WARNING}" in lines
    assert UDP_LAN_WARNING in result["r"].warnings and result["r"].bus.endswith("@lan")
