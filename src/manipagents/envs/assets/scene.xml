<!-- Shared scene: physics options, table, lights, front camera (robosuite-like layout:
     table top at z = 0.8 m, gripper approaching from -x, front camera at +x). -->
<mujoco>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="1"
          iterations="20" ls_iterations="8" tolerance="1e-6"/>
  <size memory="2M"/>
  <visual>
    <global offwidth="256" offheight="256"/>
    <quality offsamples="0" shadowsize="0"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="1 0.005 0.0001"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
  </default>
  <asset>
    <material name="table" rgba="0.55 0.45 0.35 1"/>
    <material name="floor" rgba="0.3 0.32 0.35 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" castshadow="false" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="1" conaffinity="1"/>
    <body name="table">
      <geom name="table_top" type="box" pos="0 0 0.775" size="0.4 0.4 0.025" material="table"
            contype="1" conaffinity="1"/>
      <geom class="visual" type="box" pos="0 0 0.375" size="0.05 0.05 0.375" material="table"/>
    </body>
    <camera name="agentview" pos="0.4 0 1.25" xyaxes="0 1 0 -0.664 0 0.747" fovy="45"/>
  </worldbody>
</mujoco>
