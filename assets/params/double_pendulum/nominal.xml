<!-- The nominal plant: the defaults of assets/double_pendulum.xml (docs/plant.md), stated explicitly. -->
<params name="nominal" description="nominal double pendulum (paper section 3)">
  <joint name="shoulder" damping="0.1"/>
  <joint name="elbow" damping="0.1"/>
  <body name="link1" mass="0.2" com="0.25" inertia="0.0041667"/>
  <body name="link2" mass="0.2" com="0.25" inertia="0.0041667"/>
</params>
