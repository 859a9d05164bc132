"""Transport test doubles shared by the fault tests (a bus that fails as a real one can)."""

from __future__ import annotations

from mrm_hil.errors import BusError


class FailingTransport:
    """A transport double whose sends fail from a given send on (bus-off / send failure)."""

    def __init__(self, real, fail_after_sends):
        self.real, self.left = real, fail_after_sends

    def send(self, arbitration_id, data):
        self.left -= 1
        if self.left < 0:
            raise BusError("CAN send failed on virtual:test: bus-off (transport double)")
        return self.real.send(arbitration_id, data)

    def receive(self, timeout_s):
        return self.real.receive(timeout_s)

    def drain(self):
        return self.real.drain()

    def close(self):
        self.real.close()
