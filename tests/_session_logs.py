"""Lock-step sessions with their logs: a short one made once for a test module's fixtures (tests of
what reads logs: export, plot, replay, the python-can reader, bad input, log integrity), and one
run and read back (tests of protocols)."""

from __future__ import annotations

from mrm_hil.config import load_profile
from mrm_hil.host.session import Session, SessionOptions
from mrm_hil.log import open_log


def make_lockstep_log(tmp_path_factory, channel: str, duration_s: float, seed: int = 0, controller: str = "pd",
                     profile_name: str = "mrm2", **overrides):
    """The MCAP log of a lock-step session (mrm2 unless profile_name says) on its own virtual
    channel (overrides: profile sections, e.g. human={"ramp_in_s": 0.1}); it must end with exit 0."""
    profile = load_profile(profile_name).with_overrides(bus={"channel": channel}, **overrides)
    path = tmp_path_factory.mktemp(channel) / "s.mcap"
    options = SessionOptions(controller=controller, duration_s=duration_s, lockstep=True, log_path=path, seed=seed)
    result = Session(profile, options).run()
    assert result.exit_code == 0, result.reason
    return path


def run_logged(profile, log_path, **options):
    """A lock-step session of `profile` with its log at log_path: (session, result, the log read
    back); options: SessionOptions' (controller, duration_s, seed, faults, ...)."""
    session = Session(profile, SessionOptions(lockstep=True, log_path=log_path, **options))
    return session, session.run(), open_log(log_path)


def assert_measured_as_the_truth(session, log, min_running_cycles: int = 1400, torsion_counts: float = 4) -> None:
    """The host measured the emulated arm through the protocol's frames: in every running cycle,
    each link angle within two link-encoder counts of the truth at its sample time and the torsion
    within that plus torsion_counts motor counts (a protocol whose motor position is coarser than
    the motor encoder: half its step)."""
    import math

    truth = {t["t_ns"]: t for t in log.messages("/truth")}
    running = [c for c in log.messages("/cycle") if c["state"] == "running"]
    assert len(running) >= min_running_cycles
    worst_q = worst_torsion = 0.0
    for c in running:
        t = truth[c["sample_t_ns"]]
        for i, joint in enumerate(session.profile.joints):
            worst_q = max(worst_q, abs(c["q_rad"][i] - t["q_rad"][i]) * (1 << joint.link_encoder_bits) / (2 * math.pi))
            true_torsion = t["theta_m_rad"][i] / joint.gear_ratio - t["q_rad"][i]
            motor_count_rad = 2 * math.pi / joint.motor_encoder_counts_per_rev / joint.gear_ratio
            link_count_rad = 2 * math.pi / (1 << joint.link_encoder_bits)
            worst_torsion = max(worst_torsion, (abs(c["torsion_rad"][i] - true_torsion) - 2 * link_count_rad)
                                / motor_count_rad)
    assert worst_q <= 2, f"a link angle {worst_q:.2f} counts off the truth"
    assert worst_torsion <= torsion_counts, f"a torsion {worst_torsion:.2f} motor counts beyond two link counts off the truth"
