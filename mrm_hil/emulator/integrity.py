"""Whether a profile's emulated arm can be integrated: profile_plant_problem, with the stiffest
drives its deviations allow. Checked once where an emulated arm is built (the session before its
log exists, so a calibration too; `mrm-hil emulate`) and by `mrm-hil profile check`, before anything starts: a real arm's
profile is not refused for the emulator's sake."""

from __future__ import annotations

import math

import numpy as np

from mrm_hil.emulator.build import true_plant_params
from mrm_hil.errors import ConfigError
from mrm_hil.emulator.plant import IntegrationCheck, integration_check, static_torque_problem
from mrm_hil.model import kinematics
from mrm_hil.model.compliance import DriveParams


def check_plant(profile, label: str | None = None) -> None:
    """ConfigError (exit 2) naming the field when the profile's emulated arm cannot be integrated:
    a plant that cannot start (a drive overloaded at rest) or whose sub-steps diverge (NaN within
    milliseconds, which the session would report as a bus fault) is the profile's error."""
    problem = profile_plant_problem(profile)
    if problem:
        raise ConfigError(f"profile {label or profile.name}: {problem}")


def profile_plant_problem(profile) -> str | None:
    """Why the emulated arm of a profile (config.Profile) cannot be integrated, as "field: reason",
    or None. Checked with the stiffest drives the profile's deviations allow (the truth is drawn
    within +-emulator.drive_deviation_rel of nominal, all four law parameters stiffen the drive)
    so that no emulator.seed decides, at the poses the joint limits span (start pose, limits,
    middle, 0 and pi where inside) and with the drives from rest up to the largest torque a drive
    carries for more than a moment: its link's load, gravity (all outboard mass at the joint's
    reach) plus the largest hand force the supervision lets stand (safety.force_hard_limit_n) at
    that reach, and never more than the motor holds (gear_ratio * torque_limit_nm; a larger load
    backdrives it). Beyond that a drive twists only for moments (a brake catching a swinging
    link), and such a transient through a stiffer range decays as the stiffness falls with the
    torque: measured, drives twisted far beyond it and let go stay finite."""
    try:
        with np.errstate(all="ignore"):  # an overflow is reported below, as a value, not warned about
            return _plant_problem(profile)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as e:  # values too extreme to even build it
        return f"emulator: the emulated arm cannot be built from these values: {e}"


def _plant_problem(profile) -> str | None:
    from dataclasses import replace as _replace

    params = true_plant_params(profile)
    n = params.n
    q0 = tuple(profile.arm.start_pose_rad)
    gravity = kinematics.gravity_torque(params.geometry, q0)
    for i, j in enumerate(profile.joints):
        problem = static_torque_problem(params, i, gravity[i])
        if problem:
            return (f"arm: the emulated arm cannot hang at start_pose_rad: joint {j.name}'s {problem} "
                    f"(link_length_m {list(profile.arm.link_length_m)}, link_mass_kg {list(profile.arm.link_mass_kg)})")
    r = profile.emulator.drive_deviation_rel
    stiffest = tuple(_stiffened_drive(j, 1.0 + r) for j in profile.joints)
    rf = profile.emulator.friction_deviation_rel
    params = _replace(params, drive=stiffest,
                      friction_b_nms_per_rad=tuple(j.friction.viscous_nm_s_per_rad * (1 + rf) for j in profile.joints))
    poses = _poses(profile)
    human = profile.human
    g_h = human.stiffness_n_per_m * (1 + human.impedance_variation_rel) if human.present else 0.0
    c_h = human.damping_ns_per_m * (1 + human.impedance_variation_rel) if human.present else 0.0

    geom = params.geometry
    g_norm = math.hypot(*geom.gravity_mps2)
    load = []
    for i in range(n):
        reach = sum(geom.link_length_m[i:])
        outboard = sum(geom.link_mass_kg[i:]) + sum(geom.tip_mass_kg[i:])
        load.append(reach * (g_norm * outboard + profile.safety.force_hard_limit_n))

    def check(gear_ratios) -> IntegrationCheck:
        p = _replace(params, drive=tuple(_replace(d, gear_ratio=g) for d, g in zip(params.drive, gear_ratios)))
        top = [min(g * j.torque_limit_nm, w) for g, j, w in zip(gear_ratios, profile.joints, load)]
        rows = [[f * t for t in top] for f in (0.0, 0.25, 0.5, 0.75, 1.0)]
        return integration_check(p, poses, rows, g_h, c_h)

    gears = [j.gear_ratio for j in profile.joints]
    result = check(gears)
    if result.bounded:
        return None
    i = result.joint
    j = profile.joints[i]
    why = (f"the emulated drive diverges: its fastest mode ({result.frequency_hz:.3g} Hz, at a drive torque of "
           f"{result.drive_torque_nm[i]:.3g} N·m) grows {result.amplification:.3g}x per RK4 sub-step of "
           f"emulator.substep_s = {params.substep_s:g} s (|h lambda| {result.h_lambda:.3g})")
    least = _least_gear_ratio(check, gears)
    if least is not None and least > j.gear_ratio:
        return (f"joints.{i}.gear_ratio: {j.gear_ratio:g} is too low for joint {j.name}: {why}; "
                f"gear ratios >= {least:.3g} integrate (or a shorter emulator.substep_s)")
    return (f"joints.{i}: joint {j.name}: {why}: shorten emulator.substep_s or change the values that make the "
            f"mode fast (motor_inertia_kg_m2, drive stiffness, damping, the link's length and mass, the human's impedance)")


def _stiffened_drive(joint, factor: float) -> DriveParams:
    d = joint.drive
    return DriveParams(joint.gear_ratio, d.k_f0_nm_per_rad * factor, d.c_f_per_nm * factor,
                       d.k_w0_nm_per_rad * factor, d.c_w_per_nm * factor)


def _poses(profile) -> list[tuple]:
    # M(q) depends on q_2..q_n only, and J^T J of an isotropic impedance too: q_1 stays at the start
    candidates = [[profile.arm.start_pose_rad[0]]]
    for q0, j in zip(profile.arm.start_pose_rad[1:], profile.joints[1:]):
        lo, hi = j.position_min_rad, j.position_max_rad
        inside = [v for v in (0.0, math.pi, -math.pi) if lo < v < hi]
        candidates.append(sorted({q0, lo, hi, 0.5 * (lo + hi), *inside}))
    poses = [()]
    for values in candidates:
        poses = [p + (v,) for p in poses for v in values]
    return poses


def _least_gear_ratio(check, gears, top: float = 1000.0) -> float | None:
    """The smallest gear ratio from which check() is bounded when every joint's is at least that
    (the larger ones as given), to ~1 %, if raising them helps at all (up to `top`)."""
    def bounded(g: float) -> bool:
        return check([max(g, v) for v in gears]).bounded

    lo = min(gears)
    hi = lo
    while not bounded(hi):
        lo, hi = hi, hi * 2.0
        if hi > top:
            return None
    while hi - lo > 0.01 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if bounded(mid) else (mid, hi)
    return hi
