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


def main(argv: list[str]) -> int:
    from mrm_hil.config import load_profile
    from mrm_hil.model.urdf_model import planar_urdf

    profile = load_profile(argv[1])
    arm = profile.arm
    sys.stdout.write(planar_urdf(profile.name, arm.link_length_m, arm.link_mass_kg, arm.tip_mass_kg or (0.0,) * arm.n_joints,
                                 [j.name for j in profile.joints],
                                 [(j.position_min_rad, j.position_max_rad) for j in profile.joints]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
