"""An emulated CANopen device (drivers/canopen_node/) served on a python-can virtual bus by a thread,
as the emulator will serve it, with a python canopen Network on the same bus: how the tests put
canopen's own master in front of the project's devices."""

from __future__ import annotations

import contextlib
import threading
import time

import can
import canopen

from _waits import EVENT_TIMEOUT_S


@contextlib.contextmanager
def served(device, channel: str):
    """Yields (network, lock): hold the lock to change the device while its thread serves it."""
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    stop, lock = threading.Event(), threading.Lock()

    def send(frames):
        for can_id, data in frames:
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def serve():
        while not stop.is_set():
            msg = bus.recv(timeout=0.005)
            now = time.monotonic_ns()
            with lock:
                out = device.handle(msg.arbitration_id, bytes(msg.data), now) if msg is not None else []
                out += device.periodic(now)
            send(out)

    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    send(device.power_on(time.monotonic_ns()))
    try:
        yield network, lock
    finally:
        network.sync.stop()
        network.disconnect()
        stop.set()
        thread.join(EVENT_TIMEOUT_S)
        bus.shutdown()
