<!--
  Cart double pendulum: a cart on a track of finite length, driven by a force, with two unactuated
  poles hinged on it (tnctl shipped mechanism).

  Geometry, masses (geom-derived at density 1000), damping, track length and force limit are those
  of gymnasium's InvertedDoublePendulum (mujoco/inverted_double_pendulum.xml, v5): a cart capsule of
  radius 0.1 m and half-length 0.1 m (10.47 kg), two pole capsules of radius 0.045 m and length 0.6 m
  (4.20 kg each), damping 0.05 on every joint, the cart's slide limited to +-1 m, the force
  +-500 N (gymnasium: control +-1 times gear 500, written here as a force in N with gear 1).
  Changed from gymnasium: timestep 1 ms with RK4 (gymnasium: 10 ms, stepped 5 times per action)
  and gravity exactly vertical (gymnasium adds 1e-5 along x).

  Conventions as for the double pendulum (docs/plant.md): the cart's position in m along +x, the
  pole angles from the upright vertical about +y, pole 2 relative to pole 1; upright at the track's
  centre is (0, 0, 0). Geoms are visual only.
-->
<mujoco model="cart_double_pendulum">
  <compiler angle="radian" autolimits="true" inertiafromgeom="true"/>
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <joint damping="0.05"/>
    <geom contype="0" conaffinity="0"/>
  </default>

  <worldbody>
    <light name="key" pos="0 -4 3" dir="0 1 -0.7"/>
    <camera name="side" pos="0 -4 0.6" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <geom name="rail" type="capsule" pos="0 0 0" quat="0.707107 0 0.707107 0" size="0.02 1" density="0" mass="0" rgba="0.3 0.3 0.7 1"/>
    <body name="cart" pos="0 0 0">
      <joint name="cart" type="slide" axis="1 0 0" range="-1 1"/>
      <geom name="cart" type="capsule" quat="0.707107 0 0.707107 0" size="0.1 0.1" rgba="0.7 0.7 0 1"/>
      <body name="pole1" pos="0 0 0">
        <joint name="hinge1" type="hinge" axis="0 1 0"/>
        <geom name="pole1" type="capsule" fromto="0 0 0 0 0 0.6" size="0.045" rgba="0 0.7 0.7 1"/>
        <body name="pole2" pos="0 0 0.6">
          <joint name="hinge2" type="hinge" axis="0 1 0"/>
          <geom name="pole2" type="capsule" fromto="0 0 0 0 0 0.6" size="0.045" rgba="0 0.7 0.7 1"/>
          <site name="tip" pos="0 0 0.6" size="0.01"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="cart" joint="cart" gear="1" ctrlrange="-500 500"/>
  </actuator>

  <!-- Position encoders, as on a laboratory cart-pendulum (e.g. 4096 counts a turn on the poles, 1.5 mrad a count):
       0.0005 rad (m on the cart) of noise, the plant's default measurement noise on this mechanism. MuJoCo does not
       apply sensor noise; tnctl's plant does (docs/plant.md). -->
  <sensor>
    <jointpos name="cart_pos" joint="cart" noise="0.0005"/>
    <jointpos name="hinge1_pos" joint="hinge1" noise="0.0005"/>
    <jointpos name="hinge2_pos" joint="hinge2" noise="0.0005"/>
  </sensor>

  <!-- The controllers' default force weight, per N^2: 1 (a torque's of 1 N m) brings the cart back in 10 s;
       1e-4 in about one (docs/plant.md). -->
  <custom>
    <numeric name="control_r" data="1e-4"/>
  </custom>
  <keyframe>
    <!-- The default start of every command: pole 1 0.02 rad off upright, the cart at the centre, at rest. -->
    <key name="start" qpos="0 0.02 0" qvel="0 0 0"/>
  </keyframe>
</mujoco>
