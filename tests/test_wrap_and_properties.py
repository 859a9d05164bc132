"""Encoder wrap in a running session, and the supervisor's property under arbitrary frame faults."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st

from mrm_hil.control import JointPdController
from mrm_hil.emulator.faults import FaultKind, FaultSpec
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.metrics import sample_times_ns
from mrm_hil.runtime import Session, SessionOptions

LINK_COUNT = 2 * math.pi / 2**19


def test_session_crossing_both_encoder_boundaries_in_both_directions_has_no_glitch(mrm2, tmp_path, channel):
    # Joint 1 swings through q = -0.02 rad, where its absolute link encoder wraps (zero count
    # chosen so), and through theta_m = 0 (q + torsion = 0 after homing), where the 32-bit motor
    # counter wraps: both boundaries, both directions, several times.
    q_wrap = -0.02
    zero = (-math.floor(q_wrap * 2**19 / (2 * math.pi))) % 2**19
    joints = [j.model_dump(mode="json") for j in mrm2.joints]
    joints[0].update(link_encoder_zero_count=zero, position_min_rad=-0.6, position_max_rad=0.6)
    profile = mrm2.with_overrides(bus={"channel": channel}, joints=joints, human={"present": False},
                                  arm={"start_pose_rad": [-0.02, 1.5707963]})
    q0 = tuple(profile.arm.start_pose_rad)

    def swing(t):
        w = 2 * math.pi * 0.8
        return (q0[0] + 0.06 * math.sin(w * t), q0[1]), (0.06 * w * math.cos(w * t), 0.0)

    result = Session(profile, SessionOptions(duration_s=2.5, lockstep=True, log_path=tmp_path / "w.mcap", seed=1),
                     controller=JointPdController(profile, 400.0, 10.0, trajectory=swing)).run()
    assert result.exit_code == 0, result.reason
    log = open_log(tmp_path / "w.mcap")
    cyc, truth = log.columns(topics.TOPIC_CYCLE), log.columns(topics.TOPIC_TRUTH)
    running = np.asarray(cyc["state"]) == "running"
    q_host = np.asarray(cyc["q_rad"])[running, 0]
    theta_host = np.asarray(cyc["theta_m_rad"])[running, 0]
    t_run = sample_times_ns(cyc)[running]
    j = np.searchsorted(np.asarray(truth["t_ns"]), t_run)
    q_true = np.asarray(truth["q_rad"])[j, 0]
    theta_true = np.asarray(truth["theta_m_rad"])[j, 0]
    # the swing really crosses both boundaries, both ways
    assert (q_true < q_wrap).any() and (q_true > q_wrap).any()
    assert (theta_true < 0).any() and (theta_true > 0).any()
    assert np.sum(np.diff(np.sign(theta_true)) != 0) >= 4
    # no glitch: the host's angles follow the truth within quantization everywhere
    assert np.max(np.abs(q_host - q_true)) <= 1.0 * LINK_COUNT
    assert np.max(np.abs(theta_host / 100.0 - theta_true / 100.0)) <= 5 * LINK_COUNT
    assert np.max(np.abs(np.diff(q_host))) < 0.01


FRAME_FAULTS = [FaultKind.drop_feedback, FaultKind.duplicate, FaultKind.corrupt, FaultKind.reorder, FaultKind.delay]


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(FRAME_FAULTS), st.floats(0.2, 0.5), st.integers(1, 2), st.integers(1, 12)),
                min_size=1, max_size=4))
def test_after_a_fault_the_supervisor_never_enables_torque_again(mrm2, tmp_path, faults):
    """Arbitrary lost/duplicated/corrupted/reordered/delayed frames: once a fault is declared the
    commands are the hold law's until the brakes hold, then zero and disabled, never enabled again."""
    specs = tuple(FaultSpec(kind=k, at_s=at, joint=joint, count=count) for k, at, joint, count in faults)
    channel = f"prop-{abs(hash(tuple(faults))) % 10**9}"
    profile = mrm2.with_overrides(bus={"channel": channel})
    result = Session(profile, SessionOptions(controller="pd", duration_s=0.5, lockstep=True,
                                             log_path=tmp_path / f"{channel}.mcap", seed=3, faults=specs)).run()
    assert result.exit_code in (0, 4), result.reason
    log = open_log(tmp_path / f"{channel}.mcap")
    tx = [m for m in log.messages(topics.TOPIC_CAN) if m["direction"] == "tx" and m["arbitration_id"] == 0x080]
    from mrm_hil.drivers.mrmcan import codec

    commands = [codec.decode(m["arbitration_id"], m["data"]) for m in tx]
    cyc = log.columns(topics.TOPIC_CYCLE)
    states = list(cyc["state"])
    if result.exit_code == 4:
        first_stop = states.index("stopping")
        after = commands[first_stop + 1:]
        # once the torque has been turned off (enables cleared), it never comes back
        off = next(i for i, c in enumerate(after) if not any(c.enables))
        assert all(not any(c.enables) and not any(c.torques_nm) for c in after[off:])
        hold_limit = max(j.torque_limit_nm for j in profile.joints)
        assert all(abs(t) <= hold_limit for c in after for t in c.torques_nm)
    assert np.all(np.asarray(cyc["tau_cmd_nm"])[-1] == 0.0)
