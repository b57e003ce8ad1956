<!--
  HyQ-like quadruped for MuJoCo C and MJX (nmpc_jax, paper: Rathod et al., IEEE Access 2021).

  Sources of every number (nothing is tuned):
  * Kinematics and inertials: the public HyQ URDF, Gepetto/example-robot-data,
    robots/hyq_description/robots/hyq_no_sensors.urdf (upstream iit-DLSLab/hyq-description,
    Apache-2.0), copied verbatim: joint origins (xyz, rpy), link masses, link CoMs and inertia
    tensors in the URDF link frames, joint ranges, 150 Nm effort limits, joint damping 0.1.
    URDF rpy is a fixed-axis X-Y-Z rotation, hence compiler eulerseq="XYZ" (upper case =
    extrinsic) so the URDF rpy triples can be used unchanged as body euler angles.
    Trunk 60.96 kg; per leg hip assembly 2.93 kg, upper leg 2.638 kg, lower leg 0.881 kg;
    total 86.756 kg.  HAA joints at (+-0.3735, +-0.207, 0); HFE 0.08 m from HAA along the hip
    link (pointing down at zero HAA); thigh 0.35 m; shank 0.346 m to the foot centre; sphere
    feet r = 0.02175 m.  Knees in the "X" configuration (front KFE < 0, hind KFE > 0).
  * Joint conventions match nmpc_jax/kinematics.py (tested in tests/test_hyq_model.py):
    HAA about trunk -x (left legs) / +x (right legs), HFE and KFE about the HAA-rotated trunk +y,
    zero angles = leg straight down.
  * Keyframe "stand": the SRDF standing pose of the same package (HAA -0.2, HFE +-0.75,
    KFE -+1.5).  The SRDF base height 0.5775 m puts the foot *centres* at z = 0; with sphere
    feet resting on the floor the trunk is 0.02175 m higher: z = 0.5775 + 0.02175 = 0.59925.
  * Trunk collision box (fall detection only): HyQ's trunk is about 1.0 x 0.5 x 0.2 m (URDF
    mesh bounding box, approximated).

  Leg order LF, RF, LH, RH everywhere (joints, actuators, sites: qpos[7:19], qvel[6:18]).
  Collisions: only the four feet and the trunk box have contype=1 (conaffinity=0), so they
  collide with terrain geoms (contype=0, conaffinity=1, see scene_*.xml) and never with each
  other; the leg capsules are visual only.  Solver settings follow shared/NOTES-stack.md
  (Newton, few iterations, 1 kHz) for MJX speed.
