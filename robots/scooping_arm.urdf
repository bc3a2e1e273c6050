<?xml version="1.0"?>
<!--
  4-DoF scooping arm, HEBI-like (Kuo et al., RA-L 2021, Sec. V-B, Fig. 3 right): base yaw (z),
  shoulder, elbow and wrist pitch (y), links about 0.3 m, a spoon with a shallow rectangular bowl
  at the tip.

  Single source of truth for Pinocchio (kinematics) and MuJoCo (scenes).
  World frame: z up, the table top at z = 0. The robot stands on a 0.25 m pedestal at the world
  origin; the shoulder axis is at z = 0.35 m. At q = 0 the arm is stretched horizontally along +x
  with the spoon's bowl opening upwards (+z); a positive shoulder/elbow/wrist angle turns the
  next link downwards (right-hand rotation about +y takes +x towards -z), so bowls on the table in
  front of the robot (x about 0.35-0.55 m) are reached with the arm pointing forward and down.

  Frames (link names) other code relies on (docs/design.md):
    spoon       the spoon body (handle + bowl), rigidly fixed to the wrist flange.
    spoon_bowl  centre of the bowl's floor (inner surface), z axis out of the bowl.

  Inertias are those of solid primitives about their centre of mass:
    box a x b x c (along x, y, z), mass m:  Ixx = m (b^2 + c^2) / 12, Iyy = m (a^2 + c^2) / 12,
                                             Izz = m (a^2 + b^2) / 12
    cylinder radius r, length h along z:     Ixx = Iyy = m (3 r^2 + h^2) / 12, Izz = m r^2 / 2
  Each link's mass includes a HEBI-X-sized actuator (0.3-0.5 kg) spread uniformly over the link.
