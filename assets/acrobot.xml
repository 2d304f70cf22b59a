<!--
  Acrobot: a double pendulum actuated at the elbow only (tnctl shipped mechanism).

  Geometry, masses, centres of mass, inertias and the elbow's torque limit are those identified for
  the DFKI underactuated-lab double pendulum, design C.1, model 1.0 (its model_parameters.yml:
  l1 0.2, l2 0.3 m; m1 0.5234602302310271, m2 0.6255677234174437 kg; centres of mass r1 0.2 and
  r2 0.25569305436052964 m from the joints; inertias about the joints I1 0.031887199591513114 and
  I2 0.05086984812807257 kg m^2; viscous damping b1 = b2 = 0.001 N m s/rad; 6 N m on the elbow, the
  torque limit of DFKI's acrobot leaderboards). The inertias below are about the centres of mass,
  I - m r^2 converted in exact arithmetic and written to the double's 17 digits:
  I1 - m1 r1^2 = 0.01094879038227203, I2 - m2 r2^2 = 0.009970894693799519
  (tests/test_dfki.py checks MuJoCo's accelerations against DFKI's equations of motion to 1e-9).
  As in that project's acrobot simulations, Coulomb friction and motor inertia are left out.

  Conventions as for the double pendulum (docs/plant.md): angles from the upright vertical about +y,
  the elbow relative to link 1; upright is (0, 0). Geoms are visual only.
-->
<mujoco model="acrobot">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <default class="visual">
      <geom type="capsule" contype="0" conaffinity="0" group="1" density="0" mass="0"/>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="0 -2 2" dir="0 1 -1"/>
    <camera name="side" pos="0 -2 0.3" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <geom name="base" type="box" size="0.04 0.04 0.02" pos="0 0 -0.02" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.001"/>
      <inertial pos="0 0 0.2" mass="0.5234602302310271" diaginertia="0.01094879038227203 0.01094879038227203 1e-6"/>
      <geom name="link1_geom" class="visual" size="0.015" fromto="0 0 0 0 0 0.2" rgba="0.2 0.5 0.9 1"/>
      <body name="link2" pos="0 0 0.2">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.001"/>
        <inertial pos="0 0 0.25569305436052964" mass="0.6255677234174437" diaginertia="0.009970894693799519 0.009970894693799519 1e-6"/>
        <geom name="link2_geom" class="visual" size="0.015" fromto="0 0 0 0 0 0.3" rgba="0.9 0.5 0.2 1"/>
        <site name="tip" pos="0 0 0.3" size="0.01"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="elbow" joint="elbow" gear="1" ctrlrange="-6 6"/>
  </actuator>

  <sensor>
    <!-- Encoder-class position sensors, as on the hardware: DFKI's AK80-6 motors read a 12-bit absolute encoder
         on the rotor, before the 6:1 transmission, 2 pi / (4096 * 6) = 2.6e-4 rad per count at the joint (a
         quantisation std of 7.4e-5 rad; 1e-4 here). tnctl's plant applies the noise (MuJoCo does not); it is every
         command's default measurement noise on this mechanism (docs/plant.md). -->
    <jointpos name="shoulder_pos" joint="shoulder" noise="0.0001"/>
    <jointpos name="elbow_pos" joint="elbow" noise="0.0001"/>
  </sensor>

  <custom>
    <!-- The swing-up's length, s (tnctl.control.swingup): a 2 s plan reaches the balance band at 3.2 s, the default
         3 s one at 4.4 s (median of 10 seeds); the MPC's catch after the plan is what takes the time (docs/control.md). -->
    <numeric name="swingup_seconds" data="2"/>
  </custom>

  <keyframe>
    <!-- The default start of every command: 0.02 rad off upright at the shoulder, at rest. -->
    <key name="start" qpos="0.02 0" qvel="0 0"/>
  </keyframe>
</mujoco>
