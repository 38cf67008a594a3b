<!-- Two-finger hand (paper Section 3.1, Fig. 8): the reach scene.

Each finger has three actuated hinges: abduction (about x, moves the tip sideways in y) and two
flexion joints (about y, bend the finger towards +x). Position servos (kp 0.5 N m/rad, ctrlrange
= joint range, torque limit 0.3 N m). Collisions are all off (contype = conaffinity = 0);
scenes that need contact add explicit <contact><pair> elements (see pointer.xml).
Solver iterations / timestep are overwritten from EnvConfig at load time (dexjax.envs.hand).
-->
<mujoco model="two_finger_hand">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="2" ls_iterations="4" integrator="Euler">
    <flag eulerdamp="enable"/>
  </option>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" density="1000"/>
    <joint armature="0.001" damping="0.03" limited="true"/>
    <position kp="0.5" forcerange="-0.3 0.3"/>
    <default class="abd">
      <joint axis="1 0 0" range="-0.5 0.5"/>
      <position ctrlrange="-0.5 0.5"/>
    </default>
    <default class="flex1">
      <joint axis="0 1 0" range="-0.3 1.4"/>
      <position ctrlrange="-0.3 1.4"/>
    </default>
    <default class="flex2">
      <joint axis="0 1 0" range="0 1.6"/>
      <position ctrlrange="0 1.6"/>
    </default>
    <default class="link">
      <geom type="capsule" size="0.008" rgba="0.75 0.6 0.45 1"/>
    </default>
    <default class="tip">
      <geom type="sphere" size="0.01" rgba="0.9 0.3 0.3 1"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.3 0.35 0.4"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0.05 0 0.6" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <light name="side" pos="0.4 -0.4 0.4" dir="-1 1 -1" diffuse="0.4 0.4 0.4"/>
    <camera name="fixed" pos="0.33 -0.27 0.24" xyaxes="0.63 0.77 0 -0.35 0.29 0.89" fovy="45"/>
    <geom name="floor" type="plane" size="0.3 0.3 0.01" pos="0 0 -0.03" material="grid"/>
    <geom name="palm" type="box" size="0.02 0.05 0.01" pos="0 0 -0.01" rgba="0.4 0.4 0.45 1"/>

    <body name="f1_base" pos="0 0.03 0">
      <joint name="f1_abd" class="abd"/>
      <geom name="f1_knuckle" type="sphere" size="0.01" rgba="0.4 0.4 0.45 1"/>
      <body name="f1_prox">
        <joint name="f1_flex1" class="flex1"/>
        <geom name="f1_prox" class="link" fromto="0 0 0 0 0 0.05"/>
        <body name="f1_dist" pos="0 0 0.05">
          <joint name="f1_flex2" class="flex2"/>
          <geom name="f1_dist" class="link" fromto="0 0 0 0 0 0.04"/>
          <geom name="f1_tip" class="tip" pos="0 0 0.04"/>
          <site name="f1_tip" pos="0 0 0.04" size="0.004"/>
        </body>
      </body>
    </body>

    <body name="f2_base" pos="0 -0.03 0">
      <joint name="f2_abd" class="abd"/>
      <geom name="f2_knuckle" type="sphere" size="0.01" rgba="0.4 0.4 0.45 1"/>
      <body name="f2_prox">
        <joint name="f2_flex1" class="flex1"/>
        <geom name="f2_prox" class="link" fromto="0 0 0 0 0 0.05"/>
        <body name="f2_dist" pos="0 0 0.05">
          <joint name="f2_flex2" class="flex2"/>
          <geom name="f2_dist" class="link" fromto="0 0 0 0 0 0.04"/>
          <geom name="f2_tip" class="tip" pos="0 0 0.04" rgba="0.3 0.8 0.3 1"/>
          <site name="f2_tip" pos="0 0 0.04" size="0.004"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="f1_abd" joint="f1_abd" class="abd"/>
    <position name="f1_flex1" joint="f1_flex1" class="flex1"/>
    <position name="f1_flex2" joint="f1_flex2" class="flex2"/>
    <position name="f2_abd" joint="f2_abd" class="abd"/>
    <position name="f2_flex1" joint="f2_flex1" class="flex1"/>
    <position name="f2_flex2" joint="f2_flex2" class="flex2"/>
  </actuator>

  <sensor>
    <jointpos name="f1_abd_pos" joint="f1_abd"/>
    <jointpos name="f1_flex1_pos" joint="f1_flex1"/>
    <jointpos name="f1_flex2_pos" joint="f1_flex2"/>
    <jointpos name="f2_abd_pos" joint="f2_abd"/>
    <jointpos name="f2_flex1_pos" joint="f2_flex1"/>
    <jointpos name="f2_flex2_pos" joint="f2_flex2"/>
    <jointvel name="f1_abd_vel" joint="f1_abd"/>
    <jointvel name="f1_flex1_vel" joint="f1_flex1"/>
    <jointvel name="f1_flex2_vel" joint="f1_flex2"/>
    <jointvel name="f2_abd_vel" joint="f2_abd"/>
    <jointvel name="f2_flex1_vel" joint="f2_flex1"/>
    <jointvel name="f2_flex2_vel" joint="f2_flex2"/>
    <actuatorfrc name="f1_abd_frc" actuator="f1_abd"/>
    <actuatorfrc name="f1_flex1_frc" actuator="f1_flex1"/>
    <actuatorfrc name="f1_flex2_frc" actuator="f1_flex2"/>
    <actuatorfrc name="f2_abd_frc" actuator="f2_abd"/>
    <actuatorfrc name="f2_flex1_frc" actuator="f2_flex1"/>
    <actuatorfrc name="f2_flex2_frc" actuator="f2_flex2"/>
  </sensor>
</mujoco>
