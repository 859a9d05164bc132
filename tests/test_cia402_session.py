"""mrm2 behind emulated CiA 402 drives (profiles/mrm2-cia402.toml, drivers/cia402): a lock-step session
through every phase with nothing but CANopen on the bus, the host measuring the arm through the
TPDOs, the handshake as mrmcan's for the same seed, and faults ending as the fault table says."""

from __future__ import annotations

import re

import numpy as np
import pytest
from canopen.sdo import SdoAbortedError
from _session_logs import assert_measured_as_the_truth, run_logged

from mrm_hil.config import load_profile
from mrm_hil.fault_specs import parse_fault
from mrm_hil.host.session import Session, SessionOptions
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.tools.metrics import inspect_log


def _session(channel, tmp_path, name="mrm2-cia402", controller="pd", duration_s=1.5, faults=(), seed=3):
    profile = load_profile(name).with_overrides(bus={"channel": channel})
    return run_logged(profile, tmp_path / f"{name}-{controller}.mcap", controller=controller, duration_s=duration_s,
                      seed=seed, faults=tuple(parse_fault(f) for f in faults))


def test_a_lockstep_session_of_mrm2_runs_through_cia402_drives(channel, tmp_path):
    session, result, log = _session(channel, tmp_path)
    assert (result.exit_code, result.state.value) == (0, "stopped"), result.reason
    states = [e["state"] for e in log.messages("/events") if e["kind"] == "state"]
    assert states == ["discovering", "homing", "enabling", "running", "stopping", "stopped"]
    nodes = [j.node_id for j in session.profile.joints]
    canopen_ids = ({0x000, 0x080, 0x700 + 0x7F, 0x180 + 0x20}
                   | {base + n for n in nodes for base in (0x180, 0x280, 0x200, 0x580, 0x600, 0x700, 0x080)})
    frames = list(log.messages("/can"))
    assert {m["arbitration_id"] for m in frames} <= canopen_ids
    assert all(m["dlc"] == 0 for m in frames if m["arbitration_id"] == 0x080)  # SYNC, not mrmcan's TORQUE_CMD
    assert {0x600 + nodes[0], 0x580 + nodes[0], 0x180 + nodes[1], 0x280 + nodes[1], 0x200 + nodes[0]} <= {
        m["arbitration_id"] for m in frames}
    # the host measures the emulated arm through the TPDOs
    assert_measured_as_the_truth(session, log)


@pytest.mark.slow
def test_the_handshake_through_cia402_is_mrmcans_for_the_same_seed(tmp_path):
    figures = {}
    for name in ("mrm2", "mrm2-cia402"):
        _, result, _ = _session(f"test-cia402-handshake-{name}", tmp_path, name, "proposed", 10.0, seed=1)
        assert result.exit_code == 0, result.reason
        figures[name] = inspect_log(tmp_path / f"{name}-proposed.mcap")["metrics"]
    for key in ("force_rms_n", "force_peak_n"):
        assert figures["mrm2-cia402"][key] == pytest.approx(figures["mrm2"][key], rel=0.10), key


@pytest.mark.parametrize("fault,reason", [
    ("module-fault:at=0.8,joint=1,code=4", r"joint 1 \(shoulder, node 1\): module reports fault 4 \(OVER_CURRENT\)"),
    ("drop-feedback:at=0.8,joint=2,count=50", r"joint 2 \(elbow, node 2\): no feedback for 4 cycles"),
    ("stuck-encoder:at=1.0,joint=1", r"joint 1 \(shoulder, node 1\): encoders disagree with the motor torque"),
])
def test_faults_through_cia402_end_as_they_do_through_mrmcan(tmp_path, fault, reason):
    # the fault table's rows that apply to a CANopen drive: the same stop, exit code and reason
    ends = {}
    for name in ("mrm2", "mrm2-cia402"):
        _, result, log = _session(f"test-cia402-fault-{name}-{fault[:12]}", tmp_path, name, duration_s=2.0,
                                  faults=(fault,), seed=0)
        assert any(e["kind"] == "fault" for e in log.messages("/events"))
        ends[name] = (result.exit_code, result.state.value, re.sub(r"[-+]?\d+\.\d+", "#", result.reason))
    assert ends["mrm2-cia402"][:2] == (4, "faulted") and re.search(reason, ends["mrm2-cia402"][2])
    assert ends["mrm2-cia402"] == ends["mrm2"]


