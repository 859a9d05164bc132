"""Where a lock-step cycle's time goes (mrm_hil/tools/cycle_profile.py, `mrm-hil bench --lockstep`):
a sample belongs to the innermost frame of a known part, the parts of a real run add up to the
loop's time per cycle, and the controller's part is there."""

from __future__ import annotations

import pytest

from mrm_hil.tools.cycle_profile import OTHER, part_of, profile_lockstep, render_profile


def test_a_sample_belongs_to_the_innermost_frame_of_a_known_part():
    # numpy inside the controller is the controller's; the session loop around it does not count
    stack = ["/usr/lib/numpy/linalg.py", "/x/mrm_hil/control/controllers.py", "/x/mrm_hil/host/session.py"]
    assert part_of(stack) == "estimator + controller"
    assert part_of(["/x/mrm_hil/log/writer.py", "/x/mrm_hil/host/session.py"]) == "log serialization and hand-over"
    assert part_of(["/x/drivers/cia402/host.py", "/x/mrm_hil/host/session.py"]) == "protocol drivers (codecs, links)"
    assert part_of(["/x/mrm_hil/emulator/plant.py", "/x/mrm_hil/emulator/arm.py"]) == "emulator plant"
    assert part_of(["/x/mrm_hil/host/session.py"]) == "session: phases, supervision, scheduling"
    assert part_of(["/usr/lib/python3.11/threading.py"]) == OTHER


@pytest.mark.slow
def test_a_sampled_lockstep_run_accounts_for_its_loop_time():
    report = profile_lockstep("mrm2", "pd", duration_s=0.6, interval_s=0.001)
    assert report["cycles"] >= 600 and report["samples"] > 20
    assert sum(p["share"] for p in report["parts"]) == pytest.approx(1.0)
    assert sum(p["us_per_cycle"] for p in report["parts"]) == pytest.approx(report["loop_us_per_cycle"])
    parts = {p["part"] for p in report["parts"]}
    assert {"estimator + controller", "emulator plant"} <= parts
    assert report["writer_process_cpu_us_per_cycle"] > 0  # the log is on: its process did work
    text = render_profile(report)
    assert "part of the cycle" in text and "pure-Python reference workload" in text
