"""Profiles: the shipped ones validate; every class of bad field gives one line naming the field."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from mrm_hil.config import load_profile, shipped_profiles
from mrm_hil.errors import ConfigError
from mrm_hil.emulator.build import true_drives

SHIPPED = Path(__file__).resolve().parents[1] / "profiles"


def test_shipped_profiles_load_by_name():
    assert {"mrm2", "mrm3"} <= set(shipped_profiles())
    p2, p3 = load_profile("mrm2"), load_profile("mrm3")
    assert (p2.n_joints, p3.n_joints) == (2, 3)
    assert p2.arm.plane.value == "vertical"
    assert all(j.motor_encoder_counts_per_rev == 16384 for j in p2.joints)
    assert p2.emulator.hysteresis_nm == pytest.approx(0.3)
    assert load_profile(SHIPPED / "mrm2.toml").hash == p2.hash


def _bad_profile(tmp_path: Path, edit) -> Path:
    text = (SHIPPED / "mrm2.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(edit(text))
    return path


@pytest.mark.parametrize(
    "edit, must_name",
    [
        (lambda s: s.replace("gear_ratio = 100.0", "gear_ratio = 100.0\ngear_ratoi = 3", 1), "joints.0.gear_ratoi: unknown key"),
        (lambda s: s.replace("link_length_m = [0.30, 0.30]\n", ""), "arm.link_length_m: missing field"),
        (lambda s: s.replace("rate_hz = 1000.0", 'rate_hz = "fast"'), "control.rate_hz"),
        (lambda s: s.replace("gear_ratio = 100.0", "gear_ratio = 0.5", 1), "joints.0.gear_ratio"),
        (lambda s: s.replace("hysteresis_nm = 0.3", "hysteresis_nm = nan"), "emulator.hysteresis_nm"),
        (lambda s: s.replace("k_f0_nm_per_rad = 1.9e4", "k_f0_nm_per_rad = inf", 1), "k_f0_nm_per_rad"),
        (lambda s: s.replace("node_id = 2", "node_id = 1"), "node_id values must be unique"),
        (lambda s: s.replace("[bus]", "[bus\n"), "not valid TOML"),
    ],
    ids=["unknown-key", "missing", "wrong-type", "out-of-range", "nan", "inf", "cross-field", "syntax"],
)
def test_bad_profile_gives_one_line_naming_the_field(tmp_path, edit, must_name):
    path = _bad_profile(tmp_path, edit)
    with pytest.raises(ConfigError) as info:
        load_profile(path)
    message = str(info.value)
    assert must_name in message
    assert "\n" not in message
    assert info.value.exit_code == 2


def test_unknown_profile_name_lists_shipped_ones():
    with pytest.raises(ConfigError, match="shipped: .*mrm2"):
        load_profile("nonexistent-profile")


def test_profile_is_frozen_and_hash_tracks_content(tmp_path):
    p = load_profile("mrm2")
    with pytest.raises(Exception):
        p.name = "x"
    other = p.with_overrides(human={"amplitude_m": 0.03})
    assert other.hash != p.hash
    assert other.plant_hash == p.plant_hash  # the human does not invalidate a calibration
    stiffer = p.with_overrides(emulator={"seed": 8})
    assert stiffer.plant_hash != p.plant_hash


def test_true_drive_deviates_from_nominal_by_the_profile_seed():
    p = load_profile("mrm2")
    a, b = true_drives(p), true_drives(p)
    assert a == b
    nominal = p.joints[0].drive.k_f0_nm_per_rad
    assert a[0].k_f0_nm_per_rad != nominal
    assert abs(a[0].k_f0_nm_per_rad / nominal - 1) <= p.emulator.drive_deviation_rel
    assert true_drives(p.with_overrides(emulator={"seed": 99}))[0] != a[0]
