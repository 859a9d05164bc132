"""Log durability and the module side: SIGKILL of a running session, and a host that vanishes."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mrm_hil.drivers.mrmcan import codec
from mrm_hil.emulator.arm import EmulatedArm
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.metrics import inspect_log


@pytest.mark.slow
def test_sigkill_of_a_running_session_loses_at_most_a_quarter_second(tmp_path, mrm2):
    log = tmp_path / "killed.mcap"
    # real time on a shared VM: loss limits sized to its stalls (TARGETS.md), not hardware-grade
    relaxed = mrm2.with_overrides(
        safety={"feedback_loss_limit": 500, "overrun_limit": 5000},
        joints=[{**j.model_dump(mode="json"), "command_timeout_s": 1.0} for j in mrm2.joints],
    )
    profile = tmp_path / "relaxed.json"
    profile.write_text(relaxed.model_dump_json())
    cmd = [sys.executable, "-m", "mrm_hil.cli", "run", str(profile), "--controller", "pd", "--duration", "20", "--log", str(log)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path)
    # wait until the session is running (the log grows), then give it a second more
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 200_000):
        time.sleep(0.05)
    time.sleep(1.0)
    kill_wall_ns = time.time_ns()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    time.sleep(1.0)  # the writer process notices and finishes what it has
    report = inspect_log(log)
    assert report["cycles"] > 500
    assert report["final_state"].startswith("unknown")
    lf = open_log(log)
    clock_event = next(e for e in lf.messages(topics.TOPIC_EVENTS) if e["kind"] == "clock")
    start_wall_ns = int(clock_event["message"].split("wall time ")[1].split()[0])
    last_t_ns = int(np.asarray(lf.columns(topics.TOPIC_CYCLE)["t_ns"])[-1])
    lost_s = (kill_wall_ns - start_wall_ns - last_t_ns) * 1e-9
    assert lost_s <= 0.25, f"lost {lost_s:.3f} s of cycles"
    # the CLI reads it too, without a traceback
    done = subprocess.run([sys.executable, "-m", "mrm_hil.cli", "inspect", str(log), "--json"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["cycles"] == report["cycles"]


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
        samples.append((t - t_stop, [m.applied_torque(thd[i], t) for i, m in enumerate(arm.modules)], list(arm.plant.brake_engaged),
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
    m = arm.modules[1]
    assert m.applied_torque(50.0, t + period) == pytest.approx(0.2)  # within the silence window
    damping = profile.joints[1].silence_damping_nm_s_per_rad / profile.joints[1].gear_ratio ** 2
    late = t + int(profile.joints[1].silence_damping_after_s * 1e9) + period
    assert m.applied_torque(50.0, late) == pytest.approx(0.2 - damping * 50.0)
    timeout_ns = int(profile.joints[1].command_timeout_s * 1e9)
    arm.advance_to(t + timeout_ns + 50 * period)  # one call across the whole silence
    assert all(mod.state is codec.ModuleState.FAULT and mod.command_timeout for mod in arm.modules)
    # the elbow was driven for the timeout only (20 ms), then braked: it never got fast
    assert abs(arm.plant.qd_rad_s[1]) < 0.2
