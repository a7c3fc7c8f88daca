<!-- PickPlaceCan: move the can from the large source bin (y < 0) into the smaller target
     bin (y > 0). Bin floors are the table top; walls are 5 cm high. -->
<mujoco model="pick_place_can">
  <include file="scene.xml"/>
  <include file="gripper.xml"/>
  <asset>
    <material name="bin" rgba="0.45 0.3 0.2 1"/>
    <material name="target_bin" rgba="0.25 0.35 0.55 1"/>
  </asset>
  <worldbody>
    <body name="source_bin" pos="0 -0.2 0.8">
      <geom type="box" pos="0 0.105 0.025" size="0.11 0.005 0.025" material="bin"/>
      <geom type="box" pos="0 -0.105 0.025" size="0.11 0.005 0.025" material="bin"/>
      <geom type="box" pos="0.105 0 0.025" size="0.005 0.1 0.025" material="bin"/>
      <geom type="box" pos="-0.105 0 0.025" size="0.005 0.1 0.025" material="bin"/>
    </body>
    <body name="target_bin" pos="0 0.2 0.8">
      <geom type="box" pos="0 0.065 0.025" size="0.07 0.005 0.025" material="target_bin"/>
      <geom type="box" pos="0 -0.065 0.025" size="0.07 0.005 0.025" material="target_bin"/>
      <geom type="box" pos="0.065 0 0.025" size="0.005 0.06 0.025" material="target_bin"/>
      <geom type="box" pos="-0.065 0 0.025" size="0.005 0.06 0.025" material="target_bin"/>
    </body>
    <body name="can" pos="0 -0.2 0.86">
      <freejoint name="can_free"/>
      <geom name="can" type="cylinder" size="0.03 0.06" density="300" rgba="0.75 0.1 0.1 1"
            contype="1" conaffinity="3"/>
      <geom class="visual" type="cylinder" pos="0 0 0.045" size="0.0305 0.012" rgba="0.9 0.9 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
