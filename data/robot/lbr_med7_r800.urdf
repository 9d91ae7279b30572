<?xml version="1.0"?>
<!--
  KUKA LBR Med 7 R800 with the rbus probe holder and a linear probe (Siemens VF13-5-like).
  The one robot description of rbus: pinocchio (acquisition/robot_model.py) and MuJoCo
  (acquisition/scene.py) both load this file, so their kinematics and dynamics cannot drift.

  Sources of the numbers
  - Kinematics (KUKA LBR Med 7 R800 data sheet / LBR iiwa 7 R800 spec): link offsets 0.34 / 0.40 / 0.40 /
    0.126 m along z (0.1475 + 0.1925, 0.2075 + 0.1925, 0.2075 + 0.1925, 0.091 + 0.035 to the flange);
    axes z, y, z, -y, z, y, z. Every joint frame lies on the arm's centre line here; the zero configuration
    is the arm stretched straight up.
  - Limits (data sheet): position +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg; velocity 98, 98, 100,
    130, 140, 180, 180 deg/s; torque 176, 176, 110, 110, 110, 40, 40 N m.
  - Link masses, centres of mass and inertias: the public med7 model of lbr-stack/lbr_fri_ros2_stack
    (lbr_description/urdf/med7/med7_description.xacro, extracted from CAD with fusion2urdf). That model places
    some joint frames 10.5 mm / 70.7 mm off the centre line along the joint axis (the offsets cancel); the
    centres of mass below are shifted by those offsets into the on-axis frames used here
    (link_2: -0.0105, link_4: +0.0105, link_6: -0.0707 in y). Inertias are about the centre of mass, axes of
    the link frame, as in the source. Total arm mass 25.5 kg (data sheet: about 25.5 kg).
  - Reflected rotor inertia (<rotor_inertia> in each joint, kg m^2, read by rbus for pinocchio's
    model.armature and MuJoCo's dof_armature): not published by KUKA. These are order-of-magnitude estimates
    of harmonic-drive reflected motor inertia (ratio ~100-160 times a rotor inertia of a few 1e-5 kg m^2)
    so that the simulated distal joints are not lighter than a real drive; an assumption, not a measurement.
  - End effector (probe holder + probe), link "probe_holder": the paper's end-effector CAD is not public.
    Assumed: a 45 mm adapter and a 155 mm probe on the flange axis, together 0.50 kg, centre of mass 90 mm
    from the flange, inertia of a 60 x 40 x 180 mm box. flange_T_probe: probe face centre 0.200 m along the
    flange z axis, probe axes parallel to the flange axes (x along the array, z along the beam).
  Visual/collision shapes are plain cylinders (no meshes); rbus computes probe-tissue contact itself and
  disables MuJoCo contacts for the arm.
-->
<robot name="lbr_med7_r800">
  <mujoco>
    <compiler fusestatic="false" discardvisual="true" angle="radian"/>
  </mujoco>

  <link name="link_0">
    <inertial>
      <origin xyz="-0.001896 0.0 0.076263" rpy="0 0 0"/>
      <mass value="7.143112"/>
      <inertia ixx="0.038694" ixy="0.0" ixz="-0.000686" iyy="0.039461" iyz="0.0" izz="0.054387"/>
    </inertial>
    <collision><origin xyz="0 0 0.0737" rpy="0 0 0"/><geometry><cylinder radius="0.09" length="0.1475"/></geometry></collision>
  </link>

  <joint name="A1" type="revolute">
    <origin xyz="0 0 0.1475" rpy="0 0 0"/>
    <parent link="link_0"/><child link="link_1"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597" upper="2.9670597" velocity="1.7104227" effort="176"/>
    <rotor_inertia value="0.30"/>
  </joint>
  <link name="link_1">
    <inertial>
      <origin xyz="0.0 -0.034819 0.123299" rpy="0 0 0"/>
      <mass value="3.271499"/>
      <inertia ixx="0.020611" ixy="0.0" ixz="0.0" iyy="0.019667" iyz="0.00366" izz="0.00729"/>
    </inertial>
    <collision><origin xyz="0 0 0.0962" rpy="0 0 0"/><geometry><cylinder radius="0.07" length="0.1925"/></geometry></collision>
  </link>

  <joint name="A2" type="revolute">
    <origin xyz="0 0 0.1925" rpy="0 0 0"/>
    <parent link="link_1"/><child link="link_2"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0943951" upper="2.0943951" velocity="1.7104227" effort="176"/>
    <rotor_inertia value="0.30"/>
  </joint>
  <link name="link_2">
    <inertial>
      <origin xyz="0.0 0.029293 0.086944" rpy="0 0 0"/>
      <mass value="3.886413"/>
      <inertia ixx="0.030552" ixy="0.0" ixz="0.0" iyy="0.028995" iyz="0.005676" izz="0.009317"/>
    </inertial>
    <collision><origin xyz="0 0 0.1037" rpy="0 0 0"/><geometry><cylinder radius="0.07" length="0.2075"/></geometry></collision>
  </link>

  <joint name="A3" type="revolute">
    <origin xyz="0 0 0.2075" rpy="0 0 0"/>
    <parent link="link_2"/><child link="link_3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597" upper="2.9670597" velocity="1.7453293" effort="110"/>
    <rotor_inertia value="0.15"/>
  </joint>
  <link name="link_3">
    <inertial>
      <origin xyz="0.0 0.034819 0.123299" rpy="0 0 0"/>
      <mass value="3.271499"/>
      <inertia ixx="0.020611" ixy="0.0" ixz="0.0" iyy="0.019667" iyz="-0.00366" izz="0.00729"/>
    </inertial>
    <collision><origin xyz="0 0 0.0962" rpy="0 0 0"/><geometry><cylinder radius="0.065" length="0.1925"/></geometry></collision>
  </link>

  <joint name="A4" type="revolute">
    <origin xyz="0 0 0.1925" rpy="0 0 0"/>
    <parent link="link_3"/><child link="link_4"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.0943951" upper="2.0943951" velocity="2.2689280" effort="110"/>
    <rotor_inertia value="0.15"/>
  </joint>
  <link name="link_4">
    <inertial>
      <origin xyz="0.0 -0.029293 0.086944" rpy="0 0 0"/>
      <mass value="3.886411"/>
      <inertia ixx="0.030547" ixy="0.0" ixz="0.0" iyy="0.028993" iyz="-0.005676" izz="0.009313"/>
    </inertial>
    <collision><origin xyz="0 0 0.1037" rpy="0 0 0"/><geometry><cylinder radius="0.065" length="0.2075"/></geometry></collision>
  </link>

  <joint name="A5" type="revolute">
    <origin xyz="0 0 0.2075" rpy="0 0 0"/>
    <parent link="link_4"/><child link="link_5"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597" upper="2.9670597" velocity="2.4434610" effort="110"/>
    <rotor_inertia value="0.10"/>
  </joint>
  <link name="link_5">
    <inertial>
      <origin xyz="0.0 -0.029824 0.076267" rpy="0 0 0"/>
      <mass value="1.474048"/>
      <inertia ixx="0.008179" ixy="0.0" ixz="0.0" iyy="0.006879" iyz="0.002704" izz="0.003709"/>
    </inertial>
    <collision><origin xyz="0 0 0.0962" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.1925"/></geometry></collision>
  </link>

  <joint name="A6" type="revolute">
    <origin xyz="0 0 0.1925" rpy="0 0 0"/>
    <parent link="link_5"/><child link="link_6"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0943951" upper="2.0943951" velocity="3.1415927" effort="40"/>
    <rotor_inertia value="0.05"/>
  </joint>
  <link name="link_6">
    <inertial>
      <origin xyz="-0.000001 0.00032 0.004953" rpy="0 0 0"/>
      <mass value="2.316911"/>
      <inertia ixx="0.006813" ixy="0.0" ixz="0.0" iyy="0.006559" iyz="0.0003" izz="0.004462"/>
    </inertial>
    <collision><origin xyz="0 0 0.0455" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.091"/></geometry></collision>
  </link>

  <joint name="A7" type="revolute">
    <origin xyz="0 0 0.091" rpy="0 0 0"/>
    <parent link="link_6"/><child link="link_7"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0543262" upper="3.0543262" velocity="3.1415927" effort="40"/>
    <rotor_inertia value="0.05"/>
  </joint>
  <link name="link_7">
    <inertial>
      <origin xyz="0.000003 -0.000002 0.013782" rpy="0 0 0"/>
      <mass value="0.250108"/>
      <inertia ixx="0.000165" ixy="0.0" ixz="0.0" iyy="0.000165" iyz="0.0" izz="0.000288"/>
    </inertial>
    <collision><origin xyz="0 0 0.0175" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.035"/></geometry></collision>
  </link>

  <joint name="flange_joint" type="fixed">
    <origin xyz="0 0 0.035" rpy="0 0 0"/>
    <parent link="link_7"/><child link="flange"/>
  </joint>
  <link name="flange">
    <!-- a tiny mass so MuJoCo keeps the frame as a body; pinocchio merges it into link_7 either way -->
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-8" ixy="0" ixz="0" iyy="1e-8" iyz="0" izz="1e-8"/>
    </inertial>
  </link>

  <joint name="probe_holder_joint" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <parent link="flange"/><child link="probe_holder"/>
  </joint>
  <link name="probe_holder">
    <!-- 0.50 kg box 60 x 40 x 180 mm: ixx = m (0.04^2 + 0.18^2) / 12, iyy = m (0.06^2 + 0.18^2) / 12,
         izz = m (0.06^2 + 0.04^2) / 12 -->
    <inertial>
      <origin xyz="0 0 0.090" rpy="0 0 0"/>
      <mass value="0.50"/>
      <inertia ixx="0.0014167" ixy="0" ixz="0" iyy="0.0015" iyz="0" izz="0.00021667"/>
    </inertial>
    <collision><origin xyz="0 0 0.100" rpy="0 0 0"/><geometry><box size="0.045 0.015 0.200"/></geometry></collision>
  </link>

  <joint name="probe_joint" type="fixed">
    <origin xyz="0 0 0.200" rpy="0 0 0"/>
    <parent link="probe_holder"/><child link="probe"/>
  </joint>
  <link name="probe">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-8" ixy="0" ixz="0" iyy="1e-8" iyz="0" izz="1e-8"/>
    </inertial>
  </link>
</robot>