def test_a_drive_that_leaves_nmt_operational_mid_run_stops_the_session_braked(channel, tmp_path):
    # its own error behaviour (0x1029) takes the elbow's drive to NMT stopped: no PDO any more, so
    # the host loses its feedback (the loss limit, 3, as any silent module) and its heartbeat then
    # says stopped; the module, without commands, brakes itself after its command timeout
    profile = load_profile("mrm2-cia402").with_overrides(bus={"channel": channel})
    k_fault = 800
    session = None

    def hook(k, out):
        if k == k_fault:
            drive = session.emulator.node.arm.link.drives[1]
            drive.handle(0x000, bytes((0x02, drive.node_id)), 0)
        return out

    session = Session(profile, SessionOptions(controller="pd", duration_s=1.5, lockstep=True, seed=3,
                                              log_path=tmp_path / "nmt.mcap"), core_hook=hook)
    result = session.run()
    assert (result.exit_code, result.state.value) == (4, "faulted"), result.reason
    assert result.reason.startswith("joint 2 (elbow, node 2): no feedback for 4 cycles"), result.reason
    log = open_log(tmp_path / "nmt.mcap")
    cyc = log.columns(topics.TOPIC_CYCLE)
    k, states = np.asarray(cyc["period_index"]), np.asarray(cyc["state"])
    assert 0 <= k[np.nonzero(states == "stopping")[0][0]] - k_fault <= 4
    truth = log.columns(topics.TOPIC_TRUTH)
    assert np.all(np.asarray(truth["brake_engaged"])[-1]) and np.all(np.asarray(truth["tau_m_nm"])[-1] == 0.0)


class _WrongDeviceType:
    """The elbow's node answers as a CiA 406 encoder would (device type 0x00010196)."""

    def adapt(self, drive):
        drive.node.set_data(0x1000, 0, (0x00010196).to_bytes(4, "little"))

    reason = r"device type \(0x1000:00\): device type 0x00010196 is not a CiA 402 drive"


class _NoTorqueMode:
    """The elbow's drive refuses cyclic synchronous torque (an SDO abort: value range exceeded)."""

    def adapt(self, drive):
        written = drive._on_write

        def on_write(index, subindex, value):
            if index == 0x6060:
                raise SdoAbortedError(0x06090030)
            written(index, subindex, value)

        drive._on_write = on_write

    reason = r"mode of operation: cyclic synchronous torque \(0x6060:00\).*0x06090030"


class _OtherEncoder:
    """The elbow's drive counts 65536 increments a motor revolution, the profile 16384."""

    def adapt(self, drive):
        set_data = drive.node.set_data

        def resolution_of_its_own(index, sub, data, *args, **kwargs):  # whatever the emulator configures
            set_data(index, sub, (65536).to_bytes(4, "little") if (index, sub) == (0x608F, 1) else data, *args, **kwargs)

        drive.node.set_data = resolution_of_its_own

    reason = (r"position encoder resolution: motor revolutions \(0x608F:02\): position encoder resolution 0x608F is "
              r"65536 increments per 1 motor revolution\(s\); the profile's motor_encoder_counts_per_rev is 16384")


@pytest.mark.parametrize("node", [_WrongDeviceType(), _NoTorqueMode(), _OtherEncoder()],
                         ids=["wrong-device-type", "sdo-abort", "encoder-resolution"])
