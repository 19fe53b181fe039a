<?xml version="1.0"?>
<!--
  A UR5-class 6R arm on a 2 m linear track: 7 joints, the track first (prismatic along the
  world x axis), one degree of redundancy for a position-and-orientation task.

  Kinematics of the arm: the UR5's standard Denavit-Hartenberg parameters as Universal Robots
  publishes them ("DH parameters for calculations of kinematics and dynamics", UR support
  article; the same table as roboticstoolbox-python's models.DH.UR5):
      joint  d (m)      a (m)      alpha (rad)
      1      0.089159   0          pi/2
      2      0          -0.425     0
      3      0          -0.39225   0
      4      0.10915    0          pi/2
      5      0.09465    0          -pi/2
      6      0.0823     0          0
  written here as URDF placements: standard DH link i is Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i),
  so joint i+1's <origin> is xyz (a_i, 0, d_i), rpy (alpha_i, 0, 0) and every revolute axis is
  z; the last link's Tz(d_6) is the fixed joint to tool0 (the flange). Numbers are facts, written
  by hand from that table (no file copied).
  Limits: +-360 deg (+-2 pi rad) per joint and 180 deg/s (pi rad/s) per joint, the UR5 (CB3)
  data sheet's; efforts 150 N m (joints 1-3) and 28 N m (wrist), as ur_description's ur5.urdf.
  Assumptions (no source): the track's travel 0 .. 2 m along x, speed 1 m/s, force 1000 N; the
  arm's base 0.2 m above the track's frame (a carriage plate). URDF gives no rotor inertia or
  moving mass (the configuration file's I_r).
-->
<robot name="ur5_on_rail">
  <link name="world"/>
  <link name="carriage"/>
  <link name="base_link"/>
  <link name="shoulder_link"/>
  <link name="upper_arm_link"/>
  <link name="forearm_link"/>
  <link name="wrist_1_link"/>
  <link name="wrist_2_link"/>
  <link name="wrist_3_link"/>
  <link name="tool0"/>

  <joint name="rail" type="prismatic">
    <parent link="world"/>
    <child link="carriage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0.0" upper="2.0" velocity="1.0" effort="1000.0"/>
  </joint>
  <joint name="carriage_plate" type="fixed">
    <parent link="carriage"/>
    <child link="base_link"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
  </joint>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="150.0"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0.089159" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="150.0"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="150.0"/>
  </joint>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.39225 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="28.0"/>
  </joint>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0 0 0.10915" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="28.0"/>
  </joint>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0 0 0.09465" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="28.0"/>
  </joint>
  <joint name="flange" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="tool0"/>
    <origin xyz="0 0 0.0823" rpy="0 0 0"/>
  </joint>
</robot>
