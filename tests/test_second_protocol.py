"""A protocol defined in tests/ (tests/_toy_protocol.py: one float32 command frame per joint, no
checksum, 8-bit counters, 24-bit encoder fields) runs mrm2 through every phase in lock-step, the
host's and the emulator's sides both, with nothing outside tests/ edited for it: the protocol
interface (mrm_hil/protocol/) is the whole seam."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import _toy_protocol as toy
from _session_logs import assert_measured_as_the_truth, run_logged
from mrm_hil.config import load_profile
from mrm_hil.fault_specs import parse_fault
from mrm_hil.log import open_log

TESTS = Path(__file__).resolve().parent
TOY = "_toy_protocol:PROTOCOL"
TOY_BASES = {toy.COMMAND, toy.REQUEST, toy.SAMPLE, toy.ANSWER, toy.STATUS, toy.FORCE, toy.BEAT}


def _toy_profile(channel: str):
    return load_profile("mrm2").with_overrides(bus={"protocol": TOY, "channel": channel})


def _toy_session(channel: str, tmp_path: Path, faults=(), duration_s: float = 1.5):
    return run_logged(_toy_profile(channel), tmp_path / "toy.mcap", duration_s=duration_s, seed=3, faults=tuple(faults))


def test_a_lockstep_session_of_mrm2_runs_through_the_toy_protocol(channel, tmp_path):
    session, result, log = _toy_session(channel, tmp_path)
    assert (result.exit_code, result.state.value) == (0, "stopped"), result.reason
    states = [e["state"] for e in log.messages("/events") if e["kind"] == "state"]
    assert states == ["discovering", "homing", "enabling", "running", "stopping", "stopped"]
    # every frame on the bus is the toy protocol's, none is mrmcan's
    ids = {m["arbitration_id"] for m in log.messages("/can")}
    assert ids and {i & 0x700 for i in ids} <= TOY_BASES, sorted(hex(i) for i in ids)
    assert {toy.COMMAND + 1, toy.SAMPLE + 2, toy.FORCE} <= ids
    # the host measures the emulated arm through the toy frames (the torsion homed through the
    # toy's request and answer)
    assert_measured_as_the_truth(session, log)
    assert result.stats["max_estimated_force_n"] > 1.0  # the human shook the hand: the estimate saw it
    assert all(lost == 0 for lost in result.stats["feedback_lost"])


def test_lost_answers_through_the_toy_protocol_take_the_fault_layer_and_the_hosts_python_path(channel, tmp_path):
    # an injected fault drops the toy's answers in the emulator's fault layer, and a cycle without
    # an answer goes through the host's Python path: both speak the toy protocol
    _, result, _ = _toy_session(channel, tmp_path, [parse_fault("drop-feedback:joint=1,at=1.0,count=2")])
    assert (result.exit_code, result.state.value) == (0, "stopped"), result.reason
    assert result.stats["feedback_lost"] == [2, 0]


def test_a_profile_naming_the_toy_protocol_runs_from_the_cli(tmp_path):
    profile = tmp_path / "toy.toml"
    profile.write_text(f'name = "mrm2-toy"\nextends = "mrm2"\n\n[bus]\nprotocol = "{TOY}"\n')
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "mrm_hil.cli", *map(str, args)], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=600)

    done = cli("busload", profile)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "command_1" in done.stdout and f"protocol {TOY}" in done.stdout
    log = tmp_path / "toy.mcap"
    done = cli("run", profile, "--lockstep", "--duration", "0.5", "--log", log, "--json")
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1])["state"] == "stopped"
    assert json.loads(open_log(log).session["profile"])["bus"]["protocol"] == TOY
    done = cli("inspect", log, "--json")
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["cycles"] > 500


def test_a_protocol_path_that_does_not_load_is_the_profiles_error(tmp_path):
    from mrm_hil.errors import ConfigError

    with pytest.raises(ConfigError, match=r"bus.protocol.*_toy_protocol:NOSUCH.*failed to load"):
        load_profile("mrm2").with_overrides(bus={"protocol": "_toy_protocol:NOSUCH"})


def test_a_joints_limits_are_its_protocols_a_40_nm_drive_at_node_100_is_a_valid_profile():
    from mrm_hil.errors import ConfigError

    base = load_profile("mrm2")
    strong = [dict(j.model_dump(mode="json"), torque_limit_nm=40.0) for j in base.joints]
    far = [dict(joint, node_id=100 + i) for i, joint in enumerate(strong)]
    profile = base.with_overrides(bus={"protocol": TOY}, joints=far)  # float32 torques, 8-bit node ids
    assert [(j.node_id, j.torque_limit_nm) for j in profile.joints] == [(100, 40.0), (101, 40.0)]
    # mrmcan's command carries 12 bits of 0.0005 N·m: the same drives are refused, naming the field
    with pytest.raises(ConfigError, match=r"joints\[0\]\.torque_limit_nm = 40 N·m \(shoulder\): protocol mrmcan "
                                          r"carries motor torques up to 1\.0235 N·m"):
        base.with_overrides(joints=strong)
