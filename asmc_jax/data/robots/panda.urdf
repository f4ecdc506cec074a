<?xml version="1.0" encoding="utf-8"?>
<!--
  Franka Emika Panda: 7 revolute joints, rigid-body model for asmc_jax (URDF, no meshes).

  SOURCES
  [1] Kinematics and joint limits: frankaemika/franka_ros, franka_description/robots/panda_arm.xacro,
      commit 034e2846a1dc2087b297e7a78d3f4f0efa664463,
      https://github.com/frankaemika/franka_ros/blob/034e2846a1dc2087b297e7a78d3f4f0efa664463/franka_description/robots/panda_arm.xacro
      Joint origins (xyz, rpy), axes z, the fixed flange joint panda_joint8 (0 0 0.107) and the
      <limit> lower/upper [rad], effort [N m], velocity [rad/s] are copied from it (pi/2 written
      out as 1.5707963267948966). These origins encode Franka's modified (Craig) DH table
         a     = [0, 0, 0, 0.0825, -0.0825, 0, 0.088, 0]        m
         d     = [0.333, 0, 0.316, 0, 0.384, 0, 0, 0.107]       m
         alpha = [0, -pi/2, pi/2, pi/2, -pi/2, pi/2, pi/2, 0]   rad
      (the last column is the fixed flange), the table also coded in [2]
      matlab/utils/Load_Franka_DH.m. The link frames panda_link0..panda_link7 are thus the
      modified-DH frames, the frames of the inertial parameters of [2]; panda_link8 is the
      massless flange (tool frame).
      Limits (same values in franka_description/robots/panda/joint_limits.yaml, commit
      b2a62ff6052db4deff8b5ad734658deea2403390): q_min = [-2.8973, -1.7628, -2.8973, -3.0718,
      -2.8973, -0.0175, -2.8973], q_max = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525,
      2.8973] rad; velocity [2.175 x4, 2.61 x3] rad/s; torque [87 x4, 12 x3] N m.
  [2] Inertial parameters: C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca,
      "Dynamic Identification of the Franka Emika Panda Robot With Retrieval of Feasible
      Parameters Using Penalty-Based Optimization", IEEE RA-L 4(4):4147-4154, 2019,
      doi:10.1109/LRA.2019.2931248. Numbers: the feasible parameters p^ of Tables VIII (masses,
      centres of mass) and IX (inertia tensors) of the supplementary material,
      pdf/RA-L_2019_PandaDynIdent_SUPPLEMENTARY_MATERIAL.pdf (revised Oct. 15, 2019), and the
      same numbers in matlab/ConvertDynPars2VREP/DynPars2VREP.m (variables m, CoM_l, Il), of
      https://github.com/marcocognetti/FrankaEmikaPandaDynModel at commit
      24d85ce4e648e2e894c832bfeee9b16711eb1a1a.
      Convention: centre of mass c_i in link frame i; barycentric inertia tensor (about c_i),
      axes of link frame i ("express the Barycentral Inertia tensor (I) in link frame",
      DynPars2VREP.m), which is exactly URDF's <inertial> with rpy = 0. Checked against the
      paper's own column pi(p^) of Table III (dynamic coefficients computed from p^): 37 of
      the 41 legible entries are reproduced to the printed 4 decimals under this convention
      (e.g. J7zz = I7zz + m7 (c7x^2 + c7y^2) = 0.0049, c6y m6 - c7z m7 = -0.0688,
      0.088 m7 + c6x m6 = 0.1650, c7x m7 = 0.0077); 23 with the products of inertia negated,
      13 with the tensors taken about the link-frame origin.
      KNOWN INCONSISTENCY OF THE SOURCE, left as published: the three Table III entries that
      involve c6z (c5y m5 - c6z m6 = 0.0824, J6yy + J5zz + 0.0077 m7 = 0.0276, J6yz = -0.0001)
      fit c6z = -0.0192, not the c6z = -1.0517e-02 of Table VIII and DynPars2VREP.m (the same
      digits as c7x = 1.0517e-02); one more entry (J5xx - J5yy + J6yy + 0.0077 m7 = -0.0075)
      fits neither. The published c6z = -1.0517e-02 is used here, as in the other public copies found.
      c1z is "don't care" in Table VIII (it does not enter the joint-space dynamics); 0 is
      used, as in DynPars2VREP.m. Friction (Table I of the supplement) is not modelled.
  No visual or collision elements; zero joint damping and friction. URDF has no gravity:
  MuJoCo's default (0 0 -9.81) and Pinocchio's default (0 0 -9.81) apply. MuJoCo loads the
  file as is (no <mujoco> extension needed); its URDF default fusestatic="true" merges the
  static panda_link0 into the world and the massless flange panda_link8 into panda_link7.
  To keep them as bodies: spec = mujoco.MjSpec.from_file(path);
  spec.compiler.fusestatic = False; spec.compile().
  Verified by tests/test_model_files.py: MuJoCo and Pinocchio built from this file agree on
  the mass matrix and bias forces to 1e-10, and both match a modified-DH model assembled from
  the numbers above.
