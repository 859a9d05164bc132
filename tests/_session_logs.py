"""A short lock-step session's log, made once for a test module's fixtures (tests of what reads
logs: export, plot, replay, the python-can reader, bad input, log integrity)."""

from __future__ import annotations

from mrm_hil.config import load_profile
from mrm_hil.host.session import Session, SessionOptions


def make_lockstep_log(tmp_path_factory, channel: str, duration_s: float, seed: int = 0, controller: str = "pd",
                 **overrides):
    """The MCAP log of an mrm2 lock-step session on its own virtual channel (overrides: profile
    sections, e.g. human={"ramp_in_s": 0.1}); the session must end with exit 0."""
    profile = load_profile("mrm2").with_overrides(bus={"channel": channel}, **overrides)
    path = tmp_path_factory.mktemp(channel) / "s.mcap"
    options = SessionOptions(controller=controller, duration_s=duration_s, lockstep=True, log_path=path, seed=seed)
    result = Session(profile, options).run()
    assert result.exit_code == 0, result.reason
    return path
