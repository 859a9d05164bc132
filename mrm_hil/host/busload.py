"""Worst-case CAN bus load of a profile's control cycle (warn > 70 %, refuse > 100 %)."""

from __future__ import annotations

from mrm_hil.config import Profile, load_profile
from mrm_hil.protocol.registry import load_protocol
from mrm_hil.protocol.schedule import busload_of_frames, highest_rate_hz
from mrm_hil.errors import ConfigError

WARN_FRACTION = 0.70
REFUSE_FRACTION = 1.00


def busload_of(profile: Profile, rate_hz: float | None = None):
    """The worst-case load of the profile's cycle at its control rate (or at rate_hz)."""
    protocol = load_protocol(profile.bus.protocol)
    frames = protocol.profile_frames(profile)
    return busload_of_frames(frames, profile.control.rate_hz if rate_hz is None else rate_hz, profile.bus.bitrate_bps)


def highest_rates_hz(profile: Profile) -> tuple[float, float]:
    """The highest control rates whose worst-case load stays at or below 70 % and 100 %."""
    return tuple(highest_rate_hz(lambda hz: busload_of(profile, hz), limit) for limit in (WARN_FRACTION, REFUSE_FRACTION))


def profile_busload(name_or_path: str):
    profile = load_profile(name_or_path)
    return profile, busload_of(profile)


def check_busload(profile: Profile) -> str | None:
    """ConfigError above 100 %; a warning line above 70 %; None otherwise."""
    load = busload_of(profile)
    if load.load_fraction > REFUSE_FRACTION:
        raise ConfigError(
            f"profile {profile.name}: worst-case bus load {load.load_fraction:.0%} exceeds 100 % "
            f"({profile.n_joints} joints at {profile.control.rate_hz:g} Hz on {profile.bus.bitrate_bps / 1e6:g} Mbit/s)"
        )
    if load.load_fraction > WARN_FRACTION:
        return f"worst-case bus load {load.load_fraction:.0%} is above 70 %"
    return None


def render_busload(result) -> str:
    profile, load = result
    lines = [
        f"profile {profile.name}: {profile.n_joints} joints, force sensor {'yes' if profile.force_sensor.present else 'no'}, "
        f"{profile.control.rate_hz:g} Hz, {profile.bus.bitrate_bps / 1e6:g} Mbit/s, protocol {profile.bus.protocol}",
        f"{'frame':<16} {'id':>6} {'dir':<13} {'frames/cycle':>12} {'bits/frame':>10} {'bits/cycle':>10}",
    ]
    for row in load.rows:
        f = row.frame
        lines.append(
            f"{f.name:<16} 0x{f.arbitration_id:03X} {str(f.direction):<13} {row.frames_per_cycle:>12.3f} "
            f"{row.worst_case_bits_per_frame:>10d} {row.worst_case_bits_per_cycle:>10.1f}"
        )
    verdict = "ok" if load.load_fraction <= WARN_FRACTION else ("WARNING > 70 %" if load.load_fraction <= 1 else "REFUSED > 100 %")
    lines.append(
        f"total {load.frames_per_cycle:.2f} frames/cycle, {load.worst_case_bits_per_cycle:.0f} bits worst case "
        f"= {load.worst_case_busy_s * 1e6:.0f} us per {1e6 / load.rate_hz:.0f} us period: "
        f"worst-case load {load.load_fraction:.1%} (no stuffing {load.nominal_load_fraction:.1%}) {verdict}"
    )
    warn_hz, refuse_hz = highest_rates_hz(profile)
    lines.append(f"highest control rate at or below 70 %: {warn_hz:.0f} Hz (at or below 100 %: {refuse_hz:.0f} Hz)")
    return "\n".join(lines)
