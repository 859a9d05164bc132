"""An arm's rigid-body model from its URDF, through Pinocchio (`pin` on PyPI): the joints a profile's
modules drive, from a base frame to a tip frame, and the algorithms the method needs of it
(gravity, mass matrix, velocity-product torques, inverse dynamics, the tip frame and its Jacobian).

What a third-party URDF may hold beside the chain is handled, not refused: fixed joints become
frames, meshes are not read (only kinematics and inertia matter here), and every joint the profile
does not drive (a gripper's, a mimic joint, a joint off the base-tip chain) is locked at 0 in a
reduced model (`locked` names them, `mrm-hil profile check` says so). What cannot be a joint module
here is refused with one line naming the file and the element (UrdfError): a file that is missing
or not URDF, a joint name the file does not have, a driven joint that is not revolute (prismatic,
continuous, floating, planar), a moving link without an <inertial>, a tip frame that is not
downstream of the base frame, driven joints that are not all on the base-tip chain.

World frame as URDF has it: z up, gravity (0, 0, -9.81) m/s².
"""

from __future__ import annotations

import numpy as np

from mrm_hil.urdf_chain import UrdfChain, UrdfError, read_urdf_chain

__all__ = ["UrdfArm", "UrdfChain", "UrdfError", "planar_urdf", "read_urdf_chain", "urdf_report"]


