<!--
  Acrobot: a double pendulum actuated at the elbow only (tnctl shipped mechanism).

  Geometry, masses, centres of mass, inertias and the elbow's torque limit are those identified for
  the DFKI underactuated-lab double pendulum, design C.1, model 1.0 (l1 0.2 m, l2 0.3 m, m1 0.523 kg,
  m2 0.626 kg, centres of mass 0.2 m and 0.256 m from the joints, inertias 0.0319 and 0.0509 kg m^2
  about the joints, viscous damping 0.001 N m s/rad, acrobot torque limit 6 N m on the elbow). The
  inertias below are about the centres of mass (joint inertia minus m r^2). As in that project's
  acrobot simulations, Coulomb friction and motor inertia are left out.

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
      <inertial pos="0 0 0.2" mass="0.5234602" diaginertia="0.0109327 0.0109327 1e-6"/>
      <geom name="link1_geom" class="visual" size="0.015" fromto="0 0 0 0 0 0.2" rgba="0.2 0.5 0.9 1"/>
      <body name="link2" pos="0 0 0.2">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.001"/>
        <inertial pos="0 0 0.2556931" mass="0.6255677" diaginertia="0.0099711 0.0099711 1e-6"/>
        <geom name="link2_geom" class="visual" size="0.015" fromto="0 0 0 0 0 0.3" rgba="0.9 0.5 0.2 1"/>
        <site name="tip" pos="0 0 0.3" size="0.01"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="elbow" joint="elbow" gear="1" ctrlrange="-6 6"/>
  </actuator>

  <keyframe>
    <!-- The default start of every command: 0.02 rad off upright at the shoulder, at rest. -->
    <key name="start" qpos="0.02 0" qvel="0 0"/>
  </keyframe>
</mujoco>
