"""The emulated CiA 406 link encoder (drivers/cia406/) against python canopen's master: read by SDO,
its TPDO after each SYNC carries the count it was given, in the configured code sequence."""

from __future__ import annotations


import canopen
import pytest

from _canopen_devices import served
from _waits import EVENT_TIMEOUT_S, wait_until
from mrm_hil.drivers.cia406 import DEFAULT_EDS, EmulatedEncoder

NODE = 9


def test_the_eds_is_a_cia406_encoder_as_canopen_reads_it():
    od = canopen.import_od(str(DEFAULT_EDS), NODE)
    assert od[0x1000].default & 0xFFFF == 406  # device profile CiA 406
    assert od[0x1A00][1].default == 0x60040020 and od[0x1800][1].default == 0x180 + NODE
    assert od[0x6004].pdo_mappable and od[0x6001].default == 1 << 19


def test_canopens_master_reads_the_encoder_by_sdo_and_by_tpdo_on_sync(channel):
    encoder = EmulatedEncoder(NODE)
    with served(encoder, channel) as (network, lock):
        node = network.add_node(NODE, str(DEFAULT_EDS))
        node.sdo.RESPONSE_TIMEOUT = EVENT_TIMEOUT_S
        node.nmt.state = "PRE-OPERATIONAL"
        node.tpdo.read()  # the encoder's TPDO configuration, by SDO
        with lock:
            encoder.set_count(123456)
        assert node.sdo[0x6004].raw == 123456
        node.nmt.state = "OPERATIONAL"
        received = []
        node.tpdo[1].add_callback(lambda pdo: received.append(pdo[0x6004].raw))
        network.sync.transmit()
        wait_until(lambda: received, "the encoder's TPDO after SYNC")
        assert received[-1] == 123456

        node.sdo[0x6000].raw = 1  # code sequence: counting the other way
        with lock:
            encoder.set_count(1000)
        network.sync.transmit()
        wait_until(lambda: received[-1] != 123456, "the next TPDO")
        assert received[-1] == (1 << 19) - 1000 == node.sdo[0x6004].raw
        with pytest.raises(canopen.SdoAbortedError):
            node.sdo[0x6002].raw = 0


def test_no_tpdo_before_operational_and_every_sync_after():
    encoder = EmulatedEncoder(NODE)
    encoder.power_on(0)
    encoder.set_count(5)
    assert encoder.handle(0x80, b"", 0) == []
    encoder.handle(0x000, bytes((0x01, 0)), 0)
    assert encoder.handle(0x80, b"", 0) == [(0x180 + NODE, (5).to_bytes(4, "little"))]
    encoder.set_count((1 << 19) + 7)  # a count past a turn is within the measuring range
    assert encoder.handle(0x80, b"", 0) == [(0x180 + NODE, (7).to_bytes(4, "little"))]