class UrdfArm:
    """The reduced Pinocchio model of a URDF arm: q and qd are the driven joints' angles and rates,
    in the profile's joint order (SI units, numpy arrays of n)."""

    def __init__(self, chain: UrdfChain):
        import pinocchio as pin

        self.pin = pin
        self.chain = chain
        where = f"URDF {chain.path}"
        try:
            full = pin.buildModelFromUrdf(str(chain.path))
        except (RuntimeError, ValueError) as e:
            raise UrdfError(f"{where}: Pinocchio cannot read it: {' '.join(str(e).split())}") from None
        # lock what the profile does not drive (at 0); the driven joints keep the chain's order
        self.locked = chain.locked
        lock_ids = [full.getJointId(name) for name in chain.locked]
        model = pin.buildReducedModel(full, lock_ids, pin.neutral(full)) if lock_ids else full
        self.model, self.data = model, model.createData()
        self.joint_names = [j.name for j in chain.joints]
        self.n = len(self.joint_names)
        self._index = [model.idx_qs[model.getJointId(name)] for name in self.joint_names]
        if model.nq != self.n:
            raise UrdfError(f"{where}: the reduced model has {model.nq} coordinates for {self.n} joint modules")
        self._base = self._frame_id(chain.base_link, where)
        self._tip = self._frame_id(chain.tip_link, where)

    def _frame_id(self, name: str, where: str) -> int:
        if not self.model.existFrame(name):
            raise UrdfError(f"{where}: frame \"{name}\" is not in the reduced model")
        return self.model.getFrameId(name)

    # ---------------------------------------------------------------- configuration order
    def _q(self, q) -> np.ndarray:
        out = np.zeros(self.model.nq)
        out[self._index] = np.asarray(q, dtype=float)
        return out

    def _v(self, v) -> np.ndarray:
        out = np.zeros(self.model.nv)
        out[self._index] = np.asarray(v, dtype=float)
        return out

    def _joint_order(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[self._index]

    # ---------------------------------------------------------------- dynamics (link side)
    def gravity_torque(self, q) -> np.ndarray:
        """g(q), N·m: the joint torques that hold the arm still against gravity."""
        return self._joint_order(self.pin.computeGeneralizedGravity(self.model, self.data, self._q(q)))

    def mass_matrix(self, q) -> np.ndarray:
        """M(q), kg·m² (symmetric, n x n)."""
        m = self.pin.crba(self.model, self.data, self._q(q))
        m = np.triu(m) + np.triu(m, 1).T
        return m[np.ix_(self._index, self._index)]

    def coriolis_times_qd(self, q, qd) -> np.ndarray:
        """C(q, qd) qd, N·m: the velocity-product torques."""
        qv, vv = self._q(q), self._v(qd)
        nle = self.pin.nonLinearEffects(self.model, self.data, qv, vv)
        return self._joint_order(nle) - self.gravity_torque(q)

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """M qdd + C qd + g, N·m (RNEA)."""
        return self._joint_order(self.pin.rnea(self.model, self.data, self._q(q), self._v(qd), self._v(qdd)))

    def potential_energy_j(self, q) -> float:
        return float(self.pin.computePotentialEnergy(self.model, self.data, self._q(q)))

    def kinetic_energy_j(self, q, qd) -> float:
        return float(self.pin.computeKineticEnergy(self.model, self.data, self._q(q), self._v(qd)))

    # ---------------------------------------------------------------- kinematics
    def tip_placement(self, q):
        """The tip frame in the base frame (a pinocchio SE3: .translation in m, .rotation)."""
        pin = self.pin
        pin.framesForwardKinematics(self.model, self.data, self._q(q))
        return self.data.oMf[self._base].actInv(self.data.oMf[self._tip])

    def tip_jacobian(self, q) -> np.ndarray:
        """6 x n: the tip frame's linear (rows 0-2, m/s per rad/s) and angular (rows 3-5) velocity,
        in axes parallel to the base frame."""
        pin = self.pin
        qv = self._q(q)
        pin.computeJointJacobians(self.model, self.data, qv)
        pin.updateFramePlacements(self.model, self.data)
        jac = pin.getFrameJacobian(self.model, self.data, self._tip, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        rotation = self.data.oMf[self._base].rotation.T  # world -> base axes
        out = np.vstack((rotation @ jac[:3], rotation @ jac[3:]))
        return out[:, self._index]

    @property
    def total_mass_kg(self) -> float:
        return float(sum(self.model.inertias[j].mass for j in range(1, self.model.njoints)))


def urdf_report(profile) -> list[str]:
    """What `mrm-hil profile check` says of a profile's URDF: the chain, what was locked or taken as
    frames, the masses, and the gravity torques at the start pose beside the planar model's (which
    the host and emulator use so far)."""
    from mrm_hil.model import kinematics
    from mrm_hil.model.nominal import nominal_geometry

    chain = read_urdf_chain(profile.urdf_path, profile.urdf_joint_names, profile.arm.base_link, profile.arm.tip_link)
    arm = UrdfArm(chain)
    lines = [f"urdf: {chain.path}: {chain.base_link} -> " + " -> ".join(f"{j.name} ({j.child_link}, {j.mass_kg:g} kg)"
                                                                         for j in chain.joints) + f" -> {chain.tip_link}"]
    if chain.locked:
        lines.append(f"urdf: locked at 0 (no joint module drives them): {', '.join(chain.locked)}")
    if chain.fixed:
        lines.append(f"urdf: fixed joints (frames): {', '.join(chain.fixed)}")
    q0 = list(profile.arm.start_pose_rad)
    g_urdf = arm.gravity_torque(q0)
    g_planar = np.asarray(kinematics.gravity_torque(nominal_geometry(profile), q0))
    scale = max(1e-12, float(np.max(np.abs(g_planar))))
    lines.append(f"urdf: moving mass {arm.total_mass_kg:g} kg; gravity torques at the start pose "
                 + ", ".join(f"{v:+.4f}" for v in g_urdf) + " N·m (planar model: "
                 + ", ".join(f"{v:+.4f}" for v in g_planar) + f"; largest difference {np.max(np.abs(g_urdf - g_planar)) / scale:.1e} "
                 "of the largest)")
    return lines


def planar_urdf(name: str, lengths, masses, tips, joint_names, limits) -> str:
    """The URDF of a planar arm as the planar model describes it (tools/planar_urdf.py writes the
    shipped ones with it): each link a uniform rod (centre of mass at half its length, inertia
    m l^2 / 12 about it) with the point mass at its end, the joints revolute in the world's x-z plane
    (axis -y: a positive angle turns +x towards +z, up, as the planar model's counter-clockwise
    angle), a fixed "tip" frame at the last link's end."""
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
