"""The emulated modules' compiled fault-free cycle (emulator/cycle.py) against the Python path.

Two arms from one profile and seed: one without faults (compiled path), one with a fault that
never becomes active (every frame through the Python path of emulator/arm.py). Fed the same
frames, advanced the same way, they must answer with the same bytes, keep the same module state
and the same physics, through commands that are stale, duplicated, over the torque limit or
without their enable bit, a silence long enough for the damping, and a command timeout.
"""

from __future__ import annotations

import random

from mrm_hil.drivers.mrmcan import codec
from mrm_hil.emulator.arm import EmulatedArm
from mrm_hil.emulator.faults import parse_fault

MS = 1_000_000
FIELDS = ("state", "fault_code", "torque_nm", "enable_bit", "torque_limited", "last_cmd_ns", "last_cmd_counter",
          "homed", "command_timeout", "rejected_commands", "status_counter", "next_status_ns", "last_status_key",
          "brake_engaged_cmd", "counter_offset")


def _module_states(arm):
    return [tuple(getattr(m, f) for f in FIELDS) for m in arm.modules]


def _control(arm_pair, node, command, argument, counter, t_ns):
    frame = codec.encode_control(node, command, argument, counter)
    return [arm.handle(frame.arbitration_id, frame.data, t_ns) for arm in arm_pair]


def test_compiled_cycle_answers_and_moves_as_the_python_path(mrm2):
    fast = EmulatedArm(mrm2, 3)
    slow = EmulatedArm(mrm2, 3, faults=(parse_fault("corrupt:at=1000,joint=1"),))
    pair = (fast, slow)
    nodes = [j.node_id for j in mrm2.joints]
    rng = random.Random(7)
    t = 0
    counter = 0
    sent = 0
    for node in nodes:  # home, enable, release the brakes (control frames: Python on both)
        for k, (cmd, arg) in enumerate(((codec.ControlCommand.SET_HOME, 123456), (codec.ControlCommand.ENABLE, 0),
                                        (codec.ControlCommand.BRAKE_RELEASE, 0))):
            a, b = _control(pair, node, cmd, arg, k, t)
            assert a == b
    for k in range(400):
        t = k * MS
        frames = ([], [])
        silent = 150 <= k < 160 or k >= 300  # 10 ms of silence (damping), then the timeout
        if not silent:
            kind = rng.random()
            if kind < 0.1:
                c = counter  # a duplicate: rejected
            elif kind < 0.15:
                c = (counter - 3) % 16  # stale: rejected
            else:
                counter = (counter + rng.choice((1, 1, 1, 2, 5))) % 16
                c = counter
            torques = [rng.uniform(-1.2, 1.2) if rng.random() < 0.2 else rng.uniform(-0.05, 0.05) for _ in nodes]
            enables = [rng.random() > 0.05 for _ in nodes]
            frame, _ = codec.encode_torque_command(torques, enables, c, 0)
            for arm, out in zip(pair, frames):
                out.extend(arm.handle(frame.arbitration_id, frame.data, t))
            sent += 1
        for arm, out in zip(pair, frames):
            out.extend(arm.periodic(t))
            arm.advance_to(t + MS)
        assert frames[0] == frames[1], k
        assert _module_states(fast) == _module_states(slow), k
        assert repr(fast.truth()) == repr(slow.truth()), k
    assert sent > 250
    # the run went through what it was meant to: rejections, the limit, a timeout
    assert all(m.rejected_commands > 0 for m in fast.modules)
    assert all(m.state is codec.ModuleState.FAULT and m.command_timeout for m in fast.modules)
    # a command with a bad CRC is refused and counted the same way
    frame, _ = codec.encode_torque_command([0.0] * len(nodes), [True] * len(nodes), counter + 1, 0)
    bad = frame.data[:7] + bytes([frame.data[7] ^ 0xFF])
    assert fast.handle(frame.arbitration_id, bad, t) == slow.handle(frame.arbitration_id, bad, t) == []
    assert _module_states(fast) == _module_states(slow)
