<!-- A changed acrobot: a 0.15 kg payload on link 2 (its mass +24 %, centre of mass 2 cm further out) and ten times
     the shoulder's damping. -->
<params name="changed" description="acrobot with a payload on link 2 and a stiffer shoulder bearing">
  <joint name="shoulder" damping="0.01"/>
  <body name="link2" mass="0.7755677234174437" com="0.27569305436052964"/>
</params>
