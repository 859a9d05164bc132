"""The host's nominal model of the arm, from the profile (what the runtime believes, not the truth)."""

from __future__ import annotations

from mrm_hil.config import Profile
from mrm_hil.model import kinematics
from mrm_hil.model.compliance import DriveParams


def nominal_geometry(profile: Profile) -> kinematics.ArmGeometry:
    arm = profile.arm
    return kinematics.ArmGeometry(
        link_length_m=tuple(arm.link_length_m),
        link_mass_kg=tuple(arm.link_mass_kg),
        tip_mass_kg=tuple(arm.tip_mass_kg or (0.0,) * arm.n_joints),
        gravity_mps2=arm.gravity_mps2,
    )


def nominal_drive(profile: Profile, i: int) -> DriveParams:
    j = profile.joints[i]
    d = j.drive
    return DriveParams(j.gear_ratio, d.k_f0_nm_per_rad, d.c_f_per_nm, d.k_w0_nm_per_rad, d.c_w_per_nm)
