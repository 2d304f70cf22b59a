<!-- The paper's changed plant (section 4): shoulder damping 0.1 -> 0.01, link 2 mass 0.2 -> 0.3 kg.
     Link 2's inertia scales with its mass (same beam, heavier material): 0.0041667 * 1.5. -->
<params name="changed" description="paper's changed plant: c1 = 0.01, m2 = 0.3 kg">
  <joint name="shoulder" damping="0.01"/>
  <body name="link2" mass="0.3" inertia="0.00625"/>
</params>
