"""Log durability and the module side: SIGKILL of a running session, and a host that vanishes."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from _waits import EVENT_TIMEOUT_S, observed_cli, read_progress, wait_running, wait_until

from mrm_hil.drivers.mrmcan import codec
from mrm_hil.emulator.arm import EmulatedArm
from mrm_hil.errors import LogError
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.tools.metrics import inspect_log


@pytest.mark.slow
def test_sigkill_of_a_running_session_loses_at_most_a_quarter_second(tmp_path, mrm2):
    """`mrm-hil run` killed while it runs: the log holds every cycle the session had produced but
    for at most a quarter second of them (a batch is 10 ms of log time). Counted in cycles the
    session published (tests/_waits.py observed_cli), not against the wall clock: a loaded
    machine may stall the process just before the kill, and a stalled loop produces nothing."""
    log = tmp_path / "killed.mcap"
    progress = tmp_path / "progress"
    # real time on a shared VM: loss limits sized to its stalls (README, mrm2-vm), not hardware-grade
    relaxed = mrm2.with_overrides(
        safety={"feedback_loss_limit": 500, "overrun_limit": 5000},
        joints=[{**j.model_dump(mode="json"), "command_timeout_s": 1.0} for j in mrm2.joints],
    )
    profile = tmp_path / "relaxed.json"
    profile.write_text(relaxed.model_dump_json())
    cmd = observed_cli(progress, "run", str(profile), "--controller", "pd", "--duration", "600", "--log", str(log))
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        wait_running(progress, proc, 1000)  # a second of running cycles
    except AssertionError as e:
        proc.kill()
        raise AssertionError(f"{e}\n{proc.communicate()[1]}") from None
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(EVENT_TIMEOUT_S)
    produced, state = read_progress(progress)
    assert state == "running"
    # the writer process notices and finishes what it has
    lf = wait_until(lambda: _finished(log), "the orphaned writer finishing the log")
    assert lf.producer_lost
    report = inspect_log(log)
    assert report["final_state"].startswith("unknown")
    cyc = lf.columns(topics.TOPIC_CYCLE)
    k = np.asarray(cyc["period_index"])
    assert report["cycles"] == len(k) == lf.topic_counts[topics.TOPIC_CYCLE]
    assert list(cyc["state"])[-1] == "running"
    lost_s = (produced - int(k[-1])) * mrm2.period_ns * 1e-9
    assert 0.0 <= lost_s <= 0.25, f"lost {lost_s:.3f} s of cycles (produced up to {produced}, logged up to {k[-1]})"
    # the CLI reads it too, without a traceback
    done = subprocess.run([sys.executable, "-m", "mrm_hil.cli", "inspect", str(log), "--json"], capture_output=True,
                          text=True, timeout=EVENT_TIMEOUT_S)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["cycles"] == report["cycles"]


def _finished(path):
    """The log once its writer has finished it (None while it is still being written)."""
    try:
        f = open_log(path)
    except LogError:
        return None
    return f if f.finished else None


def _frame(f):
    return f.arbitration_id, f.data


def test_modules_brake_and_drop_torque_when_the_host_stops_sending(mrm2):
    """Module-side command timeout, independent of the host: brake, torque off, arm does not fall."""
    arm = EmulatedArm(mrm2.with_overrides(human={"present": False}), seed=1)
    period = mrm2.period_ns
    t = 0
    counter = 0

    def cycle(torques, enables, controls=()):
        nonlocal t, counter
        if t % 100_000_000 == 0:  # the host's heartbeat (a module enables only with a live host)
            arm.handle(*_frame(codec.encode_host_heartbeat(1, t // 100_000_000)), t)
        for c in controls:
            arm.handle(*_frame(c), t)
        frame, _ = codec.encode_torque_command(torques, enables, counter)
        arm.handle(*_frame(frame), t)
        arm.periodic(t)
        counter = (counter + 1) % 16
        t += period
        arm.advance_to(t)

    hold = [th / 100.0 for th in arm.plant.holding_torque_nm]
    home = [codec.encode_control(n, codec.ControlCommand.SET_HOME, 0, 20 + n) for n in (1, 2)]
    cycle([0.0, 0.0], [False, False], home + [codec.encode_control(n, codec.ControlCommand.ENABLE, 0, n) for n in (1, 2)])
    assert all(m.state is codec.ModuleState.ENABLED for m in arm.modules)
    for _ in range(30):
        cycle(hold, [True, True])
    cycle(hold, [True, True], [codec.encode_control(n, codec.ControlCommand.BRAKE_RELEASE, 0, 10 + n) for n in (1, 2)])
    for _ in range(300):  # the motors hold the arm on their own torque
        cycle(hold, [True, True])
    assert not any(arm.plant.brake_engaged)
    q_before = np.array(arm.plant.q_rad)
    t_stop = t
    timeout_ns = int(mrm2.joints[0].command_timeout_s * 1e9)
    engage_ns = int(mrm2.emulator.brake_engage_s * 1e9)
    samples = []
    while t < t_stop + timeout_ns + engage_ns + 200 * period:  # the host is gone: no more frames
        t += period
        arm.advance_to(t)
        thd = arm.plant.theta_m_d_rad_s
        samples.append((t - t_stop, [arm.applied_torque(i, t, thd[i]) for i in range(arm.n)], list(arm.plant.brake_engaged),
                        np.abs(arm.plant.qd_rad_s).max()))
    torque_off_at = next(dt for dt, tau, _, _ in samples if all(v == 0.0 for v in tau))
    braked_at = next(dt for dt, _, brk, _ in samples if all(brk))
    assert torque_off_at <= timeout_ns + 2 * period
    assert braked_at <= timeout_ns + engage_ns + 2 * period
    assert all(m.state is codec.ModuleState.FAULT and m.fault_code == codec.FaultCode.COMMAND_TIMEOUT for m in arm.modules)
    # the arm does not fall: it sags on the brake by the drive's twist, no more
    assert np.max(np.abs(np.array(arm.plant.q_rad) - q_before)) < 0.01
    assert max(s[3] for s in samples) < 0.2
    assert samples[-1][3] < 0.02


def test_a_silent_host_gets_damping_then_the_timeout_even_inside_one_long_advance(mrm2):
    """Module firmware while commands are missing: the last torque plus link-side damping from
    silence_damping_after_s (a torque meant for a moving arm must not keep accelerating it), and
    the command timeout applies within one long advance (the lock-step emulator crossing periods
    the host skipped), not only at its end."""
    profile = mrm2.with_overrides(human={"present": False})
    arm = EmulatedArm(profile, seed=1)
    period = profile.period_ns
    t = 0
    enable = [codec.encode_host_heartbeat(1, 0)] + [codec.encode_control(n, codec.ControlCommand.SET_HOME, 0, 20 + n)
                                                     for n in (1, 2)]
    enable += [codec.encode_control(n, codec.ControlCommand.ENABLE, 0, n) for n in (1, 2)]
    for c in enable:
        arm.handle(*_frame(c), t)
    assert all(mod.state is codec.ModuleState.ENABLED for mod in arm.modules)
    frame, _ = codec.encode_torque_command([0.0, 0.2], [True, True], 1)  # spins the elbow up
    arm.handle(*_frame(frame), t)
    assert arm.applied_torque(1, t + period, 50.0) == pytest.approx(0.2)  # within the silence window
    damping = profile.joints[1].silence_damping_nm_s_per_rad / profile.joints[1].gear_ratio ** 2
    late = t + int(profile.joints[1].silence_damping_after_s * 1e9) + period
    assert arm.applied_torque(1, late, 50.0) == pytest.approx(0.2 - damping * 50.0)
    timeout_ns = int(profile.joints[1].command_timeout_s * 1e9)
    arm.advance_to(t + timeout_ns + 50 * period)  # one call across the whole silence
    assert all(mod.state is codec.ModuleState.FAULT and mod.command_timeout for mod in arm.modules)
    # the elbow was driven for the timeout only (20 ms), then braked: it never got fast
    assert abs(arm.plant.qd_rad_s[1]) < 0.2
