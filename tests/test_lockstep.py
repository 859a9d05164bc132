"""Lock-step runs are reproducible bit for bit across fresh processes; --seed moves the human only."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from mrm_hil.log import topics
from mrm_hil.log.reader import open_log

WALL_CLOCK_FIELDS = {"wake_lateness_ns", "compute_ns"}
EXACT_TOPICS = (topics.TOPIC_CAN, topics.TOPIC_TRUTH, topics.TOPIC_EVENTS)


def _run(tmp_path, name, seed):
    log = tmp_path / f"{name}.mcap"
    cmd = [sys.executable, "-m", "mrm_hil.cli", "run", "mrm2", "--lockstep", "--duration", "1", "--controller", "pd",
           "--seed", str(seed), "--log", str(log), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return open_log(log)


def _records(log, topic, drop=()):
    # repr: exact for floats (shortest round trip) and NaN compares equal to NaN
    return [repr({k: v for k, v in m.items() if k not in drop}) for m in log.messages(topic)]


@pytest.mark.slow
def test_two_fresh_processes_give_identical_logs_and_seed_moves_only_the_human(tmp_path):
    a, b, c = _run(tmp_path, "a", 3), _run(tmp_path, "b", 3), _run(tmp_path, "c", 4)
    for topic in EXACT_TOPICS:
        ra, rb = _records(a, topic), _records(b, topic)
        assert len(ra) > 0 and ra == rb, topic
    ca, cb = _records(a, topics.TOPIC_CYCLE, WALL_CLOCK_FIELDS), _records(b, topics.TOPIC_CYCLE, WALL_CLOCK_FIELDS)
    assert len(ca) > 1000 and ca == cb
    # the wall clock appears nowhere else: timestamps are the session clock
    assert all(m["timestamp_ns"] == m["log_time_ns"] for m in list(a.messages(topics.TOPIC_CAN))[:50])
    # another seed: another human (intention), the same drive
    za = np.asarray(a.columns(topics.TOPIC_TRUTH)["z_hd_m"])
    zc = np.asarray(c.columns(topics.TOPIC_TRUTH)["z_hd_m"])
    n = min(len(za), len(zc))  # the stop may take longer with another human
    assert np.max(np.abs(za[:n] - zc[:n])) > 1e-3
    assert a.metadata["mrm_hil"]["emulator_true_drives"] == c.metadata["mrm_hil"]["emulator_true_drives"]
    drives = json.loads(a.metadata["mrm_hil"]["emulator_true_drives"])
    assert drives[0]["k_f0_nm_per_rad"] != 1.9e4


def test_two_lockstep_runs_in_one_process_give_identical_logs(mrm2, tmp_path, channel):
    """The same in one process, short (the fast loop's check): two lock-step sessions with one seed
    log the same frames, truth, events and cycles (wall-clock fields aside), record for record."""
    from mrm_hil.host.session import Session, SessionOptions

    logs = []
    for name in ("a", "b"):
        profile = mrm2.with_overrides(bus={"channel": channel})  # one after the other: the channel is logged
        path = tmp_path / f"{name}.mcap"
        result = Session(profile, SessionOptions(controller="pd", duration_s=0.3, lockstep=True, seed=3,
                                                 log_path=path)).run()
        assert result.exit_code == 0, result.reason
        logs.append(open_log(path))
    a, b = logs
    for topic in EXACT_TOPICS:
        ra, rb = _records(a, topic), _records(b, topic)
        assert len(ra) > 0 and ra == rb, topic
    ca, cb = _records(a, topics.TOPIC_CYCLE, WALL_CLOCK_FIELDS), _records(b, topics.TOPIC_CYCLE, WALL_CLOCK_FIELDS)
    assert len(ca) == a.topic_counts[topics.TOPIC_CYCLE] > 300 and ca == cb
