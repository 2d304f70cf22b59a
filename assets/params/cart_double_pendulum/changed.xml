<!-- A changed cart double pendulum: pole 2 a quarter heavier (4.20 -> 5.25 kg, its inertia scaled with it) and ten
     times the cart's damping on its track. -->
<params name="changed" description="cart double pendulum with a heavier pole 2 and a stiffer cart">
  <joint name="cart" damping="0.5"/>
  <geom name="pole2" mass="5.25"/>
</params>
