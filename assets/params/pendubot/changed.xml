<!-- A changed pendubot: the acrobot's changed set on the pendubot's hardware, a 0.15 kg payload on link 2 (its mass
     +24 %, centre of mass 2 cm further out) and ten times the elbow's damping (the unactuated joint's bearing). -->
<params name="changed" description="pendubot with a payload on link 2 and a stiffer elbow bearing">
  <joint name="elbow" damping="0.01"/>
  <body name="link2" mass="0.7755677234174437" com="0.27569305436052964"/>
</params>
