"""mrm2 behind emulated MIT actuators with a CiA 406 link encoder each (profiles/mrm2-mit.toml,
drivers/mit): a lock-step session through every phase with nothing but MIT and CANopen frames on
the bus, the host measuring the arm as finely as the reply's 16-bit position allows, the torque
estimate as noisy as that resolution makes it and no noisier, and an encoder that fails its
bring-up refusing the session."""

from __future__ import annotations

import math
import random
import re

import numpy as np
import pytest
from _session_logs import assert_measured_as_the_truth, run_logged

from mrm_hil.config import load_profile
from mrm_hil.drivers.mit import codec
from mrm_hil.drivers.mit.host import MitHostLink
from mrm_hil.drivers.mit.options import options_of
from mrm_hil.log import topics
from mrm_hil.tools.metrics import inspect_log


def _session(channel, tmp_path, name="mrm2-mit", controller="pd", duration_s=1.5, seed=3):
    profile = load_profile(name).with_overrides(bus={"channel": channel})
    return run_logged(profile, tmp_path / f"{name}-{controller}.mcap", controller=controller, duration_s=duration_s,
                      seed=seed)


def _reply_step_motor_counts(profile, joint) -> float:
    """One step of the reply's output position, in motor encoder counts."""
    step_rad = options_of(profile).ranges.step("position")
    return step_rad * joint.gear_ratio * joint.motor_encoder_counts_per_rev / (2 * math.pi)


def test_a_lockstep_session_of_mrm2_runs_through_mit_actuators_and_cia406_encoders(channel, tmp_path):
    session, result, log = _session(channel, tmp_path)
    assert (result.exit_code, result.state.value) == (0, "stopped"), result.reason
    states = [e["state"] for e in log.messages("/events") if e["kind"] == "state"]
    assert states == ["discovering", "homing", "enabling", "running", "stopping", "stopped"]
    profile = session.profile
    actuators, encoders = [j.node_id for j in profile.joints], profile.bus.options["encoder_node_ids"]
    ids = ({0x000, 0x080, 0x700 + 0x7F, 0x180 + 0x20, profile.bus.options["reply_id"], *actuators}
           | {base + e for e in encoders for base in (0x180, 0x580, 0x600, 0x700)})
    frames = list(log.messages("/can"))
    assert {m["arbitration_id"] for m in frames} <= ids
    special = {bytes(m["data"]) for m in frames if m["arbitration_id"] in actuators}
    assert {codec.ENTER_MOTOR_MODE, codec.EXIT_MOTOR_MODE, codec.SET_ZERO} <= special
    assert {0x600 + encoders[0], 0x580 + encoders[1], 0x180 + encoders[1]} <= {m["arbitration_id"] for m in frames}
    # requests' replies are answers, not rejected frames; no answer was lost
    assert result.stats["frames_rejected"] == [0, 0] and result.stats["feedback_lost"] == [0, 0]
    # the link angle from the encoders exactly; the torsion as finely as the reply's position says
    assert_measured_as_the_truth(session, log, torsion_counts=max(_reply_step_motor_counts(profile, j)
                                                                  for j in profile.joints) / 2 + 1)
    # the end: out of motor mode (the brake with it), torque off
    truth = log.columns(topics.TOPIC_TRUTH)
    assert np.all(np.asarray(truth["brake_engaged"])[-1]) and np.all(np.asarray(truth["tau_m_nm"])[-1] == 0.0)


def test_the_host_encodes_its_commands_as_the_codec_does():
    # the host packs a torque-mode command on its own (the cycle's hot path); the codec is the one
    # tested against cantools and the DBC
    host = MitHostLink(load_profile("mrm2-mit"))
    rng = random.Random(7)
    top = host.ranges.torque_max_nm
    values = [0.0, top, -top, 2 * top, -2 * top, host.ranges.step("torque") / 2] + [rng.uniform(-1.2, 1.2) * top for _ in range(500)]
    for output_nm in values:
        frame = host.command_frames([output_nm / 100.0, 0.0], [True, False])[0]
        assert frame == codec.encode_command(1, host.ranges, output_nm)[:2], output_nm


@pytest.mark.slow
def test_the_torque_estimate_behind_mit_is_as_fine_as_the_replys_position_and_no_finer(tmp_path):
    # mrm2's drives are stiff (1.9e4 N·m/rad): one step of the reply's position is 7.2 N·m of
    # torsion torque, whose rounding error is uniform: RMS step / sqrt(12). The estimate's error
    # is that (the measurement adds nothing), where mrmcan's motor counts give 0.1-0.25 N·m; the
    # handshake still completes (exit 0), its force above mrmcan's (README, docs/TARGETS.md).
    _, result, _ = _session("test-mit-handshake", tmp_path, "mrm2-mit", "proposed", 6.0, seed=1)
    assert result.exit_code == 0, result.reason
    metrics = inspect_log(tmp_path / "mrm2-mit-proposed.mcap")["metrics"]
    profile = load_profile("mrm2-mit")
    for i, joint in enumerate(profile.joints):
        # the torsion's stiffness, link side: the flexspline's in series with the wave generator's
        d = joint.drive
        stiffness = 1.0 / (1.0 / d.k_f0_nm_per_rad + 1.0 / (d.k_w0_nm_per_rad * joint.gear_ratio ** 2))
        step_nm = _reply_step_motor_counts(profile, joint) * 2 * math.pi / (
            joint.motor_encoder_counts_per_rev * joint.gear_ratio) * stiffness
        rounding_rms_nm = step_nm / math.sqrt(12)
        assert 0.7 * rounding_rms_nm <= metrics["torque_est_rms_nm"][i] <= 1.3 * rounding_rms_nm, (
            metrics["torque_est_rms_nm"], rounding_rms_nm)


