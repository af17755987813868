<!--
  A parallel-jaw gripper for grasp trials (included by core/physics/scene.py).

  Hand frame = the grasp pose's frame (core.grasps): origin = tool centre point between the
  pads, x = closing direction (the fingers move along +-x), y = finger width, z = approach
  (from the hand towards the object). The pads span z in [-0.035, 0.012] (12 mm of fingertip
  beyond the tool centre point), the palm sits behind them at z in [-0.063, -0.043].

  Each finger is a slide joint whose coordinate is the distance of its pad's inner face from
  the hand's yz-plane (0 = closed, 0.05 = fully open; jaw opening = left + right), driven by a
  position actuator whose force range (the grip force) the trial sets. The hand is a free body
  held to the mocap body "hand_target" by a weld; all its bodies are gravity compensated.
  Collision classes: hand geoms (contype 2, conaffinity 1) touch the object and the table
  (contype 1, conaffinity 1) but never each other.
-->
<mujoco model="parallel_jaw">
  <default>
    <default class="hand">
      <geom contype="2" conaffinity="1" condim="4" rgba="0.35 0.37 0.42 1"/>
      <default class="pad">
        <geom priority="1" friction="1.0 0.005 0.0001" condim="4" rgba="0.15 0.15 0.15 1"/>
      </default>
      <joint type="slide" range="0 0.05" limited="true" damping="20" armature="0.02"/>
    </default>
  </default>

  <worldbody>
    <body name="hand_target" mocap="true"/>
    <body name="hand" childclass="hand" gravcomp="1">
      <freejoint name="hand"/>
      <geom name="palm" type="box" size="0.064 0.016 0.01" pos="0 0 -0.053" mass="0.4"/>
      <body name="finger_left" gravcomp="1">
        <joint name="finger_left" axis="-1 0 0"/>
        <geom name="pad_left" class="pad" type="box" size="0.002 0.01 0.0235"
              pos="-0.002 0 -0.0115" mass="0.01"/>
        <geom name="finger_left" type="box" size="0.004 0.011 0.0275"
              pos="-0.008 0 -0.0155" mass="0.05"/>
      </body>
      <body name="finger_right" gravcomp="1">
        <joint name="finger_right" axis="1 0 0"/>
        <geom name="pad_right" class="pad" type="box" size="0.002 0.01 0.0235"
              pos="0.002 0 -0.0115" mass="0.01"/>
        <geom name="finger_right" type="box" size="0.004 0.011 0.0275"
              pos="0.008 0 -0.0155" mass="0.05"/>
      </body>
    </body>
  </worldbody>

  <equality>
    <weld name="hand_weld" body1="hand" body2="hand_target" solref="0.01 1"/>
  </equality>

  <actuator>
    <!-- ctrl = target pad position (m); below 0 so that a closing finger saturates at the
         force limit when it meets the object -->
    <position name="finger_left" joint="finger_left" kp="2000" ctrlrange="-0.05 0.05"
              forcelimited="true" forcerange="-40 40"/>
    <position name="finger_right" joint="finger_right" kp="2000" ctrlrange="-0.05 0.05"
              forcelimited="true" forcerange="-40 40"/>
  </actuator>
</mujoco>
