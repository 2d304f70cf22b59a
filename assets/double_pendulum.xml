<!--
  Torque-limited double inverted pendulum (tnctl plant).

  Conventions (docs/plant.md): theta1 = shoulder angle from the upright vertical, theta2 = elbow
  angle relative to link 1, both about +y. Upright is (0, 0). SI units throughout.
  Mass, centre of mass and inertia are explicit <inertial> elements; geoms are visual only
  (contype/conaffinity 0, no mass), so a parameter set can change each physical quantity alone.
  Link 1's length is the position of body link2 in link1's frame; link 2's length is the site tip.
-->
<mujoco model="double_pendulum">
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
    <camera name="side" pos="0 -3 0.5" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <geom name="base" type="box" size="0.05 0.05 0.02" pos="0 0 -0.02" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1"/>
      <inertial pos="0 0 0.25" mass="0.2" diaginertia="0.0041667 0.0041667 1e-6"/>
      <geom name="link1_geom" class="visual" size="0.02" fromto="0 0 0 0 0 0.5" rgba="0.2 0.5 0.9 1"/>
      <body name="link2" pos="0 0 0.5">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.1"/>
        <inertial pos="0 0 0.25" mass="0.2" diaginertia="0.0041667 0.0041667 1e-6"/>
        <geom name="link2_geom" class="visual" size="0.02" fromto="0 0 0 0 0 0.5" rgba="0.9 0.5 0.2 1"/>
        <site name="tip" pos="0 0 0.5" size="0.01"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1" ctrlrange="-1.5 1.5"/>
    <motor name="elbow" joint="elbow" gear="1" ctrlrange="-1.5 1.5"/>
  </actuator>

  <sensor>
    <jointpos name="shoulder_pos" joint="shoulder"/>
    <jointpos name="elbow_pos" joint="elbow"/>
  </sensor>
</mujoco>
