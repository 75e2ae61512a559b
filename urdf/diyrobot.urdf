<?xml version="1.0"?>
<!-- DIYRobot: a 14-DoF bimanual arm on a table. Derivation: urdf/README.md.
     Joint order of every action/state vector: kinrt_edge/joints.py (JOINT_NAMES).
     Gripper command joints (left_gripper, right_gripper) are each finger's travel in metres
     from closed; the finger gap is 2*q (+3 mm). The second finger mimics the first. -->
<robot name="diyrobot">
  <material name="printed"><color rgba="0.92 0.92 0.90 1"/></material>
  <material name="motor"><color rgba="0.15 0.15 0.17 1"/></material>
  <material name="pad"><color rgba="0.25 0.25 0.28 1"/></material>
  <material name="table"><color rgba="0.55 0.42 0.30 1"/></material>
  <link name="table">
    <inertial>
      <origin xyz="0.25 0 -0.02" rpy="0 0 0"/>
      <mass value="20"/>
      <inertia ixx="3.26933" ixy="0" ixz="0" iyy="1.35267" iyz="0" izz="4.61667"/>
    </inertial>
    <visual>
      <origin xyz="0.25 0 -0.02" rpy="0 0 0"/>
      <geometry><box size="0.9 1.4 0.04"/></geometry>
      <material name="table"/>
    </visual>
    <collision>
      <origin xyz="0.25 0 -0.02" rpy="0 0 0"/>
      <geometry><box size="0.9 1.4 0.04"/></geometry>
    </collision>
  </link>
  <link name="left_base_link">
    <inertial>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="0.00057875" ixy="0" ixz="0" iyy="0.00057875" iyz="0" izz="0.0009075"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.05"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.05"/></geometry>
    </collision>
  </link>
  <joint name="left_mount" type="fixed">
    <parent link="table"/>
    <child link="left_base_link"/>
    <origin xyz="0 0.28 0" rpy="0 0 0"/>
  </joint>
  <link name="left_link1">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.45"/>
      <inertia ixx="0.000362812" ixy="0" ixz="0" iyy="0.000362812" iyz="0" izz="0.000455625"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.06"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.06"/></geometry>
    </collision>
  </link>
  <joint name="left_joint1" type="revolute">
    <parent link="left_base_link"/>
    <child link="left_link1"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6" upper="2.6" effort="27" velocity="3"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="left_link2">
    <inertial>
      <origin xyz="0 0 0.088672" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.00406867" ixy="0" ixz="0" iyy="0.00406694" iyz="0" izz="0.000321946"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.04" length="0.07"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.04" length="0.07"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.1425" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.205"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.1425" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.205"/></geometry>
    </collision>
  </link>
  <joint name="left_joint2" type="revolute">
    <parent link="left_link1"/>
    <child link="left_link2"/>
    <origin xyz="0 0 0.07" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.57" upper="1.9" effort="27" velocity="3"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="left_link3">
    <inertial>
      <origin xyz="0 0 0.0383768" rpy="0 0 0"/>
      <mass value="0.38"/>
      <inertia ixx="0.000942411" ixy="0" ixz="0" iyy="0.000933096" iyz="0" izz="0.000198227"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.035" length="0.065"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.035" length="0.065"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.0825" rpy="0 0 0"/>
      <geometry><cylinder radius="0.027" length="0.095"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0825" rpy="0 0 0"/>
      <geometry><cylinder radius="0.027" length="0.095"/></geometry>
    </collision>
  </link>
  <joint name="left_joint3" type="revolute">
    <parent link="left_link2"/>
    <child link="left_link3"/>
    <origin xyz="0 0 0.28" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="2.7" effort="27" velocity="3"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="left_link4">
    <inertial>
      <origin xyz="0 0 0.0525" rpy="0 0 0"/>
      <mass value="0.32"/>
      <inertia ixx="0.00035232" ixy="0" ixz="0" iyy="0.00035232" iyz="0" izz="0.00011664"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0525" rpy="0 0 0"/>
      <geometry><cylinder radius="0.027" length="0.105"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0525" rpy="0 0 0"/>
      <geometry><cylinder radius="0.027" length="0.105"/></geometry>
    </collision>
  </link>
  <joint name="left_joint4" type="revolute">
    <parent link="left_link3"/>
    <child link="left_link4"/>
    <origin xyz="0 0 0.13" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="9" velocity="4"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="left_link5">
    <inertial>
      <origin xyz="0 0 0.00885804" rpy="0 0 0"/>
      <mass value="0.25"/>
      <inertia ixx="0.000163794" ixy="0" ixz="0" iyy="0.000152958" iyz="0" izz="0.000102931"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.028" length="0.055"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.028" length="0.055"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.039" rpy="0 0 0"/>
      <geometry><cylinder radius="0.024" length="0.022"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.039" rpy="0 0 0"/>
      <geometry><cylinder radius="0.024" length="0.022"/></geometry>
    </collision>
  </link>
  <joint name="left_joint5" type="revolute">
    <parent link="left_link4"/>
    <child link="left_link5"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.9" upper="1.9" effort="9" velocity="4"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="left_link6">
    <inertial>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0002725" ixy="0" ixz="0" iyy="5.3125e-05" iyz="0" izz="0.000280625"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <geometry><box size="0.035 0.1 0.03"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <geometry><box size="0.035 0.1 0.03"/></geometry>
    </collision>
  </link>
  <joint name="left_joint6" type="revolute">
    <parent link="left_link5"/>
    <child link="left_link6"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" effort="9" velocity="4"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="left_finger_a">
    <inertial>
      <origin xyz="0 0.0065 0.025" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="6.5e-06" ixy="0" ixz="0" iyy="7.46e-06" iyz="0" izz="1.46e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0.0065 0.025" rpy="0 0 0"/>
      <geometry><box size="0.022 0.01 0.05"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 0.0065 0.025" rpy="0 0 0"/>
      <geometry><box size="0.022 0.01 0.05"/></geometry>
    </collision>
  </link>
  <link name="left_finger_b">
    <inertial>
      <origin xyz="0 -0.0065 0.025" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="6.5e-06" ixy="0" ixz="0" iyy="7.46e-06" iyz="0" izz="1.46e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.0065 0.025" rpy="0 0 0"/>
      <geometry><box size="0.022 0.01 0.05"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 -0.0065 0.025" rpy="0 0 0"/>
      <geometry><box size="0.022 0.01 0.05"/></geometry>
    </collision>
  </link>
  <joint name="left_gripper" type="prismatic">
    <parent link="left_link6"/>
    <child link="left_finger_a"/>
    <origin xyz="0 0 0.03" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="30" velocity="0.15"/>
    <dynamics damping="1" friction="0"/>
  </joint>
  <joint name="left_gripper_mimic" type="prismatic">
    <parent link="left_link6"/>
    <child link="left_finger_b"/>
    <origin xyz="0 0 0.03" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" effort="30" velocity="0.15"/>
    <dynamics damping="1" friction="0"/>
    <mimic joint="left_gripper" multiplier="1" offset="0"/>
  </joint>
  <link name="left_ee"/>
  <joint name="left_ee_fixed" type="fixed">
    <parent link="left_link6"/>
    <child link="left_ee"/>
    <origin xyz="0 0 0.07" rpy="0 0 0"/>
  </joint>
  <link name="right_base_link">
    <inertial>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="0.00057875" ixy="0" ixz="0" iyy="0.00057875" iyz="0" izz="0.0009075"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.05"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.05"/></geometry>
    </collision>
  </link>
  <joint name="right_mount" type="fixed">
    <parent link="table"/>
    <child link="right_base_link"/>
    <origin xyz="0 -0.28 0" rpy="0 0 0"/>
  </joint>
  <link name="right_link1">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.45"/>
      <inertia ixx="0.000362812" ixy="0" ixz="0" iyy="0.000362812" iyz="0" izz="0.000455625"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.06"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.06"/></geometry>
    </collision>
  </link>
  <joint name="right_joint1" type="revolute">
    <parent link="right_base_link"/>
    <child link="right_link1"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6" upper="2.6" effort="27" velocity="3"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="right_link2">
    <inertial>
      <origin xyz="0 0 0.088672" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.00406867" ixy="0" ixz="0" iyy="0.00406694" iyz="0" izz="0.000321946"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.04" length="0.07"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.04" length="0.07"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.1425" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.205"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.1425" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.205"/></geometry>
    </collision>
  </link>
  <joint name="right_joint2" type="revolute">
    <parent link="right_link1"/>
    <child link="right_link2"/>
    <origin xyz="0 0 0.07" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.57" upper="1.9" effort="27" velocity="3"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="right_link3">
    <inertial>
      <origin xyz="0 0 0.0383768" rpy="0 0 0"/>
      <mass value="0.38"/>
      <inertia ixx="0.000942411" ixy="0" ixz="0" iyy="0.000933096" iyz="0" izz="0.000198227"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.035" length="0.065"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.035" length="0.065"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.0825" rpy="0 0 0"/>
      <geometry><cylinder radius="0.027" length="0.095"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0825" rpy="0 0 0"/>
      <geometry><cylinder radius="0.027" length="0.095"/></geometry>
    </collision>
  </link>
  <joint name="right_joint3" type="revolute">
    <parent link="right_link2"/>
    <child link="right_link3"/>
    <origin xyz="0 0 0.28" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="2.7" effort="27" velocity="3"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="right_link4">
    <inertial>
      <origin xyz="0 0 0.0525" rpy="0 0 0"/>
      <mass value="0.32"/>
      <inertia ixx="0.00035232" ixy="0" ixz="0" iyy="0.00035232" iyz="0" izz="0.00011664"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0525" rpy="0 0 0"/>
      <geometry><cylinder radius="0.027" length="0.105"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0525" rpy="0 0 0"/>
      <geometry><cylinder radius="0.027" length="0.105"/></geometry>
    </collision>
  </link>
  <joint name="right_joint4" type="revolute">
    <parent link="right_link3"/>
    <child link="right_link4"/>
    <origin xyz="0 0 0.13" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="9" velocity="4"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="right_link5">
    <inertial>
      <origin xyz="0 0 0.00885804" rpy="0 0 0"/>
      <mass value="0.25"/>
      <inertia ixx="0.000163794" ixy="0" ixz="0" iyy="0.000152958" iyz="0" izz="0.000102931"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.028" length="0.055"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.028" length="0.055"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.039" rpy="0 0 0"/>
      <geometry><cylinder radius="0.024" length="0.022"/></geometry>
      <material name="printed"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.039" rpy="0 0 0"/>
      <geometry><cylinder radius="0.024" length="0.022"/></geometry>
    </collision>
  </link>
  <joint name="right_joint5" type="revolute">
    <parent link="right_link4"/>
    <child link="right_link5"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.9" upper="1.9" effort="9" velocity="4"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="right_link6">
    <inertial>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0002725" ixy="0" ixz="0" iyy="5.3125e-05" iyz="0" izz="0.000280625"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <geometry><box size="0.035 0.1 0.03"/></geometry>
      <material name="motor"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <geometry><box size="0.035 0.1 0.03"/></geometry>
    </collision>
  </link>
  <joint name="right_joint6" type="revolute">
    <parent link="right_link5"/>
    <child link="right_link6"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" effort="9" velocity="4"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <link name="right_finger_a">
    <inertial>
      <origin xyz="0 0.0065 0.025" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="6.5e-06" ixy="0" ixz="0" iyy="7.46e-06" iyz="0" izz="1.46e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0.0065 0.025" rpy="0 0 0"/>
      <geometry><box size="0.022 0.01 0.05"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 0.0065 0.025" rpy="0 0 0"/>
      <geometry><box size="0.022 0.01 0.05"/></geometry>
    </collision>
  </link>
  <link name="right_finger_b">
    <inertial>
      <origin xyz="0 -0.0065 0.025" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="6.5e-06" ixy="0" ixz="0" iyy="7.46e-06" iyz="0" izz="1.46e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.0065 0.025" rpy="0 0 0"/>
      <geometry><box size="0.022 0.01 0.05"/></geometry>
      <material name="pad"/>
    </visual>
    <collision>
      <origin xyz="0 -0.0065 0.025" rpy="0 0 0"/>
      <geometry><box size="0.022 0.01 0.05"/></geometry>
    </collision>
  </link>
  <joint name="right_gripper" type="prismatic">
    <parent link="right_link6"/>
    <child link="right_finger_a"/>
    <origin xyz="0 0 0.03" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="30" velocity="0.15"/>
    <dynamics damping="1" friction="0"/>
  </joint>
  <joint name="right_gripper_mimic" type="prismatic">
    <parent link="right_link6"/>
    <child link="right_finger_b"/>
    <origin xyz="0 0 0.03" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" effort="30" velocity="0.15"/>
    <dynamics damping="1" friction="0"/>
    <mimic joint="right_gripper" multiplier="1" offset="0"/>
  </joint>
  <link name="right_ee"/>
  <joint name="right_ee_fixed" type="fixed">
    <parent link="right_link6"/>
    <child link="right_ee"/>
    <origin xyz="0 0 0.07" rpy="0 0 0"/>
  </joint>
</robot>
