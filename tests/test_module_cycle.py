"""An idle fault layer (emulator/faults.py) changes nothing the emulated modules do.

Two arms from one profile and seed: one without faults, one with a fault that never becomes
active (the fault layer consulted on every frame, every report and every physics step). Fed the
same frames, advanced the same way, they must answer with the same bytes, keep the same module
state (every field of emulator/modules.py) and the same physics, through host heartbeats,
commands that are exact duplicates, lost, over the torque limit or without their enable bit, a
silence long enough for the damping, a command timeout, and a second sender's command.
tests/test_module_safety.py runs its rules both ways as well. (Until issue 16's step 7 the fault
path was a Python twin of emulator/cycle.py; this test compared the two.)
"""

from __future__ import annotations

import random

from mrm_hil.drivers.mrmcan import codec
from mrm_hil.emulator.arm import EmulatedArm
from mrm_hil.fault_specs import parse_fault
from mrm_hil.emulator.modules import FLOAT_FIELDS, INT_FIELDS

MS = 1_000_000
FIELDS = tuple(f for f in INT_FIELDS | FLOAT_FIELDS if not f.startswith("status_key_")) + ("last_status_key",)


def _module_states(arm):
    return [tuple(getattr(m, f) for f in FIELDS) for m in arm.modules]


def _control(arm_pair, node, command, argument, counter, t_ns):
    frame = codec.encode_control(node, command, argument, counter)
    return [arm.handle(frame.arbitration_id, frame.data, t_ns) for arm in arm_pair]


def test_an_idle_fault_layer_changes_no_answer_state_or_physics(mrm2):
    fast = EmulatedArm(mrm2, 3)
    slow = EmulatedArm(mrm2, 3, faults=(parse_fault("corrupt:at=1000,joint=1"),))
    pair = (fast, slow)
    nodes = [j.node_id for j in mrm2.joints]
    rng = random.Random(7)
    t = 0
    counter = 0
    sent = 0
    heartbeat = codec.encode_host_heartbeat(1, 0)
    for arm in pair:
        assert arm.handle(heartbeat.arbitration_id, heartbeat.data, t) == []
    for node in nodes:  # home, enable, release the brakes (control frames: Python on both)
        for k, (cmd, arg) in enumerate(((codec.ControlCommand.SET_HOME, 123456), (codec.ControlCommand.ENABLE, 0),
                                        (codec.ControlCommand.BRAKE_RELEASE, 0))):
            a, b = _control(pair, node, cmd, arg, k, t)
            assert a == b and codec.decode(*a[0]).result is codec.ControlResult.OK
    frame = None
    for k in range(400):
        t = k * MS
        frames = ([], [])
        silent = 150 <= k < 160 or k >= 300  # 10 ms of silence (damping), then the timeout
        if k % 100 == 0 and k < 300:  # the host's heartbeat, until it goes
            heartbeat = codec.encode_host_heartbeat(1, k // 100)
            for arm, out in zip(pair, frames):
                out.extend(arm.handle(heartbeat.arbitration_id, heartbeat.data, t))
        if not silent:
            if frame is not None and rng.random() < 0.1:
                pass  # the last frame again, bit for bit (a CAN retransmission): rejected, counted
            else:
                # gaps (lost frames) are no error; a silence (a host's skip) does not advance it
                counter = (counter + rng.choice((1, 1, 1, 2, 5))) % 16
                torques = [rng.uniform(-1.2, 1.2) if rng.random() < 0.2 else rng.uniform(-0.05, 0.05) for _ in nodes]
                enables = [rng.random() > 0.05 for _ in nodes]
                frame, _ = codec.encode_torque_command(torques, enables, counter, 0)
            for arm, out in zip(pair, frames):
                out.extend(arm.handle(frame.arbitration_id, frame.data, t))
            sent += 1
        for arm, out in zip(pair, frames):
            out.extend(arm.periodic(t))
            arm.advance_to(t + MS)
        assert frames[0] == frames[1], k
        assert _module_states(fast) == _module_states(slow), k
        assert repr(fast.truth()) == repr(slow.truth()), k
        if k == 299:  # the duplicates and the silence left them enabled, for the timeout to come
            assert all(m.state is codec.ModuleState.ENABLED for m in fast.modules)
    assert sent > 250
    # the run went through what it was meant to: rejections, the limit, a timeout
    assert all(m.rejected_commands > 0 for m in fast.modules)
    assert all(m.state is codec.ModuleState.FAULT and m.command_timeout for m in fast.modules)
    # a command with a bad CRC is refused and counted the same way
    frame, _ = codec.encode_torque_command([0.0] * len(nodes), [True] * len(nodes), counter + 1, 0)
    bad = frame.data[:7] + bytes([frame.data[7] ^ 0xFF])
    assert fast.handle(frame.arbitration_id, bad, t) == slow.handle(frame.arbitration_id, bad, t) == []
    assert _module_states(fast) == _module_states(slow)
    # reset, enable again, then a second sender: the host's counter with other data
    t += MS
    heartbeat = codec.encode_host_heartbeat(1, 3)
    assert fast.handle(heartbeat.arbitration_id, heartbeat.data, t) == slow.handle(heartbeat.arbitration_id, heartbeat.data, t)
    for node in nodes:
        for k, cmd in enumerate((codec.ControlCommand.FAULT_RESET, codec.ControlCommand.ENABLE)):
            a, b = _control(pair, node, cmd, 0, 10 + k, t)
            assert a == b and codec.decode(*a[0]).result is codec.ControlResult.OK
    for k in range(20):  # the first command comes after a long silence: taken whatever its counter
        foreign = k == 19
        counter = (counter + (0 if foreign else 1)) % 16
        torques = [0.3, -0.3] if foreign else [0.01, -0.01]
        frame, _ = codec.encode_torque_command(torques, [True] * len(nodes), counter, 0)
        assert fast.handle(frame.arbitration_id, frame.data, t) == slow.handle(frame.arbitration_id, frame.data, t)
        assert fast.periodic(t) == slow.periodic(t)
        t += MS
        for arm in pair:
            arm.advance_to(t)
        assert _module_states(fast) == _module_states(slow), k
        assert repr(fast.truth()) == repr(slow.truth()), k
    assert all(m.state is codec.ModuleState.FAULT and m.fault_code == codec.FaultCode.FOREIGN_COMMAND
               for m in fast.modules)
