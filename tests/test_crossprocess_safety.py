"""The safety cases across processes, over udp_multicast on loopback: `mrm-hil emulate` in its
own process, host sessions in theirs, and the test itself on the bus as a watcher (and, once, as a
second sender). Waits are for frames on the bus and for processes to end, never for a time.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from _waits import EVENT_TIMEOUT_S

from mrm_hil.drivers.mrmcan import codec
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.io.transport import Transport


GROUP = "239.74.163.45"  # and a free port per test (the udp_port fixture)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mrm_hil.cli", *args]


def _wait_ready(proc: subprocess.Popen) -> None:
    lines = []
    end = time.monotonic() + EVENT_TIMEOUT_S
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if "ready:" in line:
            return
    proc.kill()
    raise AssertionError("the emulator did not get ready:\n" + "".join(lines))


def _wait_for_frame(bus: Transport, what: str, predicate) -> None:
    end = time.monotonic() + EVENT_TIMEOUT_S
    while time.monotonic() < end:
        frame = bus.receive(0.5)
        if frame is None or frame.is_error_frame:
            continue
        try:
            msg = codec.decode(frame.arbitration_id, frame.data)
        except Exception:  # noqa: BLE001 - not a frame of ours
            continue
        if predicate(msg):
            return
    raise AssertionError(f"no {what} on the bus within {EVENT_TIMEOUT_S} s")


def _brakes_released(msg) -> bool:
    """A module acknowledged BRAKE_RELEASE: the host is entering its running phase."""
    return isinstance(msg, codec.ControlAck) and msg.command == codec.ControlCommand.BRAKE_RELEASE \
        and msg.result == codec.ControlResult.OK


def _fault_status(*codes):
    return lambda msg: isinstance(msg, codec.Status) and msg.state == codec.ModuleState.FAULT and msg.fault_code in codes


@pytest.mark.slow
def test_over_udp_a_session_after_a_killed_one_runs_and_a_second_sender_is_stopped(tmp_path, udp_port):
    bus = f"udp_multicast:{GROUP}:{udp_port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    emu = subprocess.Popen(_cli("emulate", "mrm2-vm", "--bus", bus, "--duration", "600", "--json"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    watcher = None
    hosts = []
    try:
        _wait_ready(emu)
        watcher = Transport("udp_multicast", f"{GROUP}:{udp_port}", 1_000_000, time.monotonic_ns)

        # 1. A host killed while it runs: the modules fault on their own, on whichever of their
        # timeouts expires first (mrm2-vm: commands and heartbeats both 1.0 s; the last heartbeat
        # is up to 100 ms older than the last command, so it is mostly HOST_LOST).
        killed = subprocess.Popen(_cli("run", "mrm2-vm", "--bus", bus, "--controller", "pd", "--duration", "60",
                                       "--no-live", "--log", str(tmp_path / "killed.mcap")),
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        hosts.append(killed)
        _wait_for_frame(watcher, "BRAKE_RELEASE answer", _brakes_released)
        killed.send_signal(signal.SIGKILL)
        killed.wait(EVENT_TIMEOUT_S)
        _wait_for_frame(watcher, "module in FAULT (COMMAND_TIMEOUT or HOST_LOST)",
                        _fault_status(codec.FaultCode.COMMAND_TIMEOUT, codec.FaultCode.HOST_LOST))

        # 2. The next host resets them and runs to its end.
        log = tmp_path / "after.mcap"
        run = subprocess.run(_cli("run", "mrm2-vm", "--bus", bus, "--controller", "pd", "--duration", "1.5",
                                  "--no-live", "--json", "--log", str(log)),
                             capture_output=True, text=True, timeout=EVENT_TIMEOUT_S, env=env)
        summary = json.loads(run.stdout.strip().splitlines()[-1])
        assert summary["exit_code"] == 0 and summary["state"] == "stopped", f"{summary['reason']}\n{run.stderr}"
        sent = [m for m in open_log(log).messages(topics.TOPIC_CAN) if m["direction"] == "tx"]
        assert any(0x200 < m["arbitration_id"] < 0x280 and m["data"][0] == codec.ControlCommand.FAULT_RESET for m in sent)

        # 3. A second sender of TORQUE_CMD while a host runs: the host stops (exit 4) and the
        # modules fault on it (FOREIGN_COMMAND), whichever sees it first. What the watcher heard of
        # host 2 goes first: its BRAKE_RELEASE answer, still queued, is not the new host's.
        watcher.drain()
        attacked = subprocess.Popen(_cli("run", "mrm2-vm", "--bus", bus, "--controller", "pd", "--duration", "60",
                                         "--no-live", "--json", "--log", str(tmp_path / "attacked.mcap")),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        hosts.append(attacked)
        _wait_for_frame(watcher, "BRAKE_RELEASE answer", _brakes_released)
        frame, _ = codec.encode_torque_command([0.4, 0.4], [True, True], 3, 0)
        watcher.send(frame.arbitration_id, frame.data)
        out, err = attacked.communicate(timeout=EVENT_TIMEOUT_S)
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["exit_code"] == 4, f"{summary['reason']}\n{err}"
        assert "another sender on the bus" in summary["reason"] or "FOREIGN_COMMAND" in summary["reason"], summary["reason"]
        _wait_for_frame(watcher, "module in FAULT (FOREIGN_COMMAND)", _fault_status(codec.FaultCode.FOREIGN_COMMAND))
    finally:
        for proc in hosts:
            if proc.poll() is None:
                proc.kill()
                proc.wait(30)
        if watcher is not None:
            watcher.close()
        emu.send_signal(signal.SIGTERM)
        emu_out, emu_err = emu.communicate(timeout=EVENT_TIMEOUT_S)
    assert emu.returncode == 0, emu_err
    assert json.loads(emu_out.strip().splitlines()[-1])["host_sessions"] == 3


@pytest.mark.parametrize("name", ["mrm2", "mrm3"])
def test_a_host_listens_for_the_frames_only_a_host_sends(name):
    """What makes a second sender visible across processes (no bus process: the fast loop's check):
    a host's receive filter holds its modules' answers and every id the modules listen to
    (TORQUE_CMD, CONTROL, HOST_HEARTBEAT), so a second host's frame reaches it; the modules do
    not listen to one another's answers."""
    from mrm_hil.config import load_profile
    from mrm_hil.drivers.mrmcan.host import host_receive_ids, module_receive_ids

    profile = load_profile(name)
    host, modules = host_receive_ids(profile), module_receive_ids(profile)
    nodes = [j.node_id for j in profile.joints]
    answers = {base + n for n in nodes for base in (codec.FEEDBACK_BASE_ID, codec.CONTROL_ACK_BASE_ID, codec.STATUS_BASE_ID)}
    answers.add(codec.FT_FEEDBACK_BASE_ID + profile.force_sensor.node_id)
    only_a_host_sends = {codec.TORQUE_CMD_BASE_ID + (n - 1) // 4 for n in nodes}
    only_a_host_sends |= {codec.CONTROL_BASE_ID + n for n in nodes} | {codec.HOST_HEARTBEAT_ID}
    assert set(modules) == only_a_host_sends
    assert set(host) == answers | only_a_host_sends and len(host) == len(set(host))
