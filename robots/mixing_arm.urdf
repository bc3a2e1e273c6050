<?xml version="1.0"?>
<!--
  2-DoF mixing arm of Kuo et al. (RA-L 2021), Sec. V-A: a horizontal two-link arm, 0.65 m in all
  (0.35 m + 0.30 m), a force/torque sensor at the tip of link 2 and a vertical stick 0.5 m long and
  0.02 m in diameter hanging down from it.

  Single source of truth for Pinocchio (kinematics) and MuJoCo (scenes).
  World frame: z up. Both joint axes are vertical (+z), the arm plane is z = 0.6 m, so at any
  configuration the stick tip (frame stick_tip) is at z = 0.1 m. At q = 0 the arm points along +x.

  Frames (link names) other code relies on (docs/design.md):
    ft_sensor  the sensor's measuring frame at the tip of link 2 (z = 0.6 m); the stick hangs from it.
    stick      body of the stick; its origin coincides with ft_sensor, so a MuJoCo force/torque
               sensor on a site there measures the stick's interaction with the arm.
    stick_tip  lower end of the stick (z = 0.1 m).

  Inertias are those of solid primitives about their centre of mass:
    box a x b x c (along x, y, z), mass m:  Ixx = m (b^2 + c^2) / 12, Iyy = m (a^2 + c^2) / 12,
                                             Izz = m (a^2 + b^2) / 12
    cylinder radius r, length h along z:     Ixx = Iyy = m (3 r^2 + h^2) / 12, Izz = m r^2 / 2
  Masses are plausible for an aluminium link with a HEBI-X5-sized actuator (about 0.3 kg) folded
  into each link's uniform mass.
-->
<robot name="mixing_arm">
  <!-- MuJoCo's URDF import: keep fixed-joint bodies (ft_sensor, stick, stick_tip) as separate
       bodies so that sites and sensors can be attached to them, and keep visual geometry. -->
  <mujoco>
    <compiler fusestatic="false" discardvisual="false" balanceinertia="false"/>
  </mujoco>

  <material name="grey"><color rgba="0.55 0.55 0.6 1"/></material>
  <material name="red"><color rgba="0.8 0.15 0.1 1"/></material>
  <material name="dark"><color rgba="0.15 0.15 0.15 1"/></material>
  <material name="wood"><color rgba="0.76 0.6 0.42 1"/></material>

  <link name="world"/>

  <!-- Base actuator housing above the arm plane, mounted to a frame overhead; joint1's axis is its
       axis. Cylinder r = 0.04 m, h = 0.08 m, m = 0.5 kg:
       Ixx = Iyy = 0.5 (3 0.04^2 + 0.08^2) / 12 = 6.667e-4, Izz = 0.5 0.04^2 / 2 = 4.0e-4. -->
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="6.667e-4" ixy="0" ixz="0" iyy="6.667e-4" iyz="0" izz="4.0e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.08"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.08"/></geometry>
    </collision>
  </link>

  <joint name="base_fixed" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 0.6" rpy="0 0 0"/>
  </joint>

  <!-- Link 1: box 0.35 x 0.05 x 0.04 m, m = 0.6 kg, centre at x = 0.175 m:
       Ixx = 0.6 (0.05^2 + 0.04^2) / 12 = 2.05e-4, Iyy = 0.6 (0.35^2 + 0.04^2) / 12 = 6.205e-3,
       Izz = 0.6 (0.35^2 + 0.05^2) / 12 = 6.25e-3. -->
  <link name="link1">
    <inertial>
      <origin xyz="0.175 0 0" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="2.05e-4" ixy="0" ixz="0" iyy="6.205e-3" iyz="0" izz="6.25e-3"/>
    </inertial>
    <visual>
      <origin xyz="0.175 0 0" rpy="0 0 0"/>
      <geometry><box size="0.35 0.05 0.04"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.175 0 0" rpy="0 0 0"/>
      <geometry><box size="0.35 0.05 0.04"/></geometry>
    </collision>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="20.0" velocity="3.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <!-- Link 2: box 0.30 x 0.05 x 0.04 m, m = 0.5 kg, centre at x = 0.15 m:
       Ixx = 0.5 (0.05^2 + 0.04^2) / 12 = 1.708e-4, Iyy = 0.5 (0.30^2 + 0.04^2) / 12 = 3.817e-3,
       Izz = 0.5 (0.30^2 + 0.05^2) / 12 = 3.854e-3. -->
  <link name="link2">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="1.708e-4" ixy="0" ixz="0" iyy="3.817e-3" iyz="0" izz="3.854e-3"/>
    </inertial>
    <visual>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <geometry><box size="0.30 0.05 0.04"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <geometry><box size="0.30 0.05 0.04"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="10.0" velocity="3.0"/>
    <dynamics damping="0.3" friction="0.0"/>
  </joint>

  <!-- Force/torque sensor: a disc r = 0.02 m, h = 0.02 m above the measuring frame (inside the
       link's tip, so it adds no protrusion below it), m = 0.05 kg:
       Ixx = Iyy = 0.05 (3 0.02^2 + 0.02^2) / 12 = 6.667e-6, Izz = 0.05 0.02^2 / 2 = 1.0e-5. -->
  <link name="ft_sensor">
    <inertial>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="6.667e-6" ixy="0" ixz="0" iyy="6.667e-6" iyz="0" izz="1.0e-5"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.02" length="0.02"/></geometry>
      <material name="red"/>
    </visual>
  </link>

  <joint name="ft_sensor_joint" type="fixed">
    <parent link="link2"/>
    <child link="ft_sensor"/>
    <origin xyz="0.30 0 0" rpy="0 0 0"/>
  </joint>

  <!-- Stick: solid cylinder r = 0.01 m, h = 0.5 m hanging down from ft_sensor, m = 0.1 kg (wood,
       about 640 kg/m^3 x pi 0.01^2 0.5 m^3), centre at z = -0.25 m:
       Ixx = Iyy = 0.1 (3 0.01^2 + 0.5^2) / 12 = 2.0858e-3, Izz = 0.1 0.01^2 / 2 = 5.0e-6. -->
  <link name="stick">
    <inertial>
      <origin xyz="0 0 -0.25" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="2.0858e-3" ixy="0" ixz="0" iyy="2.0858e-3" iyz="0" izz="5.0e-6"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.25" rpy="0 0 0"/>
      <geometry><cylinder radius="0.01" length="0.5"/></geometry>
      <material name="wood"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.25" rpy="0 0 0"/>
      <geometry><cylinder radius="0.01" length="0.5"/></geometry>
    </collision>
  </link>

  <joint name="stick_joint" type="fixed">
    <parent link="ft_sensor"/>
    <child link="stick"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <!-- Stick tip: a frame only. A tiny mass (1 g point-like sphere r = 0.005 m:
       I = 2 m r^2 / 5 = 1.0e-8) keeps MuJoCo's compiler from rejecting a massless body. -->
  <link name="stick_tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1.0e-8" ixy="0" ixz="0" iyy="1.0e-8" iyz="0" izz="1.0e-8"/>
    </inertial>
  </link>

  <joint name="stick_tip_joint" type="fixed">
    <parent link="stick"/>
    <child link="stick_tip"/>
    <origin xyz="0 0 -0.5" rpy="0 0 0"/>
  </joint>
</robot>
