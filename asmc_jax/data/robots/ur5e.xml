<!--
  Universal Robots UR5e: 6 revolute joints, rigid-body model for asmc_jax (MJCF).

  SOURCES
  [1] Universal Robots, "DH Parameters for calculations of kinematics and dynamics",
      https://www.universal-robots.com/articles/ur/application-installation/dh-parameters-for-calculations-of-kinematics-and-dynamics/
      (same UR5e table at https://www.universal-robots.com/how-tos-and-faqs/faq/ur-faq/parameters-for-calculations-of-kinematics-and-dynamics-45257/).
      UR5e, standard DH, theta offsets all 0:
        d     = [0.1625, 0, 0, 0.1333, 0.0997, 0.0996] m
        a     = [0, -0.425, -0.3922, 0, 0, 0] m
        alpha = [pi/2, 0, 0, pi/2, -pi/2, 0] rad
        mass  = [3.761, 8.058, 2.846, 1.37, 1.3, 0.365] kg
        centre of mass of link i in DH frame i [m]:
          [0, -0.02561, 0.00193], [0.2125, 0, 0.11336], [0.15, 0, 0.0265],
          [0, -0.0018, 0.01634], [0, 0.0018, 0.01634], [0, 0, -0.001159]
      The UR page gives no UR5e inertia tensors (it notes they are negligible).
  [2] Inertia tensors: UniversalRobots/Universal_Robots_ROS2_Description (ur_description),
      config/ur5e/physical_parameters.yaml, commit 3426d67483649aae5515acadce69bfe471f2c935,
      https://github.com/UniversalRobots/Universal_Robots_ROS2_Description/blob/3426d67483649aae5515acadce69bfe471f2c935/config/ur5e/physical_parameters.yaml
      (values of PR #256 "Update inertia matrix for UR3e and UR5e from measurements",
      released in ur_description 3.1.0 / 2.5.0). Its masses equal [1]; its centres of
      mass are those of [1] re-expressed in the URDF link frames. Tensors [kg m^2]
      (ixx, ixy, ixz, iyy, iyz, izz):
        shoulder  0.00700210  0.00000073 -0.00001053 0.00648091  0.00049994 0.00657286
        upper_arm 0.01505885 -0.00005400  0.00000563 0.33388086 -0.00000181 0.33247207
        forearm   0.00399632 -0.00001365  0.00137272 0.07879254 -0.00000660 0.07848510
        wrist_1   0.00165491 -0.00000282 -0.00000438 0.00135962  0.00010157 0.00126279
        wrist_2   0.00135617 -0.00000274  0.00000444 0.00127827 -0.00005048 0.00096614
        wrist_3   0.00018694  0.00000006 -0.00000017 0.00018908 -0.00000092 0.00025756
      FRAME OF THE TENSORS: ur_description (urdf/ur_macro.xacro) writes each as
      <inertial><origin xyz="cog" rpy="rotation"/>, i.e. about the centre of mass, in
      the axes of the URDF link frame turned by `rotation` (shoulder, wrist_1: roll pi/2;
      wrist_2: roll -pi/2; others 0). With ur_description's UR5e kinematics
      (config/ur5e/default_kinematics.yaml, same repository, commit
      2221ec0f720fb1af99339eb891639b499b62f1da) those axes are parallel to the DH link
      frames of [1]: the tensors are centroidal, in DH link axes (asmc_jax.Robot's
      convention). Checked numerically: a URDF-style chain built from
      default_kinematics.yaml + physical_parameters.yaml has the mass matrix and bias
      forces of this DH model to 1e-9 (the yaml's 1.570796327 rounding).
  [3] Joint ranges: +-360 deg on every joint, the UR5e working range of the UR5e
      e-Series User Manual (v5.8), as cited and used in ur_description
      config/ur5e/joint_limits.yaml (commit 2221ec0f720fb1af99339eb891639b499b62f1da,
      https://github.com/UniversalRobots/Universal_Robots_ROS2_Description/blob/2221ec0f720fb1af99339eb891639b499b62f1da/config/ur5e/joint_limits.yaml),
      which artificially halves the elbow to +-180 deg for motion planning; the
      published +-360 deg is kept here. Ranges are informative only: the constraint
      stage is disabled, so they never act in simulation.

  CONSTRUCTION (as asmc_jax.mjcf.to_mjcf writes a standard-DH Robot)
  * body link{i} is the joint frame B_i = DH frame i-1 (the world for i = 1), its hinge
    about the local z axis; body pos/quat = (a_{i-1}, 0, d_{i-1}) and Rx(alpha_{i-1}).
  * link i's centroid and tensor are moved from DH frame i into B_i:
    com_B = Rx(alpha_i) com_DH + (a_i, 0, d_i), I_B = Rx(alpha_i) I_DH Rx(alpha_i)^T,
    written as `fullinertia` (Ixx Iyy Izz Ixy Ixz Iyz) about the centroid, B_i axes.
  * site "tool" is the flange: the origin (and axes) of DH frame 6.
  * zero damping, armature and friction loss; gravity 9.81 m/s^2 along -z; massless,
    collision-free visual geoms; inertias from <inertial> only (inertiafromgeom="false").
  * verified by tests/test_model_files.py: MuJoCo's compiled model reproduces
    asmc_jax.dynamics.mass_matrix / bias_forces of the DH Robot above to 1e-10.
-->
<mujoco model="ur5e">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option gravity="0 0 -9.81" timestep="0.001" integrator="RK4">
    <flag constraint="disable" contact="disable"/>
  </option>
  <visual><global offwidth="1280" offheight="960"/></visual>
  <worldbody>
    <light name="top" pos="0 0 2.5" dir="0 0 -1" directional="true"/>
    <geom name="base" type="cylinder" size="0.08 0.05" pos="0 0 -0.05" contype="0" conaffinity="0" group="1" mass="0" rgba="0.3 0.3 0.3 1"/>
    <!-- body link1: joint frame B1 = DH frame 0 turned by q1; link 1 (DH frame 1 = B1 Tz(0.1625) Tx(0.0) Rx(pi/2)) -->
    <body name="link1" pos="0.0 0.0 0.0" quat="1 0 0 0">
      <joint name="shoulder_pan" type="hinge" axis="0 0 1" pos="0 0 0" range="-6.283185307179586 6.283185307179586" damping="0" armature="0" frictionloss="0"/>
      <inertial pos="0.0 -0.00193 0.13689" mass="3.761" fullinertia="0.0070021 0.00657286 0.00648091 1.053e-05 7.3e-07 -0.00049994"/>
      <geom name="link1_geom" contype="0" conaffinity="0" group="1" mass="0" type="capsule" size="0.03" fromto="0 0 0 0.0 0.0 0.1625" rgba="0.85 0.85 0.85 1"/>
      <!-- body link2: joint frame B2 = DH frame 1 turned by q2; link 2 (DH frame 2 = B2 Tz(0.0) Tx(-0.425) Rx(0)) -->
      <body name="link2" pos="0.0 0.0 0.1625" quat="0.7071067811865476 0.7071067811865476 0 0">
        <joint name="shoulder_lift" type="hinge" axis="0 0 1" pos="0 0 0" range="-6.283185307179586 6.283185307179586" damping="0" armature="0" frictionloss="0"/>
        <inertial pos="-0.2125 0.0 0.11336" mass="8.058" fullinertia="0.01505885 0.33388086 0.33247207 -5.4e-05 5.63e-06 -1.81e-06"/>
        <geom name="link2_geom" contype="0" conaffinity="0" group="1" mass="0" type="capsule" size="0.03" fromto="0 0 0 -0.425 0.0 0.0" rgba="0.85 0.85 0.85 1"/>
        <!-- body link3: joint frame B3 = DH frame 2 turned by q3; link 3 (DH frame 3 = B3 Tz(0.0) Tx(-0.3922) Rx(0)) -->
        <body name="link3" pos="-0.425 0.0 0.0" quat="1 0 0 0">
          <joint name="elbow" type="hinge" axis="0 0 1" pos="0 0 0" range="-6.283185307179586 6.283185307179586" damping="0" armature="0" frictionloss="0"/>
          <inertial pos="-0.2422 0.0 0.0265" mass="2.846" fullinertia="0.00399632 0.07879254 0.0784851 -1.365e-05 0.00137272 -6.6e-06"/>
          <geom name="link3_geom" contype="0" conaffinity="0" group="1" mass="0" type="capsule" size="0.03" fromto="0 0 0 -0.3922 0.0 0.0" rgba="0.85 0.85 0.85 1"/>
          <!-- body link4: joint frame B4 = DH frame 3 turned by q4; link 4 (DH frame 4 = B4 Tz(0.1333) Tx(0.0) Rx(pi/2)) -->
          <body name="link4" pos="-0.3922 0.0 0.0" quat="1 0 0 0">
            <joint name="wrist_1" type="hinge" axis="0 0 1" pos="0 0 0" range="-6.283185307179586 6.283185307179586" damping="0" armature="0" frictionloss="0"/>
            <inertial pos="0.0 -0.01634 0.1315" mass="1.37" fullinertia="0.00165491 0.00126279 0.00135962 4.38e-06 -2.82e-06 -0.00010157"/>
            <geom name="link4_geom" contype="0" conaffinity="0" group="1" mass="0" type="capsule" size="0.03" fromto="0 0 0 0.0 0.0 0.1333" rgba="0.85 0.85 0.85 1"/>
            <!-- body link5: joint frame B5 = DH frame 4 turned by q5; link 5 (DH frame 5 = B5 Tz(0.0997) Tx(0.0) Rx(-pi/2)) -->
            <body name="link5" pos="0.0 0.0 0.1333" quat="0.7071067811865476 0.7071067811865476 0 0">
              <joint name="wrist_2" type="hinge" axis="0 0 1" pos="0 0 0" range="-6.283185307179586 6.283185307179586" damping="0" armature="0" frictionloss="0"/>
              <inertial pos="0.0 0.01634 0.0979" mass="1.3" fullinertia="0.00135617 0.00096614 0.00127827 4.44e-06 2.74e-06 5.048e-05"/>
              <geom name="link5_geom" contype="0" conaffinity="0" group="1" mass="0" type="capsule" size="0.03" fromto="0 0 0 0.0 0.0 0.0997" rgba="0.85 0.85 0.85 1"/>
              <!-- body link6: joint frame B6 = DH frame 5 turned by q6; link 6 (DH frame 6 = B6 Tz(0.0996) Tx(0.0) Rx(0)) -->
              <body name="link6" pos="0.0 0.0 0.0997" quat="0.7071067811865476 -0.7071067811865476 0 0">
                <joint name="wrist_3" type="hinge" axis="0 0 1" pos="0 0 0" range="-6.283185307179586 6.283185307179586" damping="0" armature="0" frictionloss="0"/>
                <inertial pos="0.0 0.0 0.098441" mass="0.365" fullinertia="0.00018694 0.00018908 0.00025756 6e-08 -1.7e-07 -9.2e-07"/>
                <geom name="link6_geom" contype="0" conaffinity="0" group="1" mass="0" type="capsule" size="0.03" fromto="0 0 0 0.0 0.0 0.0996" rgba="0.85 0.85 0.85 1"/>
                <site name="tool" pos="0.0 0.0 0.0996" size="0.01"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_pan_motor" joint="shoulder_pan" gear="1"/>
    <motor name="shoulder_lift_motor" joint="shoulder_lift" gear="1"/>
    <motor name="elbow_motor" joint="elbow" gear="1"/>
    <motor name="wrist_1_motor" joint="wrist_1" gear="1"/>
    <motor name="wrist_2_motor" joint="wrist_2" gear="1"/>
    <motor name="wrist_3_motor" joint="wrist_3" gear="1"/>
  </actuator>
</mujoco>