class _WrongDeviceType:
    """The elbow's encoder answers as a CiA 402 drive would (device type 0x00020192)."""

    def adapt(self, encoder):
        encoder.node.set_data(0x1000, 0, (0x00020192).to_bytes(4, "little"))

    reason = r"device type \(0x1000:00\): device type 0x00020192 is not a CiA 406 encoder"


class _OtherRange:
    """The elbow's encoder is a 17-bit one; the profile says 19 bits."""

    def adapt(self, encoder):
        set_data = encoder.node.set_data

        def range_of_its_own(index, sub, data, *args, **kwargs):  # whatever the emulator configures
            set_data(index, sub, (1 << 17).to_bytes(4, "little") if index == 0x6002 else data, *args, **kwargs)

        encoder.node.set_data = range_of_its_own

    reason = r"total measuring range \(0x6002:00\): total measuring range 0x6002 is 131072 counts; .* make it 524288"


@pytest.mark.parametrize("node", [_WrongDeviceType(), _OtherRange()], ids=["wrong-device-type", "measuring-range"])
def test_an_encoder_that_fails_its_bringup_refuses_the_session_before_it_enables(channel, tmp_path, monkeypatch, node):
    from mrm_hil.drivers.mit import module

    class Adapted(module.EmulatedEncoder):
        def __init__(self, node_id, *args, **kwargs):
            super().__init__(node_id, *args, **kwargs)
            if node_id == 0x12:
                node.adapt(self)

    monkeypatch.setattr(module, "EmulatedEncoder", Adapted)
    _, result, log = _session(channel, tmp_path)
    assert result.exit_code == 3, result.reason
    assert re.search(r"mit bring-up of joint 2 \(elbow, actuator 2, encoder node 18\)'s link encoder: node 18: "
                     + node.reason, result.reason), result.reason
    assert "running" not in {c["state"] for c in log.messages("/cycle")}


@pytest.mark.parametrize("name", ["mrm2-cia402", "mrm2-mit"])
def test_the_host_starts_the_canopen_force_sensor_node_before_it_answers(channel, tmp_path, name):
    # a CANopen node sends no PDO before NMT start: the host starts the sensor with its first
    # bring-up, and no TPDO of the sensor comes before that (the emulated one keeps to it too)
    _, result, log = _session(channel, tmp_path, name, duration_s=0.5)
    assert result.exit_code == 0, result.reason
    node = load_profile(name).force_sensor.node_id
    frames = list(log.messages("/can"))
    start = [k for k, m in enumerate(frames) if m["arbitration_id"] == 0x000 and bytes(m["data"]) == bytes((0x01, node))]
    tpdos = [k for k, m in enumerate(frames) if m["arbitration_id"] == 0x180 + node]
    assert start and tpdos and start[0] < tpdos[0]


def test_a_request_frame_whose_reply_is_lost_is_sent_again():
    # exit motor mode (PING's) goes first in its cycle; no reply for 25 cycles: the same frame again
    from mrm_hil.drivers.mit.host import RESEND_AFTER_CYCLES
    from mrm_hil.protocol.types import Request

    host = MitHostLink(load_profile("mrm2-mit"))
    host.request(0, Request.ENABLE)
    sent = [host.command_frames([0.0, 0.0], [False, False]) for _ in range(2 * RESEND_AFTER_CYCLES + 1)]
    enter = [k for k, frames in enumerate(sent) if (1, codec.ENTER_MOTOR_MODE) in frames]
    assert enter == [0, RESEND_AFTER_CYCLES, 2 * RESEND_AFTER_CYCLES]


def test_a_late_reply_from_before_set_zero_does_not_answer_it():
    # an emulator (or a bus) behind: the reply to the last command, from before the zero, comes
    # after the host sent set zero; the zero's own reply says 0, and only it answers
    from mrm_hil.io.transport import RawFrame
    from mrm_hil.protocol.host import Answered, ModuleStatus
    from mrm_hil.protocol.types import Request

    host = MitHostLink(load_profile("mrm2-mit"))
    host.request(0, Request.SET_HOME, 123_456)
    frames = host.command_frames([0.0, 0.0], [False, False])
    assert frames[0] == (1, codec.SET_ZERO)

    def reply(position_rad, t_ns):
        data, _ = codec.encode_reply(1, host.ranges, position_rad, 0.0, 0.0)
        return RawFrame(t_ns, 0x7F0, data, True, False, False, None)

    events = host.absorb([reply(12.5, 10)], 5)  # the old one (clamped at the range's end)
    assert not any(isinstance(e, (Answered, ModuleStatus)) for e in events)
    events = host.absorb([reply(0.0, 20)], 15)
    answered = [e for e in events if isinstance(e, Answered)]
    assert len(answered) == 1 and answered[0].value == 123_456
    assert not any(isinstance(e, ModuleStatus) for e in events)
