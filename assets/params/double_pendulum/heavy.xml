<!-- A change the fixed-model MPC does not cope with (docs/experiments.md): the paper's changed
     plant with link 2 heavier still, 0.2 -> 0.5 kg, its inertia scaled with the mass (0.0041667 * 2.5). -->
<params name="heavy" description="c1 = 0.01, m2 = 0.5 kg: beyond what the fixed TN-MPC holds">
  <joint name="shoulder" damping="0.01"/>
  <body name="link2" mass="0.5" inertia="0.01041675"/>
</params>
