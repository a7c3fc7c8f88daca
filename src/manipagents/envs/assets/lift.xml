<!-- Lift: pick up a 4 cm cube from the centre of the table. -->
<mujoco model="lift">
  <include file="scene.xml"/>
  <include file="gripper.xml"/>
  <worldbody>
    <body name="cube" pos="0 0 0.82">
      <freejoint name="cube_free"/>
      <geom name="cube" type="box" size="0.02 0.02 0.02" density="500" rgba="0.8 0.15 0.15 1"
            contype="1" conaffinity="3"/>
    </body>
  </worldbody>
</mujoco>