-->
<robot name="panda">
  <link name="panda_link0"/>
  <joint name="panda_joint1" type="revolute">
    <parent link="panda_link0"/>
    <child link="panda_link1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.1750"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="panda_link1">
    <inertial>
      <origin xyz="0.003875 0.002081 0" rpy="0 0 0"/>
      <mass value="4.970684"/>
      <inertia ixx="0.70337" ixy="-0.000139" ixz="0.006772" iyy="0.70661" iyz="0.019169" izz="0.009117"/>
    </inertial>
  </link>
  <joint name="panda_joint2" type="revolute">
    <parent link="panda_link1"/>
    <child link="panda_link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" effort="87" velocity="2.1750"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="panda_link2">
    <inertial>
      <origin xyz="-0.003141 -0.02872 0.003495" rpy="0 0 0"/>
      <mass value="0.646926"/>
      <inertia ixx="0.007962" ixy="-0.003925" ixz="0.010254" iyy="0.02811" iyz="0.000704" izz="0.025995"/>
    </inertial>
  </link>
  <joint name="panda_joint3" type="revolute">
    <parent link="panda_link2"/>
    <child link="panda_link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.1750"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="panda_link3">
    <inertial>
      <origin xyz="0.027518 0.039252 -0.066502" rpy="0 0 0"/>
      <mass value="3.228604"/>
      <inertia ixx="0.037242" ixy="-0.004761" ixz="-0.011396" iyy="0.036155" iyz="-0.012805" izz="0.01083"/>
    </inertial>
  </link>
  <joint name="panda_joint4" type="revolute">
    <parent link="panda_link3"/>
    <child link="panda_link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.1750"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="panda_link4">
    <inertial>
      <origin xyz="-0.05317 0.104419 0.027454" rpy="0 0 0"/>
      <mass value="3.587895"/>
      <inertia ixx="0.025853" ixy="0.007796" ixz="-0.001332" iyy="0.019552" iyz="0.008641" izz="0.028323"/>
    </inertial>
  </link>
  <joint name="panda_joint5" type="revolute">
    <parent link="panda_link4"/>
    <child link="panda_link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.6100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="panda_link5">
    <inertial>
      <origin xyz="-0.011953 0.041065 -0.038437" rpy="0 0 0"/>
      <mass value="1.225946"/>
      <inertia ixx="0.035549" ixy="-0.002117" ixz="-0.004037" iyy="0.029474" iyz="0.000229" izz="0.008627"/>
    </inertial>
  </link>
  <joint name="panda_joint6" type="revolute">
    <parent link="panda_link5"/>
    <child link="panda_link6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" effort="12" velocity="2.6100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="panda_link6">
    <inertial>
      <origin xyz="0.060149 -0.014117 -0.010517" rpy="0 0 0"/>
      <mass value="1.666555"/>
      <inertia ixx="0.001964" ixy="0.000109" ixz="-0.001158" iyy="0.004354" iyz="0.000341" izz="0.005433"/>
    </inertial>
  </link>
  <joint name="panda_joint7" type="revolute">
    <parent link="panda_link6"/>
    <child link="panda_link7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.6100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="panda_link7">
    <inertial>
      <origin xyz="0.010517 -0.004252 0.061597" rpy="0 0 0"/>
      <mass value="0.735522"/>
      <inertia ixx="0.012516" ixy="-0.000428" ixz="-0.001196" iyy="0.010027" iyz="-0.000741" izz="0.004815"/>
    </inertial>
  </link>
  <joint name="panda_joint8" type="fixed">
    <parent link="panda_link7"/>
    <child link="panda_link8"/>
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>
  <link name="panda_link8"/>
</robot>
