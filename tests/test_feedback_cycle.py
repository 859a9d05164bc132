"""The host's compiled steady-state measurement step (host/feedback_cycle.py) against the Python
path: the same session, once with the compiled step and once with every cycle on the Python
path, must log the same bytes, the same estimates and the same decisions, also through the
faults that make the compiled step hand cycles back (stale, duplicated, corrupted and lost
frames, encoder faults, a module fault)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from mrm_hil.config import load_profile
from mrm_hil.host import feedback_cycle
from mrm_hil.host.joint_state import FLOAT_ROW
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.fault_specs import parse_fault
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.host.session import Session, SessionOptions
from mrm_hil.io.transport import RawFrame

WALL_CLOCK_FIELDS = {"wake_lateness_ns", "compute_ns"}
AT_S = 0.45
FAULTS = [
    (),
    (f"delay:at={AT_S},joint=1,count=3",),
    (f"duplicate:at={AT_S},joint=2,count=5",),
    (f"corrupt:at={AT_S},joint=1,count=2",),
    (f"drop-feedback:at={AT_S},joint=2,count=2",),
    (f"encoder-jump:at={AT_S},joint=2",),
    (f"stuck-encoder:at={AT_S},joint=1",),
    (f"module-fault:at={AT_S},joint=1,code=4",),
]
# a stuck encoder is normally caught by the torque-consistency check; without it, by the torsion bound
NO_MISMATCH_CHECK = {"safety": {"torque_mismatch_limit_nm": 1e9}}
CASES = [(f, {}) for f in FAULTS] + [((f"stuck-encoder:at={AT_S},joint=2",), NO_MISMATCH_CHECK)]
FAST = {(), (f"drop-feedback:at={AT_S},joint=2,count=2",)}  # the fast loop's share (-m "not slow"); the rest are slow


def _session(profile, tmp_path, name, faults, compiled, controller="proposed"):
    path = tmp_path / f"{name}.mcap"
    session = Session(profile, SessionOptions(controller=controller, duration_s=0.9, lockstep=True, log_path=path, seed=4,
                                              faults=tuple(parse_fault(f) for f in faults)))
    m = session.measurement
    m.compiled_feedback = compiled
    steady = [0]
    step, process = m.steady_step, m.process
    states = []

    def counted(frames):
        done = step(frames)
        steady[0] += done
        return done

    def process_and_keep_state(frames):
        # everything the step writes, every cycle (the log shows only some of it: the supervisor's
        # counters and filtered mismatch, the force sensor's value, the filters' inner state)
        decision = process(frames)
        js = m.joint_state
        states.append((decision, m.q, m.theta_m, m.qd, m.md, m.feedback_ok, m.f_sensor, m.f_sensor_fresh, m.blackout_ns,
                       js.ints.tolist(), repr(js.floats.tolist())))
        return decision

    m.steady_step, m.process = counted, process_and_keep_state
    result = session.run()
    return result, open_log(path), steady[0], states


def _records(log, topic):
    return [repr({k: v for k, v in m.items() if k not in WALL_CLOCK_FIELDS}) for m in log.messages(topic)]


# the same over each protocol's drives (the mrm2 arm behind them; CANopen and MIT have no corrupt
# frame of their own: drivers/cia402/PROTOCOL.md)
PROFILES = {"mrmcan": "mrm2", "cia402": "mrm2-cia402", "mit": "mrm2-mit"}


@pytest.mark.parametrize("faults,overrides,protocol", [
    pytest.param(f, o, protocol, id=("+".join(f) + ("-torsion-bound" if o else "") or "no-fault") + f"-{protocol}",
                 marks=() if f in FAST and not o else pytest.mark.slow)
    for protocol in PROFILES for f, o in CASES if not (protocol != "mrmcan" and any(x.startswith("corrupt") for x in f))
    # (an MIT actuator cannot report its fault: it goes quiet, and the session ends before most of
    # its cycles could have been steady ones; the fault table has the row)
    and not (protocol == "mit" and any(x.startswith("module-fault") for x in f))
    # (the encoder rows judge the measurement, the same whatever carries the samples: mrmcan's
    # and CiA 402's runs have them; MIT's the rows of its own frames)
    and not (protocol == "mit" and any(x.startswith(("stuck-encoder", "encoder-jump")) for x in f))])
def test_compiled_step_logs_what_the_python_path_logs(tmp_path, channel, faults, overrides, protocol):
    profile = load_profile(PROFILES[protocol]).with_overrides(bus={"channel": channel}, **overrides)
    controller = "pd" if overrides else "proposed"  # the proposed one would stop first at its force limit
    r_py, log_py, steady_py, states_py = _session(profile, tmp_path, "python", faults, False, controller)
    r_c, log_c, steady_c, states_c = _session(profile, tmp_path, "compiled", faults, True, controller)
    assert steady_py == 0
    assert len(states_py) == len(states_c)
    for k, (a, b) in enumerate(zip(states_py, states_c)):
        assert a == b, f"cycle {k}"
    # the compiled step carried most of the running cycles (else the comparison proves nothing)
    assert steady_c > 0.5 * r_c.cycles, (steady_c, r_c.cycles)
    assert (r_c.exit_code, r_c.reason) == (r_py.exit_code, r_py.reason)
    if overrides:
        assert "more than the drive can twist" in r_c.reason
    assert {k: v for k, v in r_c.stats.items() if k != "loop_wall_s"} == {
        k: v for k, v in r_py.stats.items() if k != "loop_wall_s"
    }
    for topic in (topics.TOPIC_CYCLE, topics.TOPIC_CAN, topics.TOPIC_EVENTS, topics.TOPIC_TRUTH):
        a, b = _records(log_py, topic), _records(log_c, topic)
        assert len(a) > 0 and a == b, topic


def test_compiled_step_on_three_joints_and_the_pd_controller(mrm3, tmp_path, channel):
    profile = mrm3.with_overrides(bus={"channel": channel})
    _, log_py, _, states_py = _session(profile, tmp_path, "python", (), compiled=False, controller="pd")
    r_c, log_c, steady_c, states_c = _session(profile, tmp_path, "compiled", (), compiled=True, controller="pd")
    assert steady_c > 0.5 * r_c.cycles
    assert states_py == states_c
    assert _records(log_py, topics.TOPIC_CYCLE) == _records(log_c, topics.TOPIC_CYCLE)


class _Captured:
    """A running session's cycle as the compiled step saw it: its frames, arguments and the
    JointState before it (taken at cycle 600, then the session goes on)."""

    def __init__(self, profile):
        self.session = session = Session(profile, SessionOptions(controller="pd", duration_s=0.7, lockstep=True, seed=4))
        step = session.measurement.steady_step

        def capture(frames):
            if session.k == 600 and not hasattr(self, "frames"):
                js = session.measurement.joint_state
                self.frames = list(frames)
                self.args = (session.k, session.prev_k, session.period_ns)
                self.command = (session.hardware.link.command_counter, session.hardware.command_ns)
                self.ints, self.floats, self.glob = js.ints.copy(), js.floats.copy(), session.measurement.glob.copy()
            return step(frames)

        session.measurement.steady_step = capture
        assert session.run().exit_code == 0
        assert session.state.value == "stopped" and self.frames

    def run(self, frames, constants=None):
        """The compiled steps (the protocol's decoder, then the host's measurement) on copies of
        the captured state: (result, ints, floats)."""
        c = constants or self.session.measurement.feedback_constants
        link = self.session.hardware.link
        counter_now, (link.command_counter, t_cmd_ns) = link.command_counter, self.command
        samples, force = np.zeros((len(c.ints[0]), 4), np.int64), np.zeros(2)
        try:
            fresh = link.steady_decode(frames, t_cmd_ns, samples, force)
        finally:
            link.command_counter = counter_now
        ints, floats, glob = self.ints.copy(), self.floats.copy(), self.glob.copy()
        if fresh < 0:
            return feedback_cycle.FALL_BACK, ints, floats
        result = feedback_cycle.steady_measurement(samples, *self.args, ints, floats, glob, c.ints, c.floats, c.scalars)
        if result != feedback_cycle.DONE:
            assert (ints == self.ints).all() and np.array_equal(floats, self.floats, equal_nan=True), "changed on fall-back"
        return result, ints, floats

    def feedback(self, joint: int):
        index = next(r for r, f in enumerate(self.frames) if f.arbitration_id == codec.FEEDBACK_BASE_ID + joint + 1)
        return index, codec.decode(self.frames[index].arbitration_id, self.frames[index].data)

    def replaced(self, index: int, frame):
        raw = self.frames[index]
        return self.frames[:index] + [raw._replace(data=bytes(frame.data))] + self.frames[index + 1:]


@pytest.fixture(scope="module")
def captured():
    from mrm_hil.config import load_profile

    return _Captured(load_profile("mrm2").with_overrides(bus={"channel": "feedback-cycle-capture"}))


def test_the_captured_cycle_is_an_ordinary_one(captured):
    assert captured.run(captured.frames)[0] == feedback_cycle.DONE


def test_each_rule_hands_the_cycle_back_unchanged(captured):
    index, fb = captured.feedback(1)
    node, counter, flags = fb.node, fb.counter, int(fb.status_flags)
    fault = codec.encode_feedback(node, fb.motor_count24, fb.link_count, counter, flags | codec.StatusFlag.FAULT)
    stale = codec.encode_feedback(node, fb.motor_count24, fb.link_count, (counter + 1) % 16, flags)
    bad_crc = captured.frames[index]._replace(data=captured.frames[index].data[:7] + bytes([captured.frames[index].data[7] ^ 1]))
    reserved = bytearray(captured.frames[index].data)
    reserved[6] |= 0x80
    reserved[7] = codec.frame_crc(captured.frames[index].arbitration_id, bytes(reserved[:7]))
    cases = {
        "fault flag": captured.replaced(index, fault),
        "stale counter": captured.replaced(index, stale),
        "bad CRC": captured.frames[:index] + [bad_crc] + captured.frames[index + 1:],
        "reserved status bit": captured.frames[:index] + [bad_crc._replace(data=bytes(reserved))] + captured.frames[index + 1:],
        "joint missing": captured.frames[:index] + captured.frames[index + 1:],
        "duplicated": captured.frames + [captured.frames[index]],
        "status frame": captured.frames + [RawFrame(captured.frames[0].timestamp_ns, codec.STATUS_BASE_ID + 1, bytes(8), True)],
    }
    for name, frames in cases.items():
        assert captured.run(frames)[0] == feedback_cycle.FALL_BACK, name


def test_encoder_step_bound_is_the_supervisors(captured):
    # both encoders step by about the same link angle: just inside the bound is accepted, either
    # just outside it is not (4x the speed limit over the time since the last sample, plus two
    # counts); the speed limit is lifted so that only the step bound decides
    index, fb = captured.feedback(0)
    j = captured.session.profile.joints[0]
    link_per_rad = (1 << j.link_encoder_bits) / (2 * math.pi)
    motor_per_rad = j.gear_ratio * j.motor_encoder_counts_per_rev / (2 * math.pi)
    allowed = 4 * j.speed_limit_rad_s * captured.session.dt_s + 2 / link_per_rad
    c = copy.deepcopy(captured.session.measurement.feedback_constants)
    c.floats[feedback_cycle.C_F_ROWS.index("speed_limit_rad_s"), 0] = 1e9
    results = {}
    for link_factor, motor_factor in ((0.9, 0.9), (1.1, 0.9), (0.9, 1.1)):
        link = (fb.link_count + round(link_factor * allowed * link_per_rad)) % (1 << j.link_encoder_bits)
        motor = fb.motor_count24 + round(motor_factor * allowed * motor_per_rad)
        frame = codec.encode_feedback(fb.node, motor, link, fb.counter, int(fb.status_flags))
        results[link_factor, motor_factor] = captured.run(captured.replaced(index, frame), c)[0]
    assert results == {(0.9, 0.9): feedback_cycle.DONE, (1.1, 0.9): feedback_cycle.FALL_BACK,
                       (0.9, 1.1): feedback_cycle.FALL_BACK}


def test_position_and_speed_limits_hand_the_cycle_back(captured):
    done, _, floats = captured.run(captured.frames)
    q = floats[FLOAT_ROW["q_rad"], 0]
    v = floats[FLOAT_ROW["q_vel_v"], 0]
    for row, value in (("position_max_rad", q - 1e-6), ("position_min_rad", q + 1e-6), ("speed_limit_rad_s", abs(v) * 0.99)):
        c = copy.deepcopy(captured.session.measurement.feedback_constants)
        c.floats[feedback_cycle.C_F_ROWS.index(row), 0] = value
        assert captured.run(captured.frames, c)[0] == feedback_cycle.FALL_BACK, row
