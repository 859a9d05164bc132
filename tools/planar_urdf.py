#!/usr/bin/env python3
"""Writes the URDF of a planar profile's arm (mrm2, mrm3): each link a uniform rod (centre of mass
at half its length, inertia m l^2 / 12 about it) with the point mass at its end, the joints
revolute in the world's x-z plane (axis -y, so that a positive angle turns +x towards +z, up, as
the planar model's counter-clockwise angle does), a fixed "tip" frame at the last link's end.

    python tools/planar_urdf.py mrm2 > profiles/urdf/mrm2.urdf

The shipped files are this script's output; tests/test_urdf_model.py checks them against the planar
model of their profile (gravity, mass matrix, velocity-product torques, tip position, Jacobian).
"""

from __future__ import annotations

import sys


def planar_urdf(name: str, lengths, masses, tips, joint_names, limits) -> str:
    out = ['<?xml version="1.0"?>', f'<robot name="{name}">', '  <link name="base_link"/>']
    parent, offset = "base_link", 0.0
    for i, (length, mass, tip) in enumerate(zip(lengths, masses, tips)):
        total = mass + tip
        com = (mass * length / 2 + tip * length) / total
        inertia = mass * length ** 2 / 12 + mass * (length / 2 - com) ** 2 + tip * (length - com) ** 2
        radius = 0.02  # the rod's, for its (irrelevant in the plane) inertia about its own axis
        axial = mass * radius ** 2 / 2
        link = f"link{i + 1}"
        low, high = limits[i]
        out += [f'  <joint name="{joint_names[i]}" type="revolute">', f'    <parent link="{parent}"/>',
                f'    <child link="{link}"/>', f'    <origin xyz="{offset!r} 0 0" rpy="0 0 0"/>', '    <axis xyz="0 -1 0"/>',
                f'    <limit lower="{low!r}" upper="{high!r}" effort="100" velocity="5"/>', '  </joint>',
                f'  <link name="{link}">', '    <inertial>', f'      <origin xyz="{com!r} 0 0" rpy="0 0 0"/>',
                f'      <mass value="{total!r}"/>',
                f'      <inertia ixx="{axial!r}" ixy="0" ixz="0" iyy="{inertia!r}" iyz="0" izz="{inertia!r}"/>',
                '    </inertial>', '  </link>']
        parent, offset = link, length
    out += ['  <joint name="tip_joint" type="fixed">', f'    <parent link="{parent}"/>', '    <child link="tip"/>',
            f'    <origin xyz="{offset!r} 0 0" rpy="0 0 0"/>', '  </joint>', '  <link name="tip"/>', '</robot>']
    return "\n".join(out) + "\n"


def main(argv: list[str]) -> int:
    from mrm_hil.config import load_profile

    profile = load_profile(argv[1])
    arm = profile.arm
    sys.stdout.write(planar_urdf(profile.name, arm.link_length_m, arm.link_mass_kg, arm.tip_mass_kg or (0.0,) * arm.n_joints,
                                 [j.name for j in profile.joints],
                                 [(j.position_min_rad, j.position_max_rad) for j in profile.joints]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