-->
<mujoco model="hyq">
  <compiler angle="radian" eulerseq="XYZ" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.001" solver="Newton" iterations="4" ls_iterations="8" cone="pyramidal"
          integrator="Euler"/>

  <default>
    <joint type="hinge" axis="0 0 1" damping="0.1" limited="true"/>
    <motor ctrllimited="true" ctrlrange="-150 150"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" rgba="0.7 0.7 0.7 1" mass="0"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.02175" contype="1" conaffinity="0" condim="3"
            friction="1.0 0.005 0.0001" rgba="0.1 0.1 0.1 1" mass="0"/>
    </default>
  </default>

  <worldbody>
    <body name="trunk" pos="0 0 0.59925">
      <freejoint name="root"/>
      <inertial pos="0.056 0.0215 0.00358" mass="60.96"
                fullinertia="1.5725937 8.5015928 9.1954911 0.028375 -0.203139 -0.004462"/>
      <geom name="trunk" type="box" size="0.5 0.25 0.1" contype="1" conaffinity="0"
            condim="3" rgba="0.3 0.3 0.35 1" mass="0"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <!-- LF leg -->
      <body name="LF_hip" pos="0.3735 0.207 0" euler="0 1.57079632679 3.14159265359">
        <inertial pos="0.04263 0 0.16931" mass="2.93" fullinertia="0.05071 0.05486 0.00571 -4e-05 -0.00159 -5e-05"/>
        <joint name="LF_HAA" range="-1.2217304764 0.436332312999"/>
        <geom class="visual" type="capsule" fromto="0 0 0 0.08 0 0" size="0.04"/>
        <body name="LF_thigh" pos="0.08 0 0" euler="1.57079632679 0 0">
          <inertial pos="0.15074 -0.02625 0" mass="2.638" fullinertia="0.00368 0.02719 0.02811 -0.00302 0.0001 2e-05"/>
          <joint name="LF_HFE" range="-0.872664625997 1.2217304764"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0.35 0 0" size="0.03"/>
          <body name="LF_shank" pos="0.35 0 0">
            <inertial pos="0.1254 4e-05 -0.0001" mass="0.881" fullinertia="0.00047 0.01256 0.01233 6e-05 -1e-05 0"/>
            <joint name="LF_KFE" range="-2.44346095279 -0.349065850399"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0.346 0 0" size="0.02"/>
            <geom class="foot" name="LF_foot" pos="0.346 0 0"/>
            <site name="LF_foot" pos="0.346 0 0" size="0.01"/>
          </body>
        </body>
      </body>
      <!-- RF leg -->
      <body name="RF_hip" pos="0.3735 -0.207 0" euler="0 1.57079632679 0">
        <inertial pos="0.04263 0 -0.16931" mass="2.93" fullinertia="0.05071 0.05486 0.00571 4e-05 0.00159 -5e-05"/>
        <joint name="RF_HAA" range="-1.2217304764 0.436332312999"/>
        <geom class="visual" type="capsule" fromto="0 0 0 0.08 0 0" size="0.04"/>
        <body name="RF_thigh" pos="0.08 0 0" euler="-1.57079632679 0 0">
          <inertial pos="0.15074 -0.02625 0" mass="2.638" fullinertia="0.00368 0.02719 0.02811 -0.00302 0.0001 2e-05"/>
          <joint name="RF_HFE" range="-0.872664625997 1.2217304764"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0.35 0 0" size="0.03"/>
          <body name="RF_shank" pos="0.35 0 0">
            <inertial pos="0.1254 4e-05 -0.0001" mass="0.881" fullinertia="0.00047 0.01256 0.01233 6e-05 -1e-05 0"/>
            <joint name="RF_KFE" range="-2.44346095279 -0.349065850399"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0.346 0 0" size="0.02"/>
            <geom class="foot" name="RF_foot" pos="0.346 0 0"/>
            <site name="RF_foot" pos="0.346 0 0" size="0.01"/>
          </body>
        </body>
      </body>
      <!-- LH leg -->
      <body name="LH_hip" pos="-0.3735 0.207 0" euler="0 1.57079632679 3.14159265359">
        <inertial pos="0.04263 0 -0.16931" mass="2.93" fullinertia="0.05071 0.05486 0.00571 4e-05 0.00159 -5e-05"/>
        <joint name="LH_HAA" range="-1.2217304764 0.436332312999"/>
        <geom class="visual" type="capsule" fromto="0 0 0 0.08 0 0" size="0.04"/>
        <body name="LH_thigh" pos="0.08 0 0" euler="1.57079632679 0 0">
          <inertial pos="0.15074 0.02625 0" mass="2.638" fullinertia="0.00368 0.02719 0.02811 0.00302 -0.0001 2e-05"/>
          <joint name="LH_HFE" range="-1.2217304764 0.872664625997"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0.35 0 0" size="0.03"/>
          <body name="LH_shank" pos="0.35 0 0">
            <inertial pos="0.1254 -4e-05 0.0001" mass="0.881" fullinertia="0.00047 0.01256 0.01233 -6e-05 1e-05 0"/>
            <joint name="LH_KFE" range="0.349065850399 2.44346095279"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0.346 0 0" size="0.02"/>
            <geom class="foot" name="LH_foot" pos="0.346 0 0"/>
            <site name="LH_foot" pos="0.346 0 0" size="0.01"/>
          </body>
        </body>
      </body>
      <!-- RH leg -->
      <body name="RH_hip" pos="-0.3735 -0.207 0" euler="0 1.57079632679 0">
        <inertial pos="0.04263 0 0.16931" mass="2.93" fullinertia="0.05071 0.05486 0.00571 -4e-05 -0.00159 -5e-05"/>
        <joint name="RH_HAA" range="-1.2217304764 0.436332312999"/>
        <geom class="visual" type="capsule" fromto="0 0 0 0.08 0 0" size="0.04"/>
        <body name="RH_thigh" pos="0.08 0 0" euler="-1.57079632679 0 0">
          <inertial pos="0.15074 0.02625 0" mass="2.638" fullinertia="0.00368 0.02719 0.02811 0.00302 -0.0001 2e-05"/>
          <joint name="RH_HFE" range="-1.2217304764 0.872664625997"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0.35 0 0" size="0.03"/>
          <body name="RH_shank" pos="0.35 0 0">
            <inertial pos="0.1254 -4e-05 0.0001" mass="0.881" fullinertia="0.00047 0.01256 0.01233 -6e-05 1e-05 0"/>
            <joint name="RH_KFE" range="0.349065850399 2.44346095279"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0.346 0 0" size="0.02"/>
            <geom class="foot" name="RH_foot" pos="0.346 0 0"/>
            <site name="RH_foot" pos="0.346 0 0" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="LF_HAA" joint="LF_HAA"/>
    <motor name="LF_HFE" joint="LF_HFE"/>
    <motor name="LF_KFE" joint="LF_KFE"/>
    <motor name="RF_HAA" joint="RF_HAA"/>
    <motor name="RF_HFE" joint="RF_HFE"/>
    <motor name="RF_KFE" joint="RF_KFE"/>
    <motor name="LH_HAA" joint="LH_HAA"/>
    <motor name="LH_HFE" joint="LH_HFE"/>
    <motor name="LH_KFE" joint="LH_KFE"/>
    <motor name="RH_HAA" joint="RH_HAA"/>
    <motor name="RH_HFE" joint="RH_HFE"/>
    <motor name="RH_KFE" joint="RH_KFE"/>
  </actuator>

  <keyframe>
    <key name="stand"
         qpos="0 0 0.59925 1 0 0 0
               -0.2 0.75 -1.5  -0.2 0.75 -1.5  -0.2 -0.75 1.5  -0.2 -0.75 1.5"/>
  </keyframe>
</mujoco>
