<!--
  Scooping scene of csmbrl/Scooping-v0 (paper Sec. V-B), without its arm.

  csmbrl.envs builds the env's scene from this file (csmbrl.envs.scene, models/README.md):
  it attaches the 4-DoF arm from robots/scooping_arm.urdf at the frame arm_mount, makes the
  bowls' floors and walls to the config's sizes (ScoopingConfig: bowl_diameter, bowl_wall_height,
  bowl_distance, bowl_yaw, ...) in the classes named here, pours the particles (class particle)
  into source_bowl, adds a velocity servo per joint and the spoon's force and contact sensors,
  aims the camera overview and writes the solver options of config.sim.

  Used as written: <visual>, the assets, the ground, the lights, the camera except its pose, the
  default classes, and anything else you add to a body. The bowl geoms below show the default
  config's bowls in MuJoCo's viewer (python -m mujoco.viewer --mjcf=models/scooping.xml); the
  builder remakes them from the config, so change their look in their class, their size in the
  config.
-->
<mujoco model="scooping">
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <!-- the bowls' floors and walls; the builder sets the first friction coefficient to the
         config's particle_friction -->
    <default class="bowl">
      <geom friction="0.5 0.005 0.0001" rgba="0.75 0.75 0.8 0.5"/>
      <!-- the empty bowl the particles are carried to -->
      <default class="target_bowl">
        <geom rgba="0.6 0.8 0.6 0.5"/>
      </default>
    </default>
    <!-- ring above the rim: keeps the poured pile in while it settles (collidable only then) -->
    <default class="bowl_guard">
      <geom type="box" rgba="0 0 0 0" group="3"/>
    </default>
    <!-- a column under a bowl, for looks (the scooping bowls stand on the table: none) -->
    <default class="bowl_pedestal">
      <geom type="cylinder" rgba="0.4 0.4 0.45 1" contype="0" conaffinity="0"/>
    </default>
    <!-- one particle; the builder sets its radius, mass and first friction coefficient -->
    <default class="particle">
      <geom type="sphere" condim="3" friction="0.5 0.005 0.0001" rgba="0.9 0.6 0.2 1"/>
    </default>
    <!-- the force/torque sensor's site, made on the spoon's body (ft_sensor_site) -->
    <default class="ft_sensor">
      <site size="0.01 0 0" rgba="1 0 0 0.5"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.85 0.85 0.85" rgb2="0.7 0.7 0.7"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>

  <worldbody>
    <!-- the table top -->
    <geom name="ground" type="plane" size="2 2 0.05" material="grid"/>
    <light name="key" pos="0.5 -1 2" dir="-0.2 0.5 -1" castshadow="false"/>
    <light name="fill" pos="-1 1 2" dir="0.5 -0.5 -1" castshadow="false"/>
    <!-- the builder puts the camera 0.9 m in +x, 0.9 m in -y and 0.8 m above (0.35, 0, 0.1)
         and turns it to look there -->
    <camera name="overview" pos="1.25 -0.9 0.9" quat="0.808633 0.446841 0.185087 0.334947"
            fovy="45"/>
    <!-- the arm's URDF world frame: the scene's world frame (Pinocchio's kinematics of the URDF
         put the arm there, so this frame stays at the origin) -->
    <frame name="arm_mount"/>
    <!-- the bowls: inner diameter 0.18 m, floor 0.01 m thick on the table, walls 0.06 m, 0.01 m
         thick, 0.45 m from the base at yaw -0.5 rad (source, filled) and +0.5 rad (target) -->
    <body name="source_bowl" pos="0.394912 -0.215741 0.01" childclass="bowl">
      <geom name="source_bowl_floor" type="cylinder" size="0.1 0.005" pos="0 0 -0.005"/>
      <geom name="source_bowl_wall0" type="box" size="0.005 0.0103416 0.03" pos="0.095000 0.000000 0.03" quat="1.000000 0 0 0.000000"/>
      <geom name="source_bowl_wall1" type="box" size="0.005 0.0103416 0.03" pos="0.093175 0.018534 0.03" quat="0.995185 0 0 0.098017"/>
      <geom name="source_bowl_wall2" type="box" size="0.005 0.0103416 0.03" pos="0.087769 0.036355 0.03" quat="0.980785 0 0 0.195090"/>
      <geom name="source_bowl_wall3" type="box" size="0.005 0.0103416 0.03" pos="0.078990 0.052779 0.03" quat="0.956940 0 0 0.290285"/>
      <geom name="source_bowl_wall4" type="box" size="0.005 0.0103416 0.03" pos="0.067175 0.067175 0.03" quat="0.923880 0 0 0.382683"/>
      <geom name="source_bowl_wall5" type="box" size="0.005 0.0103416 0.03" pos="0.052779 0.078990 0.03" quat="0.881921 0 0 0.471397"/>
      <geom name="source_bowl_wall6" type="box" size="0.005 0.0103416 0.03" pos="0.036355 0.087769 0.03" quat="0.831470 0 0 0.555570"/>
      <geom name="source_bowl_wall7" type="box" size="0.005 0.0103416 0.03" pos="0.018534 0.093175 0.03" quat="0.773010 0 0 0.634393"/>
      <geom name="source_bowl_wall8" type="box" size="0.005 0.0103416 0.03" pos="0.000000 0.095000 0.03" quat="0.707107 0 0 0.707107"/>
      <geom name="source_bowl_wall9" type="box" size="0.005 0.0103416 0.03" pos="-0.018534 0.093175 0.03" quat="0.634393 0 0 0.773010"/>
      <geom name="source_bowl_wall10" type="box" size="0.005 0.0103416 0.03" pos="-0.036355 0.087769 0.03" quat="0.555570 0 0 0.831470"/>
      <geom name="source_bowl_wall11" type="box" size="0.005 0.0103416 0.03" pos="-0.052779 0.078990 0.03" quat="0.471397 0 0 0.881921"/>
      <geom name="source_bowl_wall12" type="box" size="0.005 0.0103416 0.03" pos="-0.067175 0.067175 0.03" quat="0.382683 0 0 0.923880"/>
      <geom name="source_bowl_wall13" type="box" size="0.005 0.0103416 0.03" pos="-0.078990 0.052779 0.03" quat="0.290285 0 0 0.956940"/>
      <geom name="source_bowl_wall14" type="box" size="0.005 0.0103416 0.03" pos="-0.087769 0.036355 0.03" quat="0.195090 0 0 0.980785"/>
      <geom name="source_bowl_wall15" type="box" size="0.005 0.0103416 0.03" pos="-0.093175 0.018534 0.03" quat="0.098017 0 0 0.995185"/>
      <geom name="source_bowl_wall16" type="box" size="0.005 0.0103416 0.03" pos="-0.095000 0.000000 0.03" quat="0.000000 0 0 1.000000"/>
      <geom name="source_bowl_wall17" type="box" size="0.005 0.0103416 0.03" pos="-0.093175 -0.018534 0.03" quat="-0.098017 0 0 0.995185"/>
      <geom name="source_bowl_wall18" type="box" size="0.005 0.0103416 0.03" pos="-0.087769 -0.036355 0.03" quat="-0.195090 0 0 0.980785"/>
      <geom name="source_bowl_wall19" type="box" size="0.005 0.0103416 0.03" pos="-0.078990 -0.052779 0.03" quat="-0.290285 0 0 0.956940"/>
      <geom name="source_bowl_wall20" type="box" size="0.005 0.0103416 0.03" pos="-0.067175 -0.067175 0.03" quat="-0.382683 0 0 0.923880"/>
      <geom name="source_bowl_wall21" type="box" size="0.005 0.0103416 0.03" pos="-0.052779 -0.078990 0.03" quat="-0.471397 0 0 0.881921"/>
      <geom name="source_bowl_wall22" type="box" size="0.005 0.0103416 0.03" pos="-0.036355 -0.087769 0.03" quat="-0.555570 0 0 0.831470"/>
      <geom name="source_bowl_wall23" type="box" size="0.005 0.0103416 0.03" pos="-0.018534 -0.093175 0.03" quat="-0.634393 0 0 0.773010"/>
      <geom name="source_bowl_wall24" type="box" size="0.005 0.0103416 0.03" pos="-0.000000 -0.095000 0.03" quat="-0.707107 0 0 0.707107"/>
      <geom name="source_bowl_wall25" type="box" size="0.005 0.0103416 0.03" pos="0.018534 -0.093175 0.03" quat="-0.773010 0 0 0.634393"/>
      <geom name="source_bowl_wall26" type="box" size="0.005 0.0103416 0.03" pos="0.036355 -0.087769 0.03" quat="-0.831470 0 0 0.555570"/>
      <geom name="source_bowl_wall27" type="box" size="0.005 0.0103416 0.03" pos="0.052779 -0.078990 0.03" quat="-0.881921 0 0 0.471397"/>
      <geom name="source_bowl_wall28" type="box" size="0.005 0.0103416 0.03" pos="0.067175 -0.067175 0.03" quat="-0.923880 0 0 0.382683"/>
      <geom name="source_bowl_wall29" type="box" size="0.005 0.0103416 0.03" pos="0.078990 -0.052779 0.03" quat="-0.956940 0 0 0.290285"/>
      <geom name="source_bowl_wall30" type="box" size="0.005 0.0103416 0.03" pos="0.087769 -0.036355 0.03" quat="-0.980785 0 0 0.195090"/>
      <geom name="source_bowl_wall31" type="box" size="0.005 0.0103416 0.03" pos="0.093175 -0.018534 0.03" quat="-0.995185 0 0 0.098017"/>
    </body>
    <body name="target_bowl" pos="0.394912 0.215741 0.01" childclass="target_bowl">
      <geom name="target_bowl_floor" type="cylinder" size="0.1 0.005" pos="0 0 -0.005"/>
      <geom name="target_bowl_wall0" type="box" size="0.005 0.0103416 0.03" pos="0.095000 0.000000 0.03" quat="1.000000 0 0 0.000000"/>
      <geom name="target_bowl_wall1" type="box" size="0.005 0.0103416 0.03" pos="0.093175 0.018534 0.03" quat="0.995185 0 0 0.098017"/>
      <geom name="target_bowl_wall2" type="box" size="0.005 0.0103416 0.03" pos="0.087769 0.036355 0.03" quat="0.980785 0 0 0.195090"/>
      <geom name="target_bowl_wall3" type="box" size="0.005 0.0103416 0.03" pos="0.078990 0.052779 0.03" quat="0.956940 0 0 0.290285"/>
      <geom name="target_bowl_wall4" type="box" size="0.005 0.0103416 0.03" pos="0.067175 0.067175 0.03" quat="0.923880 0 0 0.382683"/>
      <geom name="target_bowl_wall5" type="box" size="0.005 0.0103416 0.03" pos="0.052779 0.078990 0.03" quat="0.881921 0 0 0.471397"/>
      <geom name="target_bowl_wall6" type="box" size="0.005 0.0103416 0.03" pos="0.036355 0.087769 0.03" quat="0.831470 0 0 0.555570"/>
      <geom name="target_bowl_wall7" type="box" size="0.005 0.0103416 0.03" pos="0.018534 0.093175 0.03" quat="0.773010 0 0 0.634393"/>
      <geom name="target_bowl_wall8" type="box" size="0.005 0.0103416 0.03" pos="0.000000 0.095000 0.03" quat="0.707107 0 0 0.707107"/>
      <geom name="target_bowl_wall9" type="box" size="0.005 0.0103416 0.03" pos="-0.018534 0.093175 0.03" quat="0.634393 0 0 0.773010"/>
      <geom name="target_bowl_wall10" type="box" size="0.005 0.0103416 0.03" pos="-0.036355 0.087769 0.03" quat="0.555570 0 0 0.831470"/>
      <geom name="target_bowl_wall11" type="box" size="0.005 0.0103416 0.03" pos="-0.052779 0.078990 0.03" quat="0.471397 0 0 0.881921"/>
      <geom name="target_bowl_wall12" type="box" size="0.005 0.0103416 0.03" pos="-0.067175 0.067175 0.03" quat="0.382683 0 0 0.923880"/>
      <geom name="target_bowl_wall13" type="box" size="0.005 0.0103416 0.03" pos="-0.078990 0.052779 0.03" quat="0.290285 0 0 0.956940"/>
      <geom name="target_bowl_wall14" type="box" size="0.005 0.0103416 0.03" pos="-0.087769 0.036355 0.03" quat="0.195090 0 0 0.980785"/>
      <geom name="target_bowl_wall15" type="box" size="0.005 0.0103416 0.03" pos="-0.093175 0.018534 0.03" quat="0.098017 0 0 0.995185"/>
      <geom name="target_bowl_wall16" type="box" size="0.005 0.0103416 0.03" pos="-0.095000 0.000000 0.03" quat="0.000000 0 0 1.000000"/>
      <geom name="target_bowl_wall17" type="box" size="0.005 0.0103416 0.03" pos="-0.093175 -0.018534 0.03" quat="-0.098017 0 0 0.995185"/>
      <geom name="target_bowl_wall18" type="box" size="0.005 0.0103416 0.03" pos="-0.087769 -0.036355 0.03" quat="-0.195090 0 0 0.980785"/>
      <geom name="target_bowl_wall19" type="box" size="0.005 0.0103416 0.03" pos="-0.078990 -0.052779 0.03" quat="-0.290285 0 0 0.956940"/>
      <geom name="target_bowl_wall20" type="box" size="0.005 0.0103416 0.03" pos="-0.067175 -0.067175 0.03" quat="-0.382683 0 0 0.923880"/>
      <geom name="target_bowl_wall21" type="box" size="0.005 0.0103416 0.03" pos="-0.052779 -0.078990 0.03" quat="-0.471397 0 0 0.881921"/>
      <geom name="target_bowl_wall22" type="box" size="0.005 0.0103416 0.03" pos="-0.036355 -0.087769 0.03" quat="-0.555570 0 0 0.831470"/>
      <geom name="target_bowl_wall23" type="box" size="0.005 0.0103416 0.03" pos="-0.018534 -0.093175 0.03" quat="-0.634393 0 0 0.773010"/>
      <geom name="target_bowl_wall24" type="box" size="0.005 0.0103416 0.03" pos="-0.000000 -0.095000 0.03" quat="-0.707107 0 0 0.707107"/>
      <geom name="target_bowl_wall25" type="box" size="0.005 0.0103416 0.03" pos="0.018534 -0.093175 0.03" quat="-0.773010 0 0 0.634393"/>
      <geom name="target_bowl_wall26" type="box" size="0.005 0.0103416 0.03" pos="0.036355 -0.087769 0.03" quat="-0.831470 0 0 0.555570"/>
      <geom name="target_bowl_wall27" type="box" size="0.005 0.0103416 0.03" pos="0.052779 -0.078990 0.03" quat="-0.881921 0 0 0.471397"/>
      <geom name="target_bowl_wall28" type="box" size="0.005 0.0103416 0.03" pos="0.067175 -0.067175 0.03" quat="-0.923880 0 0 0.382683"/>
      <geom name="target_bowl_wall29" type="box" size="0.005 0.0103416 0.03" pos="0.078990 -0.052779 0.03" quat="-0.956940 0 0 0.290285"/>
      <geom name="target_bowl_wall30" type="box" size="0.005 0.0103416 0.03" pos="0.087769 -0.036355 0.03" quat="-0.980785 0 0 0.195090"/>
      <geom name="target_bowl_wall31" type="box" size="0.005 0.0103416 0.03" pos="0.093175 -0.018534 0.03" quat="-0.995185 0 0 0.098017"/>
    </body>
  </worldbody>
</mujoco>
