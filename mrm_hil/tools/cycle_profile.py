"""Where a lock-step cycle's time goes: a sampling profile of one session, each sample put in the part
of the cycle it was taken in.

A thread wakes every `interval_s` and reads the main thread's stack (sys._current_frames: no
tracing, so the session runs at its own speed but for the sampling thread's share of the GIL,
measured and reported as the run's speed with the sampler on). A sample belongs to the innermost
frame of the stack that is in one of PARTS' files (numpy or numba called from the controller is
the controller's); a stack with none is "other". The writer process's CPU time (the log's encoding
and compression happen there) is counted apart, from the children's resource usage across the run:
with the log on, lock-step waits for the writer only when its channel is full, so that figure is
the writer's cost, not the cycle's.
"""

from __future__ import annotations

import os
import resource
import statistics
import sys
import threading
import time
from collections import Counter

#: (part, path fragments of its files), the first that matches a frame's file names the part
PARTS = (
    ("log serialization and hand-over", ("/mrm_hil/log/",)),
    ("host measurement", ("/mrm_hil/host/measur", "/mrm_hil/host/joint_state", "/mrm_hil/host/feedback")),
    ("estimator + controller", ("/mrm_hil/control/", "/mrm_hil/host/commanding", "/mrm_hil/model/")),
    ("protocol drivers (codecs, links)", ("/drivers/", "/mrm_hil/protocol/")),
    ("bus (python-can, transport)", ("/mrm_hil/io/", "/can/")),
    ("emulator plant", ("/mrm_hil/emulator/plant",)),
    ("emulator modules, human, sensor", ("/mrm_hil/emulator/",)),
    ("session: phases, supervision, scheduling", ("/mrm_hil/host/",)),
)
OTHER = "other"


def part_of(stack_files: list[str]) -> str:
    """The part of a stack (its frames' file names, innermost first)."""
    for name in stack_files:
        path = name.replace(os.sep, "/")
        for part, fragments in PARTS:
            if any(fragment in path for fragment in fragments):
                return part
    return OTHER


class StackSampler:
    """Samples one thread's stack every interval_s on a thread of its own, until stopped."""

    def __init__(self, thread_id: int, interval_s: float = 0.0005):
        self.thread_id = thread_id
        self.interval_s = interval_s
        self.counts: Counter = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cycle-profile", daemon=True)

    def _run(self) -> None:
        frames = sys._current_frames
        while not self._stop.wait(self.interval_s):
            frame = frames().get(self.thread_id)
            files = []
            while frame is not None:
                files.append(frame.f_code.co_filename)
                frame = frame.f_back
            if files:
                self.counts[part_of(files)] += 1

    def __enter__(self) -> "StackSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def profile_lockstep(profile_name: str, controller: str = "proposed", duration_s: float = 5.0, log: bool = True,
                     interval_s: float = 0.0005) -> dict:
    """One sampled lock-step session (after a warm-up run): each part's share of the samples and its
    time per cycle (share x the loop's wall time per cycle), the writer process's CPU per cycle,
    the run's speed with and without the sampler (one unsampled run beside it), and the pure-Python
    reference figure of the machine."""
    import tempfile
    from pathlib import Path

    from mrm_hil.config import load_profile
    from mrm_hil.host.session import Session, SessionOptions
    from mrm_hil.tools.bench import _needs_table, python_reference_us

    profile = load_profile(profile_name).with_overrides(bus={"channel": f"cycle-profile-{profile_name}"})
    if _needs_table(controller):
        from mrm_hil.calibration import ensure_calibration

        ensure_calibration(profile, emulated=True)
    with tempfile.TemporaryDirectory(prefix="mrm-cycle-profile-") as tmp:
        Session(profile, SessionOptions(controller=controller, duration_s=0.2, lockstep=True, seed=1)).run()

        def run(name: str, sampled: bool):
            session = Session(profile, SessionOptions(controller=controller, duration_s=duration_s, lockstep=True, seed=1,
                                                      log_path=Path(tmp) / f"{name}.mcap" if log else None))
            cpu0 = _children_cpu_s()
            if sampled:
                previous = sys.getswitchinterval()
                sys.setswitchinterval(interval_s / 2)  # so that the sampler gets the GIL when it wakes
                try:
                    with StackSampler(threading.get_ident(), interval_s) as sampler:
                        result = session.run()
                finally:
                    sys.setswitchinterval(previous)
            else:
                sampler, result = None, session.run()
            if result.exit_code != 0:
                raise RuntimeError(f"profiled session failed: {result.reason}")
            return session, result, sampler, _children_cpu_s() - cpu0

        plain, plain_result, _, _ = run("plain", False)
        sampled, result, sampler, writer_cpu_s = run("sampled", True)
    cycles = result.cycles
    per_cycle_us = sampled.loop_wall_s / cycles * 1e6
    total = sum(sampler.counts.values())
    parts = [{"part": part, "share": n / total, "us_per_cycle": n / total * per_cycle_us}
             for part, n in sorted(sampler.counts.items(), key=lambda kv: -kv[1])]
    simulated_s = cycles * profile.period_ns * 1e-9
    return {
        "profile": profile_name, "controller": controller, "log": log, "duration_s": duration_s, "cycles": cycles,
        "samples": total, "interval_s": interval_s,
        "loop_us_per_cycle": per_cycle_us,
        "speedup_sampled": simulated_s / sampled.loop_wall_s,
        "speedup_unsampled": plain_result.cycles * profile.period_ns * 1e-9 / plain.loop_wall_s,
        "parts": parts,
        "writer_process_cpu_us_per_cycle": writer_cpu_s / cycles * 1e6 if log else None,
        "python_reference_us": python_reference_us(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def render_profile(report: dict) -> str:
    lines = [f"lock-step {report['profile']} / {report['controller']}, {report['duration_s']:g} s simulated"
             f"{', full log' if report['log'] else ', no log'}: {report['loop_us_per_cycle']:.0f} us a cycle in the loop "
             f"({report['speedup_sampled']:.1f}x real time sampled, {report['speedup_unsampled']:.1f}x without the sampler); "
             f"{report['samples']} samples every {report['interval_s'] * 1e3:g} ms",
             f"  {'part of the cycle':<42} {'share':>6} {'us/cycle':>9}"]
    for p in report["parts"]:
        lines.append(f"  {p['part']:<42} {p['share']:6.1%} {p['us_per_cycle']:9.1f}")
    if report["writer_process_cpu_us_per_cycle"] is not None:
        lines.append(f"  {'(writer process, its own CPU, apart)':<42} {'':>6} {report['writer_process_cpu_us_per_cycle']:9.1f}")
    lines.append(f"  pure-Python reference workload: {report['python_reference_us']:.0f} us (divide by it to compare machines)")
    return "\n".join(lines)


def median_parts(reports: list[dict]) -> dict[str, float]:
    """Each part's median us per cycle over several reports (a part absent from one counts 0)."""
    names = {p["part"] for r in reports for p in r["parts"]}
    return {name: statistics.median([next((p["us_per_cycle"] for p in r["parts"] if p["part"] == name), 0.0)
                                      for r in reports]) for name in names}
