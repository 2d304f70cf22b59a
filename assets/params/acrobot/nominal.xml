<!-- The nominal acrobot: the defaults of assets/acrobot.xml (DFKI design C.1, model 1.0), stated explicitly. -->
<params name="nominal" description="nominal acrobot (DFKI design C.1, model 1.0)">
  <joint name="shoulder" damping="0.001"/>
  <joint name="elbow" damping="0.001"/>
  <body name="link1" mass="0.5234602302310271" com="0.2" inertia="0.01094879038227203"/>
  <body name="link2" mass="0.6255677234174437" com="0.25569305436052964" inertia="0.009970894693799519"/>
</params>
