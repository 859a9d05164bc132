"""From a profile to the emulator's truth: true plant parameters and the seeded human.

The drive's and friction's deviations from the nominal profile values are drawn from the
profile's own seed (emulator.seed), so a calibration stays valid across session seeds; the human
is drawn from the session seed (--seed).
"""

from __future__ import annotations

import numpy as np

from mrm_hil.config import Profile
from mrm_hil.model import kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.model.nominal import nominal_geometry
from mrm_hil.emulator.human import HumanParams, make_human
from mrm_hil.emulator.plant import Plant, PlantParams


def true_deviations(profile: Profile) -> dict[str, np.ndarray]:
    """Relative deviations per joint (true = nominal * (1 + dev)), seeded by emulator.seed."""
    e = profile.emulator
    rng = np.random.default_rng([e.seed, 0xD71E])
    n = profile.n_joints
    dev = {}
    for name in ("k_f0", "c_f", "k_w0", "c_w"):
        dev[name] = rng.uniform(-e.drive_deviation_rel, e.drive_deviation_rel, n)
    for name in ("b", "f_c", "f_s"):
        dev[name] = rng.uniform(-e.friction_deviation_rel, e.friction_deviation_rel, n)
    return dev


def true_drives(profile: Profile) -> tuple[DriveParams, ...]:
    dev = true_deviations(profile)
    out = []
    for i, j in enumerate(profile.joints):
        d = j.drive
        out.append(
            DriveParams(
                j.gear_ratio,
                d.k_f0_nm_per_rad * (1 + dev["k_f0"][i]),
                d.c_f_per_nm * (1 + dev["c_f"][i]),
                d.k_w0_nm_per_rad * (1 + dev["k_w0"][i]),
                d.c_w_per_nm * (1 + dev["c_w"][i]),
            )
        )
    return tuple(out)


def true_plant_params(profile: Profile) -> PlantParams:
    dev = true_deviations(profile)
    e = profile.emulator
    joints = profile.joints
    return PlantParams(
        geometry=nominal_geometry(profile),
        drive=true_drives(profile),
        motor_inertia_kgm2=tuple(j.motor_inertia_kg_m2 for j in joints),
        friction_b_nms_per_rad=tuple(j.friction.viscous_nm_s_per_rad * (1 + dev["b"][i]) for i, j in enumerate(joints)),
        friction_fc_nm=tuple(j.friction.coulomb_nm * (1 + dev["f_c"][i]) for i, j in enumerate(joints)),
        friction_fs_nm=tuple(j.friction.stribeck_nm * (1 + dev["f_s"][i]) for i, j in enumerate(joints)),
        friction_ftau_s2_per_rad2=tuple(j.friction.stribeck_s2_per_rad2 for j in joints),
        link_viscous_nms_per_rad=profile.arm.link_viscous_nm_s_per_rad,
        structural_damping_nms_per_rad=e.structural_damping_nm_s_per_rad,
        hysteresis_nm=e.hysteresis_nm,
        hysteresis_slope_nm_per_rad=e.hysteresis_slope_nm_per_rad,
        kinematic_error_rad=e.kinematic_error_rad,
        brake_holding_torque_nm=e.brake_holding_torque_nm,
        brake_engage_delay_s=e.brake_engage_s,
        brake_release_delay_s=e.brake_release_s,
        substep_s=e.substep_s,
    )


def build_human(profile: Profile, seed: int) -> HumanParams:
    h = profile.human
    z0 = kinematics.forward_kinematics(nominal_geometry(profile), tuple(profile.arm.start_pose_rad))
    return make_human(
        seed,
        (z0[0], z0[1]),
        G_H_n_per_m=h.stiffness_n_per_m,
        C_H_ns_per_m=h.damping_ns_per_m,
        amplitude_m=h.amplitude_m,
        frequency_hz=h.frequency_hz,
        ramp_in_s=h.ramp_in_s,
        impedance_variation_rel=h.impedance_variation_rel,
        tilt_sd_rad=h.tilt_max_rad / 2.5,
        amplitude_drift_rel=h.drift_rel,
    )


def build_plant(profile: Profile, human: HumanParams | None) -> Plant:
    """The plant at power-up: at rest at the start pose, hanging on engaged brakes."""
    return Plant(true_plant_params(profile), tuple(profile.arm.start_pose_rad), human=human, braked=True)
