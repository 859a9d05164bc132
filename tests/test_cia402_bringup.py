"""The host's non-blocking CiA 402 bring-up (drivers/canopen_node/sdo.py, bringup.py): its SDO frames
against python canopen's own SDO server (a LocalNode configured from the EDS, not this project's
drive), the whole bring-up against canopen's LocalNode and against the emulated drive, which then
runs with the PDOs bring-up mapped; and every way it fails, in one line naming the node, the step
and the object."""

from __future__ import annotations

import canopen

from mrm_hil.drivers.cia402 import DEFAULT_EDS, EmulatedDrive
from mrm_hil.drivers.canopen_node import sdo
from mrm_hil.drivers.cia402.bringup import Bringup, BringupConfig, cst_steps
from mrm_hil.drivers.cia406 import DEFAULT_EDS as ENCODER_EDS
from mrm_hil.drivers.canopen_node.device import Outbox

NODE = 6


def _canopen_server(eds=DEFAULT_EDS, node=NODE):
    """python canopen's LocalNode: its SdoServer answers, through an outbox instead of a bus."""
    local = canopen.LocalNode(node, str(eds))
    outbox = Outbox()
    local.associate_network(outbox)

    def answer(can_id, data):
        if can_id == 0x600 + node:
            local.sdo.on_request(can_id, data, 0.0)
        return outbox.take()
    return local, answer


def test_sdo_frames_against_canopens_server():
    local, answer = _canopen_server()
    [(can_id, frame)] = answer(0x600 + NODE, sdo.upload_request(0x1000, 0))
    assert can_id == 0x580 + NODE
    response = sdo.parse_response(frame)
    assert (response.kind, response.index, response.sub) == ("upload", 0x1000, 0)
    assert int.from_bytes(response.data, "little") == 0x00020192
    [(_, frame)] = answer(0x600 + NODE, sdo.download_request(0x6060, 0, bytes((10,))))
    assert sdo.parse_response(frame).kind == "download" and local.sdo[0x6060].raw == 10
    [(_, frame)] = answer(0x600 + NODE, sdo.upload_request(0x2345, 0))
    assert (sdo.parse_response(frame).kind, sdo.parse_response(frame).code) == ("abort", 0x06020000)
    [(_, frame)] = answer(0x600 + NODE, sdo.download_request(0x6041, 0, bytes(2)))
    assert sdo.parse_response(frame).code == 0x06010002  # read only
    assert "object does not exist" in sdo.abort_text(0x06020000)


def _run(bringup, answer, rounds=200):
    for _ in range(rounds):
        if bringup.done or bringup.failure:
            return
        for can_id, data in bringup.frames():
            for reply_id, reply in answer(can_id, data):
                bringup.absorb(reply_id, reply)
    raise AssertionError(f"bring-up did not end: at {bringup.step}")


def test_the_bringup_completes_against_canopens_server_and_leaves_what_it_wrote():
    local, answer = _canopen_server()
    bringup = Bringup(NODE, cst_steps(NODE, BringupConfig(status_every_syncs=10, heartbeat_ms=50)))
    _run(bringup, answer)
    assert bringup.done and bringup.values == {"rated_torque_mnm": 1000}
    assert local.sdo[0x6060].raw == 10 and local.sdo[0x1017].raw == 50
    assert local.sdo[0x1016][1].raw == 0x7F << 16 | 300 and local.sdo[0x1006].raw == 1000
    assert [local.sdo[0x1A01][i].raw for i in range(4)] == [3, 0x60410010, 0x60770010, 0x606C0020]
    assert local.sdo[0x1801][2].raw == 10 and local.sdo[0x1801][1].raw == 0x280 + NODE
    assert local.sdo[0x1400][2].raw == 1  # the RPDO acts at the next SYNC


def test_the_bringup_brings_the_emulated_drive_to_operational_with_its_pdos():
    drive = EmulatedDrive(NODE)
    drive.power_on(0)
    bringup = Bringup(NODE, cst_steps(NODE, BringupConfig(status_every_syncs=2)))
    _run(bringup, lambda can_id, data: drive.handle(can_id, data, 0))
    assert bringup.done and drive.nmt_state == 0x05 and drive.value(0x6060) == 10
    drive.set_measurements(1000, -2000, 30, 40)
    first = drive.handle(0x80, b"", 0)
    assert [can_id for can_id, _ in first] == [0x180 + NODE]  # TPDO2 every 2nd SYNC
    assert first[0][1] == (1000).to_bytes(4, "little", signed=True) + (-2000).to_bytes(4, "little", signed=True)
    assert [can_id for can_id, _ in drive.handle(0x80, b"", 0)] == [0x180 + NODE, 0x280 + NODE]


def test_a_node_that_is_no_cia402_drive_is_refused_naming_its_device_type():
    _, answer = _canopen_server(ENCODER_EDS)
    bringup = Bringup(NODE, cst_steps(NODE))
    _run(bringup, answer)
    assert bringup.failure == ("node 6: device type (0x1000:00): device type 0x00010196 is not a CiA 402 drive "
                               "(profile 0x0192)")


def test_an_sdo_abort_ends_the_bringup_naming_the_object(tmp_path):
    # a drive without cyclic synchronous modes: its dictionary has no 0x6060
    text = DEFAULT_EDS.read_text()
    start = text.index("[6060]")
    eds = tmp_path / "no-6060.eds"
    eds.write_text(text[:start] + text[text.index("[6061]"):])
    _, answer = _canopen_server(eds)
    bringup = Bringup(NODE, cst_steps(NODE))
    _run(bringup, answer)
    assert bringup.failure == ("node 6: mode of operation: cyclic synchronous torque (0x6060:00): SDO abort "
                               "0x06020000 (object does not exist in the object dictionary)")


def test_a_silent_node_leaves_the_bringup_waiting_for_its_caller_to_give_up():
    bringup = Bringup(NODE, cst_steps(NODE))
    assert [can_id for can_id, _ in bringup.frames()] == [0x000, 0x600 + NODE]
    assert bringup.frames() == [] and bringup.waiting and not bringup.done and bringup.failure is None
    bringup.absorb(0x580 + NODE + 1, bytes(8))  # another node's answer changes nothing
    assert bringup.waiting and bringup.position == 1


def test_an_sdo_request_whose_answer_is_lost_is_sent_again():
    from mrm_hil.drivers.canopen_node.bringup import RESEND_AFTER_CALLS

    bringup = Bringup(2, cst_steps(2, BringupConfig()))
    first = bringup.frames()  # NMT pre-operational, then the device type's upload
    request = first[-1]
    assert request[0] == 0x602
    later = [bringup.frames() for _ in range(RESEND_AFTER_CALLS)]
    assert later[:-1] == [[]] * (RESEND_AFTER_CALLS - 1) and later[-1] == [request] and bringup.resent == 1
