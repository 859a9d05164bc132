"""The logs of 18 fixed lock-step scenarios are what tests/data/log_digests.json says they are:
a refactoring that changes no behaviour changes no digest (exit code, reason, stats, and per
topic the record count and a hash of the records; tests/log_digests.py). The file is refreshed
only on purpose: `python tests/log_digests.py --refresh`, the change explained in the commit.

The proposed controller's tables are calibrated by the code under test, once per test process, in
a folder of the test's own (the first proposed session of each profile does it, as in --refresh);
the tests run on the worker of the other calibrating tests (xdist_group "calibration")."""

from __future__ import annotations

import json

import pytest

import log_digests

STORED = json.loads(log_digests.STORED.read_text()) if log_digests.STORED.is_file() else {}


@pytest.fixture(scope="module")
def calibration_dir(tmp_path_factory):
    with log_digests.fresh_calibration(tmp_path_factory.mktemp("log-digests-calibration")) as folder:
        yield folder


def test_stored_digests_name_the_scenarios():
    missing = [k for k in log_digests.SCENARIOS if k not in STORED]
    extra = [k for k in STORED if k not in log_digests.SCENARIOS]
    assert not missing and not extra, (
        f"{log_digests.STORED.name} does not name the scenarios of tests/log_digests.py SCENARIOS: "
        f"missing {missing}, not scenarios {extra}; {log_digests.REFRESH_HINT}"
    )


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
@pytest.mark.parametrize("key", list(STORED), ids=list(STORED))
def test_log_digest(key, calibration_dir):
    if key not in log_digests.SCENARIOS:
        pytest.fail(f"{key}: stored in {log_digests.STORED.name} but not a scenario of SCENARIOS; {log_digests.REFRESH_HINT}")
    diffs = log_digests.differences(STORED[key], log_digests.digest(key))
    assert not diffs, f"scenario {key}: the log differs from {log_digests.STORED.name}:\n  " + "\n  ".join(diffs) + (
        f"\n{log_digests.REFRESH_HINT}")
