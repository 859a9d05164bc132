"""The arm from URDF through Pinocchio (mrm_hil/model/urdf_model.py) against the planar model the
host and emulator run today (a closed form, mrm_hil/model/kinematics.py): the shipped URDFs of mrm2
and mrm3, and an arm in the form vendors write URDFs in (fixed joints, meshes, a gripper with a
mimic joint, a joint beside the chain); and what cannot be a profile's arm refused at load, one
line naming the file and the element."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from mrm_hil.config import load_profile
from mrm_hil.errors import ConfigError
from mrm_hil.model import kinematics
from mrm_hil.model.nominal import nominal_geometry
from mrm_hil.model.urdf_model import UrdfArm, read_urdf_chain

DATA = Path(__file__).with_name("data")
RTOL = 1e-9


def _close(a, b, what):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = max(1e-12, float(np.max(np.abs(b))))
    assert float(np.max(np.abs(a - b))) <= RTOL * scale + 1e-13, (what, a, b)  # (+: where the value is 0)


def _arm(profile) -> UrdfArm:
    return UrdfArm(read_urdf_chain(profile.urdf_path, profile.urdf_joint_names, profile.arm.base_link,
                                   profile.arm.tip_link))


def _planar_jacobian_of(arm: UrdfArm, q) -> np.ndarray:
    """The URDF arm's tip Jacobian in the planar model's rows: x, y (the world's z, up) and, for
    three joints, phi (the angle about -y)."""
    jac = arm.tip_jacobian(q)
    rows = [jac[0], jac[2]] + ([-jac[4]] if arm.n == 3 else [])
    return np.vstack(rows)


@pytest.mark.parametrize("name", ["mrm2", "mrm3"])
def test_the_shipped_urdf_is_the_planar_model_of_its_profile(name):
    profile = load_profile(name)
    geom, arm = nominal_geometry(profile), _arm(profile)
    assert arm.n == profile.n_joints and arm.locked == ()
    rng = np.random.default_rng(12)
    for _ in range(100):
        q, qd, qdd = (rng.uniform(-np.pi, np.pi, arm.n), rng.uniform(-4, 4, arm.n), rng.uniform(-20, 20, arm.n))
        m = np.asarray(kinematics.mass_matrix(geom, q), dtype=float).reshape(arm.n, arm.n)
        g = np.asarray(kinematics.gravity_torque(geom, q))
        c = np.asarray(kinematics.coriolis_times_qd(geom, q, qd))
        _close(arm.gravity_torque(q), g, "gravity")
        _close(arm.mass_matrix(q), m, "mass matrix")
        _close(arm.coriolis_times_qd(q, qd), c, "velocity-product torques")
        _close(arm.inverse_dynamics(q, qd, qdd), m @ qdd + c + g, "RNEA")
        tip = arm.tip_placement(q).translation
        fk = kinematics.forward_kinematics(geom, q)
        _close([tip[0], tip[2]], fk[:2], "tip position")
        assert abs(tip[1]) < 1e-12  # in the plane
        jac = np.asarray(kinematics.jacobian(geom, q), dtype=float).reshape(len(fk), arm.n)
        _close(_planar_jacobian_of(arm, q), jac, "tip Jacobian")
        _close(arm.kinetic_energy_j(q, qd), kinematics.kinetic_energy(geom, q, qd), "kinetic energy")


def test_a_vendor_style_urdf_locks_what_no_module_drives_and_keeps_the_masses_it_carries():
    chain = read_urdf_chain(DATA / "third_party_arm.urdf", ["joint_a1", "joint_a2"], "base_link", "flange")
    assert set(chain.locked) == {"finger_left_joint", "finger_right_joint", "camera_pan"}
    assert set(chain.fixed) == {"mount", "flange_joint", "gripper_mount"}
    arm = UrdfArm(chain)
    assert arm.model.nq == 2
    # the closed form: rods of 0.4 m, 2.5 kg and 0.35 m, 1.2 kg, the gripper (0.4 kg and two 0.05 kg
    # fingers, all at the flange) a point mass at the end of link 2; the camera stands on the base
    geom = kinematics.ArmGeometry((0.4, 0.35), (2.5, 1.2), (0.0, 0.5))
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(-np.pi, np.pi, 2)
        _close(arm.gravity_torque(q), kinematics.gravity_torque(geom, q), "gravity")
        # (the gripper's own inertia about its centre adds to the mass matrix: gravity and position only)
        _close([arm.tip_placement(q).translation[0], arm.tip_placement(q).translation[2]],
               kinematics.forward_kinematics(geom, q)[:2], "flange position")


def test_a_profile_that_extends_a_shipped_one_finds_its_urdf_where_the_parent_is(tmp_path):
    child = tmp_path / "lab.toml"
    child.write_text('extends = "mrm2"\nname = "lab"\n')
    assert load_profile(child).urdf_path == load_profile("mrm2").urdf_path
    assert load_profile("mrm2").urdf_path.is_file()


_GOOD = (DATA / "third_party_arm.urdf").read_text()


def _profile_with(tmp_path, urdf_text: str | None, joints=("joint_a1", "joint_a2"), tip="flange"):
    if urdf_text is not None:
        (tmp_path / "arm.urdf").write_text(urdf_text)
    joints_toml = "".join(f'[[joints]]\nname = "{name}"\nurdf_joint = "{urdf}"\n\n'
                          for name, urdf in zip(("shoulder", "elbow"), joints))
    text = (f'extends = "mrm2"\nname = "vendor"\n\n[arm]\nurdf = "arm.urdf"\ntip_link = "{tip}"\n\n{joints_toml}')
    path = tmp_path / "vendor.toml"
    path.write_text(text)
    return path


def test_a_profile_names_its_urdf_and_the_urdf_joint_of_each_module(tmp_path):
    profile = load_profile(_profile_with(tmp_path, _GOOD))
    assert profile.urdf_path == tmp_path / "arm.urdf" and profile.urdf_joint_names == ["joint_a1", "joint_a2"]


@pytest.mark.parametrize("urdf_text, joints, tip, must_name", [
    (None, ("joint_a1", "joint_a2"), "flange", r"arm\.urdf: URDF .*arm\.urdf: no such file"),
    ("<robot name='x'><link name='a'></robot>", ("joint_a1", "joint_a2"), "flange", r"not XML: mismatched tag"),
    ("<sdf version='1.6'/>", ("joint_a1", "joint_a2"), "flange", r"the root element is <sdf>, not <robot>"),
    (_GOOD, ("joint_a1", "joint_a9"), "flange", r'no <joint name="joint_a9"> \(its joints: camera_pan, '),
    (_GOOD.replace('name="joint_a2" type="revolute"', 'name="joint_a2" type="prismatic"'), ("joint_a1", "joint_a2"),
     "flange", r'<joint name="joint_a2" type="prismatic">: a joint module here is revolute'),
    (_GOOD.replace('name="joint_a2" type="revolute"', 'name="joint_a2" type="continuous"'), ("joint_a1", "joint_a2"),
     "flange", r'<joint name="joint_a2" type="continuous">'),
    (re.sub(r'(<link name="forearm">)\s*<inertial>.*?</inertial>', r"\1", _GOOD, flags=re.S), ("joint_a1", "joint_a2"),
     "flange", r'<link name="forearm"> \(moved by joint joint_a2\) has no <inertial>'),
    (_GOOD, ("joint_a1", "joint_a2"), "camera", r'<joint name="joint_a1"> is not on the chain from "base_link" to "camera"'),
    (_GOOD, ("joint_a1", "joint_a2"), "nowhere", r'no <link name="nowhere">'),
    (_GOOD, ("joint_a2", "joint_a1"), "flange", r"are not in the chain's order from the base"),
], ids=["missing", "malformed", "not-urdf", "unknown-joint", "prismatic", "continuous", "no-inertia", "off-chain",
        "no-tip", "order"])
def test_what_cannot_be_the_arm_refuses_the_profile_naming_file_and_element(tmp_path, urdf_text, joints, tip, must_name):
    with pytest.raises(ConfigError) as info:
        load_profile(_profile_with(tmp_path, urdf_text, joints, tip))
    message = str(info.value)
    assert "\n" not in message and info.value.exit_code == 2
    assert str(tmp_path / "arm.urdf") in message and re.search(must_name, message), message


def test_a_tip_above_the_base_is_not_downstream(tmp_path):
    # base and tip swapped: the base hangs from the tip
    path = _profile_with(tmp_path, _GOOD)
    path.write_text(path.read_text().replace('tip_link = "flange"', 'tip_link = "world"'))
    with pytest.raises(ConfigError, match=r'tip link "world" is not downstream of base link "base_link"'):
        load_profile(path)


def test_an_unknown_shipped_urdf_name_is_refused_naming_the_shipped_ones(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('extends = "mrm2"\nname = "p"\n\n[arm]\nurdf = "mrm9"\n')
    with pytest.raises(ConfigError, match=r"arm\.urdf: 'mrm9' is neither a shipped URDF \(mrm2, mrm3\) nor a path ending in \.urdf"):
        load_profile(path)


def test_profile_check_prints_the_chain_the_masses_and_the_gravity_torques(tmp_path):
    from mrm_hil.model.urdf_model import urdf_report

    lines = urdf_report(load_profile(_profile_with(tmp_path, _GOOD)))
    assert lines[0].endswith("base_link -> joint_a1 (upper_arm, 2.5 kg) -> joint_a2 (forearm, 1.2 kg) -> flange")
    assert "locked at 0 (no joint module drives them): finger_left_joint, finger_right_joint, camera_pan" in lines[1]
    assert "fixed joints (frames): mount, flange_joint, gripper_mount" in lines[2]
    assert "gravity torques at the start pose" in lines[3] and "planar model:" in lines[3]


def test_the_shipped_urdfs_are_what_the_tool_writes_from_their_profiles():
    from mrm_hil.model.urdf_model import planar_urdf

    for name in ("mrm2", "mrm3"):
        p = load_profile(name)
        arm = p.arm
        text = planar_urdf(p.name, arm.link_length_m, arm.link_mass_kg, arm.tip_mass_kg or (0.0,) * arm.n_joints,
                           [j.name for j in p.joints], [(j.position_min_rad, j.position_max_rad) for j in p.joints])
        assert p.urdf_path.read_text() == text, f"profiles/urdf/{name}.urdf: rerun tools/planar_urdf.py {name}"


@pytest.mark.parametrize("n", [1, 2, 3])
def test_the_emulators_compiled_rigid_body_dynamics_agree_with_pinocchio(tmp_path, n):
    # the plant integrates its own allocation-free algorithm (emulator/plant_kernels.py): against
    # Pinocchio on the URDF of the same arm, with tip masses, on random states
    from mrm_hil.emulator.plant import Plant, PlantParams
    from mrm_hil.model.urdf_model import planar_urdf

    lengths, masses, tips = (0.3, 0.25, 0.12)[:n], (2.0, 1.5, 0.6)[:n], (0.4, 0.0, 0.25)[:n]
    geom = kinematics.ArmGeometry(lengths, masses, tips)
    names = [f"j{i + 1}" for i in range(n)]
    path = tmp_path / "arm.urdf"
    path.write_text(planar_urdf("arm", lengths, masses, tips, names, [(-3.0, 3.0)] * n))
    arm = UrdfArm(read_urdf_chain(path, names, "base_link", "tip"))
    plant = Plant(PlantParams(geometry=geom), (0.0,) * n)
    rng = np.random.default_rng(40 + n)
    for _ in range(50):
        q, qd = rng.uniform(-np.pi, np.pi, n), rng.uniform(-4, 4, n)
        plant.set_state(q_rad=q, qd_rad_s=qd, theta_m_rad=100 * q)
        m, cqd, g = plant.dynamics_terms()
        _close(m, arm.mass_matrix(q), "mass matrix")
        _close(cqd, arm.coriolis_times_qd(q, qd), "velocity-product torques")
        _close(g, arm.gravity_torque(q), "gravity")
