"""The SocketCAN production path on a real kernel CAN interface (a vcan, or can0 with a peer).

These tests need AF_CAN and an interface: on a machine without them (such as these VMs, whose
kernel has no CAN support) every test here is skipped and says why. To run them:

    sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
    MRM_HIL_VCAN=vcan0 python -m pytest tests/test_socketcan.py

What runs everywhere instead: tests/test_transport.py (error-frame decoding, bus state, a full
transmit queue, filters and echo on udp_multicast).
"""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

CHANNEL = os.environ.get("MRM_HIL_VCAN", "vcan0")


def _why_unavailable() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN (not Linux?): SocketCAN cannot run here"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as e:
        return (f"this kernel does not support AF_CAN ({e.strerror or e}); the SocketCAN tests run on a machine with "
                f"a vcan: sudo modprobe vcan; sudo ip link add dev {CHANNEL} type vcan; sudo ip link set up {CHANNEL}")
    if not os.path.exists(f"/sys/class/net/{CHANNEL}"):
        return (f"AF_CAN works but there is no interface {CHANNEL} (set MRM_HIL_VCAN, or: sudo ip link add dev "
                f"{CHANNEL} type vcan; sudo ip link set up {CHANNEL})")
    try:
        with open(f"/sys/class/net/{CHANNEL}/operstate") as f:
            if f.read().strip() == "down":
                return f"{CHANNEL} is down: sudo ip link set up {CHANNEL}"
    except OSError:
        pass
    return None


WHY = _why_unavailable()
pytestmark = pytest.mark.skipif(WHY is not None, reason=WHY or "")


@pytest.fixture
def peer():
    """A plain python-can bus on the interface: the 'other node'."""
    import can

    bus = can.Bus(interface="socketcan", channel=CHANNEL, receive_own_messages=False)
    yield bus
    bus.shutdown()


def _drain(bus) -> None:
    while bus.recv(0.0) is not None:
        pass


def test_kernel_receive_filters_pass_only_the_profiles_ids(mrm2, peer):
    import can

    from mrm_hil.drivers.mrmcan.host import host_receive_ids
    from mrm_hil.io.transport import Transport

    ids = host_receive_ids(mrm2)
    host = Transport("socketcan", CHANNEL, 1_000_000, time.monotonic_ns, receive_ids=ids)
    try:
        assert getattr(host.bus, "_is_filtered", True), "the kernel refused CAN_RAW_FILTER (software fallback)"
        for aid in (0x101, 0x555, 0x080, 0x1A0, 0x001):
            peer.send(can.Message(arbitration_id=aid, data=bytes(8), is_extended_id=False))
        got = []
        end = time.monotonic() + 1.0
        while time.monotonic() < end and len(got) < 3:
            f = host.receive(0.1)
            if f is not None:
                got.append(f.arbitration_id)
        time.sleep(0.05)
        got += [f.arbitration_id for f in host.drain()]
        assert got == [0x101, 0x080, 0x1A0]  # 0x080: a TORQUE_CMD the host did not send
    finally:
        host.close()


def test_own_frames_are_not_received_but_others_see_them(peer):
    from mrm_hil.io.transport import Transport

    _drain(peer)
    host = Transport("socketcan", CHANNEL, 1_000_000, time.monotonic_ns)
    try:
        host.send(0x080, b"\x11" * 8)
        msg = peer.recv(1.0)
        assert msg is not None and msg.arbitration_id == 0x080 and bytes(msg.data) == b"\x11" * 8
        assert host.receive(0.05) is None
    finally:
        host.close()


def test_error_frames_on_the_interface_set_the_bus_state(peer):
    import can

    from mrm_hil.io.transport import CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE, BusState, Transport

    host = Transport("socketcan", CHANNEL, 1_000_000, time.monotonic_ns, receive_ids=[0x101])
    try:
        try:
            peer.send(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False,
                                  data=bytes([0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0])))
        except can.CanError as e:
            pytest.skip(f"this kernel does not accept error frames from user space ({e})")
        f = host.receive(0.5)
        if f is None:
            pytest.skip("this kernel does not loop user-space error frames back on the interface")
        assert f.is_error_frame and f.error.state is BusState.error_passive  # past the id filter
        assert host.bus_state is BusState.error_passive
        peer.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=False, data=bytes(8)))
        f = host.receive(0.5)
        assert f is not None and f.error.fatal and host.bus_state is BusState.bus_off
    finally:
        host.close()


def test_a_real_time_session_over_socketcan_against_the_emulator(tmp_path):
    """The production path end to end: `mrm-hil emulate` logic on the interface, the runtime on the
    same interface, real time, a short PD session (function only, not timing)."""
    from mrm_hil.config import load_profile
    from mrm_hil.emulator.process import EmulateOptions, Emulator
    from mrm_hil.log import topics
    from mrm_hil.log.reader import open_log
    from mrm_hil.host.session import Session, SessionOptions

    profile = load_profile("mrm2-vm")
    bus = f"socketcan:{CHANNEL}"
    emulator = Emulator(profile, EmulateOptions(bus=bus, duration_s=30, truth_path=tmp_path / "truth.mcap"),
                        log=lambda line: None)
    thread = threading.Thread(target=emulator.run, daemon=True)
    thread.start()
    assert emulator.ready.wait(30)
    try:
        result = Session(profile, SessionOptions(controller="pd", duration_s=1.0, bus=bus, log_path=tmp_path / "s.mcap")).run()
    finally:
        emulator.request_stop("test over")
        thread.join(30)
    assert result.exit_code == 0, result.reason
    log = open_log(tmp_path / "s.mcap")
    states = set(log.columns(topics.TOPIC_CYCLE)["state"])
    assert {"running", "stopped"} <= states
    assert log.topic_counts[topics.TOPIC_CYCLE] == result.cycles
