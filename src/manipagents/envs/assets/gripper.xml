<!-- Parallel-jaw gripper driven in end-effector space.
     The hand is a free body welded to the mocap body "hand_target"; the task moves the
     mocap target once per control step and MuJoCo's weld constraint pulls the hand there
     during the physics substeps. The hand frame's +z axis is the approach axis (pointing
     down at rest, hand quaternion (w, x, y, z) = (0, 1, 0, 0)); the fingers slide along
     the hand's y axis and are driven by position actuators. The site "grip_site" (centre
     between the finger pads) is the end effector. -->
<mujoco>
  <default>
    <default class="finger">
      <geom type="box" friction="1.5 0.05 0.0002" condim="4" rgba="0.2 0.2 0.2 1"
            contype="2" conaffinity="1" solref="0.01 1" solimp="0.95 0.99 0.001"/>
      <joint type="slide" axis="0 1 0" damping="150" armature="0.01"/>
    </default>
  </default>
  <worldbody>
    <body name="hand_target" mocap="true" pos="-0.1 0 1.0" quat="0 1 0 0"/>
    <body name="hand" pos="-0.1 0 1.0" quat="0 1 0 0" gravcomp="1">
      <freejoint name="hand_free"/>
      <inertial pos="0 0 0.02" mass="0.5" diaginertia="0.001 0.001 0.001"/>
      <geom name="palm" type="box" pos="0 0 0.02" size="0.02 0.055 0.02" rgba="0.85 0.85 0.85 1"
            contype="2" conaffinity="1"/>
      <geom class="visual" type="cylinder" pos="0 0 -0.03" size="0.025 0.03" rgba="0.85 0.85 0.85 1"/>
      <site name="grip_site" pos="0 0 0.085" size="0.004" rgba="1 0 0 0.5" group="4"/>
      <camera name="robot0_eye_in_hand" pos="0.03 0 0.025" xyaxes="0 1 0 0.985 0 0.17" fovy="75"/>
      <body name="finger_left" pos="0 0 0.04" gravcomp="1">
        <joint name="finger_left" class="finger" range="0 0.04"/>
        <inertial pos="0 0.008 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="finger_left" class="finger" pos="0 0.008 0.03" size="0.01 0.008 0.03"/>
      </body>
      <body name="finger_right" pos="0 0 0.04" gravcomp="1">
        <joint name="finger_right" class="finger" range="-0.04 0"/>
        <inertial pos="0 -0.008 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="finger_right" class="finger" pos="0 -0.008 0.03" size="0.01 0.008 0.03"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="hand" body2="finger_left"/>
    <exclude body1="hand" body2="finger_right"/>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <equality>
    <weld name="hand_weld" body1="hand_target" body2="hand" solref="0.02 1" solimp="0.99 0.999 0.001"/>
  </equality>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="1000" ctrlrange="0 0.04" forcerange="-40 40"/>
    <position name="finger_right" joint="finger_right" kp="1000" ctrlrange="-0.04 0" forcerange="-40 40"/>
  </actuator>
</mujoco>
