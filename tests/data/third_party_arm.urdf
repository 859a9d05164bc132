<?xml version="1.0"?>
<!-- An arm described the way vendors' URDFs are (written for the tests in that form, not copied):
     a world link and a fixed mounting joint, visual and collision meshes that are never read, a
     fixed flange, a two-finger gripper whose second finger mimics the first, and a camera on a pan
     joint beside the chain. Two revolute joints in the x-z plane move it, like mrm2's (axis -y);
     the gripper's mass hangs at the flange, the end of link 2. -->
<robot name="vendor_arm">
  <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>
  <link name="world"/>
  <joint name="mount" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="base_link">
    <inertial><origin xyz="0 0 -0.05"/><mass value="3.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><geometry><mesh filename="package://vendor_arm_description/meshes/base.dae"/></geometry><material name="grey"/></visual>
    <collision><geometry><mesh filename="package://vendor_arm_description/meshes/base.stl"/></geometry></collision>
  </link>
  <joint name="joint_a1" type="revolute">
    <parent link="base_link"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.1" upper="3.1" effort="80" velocity="2.0"/>
    <dynamics damping="0.1" friction="0.2"/>
  </joint>
  <link name="upper_arm">
    <inertial><origin xyz="0.2 0 0" rpy="0 0 0"/><mass value="2.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.0333333333333333" iyz="0" izz="0.0333333333333333"/></inertial>
    <visual><geometry><mesh filename="package://vendor_arm_description/meshes/upper_arm.dae" scale="0.001 0.001 0.001"/></geometry></visual>
  </link>
  <joint name="joint_a2" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.8" upper="2.8" effort="40" velocity="2.5"/>
  </joint>
  <link name="forearm">
    <inertial><origin xyz="0.175 0 0" rpy="0 0 0"/><mass value="1.2"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.01225" iyz="0" izz="0.01225"/></inertial>
    <visual><geometry><mesh filename="package://vendor_arm_description/meshes/forearm.dae"/></geometry></visual>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="forearm"/>
    <child link="flange"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
  </joint>
  <link name="flange"/>
  <joint name="gripper_mount" type="fixed">
    <parent link="flange"/>
    <child link="gripper_base"/>
    <origin xyz="0 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
  <link name="gripper_base">
    <inertial><origin xyz="0 0 0"/><mass value="0.4"/><inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0002"/></inertial>
    <visual><geometry><mesh filename="package://vendor_gripper/meshes/base.stl"/></geometry></visual>
  </link>
  <joint name="finger_left_joint" type="prismatic">
    <parent link="gripper_base"/>
    <child link="finger_left"/>
    <origin xyz="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.1"/>
  </joint>
  <link name="finger_left">
    <inertial><origin xyz="0 0 0"/><mass value="0.05"/><inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>
  </link>
  <joint name="finger_right_joint" type="prismatic">
    <parent link="gripper_base"/>
    <child link="finger_right"/>
    <origin xyz="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.1"/>
    <mimic joint="finger_left_joint" multiplier="1" offset="0"/>
  </joint>
  <link name="finger_right">
    <inertial><origin xyz="0 0 0"/><mass value="0.05"/><inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>
  </link>
  <joint name="camera_pan" type="revolute">
    <parent link="base_link"/>
    <child link="camera"/>
    <origin xyz="0 0.1 0.05"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <link name="camera">
    <inertial><origin xyz="0 0 0"/><mass value="0.2"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
  </link>
</robot>
