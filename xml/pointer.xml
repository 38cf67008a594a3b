<!-- Pointer scene (paper Section 3.3, Fig. 13): the two-finger hand of hand.xml plus a blade
hinged about the vertical axis at (0.055, 0, 0.06), within reach of both fingertips. The hinge
is damped and has no stiffness and no gravity torque (vertical axis), so the blade turns only
when a fingertip pushes it. The only contacts are the two fingertip x blade pairs below.
-->
<mujoco model="two_finger_pointer">
  <include file="hand.xml"/>

  <worldbody>
    <body name="pointer" pos="0.055 0 0.06">
      <joint name="pointer" type="hinge" axis="0 0 1" limited="false" damping="0.002"
             armature="0.0002"/>
      <geom name="pivot" type="cylinder" size="0.006 0.012" rgba="0.3 0.3 0.3 1"/>
      <geom name="blade" type="capsule" size="0.006" fromto="-0.035 0 0 0.035 0 0" density="500"
            rgba="0.2 0.4 0.9 1"/>
      <geom name="needle" type="box" size="0.012 0.002 0.002" pos="0.03 0 0.007"
            rgba="1 1 1 1"/>
    </body>
  </worldbody>

  <contact>
    <pair name="f1_blade" geom1="f1_tip" geom2="blade" condim="3" friction="0.5 0.5 0.005"/>
    <pair name="f2_blade" geom1="f2_tip" geom2="blade" condim="3" friction="0.5 0.5 0.005"/>
  </contact>

  <sensor>
    <jointpos name="pointer_pos" joint="pointer"/>
    <jointvel name="pointer_vel" joint="pointer"/>
  </sensor>
</mujoco>