-->
<robot name="scooping_arm">
  <!-- MuJoCo's URDF import: keep the fixed-joint bodies (pedestal, spoon, spoon_bowl) as separate
       bodies so that sites and sensors can be attached to them, and keep visual geometry. -->
  <mujoco>
    <compiler fusestatic="false" discardvisual="false" balanceinertia="false"/>
  </mujoco>

  <material name="grey"><color rgba="0.55 0.55 0.6 1"/></material>
  <material name="red"><color rgba="0.8 0.15 0.1 1"/></material>
  <material name="dark"><color rgba="0.15 0.15 0.15 1"/></material>
  <material name="steel"><color rgba="0.8 0.8 0.85 1"/></material>

  <link name="world"/>

  <!-- Pedestal: cylinder r = 0.06 m, h = 0.25 m standing on the table, m = 3 kg:
       Ixx = Iyy = 3 (3 0.06^2 + 0.25^2) / 12 = 1.8325e-2, Izz = 3 0.06^2 / 2 = 5.4e-3. -->
  <link name="pedestal">
    <inertial>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="1.8325e-2" ixy="0" ixz="0" iyy="1.8325e-2" iyz="0" izz="5.4e-3"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.25"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.25"/></geometry>
    </collision>
  </link>

  <joint name="pedestal_fixed" type="fixed">
    <parent link="world"/>
    <child link="pedestal"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <!-- Yaw link (base actuator and shoulder housing): box 0.1 x 0.1 x 0.1 m, m = 0.5 kg:
       Ixx = Iyy = Izz = 0.5 (0.1^2 + 0.1^2) / 12 = 8.333e-4. -->
  <link name="yaw_link">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="8.333e-4" ixy="0" ixz="0" iyy="8.333e-4" iyz="0" izz="8.333e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><box size="0.1 0.1 0.1"/></geometry>
      <material name="red"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><box size="0.1 0.1 0.1"/></geometry>
    </collision>
  </link>

  <joint name="base_yaw" type="revolute">
    <parent link="pedestal"/>
    <child link="yaw_link"/>
    <origin xyz="0 0 0.25" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="20.0" velocity="3.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <!-- Upper arm: box 0.3 x 0.05 x 0.05 m, m = 0.8 kg, centre at x = 0.15 m:
       Ixx = 0.8 (0.05^2 + 0.05^2) / 12 = 3.333e-4, Iyy = Izz = 0.8 (0.3^2 + 0.05^2) / 12 = 6.1667e-3. -->
  <link name="upper_arm">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="3.333e-4" ixy="0" ixz="0" iyy="6.1667e-3" iyz="0" izz="6.1667e-3"/>
    </inertial>
    <visual>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <geometry><box size="0.3 0.05 0.05"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <geometry><box size="0.3 0.05 0.05"/></geometry>
    </collision>
  </link>

  <joint name="shoulder" type="revolute">
    <parent link="yaw_link"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="40.0" velocity="2.0"/>
    <dynamics damping="1.0" friction="0.0"/>
  </joint>

  <!-- Forearm: box 0.3 x 0.05 x 0.05 m, m = 0.6 kg, centre at x = 0.15 m:
       Ixx = 0.6 (0.05^2 + 0.05^2) / 12 = 2.5e-4, Iyy = Izz = 0.6 (0.3^2 + 0.05^2) / 12 = 4.625e-3. -->
  <link name="forearm">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="2.5e-4" ixy="0" ixz="0" iyy="4.625e-3" iyz="0" izz="4.625e-3"/>
    </inertial>
    <visual>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <geometry><box size="0.3 0.05 0.05"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <geometry><box size="0.3 0.05 0.05"/></geometry>
    </collision>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" effort="20.0" velocity="3.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <!-- Wrist link (wrist actuator and flange): box 0.08 x 0.05 x 0.05 m, m = 0.35 kg, centre at
       x = 0.04 m: Ixx = 0.35 (0.05^2 + 0.05^2) / 12 = 1.4583e-4,
       Iyy = Izz = 0.35 (0.08^2 + 0.05^2) / 12 = 2.5958e-4. -->
  <link name="wrist_link">
    <inertial>
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <mass value="0.35"/>
      <inertia ixx="1.4583e-4" ixy="0" ixz="0" iyy="2.5958e-4" iyz="0" izz="2.5958e-4"/>
    </inertial>
    <visual>
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <geometry><box size="0.08 0.05 0.05"/></geometry>
      <material name="red"/>
    </visual>
    <collision>
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <geometry><box size="0.08 0.05 0.05"/></geometry>
    </collision>
  </link>

  <joint name="wrist" type="revolute">
    <parent link="forearm"/>
    <child link="wrist_link"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" effort="10.0" velocity="3.0"/>
    <dynamics damping="0.2" friction="0.0"/>
  </joint>

  <!-- Spoon: handle (box 0.14 x 0.015 x 0.005 m) and a shallow open bowl at x in [0.14, 0.21] m:
       floor 0.07 x 0.05 x 0.004 m with its top at z = 0, and four walls 0.015 m high.
       Mass 0.06 kg, inertia approximated by a uniform solid box over the bounding box
       0.21 x 0.05 x 0.019 m centred at (0.105, 0, 0.0055):
       Ixx = 0.06 (0.05^2 + 0.019^2) / 12 = 1.4305e-5, Iyy = 0.06 (0.21^2 + 0.019^2) / 12 = 2.22305e-4,
       Izz = 0.06 (0.21^2 + 0.05^2) / 12 = 2.33e-4. -->
  <link name="spoon">
    <inertial>
      <origin xyz="0.105 0 0.0055" rpy="0 0 0"/>
      <mass value="0.06"/>
      <inertia ixx="1.4305e-5" ixy="0" ixz="0" iyy="2.22305e-4" iyz="0" izz="2.33e-4"/>
    </inertial>
    <!-- handle -->
    <visual>
      <origin xyz="0.07 0 0.0025" rpy="0 0 0"/>
      <geometry><box size="0.14 0.015 0.005"/></geometry>
      <material name="steel"/>
    </visual>
    <collision>
      <origin xyz="0.07 0 0.0025" rpy="0 0 0"/>
      <geometry><box size="0.14 0.015 0.005"/></geometry>
    </collision>
    <!-- bowl floor -->
    <visual>
      <origin xyz="0.175 0 -0.002" rpy="0 0 0"/>
      <geometry><box size="0.07 0.05 0.004"/></geometry>
      <material name="steel"/>
    </visual>
    <collision>
      <origin xyz="0.175 0 -0.002" rpy="0 0 0"/>
      <geometry><box size="0.07 0.05 0.004"/></geometry>
    </collision>
    <!-- bowl back wall (handle side) -->
    <visual>
      <origin xyz="0.141 0 0.0075" rpy="0 0 0"/>
      <geometry><box size="0.002 0.05 0.015"/></geometry>
      <material name="steel"/>
    </visual>
    <collision>
      <origin xyz="0.141 0 0.0075" rpy="0 0 0"/>
      <geometry><box size="0.002 0.05 0.015"/></geometry>
    </collision>
    <!-- bowl front wall -->
    <visual>
      <origin xyz="0.209 0 0.0075" rpy="0 0 0"/>
      <geometry><box size="0.002 0.05 0.015"/></geometry>
      <material name="steel"/>
    </visual>
    <collision>
      <origin xyz="0.209 0 0.0075" rpy="0 0 0"/>
      <geometry><box size="0.002 0.05 0.015"/></geometry>
    </collision>
    <!-- bowl side walls -->
    <visual>
      <origin xyz="0.175 0.024 0.0075" rpy="0 0 0"/>
      <geometry><box size="0.07 0.002 0.015"/></geometry>
      <material name="steel"/>
    </visual>
    <collision>
      <origin xyz="0.175 0.024 0.0075" rpy="0 0 0"/>
      <geometry><box size="0.07 0.002 0.015"/></geometry>
    </collision>
    <visual>
      <origin xyz="0.175 -0.024 0.0075" rpy="0 0 0"/>
      <geometry><box size="0.07 0.002 0.015"/></geometry>
      <material name="steel"/>
    </visual>
    <collision>
      <origin xyz="0.175 -0.024 0.0075" rpy="0 0 0"/>
      <geometry><box size="0.07 0.002 0.015"/></geometry>
    </collision>
  </link>

  <joint name="spoon_mount" type="fixed">
    <parent link="wrist_link"/>
    <child link="spoon"/>
    <origin xyz="0.08 0 0" rpy="0 0 0"/>
  </joint>

  <!-- Spoon bowl centre: a frame only. A tiny mass (1 g point-like sphere r = 0.005 m:
       I = 2 m r^2 / 5 = 1.0e-8) keeps MuJoCo's compiler from rejecting a massless body. -->
  <link name="spoon_bowl">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1.0e-8" ixy="0" ixz="0" iyy="1.0e-8" iyz="0" izz="1.0e-8"/>
    </inertial>
  </link>

  <joint name="spoon_bowl_joint" type="fixed">
    <parent link="spoon"/>
    <child link="spoon_bowl"/>
    <origin xyz="0.175 0 0" rpy="0 0 0"/>
  </joint>
</robot>
