<?xml version="1.0"?>
<!-- KUKA LBR iiwa 14 R820: the kinematic elements of ROS-Industrial kuka_lbr_iiwa_support (kuka_experimental) as shipped in rtb-data 2.0.0, expanded with xacrodoc; visual and collision elements removed. Apache-2.0: see LICENSE-Apache-2.0 and NOTICE-kuka_experimental. -->
<robot name="kuka_lbr_iiwa_14_r820">
  <link name="base_link">
    </link>
  <link name="link_1">
    </link>
  <link name="link_2">
    </link>
  <link name="link_3">
    </link>
  <link name="link_4">
    </link>
  <link name="link_5">
    </link>
  <link name="link_6">
    </link>
  <link name="link_7">
    </link>
  <link name="tool0" />
  <joint name="joint_a1" type="revolute">
    <origin rpy="0 0 0" xyz="0 0 0" />
    <parent link="base_link" />
    <child link="link_1" />
    <axis xyz="0 0 1" />
    <limit effort="0" lower="-2.9668" upper="2.9668" velocity="1.4834" />
  </joint>
  <joint name="joint_a2" type="revolute">
    <origin rpy="0 0 0" xyz="-0.00043624 0 0.36" />
    <parent link="link_1" />
    <child link="link_2" />
    <axis xyz="0 1 0" />
    <limit effort="0" lower="-2.0942" upper="2.0942" velocity="1.4834" />
  </joint>
  <joint name="joint_a3" type="revolute">
    <origin rpy="0 0 0" xyz="0 0 0" />
    <parent link="link_2" />
    <child link="link_3" />
    <axis xyz="0 0 1" />
    <limit effort="0" lower="-2.9668" upper="2.9668" velocity="1.7452" />
  </joint>
  <joint name="joint_a4" type="revolute">
    <origin rpy="0 0 0" xyz="0.00043624 0 0.42" />
    <parent link="link_3" />
    <child link="link_4" />
    <axis xyz="0 -1 0" />
    <limit effort="0" lower="-2.0942" upper="2.0942" velocity="1.3089" />
  </joint>
  <joint name="joint_a5" type="revolute">
    <origin rpy="0 0 0" xyz="0 0 0" />
    <parent link="link_4" />
    <child link="link_5" />
    <axis xyz="0 0 1" />
    <limit effort="0" lower="-2.9668" upper="2.9668" velocity="2.2688" />
  </joint>
  <joint name="joint_a6" type="revolute">
    <origin rpy="0 0 0" xyz="0 0 0.4" />
    <parent link="link_5" />
    <child link="link_6" />
    <axis xyz="0 1 0" />
    <limit effort="0" lower="-2.0942" upper="2.0942" velocity="2.356" />
  </joint>
  <joint name="joint_a7" type="revolute">
    <origin rpy="0 0 0" xyz="0 0 0" />
    <parent link="link_6" />
    <child link="link_7" />
    <axis xyz="0 0 1" />
    <limit effort="0" lower="-3.0541" upper="3.0541" velocity="2.356" />
  </joint>
  <joint name="joint_a7-tool0" type="fixed">
    <origin rpy="0 0 0" xyz="0 0 0.126" />
    <parent link="link_7" />
    <child link="tool0" />
    <axis xyz="0 0 0" />
  </joint>
  <link name="base" />
  <joint name="base_link-base" type="fixed">
    <origin rpy="0 0 0" xyz="0 0 0" />
    <parent link="base_link" />
    <child link="base" />
  </joint>
</robot>