def test_a_drive_that_fails_its_bringup_refuses_the_session_before_it_enables(channel, tmp_path, monkeypatch, node):
    # the bring-up stops at the step, the session never enables, exit 3 (as a module missing)
    from mrm_hil.drivers.cia402 import module

    class Adapted(module.EmulatedDrive):
        def __init__(self, node_id, *args, **kwargs):
            super().__init__(node_id, *args, **kwargs)
            if node_id == 2:
                node.adapt(self)

    monkeypatch.setattr(module, "EmulatedDrive", Adapted)
    _, result, log = _session(channel, tmp_path)
    assert result.exit_code == 3, result.reason
    assert re.search(r"cia402 bring-up of joint 2 \(elbow, node 2\): node 2: " + node.reason, result.reason), result.reason
    assert "running" not in {c["state"] for c in log.messages("/cycle")}
    assert [e["state"] for e in log.messages("/events") if e["kind"] == "state"][-1] == "faulted"


def test_a_node_id_in_use_twice_stops_the_session_as_a_second_sender(channel, tmp_path, monkeypatch):
    # a second device answers as the elbow's drive from the running phase on (its TPDO1 beside the
    # drive's, with another position): a stop as a second sender on the bus, exit 4, braked
    from mrm_hil.drivers.cia402 import module

    answered = module.Cia402ModuleLink.feedback_rows
    k_second = 700

    def with_a_second_device(self, rows, count, counter):
        out = answered(self, rows, count, counter)
        self.syncs_answered = getattr(self, "syncs_answered", 0) + 1
        if self.syncs_answered >= k_second:
            out.append((0x180 + 2, (12345).to_bytes(4, "little") + (777).to_bytes(4, "little")))
        return out

    monkeypatch.setattr(module.Cia402ModuleLink, "feedback_rows", with_a_second_device)
    _, result, log = _session(channel, tmp_path)
    assert (result.exit_code, result.state.value) == (4, "faulted"), result.reason
    assert "two devices answer as joint 2 (elbow, node 2) (a node id in use twice)" in result.reason, result.reason
    truth = log.columns(topics.TOPIC_TRUTH)
    assert np.all(np.asarray(truth["brake_engaged"])[-1]) and np.all(np.asarray(truth["tau_m_nm"])[-1] == 0.0)


def test_a_drive_that_falls_to_switch_on_disabled_mid_run_stops_the_session_braked(channel, tmp_path, monkeypatch):
    # the elbow's drive leaves operation enabled by itself at a SYNC (its safe torque off input, a
    # quick stop of its own): the module is disabled there (brake, torque off), the host reads the
    # statusword and stops for a module that left its state, exit 4, braked
    from mrm_hil.drivers.cia402 import module
    from mrm_hil.drivers.cia402 import statemachine as sm

    class DropsOut(module.EmulatedDrive):
        drop_at_sync: int | None = None

        def apply_sync(self):
            super().apply_sync()
            self.syncs = getattr(self, "syncs", 0) + 1
            if self.node_id == 2 and self.syncs == self.drop_at_sync:
                self.state = sm.S.SWITCH_ON_DISABLED

    monkeypatch.setattr(module, "EmulatedDrive", DropsOut)
    DropsOut.drop_at_sync = 900
    _, result, log = _session(channel, tmp_path)
    assert (result.exit_code, result.state.value) == (4, "faulted"), result.reason
    assert re.match(r"joint 2 \(elbow, node 2\): module status .*enabled clear.* while running", result.reason), result.reason
    cyc = log.columns(topics.TOPIC_CYCLE)
    k, states = np.asarray(cyc["period_index"]), np.asarray(cyc["state"])
    # the SYNC of cycle 899 (the first goes out in cycle 0) is the 900th: read in the next cycle
    assert 0 < k[np.nonzero(states == "stopping")[0][0]] - 899 <= 2
    truth = log.columns(topics.TOPIC_TRUTH)
    assert np.all(np.asarray(truth["brake_engaged"])[-1]) and np.all(np.asarray(truth["tau_m_nm"])[-1] == 0.0)
